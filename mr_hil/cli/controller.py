"""`controller`: the ECU process. Reads sensor frames, runs a law at a fixed rate, writes the
four damper commands and its status, over any python-can bus (default: host-local virtual).

Building the parser imports nothing heavy, so `--help` answers at once."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from mr_hil import __version__
from mr_hil.diag.transport import DEFAULT_REQUEST_ID, DEFAULT_RESPONSE_ID

from . import options

MAX_RATE_HZ = 1000.0
ONCE_WAIT_S = 60.0  # mr_hil.controller.runtime.ONCE_WAIT_S (not imported: --help must not wait)
LAW_NAMES = ("passive-mr", "pid", "fuzzy", "skyhook", "skyhook-onoff", "groundhook", "sh-add")
EXIT_STATUS = {
    0: "a clean run (or stopped by Ctrl-C or SIGTERM without --once)",
    1: "no plant appeared within --wait seconds (--once), or an error at run time",
    2: "a usage error: one line naming the option or key and what is allowed",
    3: "the run was degraded: stale or invalid sensor frames put corners in fail-safe, more than 1 % of the "
       "fixed-rate ticks overran, or a plant ended before its run having accepted none of our commands "
       "(with --key: the keys differ?)",
    4: "the run was stopped as invalid: a second controller or a second plant on the bench",
}

EPILOG = f"""\
laws: {", ".join(LAW_NAMES)} (gains from the calibration file; see plant-emulator --help),
or a plug-in law of your own: --law my_laws.py:MyLaw (a subclass of mr_hil.controller.laws.Law, with its
own [section] in the calibration file; a law that raises or returns NaN gets the fail-safe
voltage for that tick, counted, and the ECU goes on), or a controller FMU: --law fmu:PATH.fmu
(FMI 2.0/3.0 co-simulation, run by FMPy: one doStep per tick, its time in the ECU's update time;
its variables and calibration section: docs/guide/fmu-law.md).

The controller runs like an ECU until Ctrl-C or SIGTERM; with --once it exits when the plant
announces the end of its run, when a plant it saw goes silent for 10 s, or when no plant appears
within --wait seconds (default {ONCE_WAIT_S:g}). Either way it writes DIR/controller_stats.json: loop period,
wake-up lateness and read/update/write time (mean, p50, p99, max), overruns, frames sent,
received, rejected by reason and lost, fail-safe time per corner, stale episodes, events.

When the plant runs --lockstep the controller follows the plant's simulated clock: one update
per plant tick marker, no wall-clock sleep, and no command that does not answer a marker; the
run is then repeatable bit for bit. Its statistics then report ticks and compute time (period,
lateness and overruns only mean something in the fixed-rate loop).

