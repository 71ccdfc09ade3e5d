"""`hil-report`: the command line of mr_hil.paper.report (the paper's comparison, plus the reference laws)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from mr_hil.cli.options import Parser, check_outputs
from mr_hil.cli.progress import Progress
from mr_hil.paper import COST_TEXT


def build_parser() -> argparse.ArgumentParser:
    ap = Parser(prog="hil-report", description="`hil-report`: the paper's comparison as one "
                                 "command, plus the reference laws.", epilog="tuning cost: " + COST_TEXT,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", metavar="DIR", default="report", help="output folder (default report/)")
    ap.add_argument("--rate", type=float, default=None, help="controller rate in Hz (default 500)")
    ap.add_argument("--params", metavar="FILE", default=None, help="plant parameter file (default: shipped)")
    ap.add_argument("--calibration", metavar="FILE", default=None, help="ECU calibration (default: shipped)")
    ap.add_argument("--law", metavar="SPEC", action="append", default=[],
                    help="also compare this law (repeatable): a plug-in, MODULE:CLASS or path/to/file.py:CLASS, "
                         "fmu:PATH.fmu (a controller FMU), or a registered name")
    ap.add_argument("--tyre", choices=("linear", "unilateral"), default="linear",
                    help="tyre model (default linear, the paper's; unilateral: the wheel can leave the road)")
    ap.add_argument("--no-frequency", action="store_true", help="skip the sine-dwell frequency response")
    ap.add_argument("--quiet", action="store_true", help="no progress display")
    return ap


def main(argv=None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    check_outputs(ap, {"--out": args.out})
    # lazy: the report loads numba and numpy (0.35 s); --help must not wait
    from mr_hil.controller.config import CalibrationError
    from mr_hil.controller.laws import LawError
    from mr_hil.paper.report import ReportOptions, load_inputs, make_report, print_report
    from mr_hil.plant.params import ParameterError

    rate = {} if args.rate is None else {"rate_hz": args.rate}  # None: the report's default
    options = ReportOptions(Path(args.out), params_file=args.params, calibration_file=args.calibration,
                            laws=tuple(args.law), frequency=not args.no_frequency, tyre_model=args.tyre, **rate)
    try:
        params, cal = load_inputs(options)
    except (ParameterError, CalibrationError, LawError) as exc:
        ap.error(str(exc))
    progress = Progress(options.steps, "steps", quiet=args.quiet, every_s=0.0)
    report = make_report(options, params, cal, lambda message: progress.advance(1, message))
    if not args.quiet:
        print_report(report, options.out)
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
