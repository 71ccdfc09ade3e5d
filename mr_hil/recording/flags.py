"""rerun's command-line flags, defined without importing rerun.

Importing rerun costs about 0.6 s, which `--help` and every run without rerun should not pay.
`add_script_args` defines the flags of `rr.script_add_args` (same names, destinations, actions,
types and defaults: a test compares them with rerun's own, so an upgrade that changes them is
caught); only the help texts are this bench's. `add_rerun_arguments` adds this bench's own.
"""

from __future__ import annotations

import argparse
import math

GRPC_PORT = 9876  # rerun's defaults
WEB_PORT = 9090
DEFAULT_URL = f"rerun+http://127.0.0.1:{GRPC_PORT}/proxy"
DEFAULT_VERTICAL_SCALE = 4.0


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
                            "machine use an SSH tunnel, see the README; 0.0.0.0 opens it to the network)")
    group.add_argument("--serve-port", metavar="PORT", type=_port, default=GRPC_PORT,
                       help=f"--serve: the gRPC port viewers and the other process connect to (default {GRPC_PORT})")
    group.add_argument("--web-viewer-port", metavar="PORT", type=_port, default=WEB_PORT,
                       help=f"--serve: the web viewer's HTTP port (default {WEB_PORT})")
    if scene:
        group.add_argument("--vertical-scale", metavar="K", type=_scale, default=DEFAULT_VERTICAL_SCALE,
                           help="exaggerate vertical motion in rerun's 3D view K times (road, wheels, body heave, "
                                f"pitch and roll; labelled in the view; default {DEFAULT_VERTICAL_SCALE:g}, "
                                "1 = true scale); plots stay in true units")


def _port(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a port number") from None
    if not 1 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"{text!r} must be a port number, 1..65535")
    return value


def _scale(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not (math.isfinite(value) and 0.1 <= value <= 50):
        raise argparse.ArgumentTypeError(f"{text!r} must be between 0.1 and 50")
    return value


def enabled(args: argparse.Namespace) -> bool:
    return bool(getattr(args, "save", None) or getattr(args, "connect", False) or getattr(args, "serve", False)
                or getattr(args, "stdout", False) or getattr(args, "url", None))


def check_arguments(ap: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Refuse rerun flag combinations that would drop one of them (exit 2 with the reason)."""
    if getattr(args, "stdout", False) and (args.save or args.connect or args.url or args.serve):
        ap.error("--stdout streams the recording to standard output; it combines with none of "
                 "--save, --connect, --url, --serve")
    if getattr(args, "serve", False) and (args.connect or args.url):
        ap.error("--serve hosts a viewer and streams to it; --connect/--url stream to another one: pick one")
    if getattr(args, "serve", False) and args.serve_port == args.web_viewer_port:
        ap.error(f"--serve-port and --web-viewer-port must differ (both {args.serve_port})")
    if args.url is not None and not args.url.startswith(("rerun://", "rerun+http://", "rerun+https://")):
        ap.error(f"--url {args.url!r}: a rerun URL starts with rerun://, rerun+http:// or rerun+https:// "
                 f"and ends in /proxy, e.g. {DEFAULT_URL}")