The last line says whether the run was clean (controller_stats.json's "verdict" says why).
{options.exit_status(EXIT_STATUS)}

examples:
  controller --bus virtual --law fuzzy --rate 500
  controller --bus virtual --law skyhook --once --out results/sky --can-log results/sky/bus.blf
  controller --bus socketcan --channel vcan0 --law pid

The first run on a machine compiles the numerical kernels (tens of seconds, said on stderr);
later runs load them from the cache.
"""


def build_parser() -> argparse.ArgumentParser:
    ap = options.Parser(prog="controller", description=__doc__.split("\n")[0] + " " + __doc__.split("\n")[1],
                                 epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    add_law_arguments(ap)
    ap.add_argument("--dbc", metavar="FILE", default=None,
                    help="bus contract (default: the shipped DBC; with --key, its authenticated variant)")
    ap.add_argument("--key", metavar="FILE", default=None,
                    help="authenticate the damper commands (AES-CMAC, SecOC) with this key file, the plant's too; "
                         "make one with: python -m mr_hil.cli.key --new-key FILE (it must be private: chmod 600)")
    ap.add_argument("--bus-load-limit", type=options.positive_float, default=None, metavar="PCT",
                    help="refuse to start above this bus load, worst-case stuffing (default 50)")
    options.add_bus_arguments(ap, "; default: python-can's configuration if it names an interface, else virtual")
    add_process_arguments(ap)
    add_xcp_arguments(ap)
    add_diagnostic_arguments(ap)
    options.add_rerun_arguments(ap)
    return ap


XCP_IDS = "0x7F0,0x7F1"  # mr_hil.controller.xcp_ecu.DEFAULT_IDS (not imported: --help must not wait)


def xcp_ids(text: str) -> tuple[int, int]:
    """--xcp-ids MASTER,SLAVE: two different 11-bit CAN ids (0x hex or decimal)."""
    try:
        master, slave = (int(x, 0) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected MASTER,SLAVE, e.g. {XCP_IDS}") from None
    if not (0 <= master <= 0x7FF and 0 <= slave <= 0x7FF) or master == slave:
        raise argparse.ArgumentTypeError(f"{text!r}: two different 11-bit ids (0..0x7FF)")
    return master, slave


def add_xcp_arguments(ap: argparse.ArgumentParser) -> None:
    """XCP on CAN: measurement and calibration by a master (pyxcp, CANape); off unless asked for."""
    ap.add_argument("--xcp", action="store_true",
                    help="serve XCP on CAN (memory read and write of the law's calibration and of the measurements, "
                         "DAQ at the control tick) for a master such as pyxcp; writes the A2L file "
                         "(docs/guide/xcp.md). Off by default: it opens calibration to anyone on the bus")
    ap.add_argument("--xcp-ids", type=xcp_ids, default=None, metavar="MASTER,SLAVE",
                    help=f"with --xcp: CAN ids master->slave (CMD) and slave->master (RES, DAQ); default {XCP_IDS}")
    ap.add_argument("--a2l", metavar="FILE", default=None, help="with --xcp: where the A2L goes (default DIR/ecu.a2l)")


def can_ids(text: str) -> tuple[int, int]:
    """--uds-ids REQUEST,RESPONSE: two different 11-bit CAN ids (hex with 0x, or decimal)."""
    try:
        ids = tuple(int(part, 0) for part in text.split(","))
    except ValueError:
        ids = ()
    if len(ids) != 2 or not all(0 <= i <= 0x7FF for i in ids) or ids[0] == ids[1]:
        raise argparse.ArgumentTypeError(f"{text!r}: expected two different 11-bit CAN ids REQUEST,RESPONSE, "
                                         f"e.g. 0x{DEFAULT_REQUEST_ID:X},0x{DEFAULT_RESPONSE_ID:X}")
    return ids


def add_diagnostic_arguments(ap: argparse.ArgumentParser) -> None:
    """UDS diagnostics (off unless asked for)."""
    ap.add_argument("--uds", action="store_true",
                    help="serve UDS diagnostics (ISO 14229) over ISO-TP: DTCs, data identifiers, the damper "
                         "self-test (docs/guide/diagnostics.md); with --once the ECU stays up past the plant's end "
                         "while a tester holds the extended session")
    ap.add_argument("--uds-ids", type=can_ids, default=None,
                    metavar="REQUEST,RESPONSE",
                    help=f"with --uds: the ISO-TP CAN ids of the tester's requests and the ECU's responses "
                         f"(default 0x{DEFAULT_REQUEST_ID:X},0x{DEFAULT_RESPONSE_ID:X}; outside the contract's ids)")


def add_law_arguments(ap: argparse.ArgumentParser) -> None:
    """The law, its rate and its calibration."""
    ap.add_argument("--law", default="fuzzy", metavar="LAW",
                    help="control law (default fuzzy): a built-in name, MODULE:CLASS or path/to/file.py:CLASS (a "
                         "plug-in law, examples/plugin_law.py), fmu:PATH.fmu (a controller FMU, "
                         "docs/guide/fmu-law.md), or a name an installed package registers in the "
                         "'mr_suspension_hil.laws' entry-point group")
    ap.add_argument("--rate", type=options.positive_float, default=None, metavar="HZ",
                    help=f"loop rate in Hz, at most {MAX_RATE_HZ:g} (default: the contract's command cycle, 500 Hz; "
                         "250 Hz with --key); above it the contract needs --bus-load-limit raised (1000 Hz needs "
                         "67.6 %%; a virtual bus has no wire)")
    ap.add_argument("--calibration", metavar="FILE", default=None, help="ECU calibration (TOML; default: shipped)")
    ap.add_argument("--set", dest="overrides", type=options.calibration_override, action="append",
                    metavar="SECTION.KEY=VALUE",
                    default=None, help="override one key of the calibration, checked like the file (repeatable), "
                                       "e.g. --set pid.p_v_per_m=50 --set pid.voltage_map=one-sided")


def add_process_arguments(ap: argparse.ArgumentParser) -> None:
    """How the process runs and what it leaves."""
    ap.add_argument("--once", action="store_true", help="exit after the plant announces the end of its run")
    ap.add_argument("--wait", type=options.positive_float, default=None, metavar="S",
                    help=f"with --once: give up (exit 1) when no plant appears within S seconds "
                         f"(default {ONCE_WAIT_S:g})")
    ap.add_argument("--out", metavar="DIR", default="results/controller", help="where controller_stats.json goes")
    ap.add_argument("--can-log", metavar="FILE", default=None,
                    help="log all frames with python-can (.blf, .asc, .log, ... by extension; .mf4: ASAM "
                         "MDF4, the DBC attached, needs asammdf)")
    ap.add_argument("--rt-priority", type=int, metavar="N", default=None,
                    help="SCHED_FIFO priority where the OS allows (skipped quietly where not)")
    ap.add_argument("--cpu", type=int, metavar="N", default=None, help="pin to this CPU where the OS allows")
    ap.add_argument("--quiet", action="store_true", help="print only errors and the last line")


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    rerun = options.rerun_options(ap, args)
    if args.rate is not None and args.rate > MAX_RATE_HZ:
        ap.error(f"--rate {args.rate:g} Hz is above the supported {MAX_RATE_HZ:g} Hz")
    if args.wait is not None and not args.once:
        ap.error("--wait applies with --once (without it the controller serves plants until Ctrl-C or SIGTERM)")
    if not args.xcp and (args.xcp_ids is not None or args.a2l is not None):
        ap.error(f"{'--xcp-ids' if args.xcp_ids is not None else '--a2l'} applies with --xcp")
    if args.uds_ids is not None and not args.uds:
        ap.error("--uds-ids applies with --uds (diagnostics are off without it)")
    options.check_outputs(ap, {"--out": args.out}, {"--can-log": args.can_log, "--save": args.save, "--a2l": args.a2l})
    # lazy: cantools, python-can and numba cost about a second; --help must not wait
    from mr_hil.controller.diagnostics import UdsOptions
    from mr_hil.controller.on_bus import ControllerRun, run_controller
    from mr_hil.node.life import SetupError

    run = ControllerRun(options.node_settings(ap, "ECU", args), law=args.law, rate_hz=args.rate,
                        calibration=args.calibration,
                        overrides=dict(args.overrides or ()), once=args.once,
                        wait_s=ONCE_WAIT_S if args.wait is None else args.wait, out_dir=Path(args.out),
                        quiet=args.quiet, rerun=rerun,
                        xcp=(args.xcp_ids or xcp_ids(XCP_IDS)) if args.xcp else None,
                        a2l=Path(args.a2l) if args.a2l else None,
                        uds=UdsOptions(*(args.uds_ids or ())) if args.uds else None)
    try:
        return run_controller(run)
    except SetupError as exc:
        ap.error(str(exc))


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
