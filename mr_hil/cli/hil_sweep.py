"""`hil-sweep SWEEP.toml --out DIR`: the command line of mr_hil.sweep (a grid of scenarios, in this
process or on Dask)."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from mr_hil.cli.options import Parser, check_outputs, exit_status, positive_int
from mr_hil.cli.progress import Progress
from mr_hil.sweep.engine import LOCAL_LIMIT_S, SweepOptions, plan, run
from mr_hil.sweep.figures import FigureHelper
from mr_hil.sweep.file import SweepError, load_sweep

EXIT_STATUS = {
    0: "done (also when stopped after the last row)",
    1: "a chunk of runs failed",
    2: "a bad sweep file or option (the message names the key)",
    3: "the Dask scheduler went away (the finished rows are kept)",
    130: "stopped by Ctrl-C (the finished chunks are kept)",
    143: "stopped by SIGTERM (the finished chunks are kept)",
}

EPILOG = f"""\
the sweep file (TOML; every list is one axis of the grid):
  [sweep]
  name = "robustness"                        # required
  laws = ["passive-mr", "pid", "fuzzy"]      # required: built-in laws, "passive", or plug-in laws
  roads = ["bump1", "iso8608-C"]             # required: any --road value; CSV paths relative to the file
  seeds = [1, 2, 3]                          # optional, default [0]; only ISO 8608 roads use them
  speeds_kmh = [10, 30]                      # optional, default the parameter file's
  duration_s = 5                             # optional, default each road's
  rate_hz = 500                              # optional, controller rate
  params_file = "car.toml"                   # optional base files, as --params and --calibration
  calibration_file = "ecu.toml"
  [sweep.params]                             # optional: parameters.toml keys, each a list
  "body.mass_kg" = [1000.0, 1100.0, 1300.0]
  [sweep.calibration]                        # optional: controller.toml keys, each a list
  "pid.p_v_per_m" = [50.0, 75.0, 100.0]
  "damper_model.sigma_b_n_s_per_m_v" = [1000.0, 1250.0, 1500.0]   # the ECU's damper model off by 20 %

A plug-in law is named as on plant-emulator: MODULE:CLASS, path/to/file.py:CLASS or fmu:PATH.fmu
(relative to the sweep file) or an entry-point name; its own calibration keys can be swept
("hybrid.alpha", an FMU's "fmu_<modelIdentifier>.<parameter>").
The passive car (law "passive") is always run once per road, seed, speed and car: summary.md
and the figures compare every law with it. A road that is not random runs once, whatever the
seeds. Each row equals the single run `plant-emulator --road R --law L --seed S --speed V
--duration D --rate H` with the row's parameters and calibration, to the last bit.

results.parquet columns: scenario_id, plant_id (shared with the row's passive reference), law,
road, seed, speed_kmh, duration_s, rate_hz, params.KEY and calibration.KEY for every swept key,
then the metrics: peak_heave_m, ..., corners.FL.peak_deflection_m, ... (as in summary.json).

where it runs: a sweep of at most {LOCAL_LIMIT_S:,.0f} s simulated in all (duration_s times the scenarios
left; 10 s a scenario on a built-in road without duration_s) runs in this process, its chunks on
threads, one per CPU (the batch kernels release the GIL; a plug-in law's chunks one at a time):
no cluster to start, no worker to load the kernels. A larger sweep, or any with --workers or --dashboard, runs on a local Dask cluster
(one single-threaded worker process per CPU, bound to 127.0.0.1); --scheduler sends it to an
existing cluster; --in-process keeps even a large one here. The rows are the same either way;
sweep.json says which way it ran and why (engine, engine_rule).

{exit_status(EXIT_STATUS)}
After 1, 3, 130 or 143 the finished rows are kept: --resume finishes the sweep.
On Dask a worker lost mid-sweep costs nothing: Dask runs its tasks again elsewhere, each row is written once.

examples:
  hil-sweep sweeps/robustness.toml --out results/robustness
  hil-sweep sweeps/robustness.toml --out results/robustness --resume     after Ctrl-C
  hil-sweep sweeps/robustness.toml --out results/r --scheduler tcp://127.0.0.1:8786
"""


def build_parser() -> argparse.ArgumentParser:
    ap = Parser(prog="hil-sweep", description="Run a grid of scenarios (laws x roads x seeds x speeds x parameters x "
                                             "calibrations) through the compiled batch kernels: a small sweep in this "
                                             "process on threads, a large one on Dask (rule below).",
                                 epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("sweep", metavar="SWEEP.toml", help="the sweep file (format below)")
    ap.add_argument("--out", metavar="DIR", required=True, help="results folder (created)")
    ap.add_argument("--resume", action="store_true",
                    help="finish the sweep already in DIR: run only the scenarios whose rows are missing")
    engine = ap.add_mutually_exclusive_group()
    engine.add_argument("--workers", type=positive_int, metavar="N", default=None,
                        help="run on a local Dask cluster of N worker processes, whatever the sweep's size (a large "
                             "sweep gets one by default, with one worker per CPU)")
    engine.add_argument("--scheduler", metavar="ADDRESS", default=None,
                        help="use an existing Dask cluster (e.g. tcp://127.0.0.1:8786) instead of a local one; its "
                             "workers need this package installed")
    engine.add_argument("--in-process", action="store_true",
                        help="run in this process on threads, one per CPU, whatever the sweep's size (the default for "
                             f"sweeps of at most {LOCAL_LIMIT_S:,.0f} s simulated)")
    ap.add_argument("--chunk", type=positive_int, metavar="N", default=None,
                    help="scenarios per task, one batch each (default 32, fewer for long runs to bound memory)")
    ap.add_argument("--dashboard", type=positive_int, metavar="PORT", default=None,
                    help="run on the local Dask cluster and serve its dashboard on 127.0.0.1:PORT (needs bokeh); "
                         "default: none")
    ap.add_argument("--no-figures", action="store_true", help="skip the box plots (no matplotlib needed)")
    ap.add_argument("--quiet", action="store_true", help="no progress, only the final lines and errors")
    return ap


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    check_outputs(ap, {"--out": args.out})
    if args.in_process and args.dashboard:
        ap.error("--dashboard serves the local Dask cluster's dashboard: drop --in-process, or the dashboard")
    started = time.perf_counter()
    options = SweepOptions(Path(args.out), args.resume, args.workers, args.scheduler, args.chunk, args.dashboard,
                           quiet=args.quiet, in_process=args.in_process)
    # First: the figures' process imports matplotlib while this one reads the sweep and runs it
    helper = None if args.no_figures else FigureHelper()
    try:
        try:
            sweep = load_sweep(args.sweep)
            job = plan(sweep, options, started, load_s=time.perf_counter() - started)
        except SweepError as exc:
            ap.error(str(exc))
        say = (lambda m: None) if args.quiet else (lambda m: print(f"hil-sweep: {m}", file=sys.stderr, flush=True))
        return run(job, options, Progress(len(job.todo), "scenarios", quiet=args.quiet), say, helper)
    finally:
        if helper is not None:
            helper.close()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
