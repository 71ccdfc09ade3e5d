"""`hil-test CAMPAIGN.toml`: the command line of mr_hil.campaign (run a test campaign and judge it)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from mr_hil.campaign.file import MODES, CampaignError, load_campaign
from mr_hil.campaign.runner import EXIT_INVALID, CaseRunner, RunOptions, checked_cases, run_campaign
from mr_hil.cli.options import (Parser, add_bus_arguments, bus_options, check_outputs, exit_status, positive_float,
                               require_asammdf)
from mr_hil.cli.plant_emulator import TIMESERIES
from mr_hil.cli.plant_emulator import main as plant_main
from mr_hil.cli.progress import Progress

EXIT_STATUS = {
    0: "every case passed",
    1: "a case failed or could not run",
    2: "the campaign file or an option is invalid (one line naming the key)",
    130: "interrupted by Ctrl-C or SIGTERM: the processes are stopped, their files and the verdicts so far written",
}

EPILOG = f"""\
modes (a case's own mode, else the campaign's; --mode runs every case that can in that mode):
  lockstep  controller and plant-emulator on the bus, the plant waiting for each tick's commands:
            deterministic, repeatable bit for bit (default)
  realtime  the same on the wall clock (the ECU's fixed-rate loop, the plant in real time)
  offline   plant and law in this process, no bus (with the DBC quantization: the lockstep numbers)
  A case that cannot run in --mode (a fault offline, law "external" offline, delay or jitter in
  lockstep) is reported as not run; naming it with --case is refused.

verdicts: a case passes when its runs are healthy and its expectations hold. Its first check is the
worst of the plant's and the ECU's own verdicts (law faults, fail-safe ticks, rejected frames, late
steps, overruns: summary.json and controller_stats.json "verdict") against the case's `verdict`:
"clean" (the default) or "degraded" (what a fault case tolerates); an invalid run always fails.

laws: a built-in name (pid, fuzzy, skyhook, ...), MODULE:CLASS, FILE.py:CLASS or fmu:FILE.fmu (a
controller FMU; both relative to the campaign file), or "external": an ECU of your own already on
the bus; hil-test then starts only the plant, on the bus options given here (e.g. --port N, the
port your ECU listens on).

bus: without bus options each case runs on a free port of the host-local virtual bus; with them
(--bus, --channel, --port, --hop-limit) every case runs on that bus.

contract: [campaign] dbc = "FILE" runs every case over that DBC (relative to the campaign file, or a
shipped one by name: "suspension_fd.dbc" is the CAN FD contract); both processes and the quantized
offline runs take it (--dbc).

outputs in DIR (default results/<campaign file name>):
  junit.xml        one testcase per case; a failure names the metric, the limit, the measured value
  report.md        a table of every case and, per case, its checks and a figure
  <case>/          the case's own files: summary.json, timeseries.csv (or .parquet, .mf4: --timeseries),
                   controller_stats.json, plant.log, controller.log, case.json (settings, commands,
                   verdicts), figure.png, and reference-passive/ (and reference-LAW/) with the
                   reference runs' files

{exit_status(EXIT_STATUS)}

examples:
  hil-test campaigns/example.toml
  hil-test campaigns/paper.toml --out results/paper
  hil-test my_campaign.toml --mode offline --case "pid on bump1"
  hil-test my_ecu.toml --port 47001          with law = "external" and your ECU on port 47001
"""


def build_parser() -> argparse.ArgumentParser:
    ap = Parser(prog="hil-test", description="Run a test campaign on the HIL bench: every case, "
                                 "its expectations judged; junit.xml, report.md and each case's files in DIR.",
                                 epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("campaign", metavar="CAMPAIGN.toml", help="the campaign file (format: below, and docs/guide/campaigns.md)")
    ap.add_argument("--out", metavar="DIR", help="output folder (default results/<campaign file name>)")
    ap.add_argument("--mode", choices=MODES, help="run every case in this mode instead of its own (those that "
                    "cannot, e.g. a fault case offline, are not run)")
    ap.add_argument("--case", metavar="NAME", action="append", default=None,
                    help="run only this case (repeatable); the others are reported as not run")
    ap.add_argument("--wait", type=positive_float, metavar="S", default=None,
                    help="how long each plant waits for the ECU (default 60 s; an external ECU may need more)")
    ap.add_argument("--timeseries", choices=TIMESERIES, default="csv",
                    help="the time series every plant run of the cases writes: csv (default), parquet, mf4 (ASAM "
                         "MDF4, needs asammdf) or none (no figures then)")
    ap.add_argument("--quiet", action="store_true", help="no progress display; only the verdicts")
    add_bus_arguments(ap, "; default: virtual, a free port per case (with law 'external': the options given, "
                          "else python-can's default port 43113)")
    return ap


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    out = Path(args.out or Path("results") / Path(args.campaign).stem)
    check_outputs(ap, {"--out": out})
    if args.timeseries == "mf4":
        require_asammdf(ap, "--timeseries mf4")
    options = RunOptions(bus_options(ap, args, environment=False), args.wait, args.timeseries)
    try:
        campaign = load_campaign(args.campaign, mode=args.mode)
        cases = checked_cases(campaign, args.case, options, out)
    except CampaignError as exc:
        print(f"hil-test: {exc}", file=sys.stderr)
        return EXIT_INVALID
    progress = Progress(len(cases), "cases", quiet=args.quiet)
    return run_campaign(campaign, cases, out, CaseRunner(campaign, options, plant_main), progress)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
