"""What the command lines share: the parser (a usage error is one line), argparse types for numbers
and overrides, the check of output paths before a run, and the option groups of the bus and of
rerun with the typed values they turn into (one definition each).

rerun's flags are defined without importing rerun: importing it costs about 0.6 s, which `--help`
and every run without rerun should not pay. `add_script_args` defines the flags of
`rr.script_add_args` (same names, destinations, actions, types and defaults: a test compares them
with rerun's own, so an upgrade that changes them is caught); only the help texts are this bench's.
"""

from __future__ import annotations

import argparse
import importlib.util
import math
import os
import textwrap
from pathlib import Path

from mr_hil.canbus import ASAMMDF_MISSING, BUS_LOAD_LIMIT
from mr_hil.canbus.bus import HOST_LOCAL_HOP_LIMIT, VIRTUAL_GROUP, VIRTUAL_PORT, BusError, BusOptions
from mr_hil.node.life import NodeSettings
from mr_hil.recording.options import DEFAULT_URL, DEFAULT_VERTICAL_SCALE, GRPC_PORT, WEB_PORT, RerunOptions


class Parser(argparse.ArgumentParser):
    """argparse's parser whose usage errors are one line: the problem, then where the options are
    explained (not the usage block, in which a one-line reason got lost)."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def exit_status(codes: dict[int, str]) -> str:
    """The 'exit status' paragraph of a command's --help, from its table (the guide's exit-code table
    is built from the same tables: mr_hil.cli.reference)."""
    lines = ["exit status:"]
    for code, meaning in codes.items():
        lines += textwrap.wrap(meaning, 96, initial_indent=f"  {code:<5}", subsequent_indent=" " * 7)
    return "\n".join(lines)


def _number(text: str, convert, kind: str, ok, must: str):
    """An argparse type's value: text converted, and checked (ArgumentTypeError names what is wrong)."""
    try:
        value = convert(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not {kind}") from None
    if not ok(value):
        raise argparse.ArgumentTypeError(f"{text!r} {must}")
    return value


def positive_float(text: str) -> float:
    return _number(text, float, "a number", lambda v: math.isfinite(v) and v > 0, "must be a positive finite number")


def nonnegative_float(text: str) -> float:
    return _number(text, float, "a number", lambda v: math.isfinite(v) and v >= 0, "must be a finite number >= 0")


def positive_int(text: str) -> int:
    return _number(text, int, "a whole number", lambda v: v >= 1, "must be at least 1")


def _override(text: str, example: str) -> tuple[str, object]:
    key, sep, value = text.partition("=")
    key = key.strip()
    if not sep or "." not in key:
        raise argparse.ArgumentTypeError(f"{text!r}: expected SECTION.KEY=VALUE, e.g. {example}")
    from mr_hil.settings import parse_value  # lazy: tomllib costs about 10 ms, which --help must not pay

    return key, parse_value(value)


def override(text: str) -> tuple[str, object]:
    """--set SECTION.KEY=VALUE of the car's parameters -> ("section.key", value); VALUE is read as
    TOML (1300, [30, 30, 30, 30], "abs"), else taken as text; checked where the file is loaded."""
    return _override(text, "body.mass_kg=1300")


def calibration_override(text: str) -> tuple[str, object]:
    """--set SECTION.KEY=VALUE of the ECU's calibration, as `override`."""
    return _override(text, "pid.p_v_per_m=50")


def _port(text: str) -> int:
    return _number(text, int, "a port number", lambda v: 1 <= v <= 65535, "must be a port number, 1..65535")


def _scale(text: str) -> float:
    return _number(text, float, "a number", lambda v: math.isfinite(v) and 0.1 <= v <= 50, "must be between 0.1 and 50")


# -- output paths ----------------------------------------------------------------------------------
def output_problem(path, folder: bool) -> str | None:
    """Why nothing could be written at `path` (a folder, or a file), or None. Asked before a run
    (creating nothing), so that a run is never lost at its end for want of a place to write it."""
    path = Path(path).absolute()
    if path.exists() and path.is_dir() != folder:
        return "is a file, not a folder" if folder else "is a folder, not a file"
    start = path if folder else path.parent
    existing = next(p for p in (start, *start.parents) if p.exists())
    if not existing.is_dir():
        return f"{existing} is a file, not a folder"
    if not os.access(existing, os.W_OK | os.X_OK):
        return f"no permission to write in {existing}"
    return None


def check_outputs(ap: argparse.ArgumentParser, folders: dict, files: dict | None = None) -> None:
    """Refuse (exit 2, one line) output folders and files, by option, that could not be written
    (an .mf4 file also without asammdf to write it)."""
    for outputs, folder in ((folders, True), (files or {}, False)):
        for flag, path in outputs.items():
            problem = None if path is None else output_problem(path, folder)
            if problem:
                ap.error(f"{flag} {path}: {problem}")
            if not folder and path is not None and Path(path).suffix.lower() == ".mf4":
                require_asammdf(ap, f"{flag} {path}")


def require_asammdf(ap: argparse.ArgumentParser, what: str) -> None:
    """Refuse (exit 2) an MDF4 output before the run when asammdf is not installed (found, not imported:
    importing it costs 0.5 s)."""
    if importlib.util.find_spec("asammdf") is None:
        ap.error(f"{what}: {ASAMMDF_MISSING}")


# -- the bus -------------------------------------------------------------------------------------
PORT_VARIABLE = "MR_HIL_PORT"


def add_bus_arguments(ap: argparse.ArgumentParser, default_note: str = "") -> None:
    g = ap.add_argument_group("CAN bus")
    g.add_argument("--bus", metavar="INTERFACE", default=None,
                   help="'virtual' (host-local, between processes, no setup), 'config' (python-can's "
                        "configuration: ~/.canrc, CAN_INTERFACE), 'unix' (opt-in, faster lockstep when both ends "
                        "are this project's plant-emulator and controller; not CAN, python-can ECUs cannot join), "
                        "or any python-can interface (socketcan, pcan, vector, ...)" + default_note)
    g.add_argument("--channel", metavar="CH", default=None,
                   help=f"interface channel; for virtual, the IPv4 multicast group (default {VIRTUAL_GROUP}); for "
                        "unix, the folder of its sockets (default one per --port in the temporary directory)")
    g.add_argument("--port", type=int, metavar="N", default=None,
                   help=f"UDP port of the virtual bus (default ${PORT_VARIABLE}, else {VIRTUAL_PORT}); give each bench "
                        f"its own: `export {PORT_VARIABLE}=$(python -m mr_hil.cli.bus --free-port)` in its shell")
    g.add_argument("--hop-limit", type=int, metavar="N", default=None,
                   help="multicast hop limit of a udp_multicast bus, from whichever source (default 0: frames "
                        "never leave this host); N > 0 sends every frame onto the network, N routers far")


def bus_options(ap: argparse.ArgumentParser, args: argparse.Namespace, environment: bool = True) -> BusOptions:
    """The bus the options name; `environment`: $MR_HIL_PORT is the default --port (hil-test, which
    gives each case a free port of its own, takes only a typed --port for an external ECU)."""
    hop_limit = HOST_LOCAL_HOP_LIMIT if args.hop_limit is None else args.hop_limit  # None: not given
    try:
        port = args.port if args.port is not None or not environment else environment_port()
    except BusError as exc:
        ap.error(str(exc))
    return BusOptions(interface=args.bus, channel=args.channel, port=port, hop_limit=hop_limit)


def environment_port() -> int | None:
    """$MR_HIL_PORT, the default --port of every command of one shell (one bench per shell, like
    ROS_DOMAIN_ID); BusError naming the variable when it is not a port."""
    text = os.environ.get(PORT_VARIABLE, "").strip()
    if not text:
        return None
    if not text.isdigit() or not 1 <= int(text) <= 65535:
        raise BusError(f"{PORT_VARIABLE}={text!r} (in the environment) is not a UDP port (1..65535)")
    return int(text)


def node_settings(ap: argparse.ArgumentParser, node: str, args: argparse.Namespace) -> NodeSettings:
    """A bus process's settings from the options the plant and the controller share."""
    return NodeSettings(node, bus_options(ap, args), dbc=args.dbc, key_file=args.key, can_log=args.can_log,
                        bus_load_limit_pct=args.bus_load_limit or 100 * BUS_LOAD_LIMIT, rt_priority=args.rt_priority,
                        cpu=args.cpu)


# -- rerun ---------------------------------------------------------------------------------------
def add_script_args(parser) -> None:
    """The flags of rerun's `rr.script_add_args`, with help that says what they do here."""
    parser.add_argument("--headless", action="store_true",
                        help="accepted for rerun's scripts; this bench never opens a viewer by itself")
    parser.add_argument("--connect", dest="connect", action="store_true",
                        help=f"stream to a running viewer (start one with `rerun`); default {DEFAULT_URL}")
    parser.add_argument("--serve", dest="serve", action="store_true",
                        help="host rerun's web viewer and its gRPC server (on --bind, ports --web-viewer-port and "
                             "--serve-port) and stream to it; after the run it keeps serving until Ctrl-C")
    parser.add_argument("--url", type=str, default=None,
                        help="stream to the viewer at this rerun URL (implies --connect)")
    parser.add_argument("--save", type=str, default=None, metavar="FILE", help="write the recording to this .rrd file")
    parser.add_argument("--stdout", dest="stdout", action="store_true",
                        help="write the recording to standard output, e.g. `| rerun -` (add --quiet)")


def add_rerun_arguments(ap: argparse.ArgumentParser, *, scene: bool = False) -> None:
    """rerun's standard flags plus the shared recording id, --bind and (where drawn) the 3D scale."""
    group = ap.add_argument_group("rerun (off unless one of --save, --connect, --url, --serve, --stdout is given; "
                                  "--save combines with --connect/--url/--serve)")
    add_script_args(group)
    group.add_argument("--recording-id", metavar="ID", default=None,
                       help="rerun recording id (default: derived from the bus and the plant's run id, "
                            "so both processes of one run share it)")
    group.add_argument("--bind", metavar="IP", default="127.0.0.1",
                       help="address --serve listens on (default 127.0.0.1: this machine only; from another "
                            "machine use an SSH tunnel, see docs/guide/viewer.md; 0.0.0.0 opens it to the network)")
    group.add_argument("--serve-port", metavar="PORT", type=_port, default=GRPC_PORT,
                       help=f"--serve: the gRPC port viewers and the other process connect to (default {GRPC_PORT})")
    group.add_argument("--web-viewer-port", metavar="PORT", type=_port, default=WEB_PORT,
                       help=f"--serve: the web viewer's HTTP port (default {WEB_PORT})")
    if scene:
        group.add_argument("--vertical-scale", metavar="K", type=_scale, default=DEFAULT_VERTICAL_SCALE,
                           help="exaggerate vertical motion in rerun's 3D view K times (road, wheels, body heave, "
                                f"pitch and roll; labelled in the view; default {DEFAULT_VERTICAL_SCALE:g}, "
                                "1 = true scale); plots stay in true units")


def rerun_options(ap: argparse.ArgumentParser, args: argparse.Namespace) -> RerunOptions:
    """The rerun options given, refusing combinations that would drop one of them (exit 2 with the reason)."""
    if args.stdout and (args.save or args.connect or args.url or args.serve):
        ap.error("--stdout streams the recording to standard output; it combines with none of "
                 "--save, --connect, --url, --serve")
    if args.serve and (args.connect or args.url):
        ap.error("--serve hosts a viewer and streams to it; --connect/--url stream to another one: pick one")
    if args.serve and args.serve_port == args.web_viewer_port:
        ap.error(f"--serve-port and --web-viewer-port must differ (both {args.serve_port})")
    if args.url is not None and not args.url.startswith(("rerun://", "rerun+http://", "rerun+https://")):
        ap.error(f"--url {args.url!r}: a rerun URL starts with rerun://, rerun+http:// or rerun+https:// "
                 f"and ends in /proxy, e.g. {DEFAULT_URL}")
    return RerunOptions(save=args.save, connect=args.connect, url=args.url, serve=args.serve, stdout=args.stdout,
                        recording_id=args.recording_id, bind=args.bind, serve_port=args.serve_port,
                        web_viewer_port=args.web_viewer_port, vertical_scale=getattr(args, "vertical_scale", None))
