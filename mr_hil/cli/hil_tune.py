"""`python -m mr_hil.cli.hil_tune --law pid|fuzzy`: the command line of the auto-tuner (mr_hil.paper.tuning)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from mr_hil.cli.options import Parser
from mr_hil.paper import COST_TEXT, TUNED_LAWS


def build_parser() -> argparse.ArgumentParser:
    ap = Parser(prog="python -m mr_hil.cli.hil_tune",
                description="Auto-tuning of the paper's controllers (the paper used Simulink's PID auto-tune).",
                                 epilog=COST_TEXT + ". With --sweep: J over the sweep's scenarios (mean, or "
                                 "--quantile), and the comparison with the two-bump tune.")
    ap.add_argument("--law", choices=TUNED_LAWS, required=True)
    ap.add_argument("--rate", type=float, default=None, help="controller rate in Hz (default 500, or the sweep's)")
    ap.add_argument("--params", default=None, help="plant parameter file (default: shipped)")
    ap.add_argument("--calibration", default=None, help="starting calibration (default: shipped)")
    ap.add_argument("--write-calibration", metavar="FILE", default=None,
                    help="write a copy of the calibration file with the tuned (with --sweep: the robust) gains")
    robust = ap.add_argument_group("robust tuning over a sweep")
    robust.add_argument("--sweep", metavar="FILE", default=None,
                        help="a hil-sweep file: minimise J over its scenarios (roads, seeds, speeds, cars, "
                             "calibrations; its laws unused)")
    robust.add_argument("--quantile", type=float, metavar="Q", default=None,
                        help="with --sweep: minimise the Q-quantile of J over the scenarios (e.g. 0.9) instead of "
                             "the mean")
    engine = robust.add_mutually_exclusive_group()
    engine.add_argument("--workers", type=int, metavar="N", default=None,
                        help="with --sweep: worker processes of the local Dask cluster (default: the CPU count)")
    engine.add_argument("--scheduler", metavar="ADDRESS", default=None, help="with --sweep: an existing Dask cluster")
    return ap


def main(argv=None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    if args.sweep is None and (args.quantile is not None or args.workers or args.scheduler):
        ap.error("--quantile, --workers and --scheduler apply to --sweep only")
    if args.quantile is not None and not 0.0 < args.quantile <= 1.0:
        ap.error(f"--quantile {args.quantile:g}: must be in (0, 1]")
    # lazy: the tuner loads numba, the kernels and dask (about a second); --help must not wait
    from mr_hil.controller.config import DEFAULT_CALIBRATION, load_calibration
    from mr_hil.offline.closed_loop import DEFAULT_RATE_HZ
    from mr_hil.paper import tuning
    from mr_hil.plant.params import load_parameters

    try:
        params, cal = load_parameters(args.params), load_calibration(args.calibration)
    except ValueError as exc:
        ap.error(str(exc))
    say = lambda m: print(m, file=sys.stderr)  # noqa: E731
    if args.sweep is None:
        result = tuning.Tuner(params, cal, args.rate or DEFAULT_RATE_HZ, hooks=tuning.SearchHooks(say)).tune(args.law)
        print(f"{args.law}: tuned {result.gains}, J = {result.cost:.4f} (paper gains: {result.paper_cost:.4f}; "
              f"{result.evaluations} candidates in {result.seconds:.1f} s)")
    else:
        result = tune_on_sweep(ap, args, params, cal, say)
    if args.write_calibration:
        tuning.write_calibration(Path(args.calibration or DEFAULT_CALIBRATION), result, Path(args.write_calibration))
        print(f"wrote {args.write_calibration}")
    return 0


def tune_on_sweep(ap: argparse.ArgumentParser, args: argparse.Namespace, params, cal, say):
    """The robust tune on Dask (a paper.tuning.TuneResult); a bad sweep file or an unreachable
    scheduler is a usage error."""
    # lazy: as main's
    from mr_hil.paper import tuning
    from mr_hil.sweep.engine import ClusterUnavailable, Engine
    from mr_hil.sweep.file import SweepError, load_sweep

    try:
        sweep = load_sweep(args.sweep)
        job = tuning.RobustTuning(args.law, sweep, tuning.sweep_scenarios(sweep, args.law), params, cal, args.rate,
                                  args.quantile)
    except SweepError as exc:
        ap.error(str(exc))
    try:
        with Engine(args.workers, args.scheduler) as engine:  # only entering raises ClusterUnavailable
            return tuning.tune_on_sweep(job, engine, say)
    except ClusterUnavailable as exc:
        ap.error(str(exc))


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
