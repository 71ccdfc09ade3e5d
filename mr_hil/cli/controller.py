"""`controller`: the ECU process. Reads sensor frames, runs a law at a fixed rate, writes the
four damper commands and its status, over any python-can bus (default: host-local virtual).

Building the parser imports nothing heavy, so `--help` answers at once."""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from mr_hil import __version__
from mr_hil.recording.options import RerunOptions, RunContext

from .options import (
    add_bus_arguments,
    add_rerun_arguments,
    bus_options,
    calibration_override,
    positive_float,
    rerun_options,
)

MAX_RATE_HZ = 1000.0
LAW_NAMES = ("passive-mr", "pid", "fuzzy", "skyhook", "skyhook-onoff", "groundhook", "sh-add")
EPILOG = f"""\
laws: {", ".join(LAW_NAMES)} (gains from the calibration file; see plant-emulator --help),
or a plug-in law of your own: --law my_laws.py:MyLaw (a subclass of mr_hil.controller.laws.Law, with its
own [section] in the calibration file; a law that raises or returns NaN gets the fail-safe
voltage for that tick, counted, and the ECU goes on).

The controller runs like an ECU until Ctrl-C or SIGTERM; with --once it exits when the plant
announces the end of its run. Either way it writes DIR/controller_stats.json: loop period,
wake-up lateness and read/update/write time (mean, p50, p99, max), overruns, frames sent,
received, rejected by reason and lost, fail-safe time per corner, stale episodes, events.

When the plant runs --lockstep the controller follows the plant's simulated clock: one update
per plant tick marker, no wall-clock sleep, and no command that does not answer a marker; the
run is then repeatable bit for bit. Its statistics then report ticks and compute time (period,
lateness and overruns only mean something in the fixed-rate loop).

The last line says whether the run was clean. Exit status: 0 clean (or stopped by Ctrl-C or
SIGTERM without --once), 3 the run was degraded (stale or invalid sensor frames put corners in
fail-safe, or more than 1 % of the fixed-rate ticks of the run overran), 4 the run was stopped as
invalid (a second controller or a second plant on the bench), 2 a usage error.

examples:
  controller --bus virtual --law fuzzy --rate 500
  controller --bus virtual --law skyhook --once --out results/sky --can-log results/sky/bus.blf
  controller --bus socketcan --channel vcan0 --law pid

The first run on a machine compiles the numerical kernels (tens of seconds, said on stderr);
later runs load them from the cache.
"""
OVERRUN_SHARE_LIMIT = 0.01


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="controller", description=__doc__.split("\n")[0] + " " + __doc__.split("\n")[1],
                                 epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    add_law_arguments(ap)
    ap.add_argument("--dbc", metavar="FILE", default=None,
                    help="bus contract (default: the shipped DBC; with --key, its authenticated variant)")
    ap.add_argument("--key", metavar="FILE", default=None,
                    help="authenticate the damper commands (AES-CMAC, SecOC) with this key file, the plant's too; "
                         "make one with: python -m mr_hil.cli.key --new-key FILE (it must be private: chmod 600)")
    ap.add_argument("--bus-load-limit", type=positive_float, default=50.0, metavar="PCT",
                    help="refuse to start above this bus load, worst-case stuffing (default 50)")
    add_bus_arguments(ap, "; default: python-can's configuration if it names an interface, else virtual")
    add_process_arguments(ap)
    add_rerun_arguments(ap)
    return ap


def add_law_arguments(ap: argparse.ArgumentParser) -> None:
    """The law, its rate and its calibration."""
    ap.add_argument("--law", default="fuzzy", metavar="LAW",
                    help="control law (default fuzzy): a built-in name, MODULE:CLASS or path/to/file.py:CLASS (a "
                         "plug-in law, examples/plugin_law.py), or a name an installed package registers in the "
                         "'mr_suspension_hil.laws' entry-point group")
    ap.add_argument("--rate", type=positive_float, default=None, metavar="HZ",
                    help=f"loop rate in Hz, at most {MAX_RATE_HZ:g} (default: the contract's command cycle, 500 Hz; "
                         "250 Hz with --key); above it the contract needs --bus-load-limit raised (1000 Hz needs "
                         "67.6 %%; a virtual bus has no wire)")
    ap.add_argument("--calibration", metavar="FILE", default=None, help="ECU calibration (TOML; default: shipped)")
    ap.add_argument("--set", dest="overrides", type=calibration_override, action="append", metavar="SECTION.KEY=VALUE",
                    default=None, help="override one key of the calibration, checked like the file (repeatable), "
                                       "e.g. --set pid.p_v_per_m=50 --set pid.voltage_map=one-sided")


def add_process_arguments(ap: argparse.ArgumentParser) -> None:
    """How the process runs and what it leaves."""
    ap.add_argument("--once", action="store_true", help="exit after the plant announces the end of its run")
    ap.add_argument("--out", metavar="DIR", default="results/controller", help="where controller_stats.json goes")
    ap.add_argument("--can-log", metavar="FILE", default=None,
                    help="log all frames with python-can (.blf, .asc, .log, ...; by extension)")
    ap.add_argument("--rt-priority", type=int, metavar="N", default=None,
                    help="SCHED_FIFO priority where the OS allows (skipped quietly where not)")
    ap.add_argument("--cpu", type=int, metavar="N", default=None, help="pin to this CPU where the OS allows")
    ap.add_argument("--quiet", action="store_true", help="print only errors and the last line")


@dataclass(frozen=True)
class ControllerRun:
    """The ECU process as the command line asked for it (node: mr_hil.node.life.NodeSettings)."""

    node: object
    law: str = "fuzzy"
    rate_hz: float | None = None  # None: the contract's command cycle
    calibration: str | None = None
    overrides: dict = field(default_factory=dict)
    once: bool = False
    out_dir: Path = Path("results/controller")
    quiet: bool = False
    rerun: RerunOptions = field(default_factory=RerunOptions)


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    rerun = rerun_options(ap, args)
    if args.rate is not None and args.rate > MAX_RATE_HZ:
        ap.error(f"--rate {args.rate:g} Hz is above the supported {MAX_RATE_HZ:g} Hz")
    # lazy: cantools, python-can and numba cost about a second; --help must not wait
    from mr_hil.node.life import NodeSettings, SetupError

    node = NodeSettings("ECU", bus_options(args), dbc=args.dbc, key_file=args.key, can_log=args.can_log,
                        bus_load_limit_pct=args.bus_load_limit, rt_priority=args.rt_priority, cpu=args.cpu)
    run = ControllerRun(node, law=args.law, rate_hz=args.rate, calibration=args.calibration,
                        overrides=dict(args.overrides or ()), once=args.once, out_dir=Path(args.out),
                        quiet=args.quiet, rerun=rerun)
    try:
        return run_controller(run)
    except SetupError as exc:
        ap.error(str(exc))


def run_controller(run: ControllerRun) -> int:
    """The ECU process: bench opened (SetupError before anything runs), the law run, stats and verdict."""
    from mr_hil import jit
    from mr_hil.controller.config import CalibrationError, load_calibration
    from mr_hil.controller.laws import LawError, calibration_sections, make_law, warm
    from mr_hil.controller.runtime import ECU, run_ecu
    from mr_hil.node.life import SetupError, exit_code, freeze_gc, say_unless
    from mr_hil.node.process import NodeProcess

    process = NodeProcess(run.node)
    rate = run.rate_hz or process.command_rate_hz
    load = process.check_bus_load(controller_rate_hz=rate)
    try:
        cal = load_calibration(run.calibration, overrides=run.overrides, extra=calibration_sections(run.law))
    except (CalibrationError, LawError, ValueError) as exc:
        raise SetupError(str(exc)) from None
    with process:
        port = process.open()
        jit.warm(warm, "controller")
        law = make_law(run.law, cal)
        run.out_dir.mkdir(parents=True, exist_ok=True)
        say = say_unless(run.quiet)
        ecu = ECU(process.contract, law, cal, rate, port=port)
        rt = process.start()
        freeze_gc()
        say(f"controller: {run.law} at {rate:g} Hz on the {process.bench}; bus load {100 * load.fraction:.1f} % "
            f"of {process.contract.bitrate / 1e3:g} kbit/s; waiting for the plant (Ctrl-C to stop)")
        stream = ControllerStream(run.rerun, process.bench, RunContext(law=run.law, bus=run.node.bus.interface))
        stats = run_ecu(ecu, rate_hz=rate, once=run.once, after=EventLines(ecu, say, stream.after(ecu)))
    judged = judge(stats)
    stats.update({"tool": "controller", "version": __version__, "law": law.describe(), "bus": process.bench,
                  "dbc": process.contract.path, "calibration": cal.source, "realtime": rt, "verdict": judged,
                  "bus_load_pct": 100 * load.fraction, "can_log": run.node.can_log,
                  "rerun_recording_ids": stream.recording_ids})
    path = run.out_dir / "controller_stats.json"
    path.write_text(json.dumps(stats, indent=2) + "\n", encoding="utf-8")
    stream.close(hurry=stats["stopped_by"] == "interrupted")  # after the outputs: a viewer cannot cost them
    say(f"controller: {summary_line(stats)}; stopped ({stats['stopped_by']}); wrote {path}")
    print(f"controller: {judged['line']}", flush=True)
    return exit_code(judged, interrupted=stats["stopped_by"] == "interrupted")


class EventLines:
    """The loop's after-step hook: run-level events as lines (a plant run starting or ending: readiness
    for scripts; the corners' stale episodes go in the verdict, not one line each), then rerun's hook."""

    SHOWN = ("plant ", "a second", "run invalid", "law error")

    def __init__(self, ecu, say, record=None):
        self.ecu, self.say, self.record, self.printed = ecu, say, record, 0

    def __call__(self, now, loop) -> None:
        events = self.ecu.events
        while self.printed < len(events):
            text = events[self.printed][1]
            if text.startswith(self.SHOWN):
                self.say(f"  {text}")
            self.printed += 1
        if self.record is not None:
            self.record(now, loop)


def summary_line(stats: dict) -> str:
    """What the loops did, in the terms that mean something for each mode."""
    loops = stats["loops"]
    parts = []
    fixed = loops["fixed_rate"]
    t = fixed["timing"]
    if "period" in t and fixed["ticks"]:
        parts.append(f"{fixed['ticks']} fixed-rate ticks, period mean {t['period']['mean_us']:.0f} us, lateness p99 "
                     f"{t['lateness']['p99_us']:.0f} us, compute p99 {t['step']['p99_us']:.0f} us, "
                     f"{fixed['overruns']} overruns")
    if "lockstep" in loops:
        ls = loops["lockstep"]
        parts.append(f"{ls['ticks']} lockstep ticks, compute p99 {ls['timing']['step']['p99_us']:.0f} us")
    return "; ".join(parts) or "no ticks"


def judge(stats: dict) -> dict:
    """Clean, degraded with the figures (stale or invalid sensors, overruns), or invalid."""
    from mr_hil.node.life import verdict

    if stats["invalid"]:
        return verdict([], stats["invalid"])
    reasons = []
    episodes = {c: n for c, n in stats["stale_episodes"].items() if n}
    if episodes:
        ticks = stats["failsafe_ticks"]
        reasons.append("corners in fail-safe: " + ", ".join(f"{c} {n} episode{'s' * (n > 1)} ({ticks[c]} ticks)"
                                                          for c, n in episodes.items()))
    rejected = sum(stats["frames_rejected"].values())
    if rejected:
        reasons.append(f"{rejected} frames rejected ({', '.join(f'{k} {v}' for k, v in stats['frames_rejected'].items())})")
    if stats["law_faults"]:
        reasons.append(f"the law failed on {stats['law_faults']} ticks (fail-safe)")
    fixed = stats["loops"]["fixed_rate"]
    ticks, over = fixed["ticks_while_running"], fixed["overruns_while_running"]
    if ticks and over > OVERRUN_SHARE_LIMIT * ticks:
        reasons.append(f"{over} of {ticks} fixed-rate ticks of the run overran (limit {100 * OVERRUN_SHARE_LIMIT:g} %)")
    return verdict(reasons)


class ControllerStream:
    """rerun for the ECU: one recording per plant run (id from the plant's RunInfo), when enabled."""

    def __init__(self, options: RerunOptions, bench: str, context: RunContext):
        from mr_hil.recording import rerun_log  # lazy: numpy; --help must not wait

        self.rerun_log = rerun_log
        self.options, self.bench, self.context = options, bench, context
        self.enabled = options.enabled
        self.run_id = self.rec = self.log = None
        self.recording_ids: list[str] = []

    def after(self, ecu):
        """The loop's after-step hook (None when rerun is off): log this tick."""
        return (lambda now, loop: self.on_tick(ecu, now, loop)) if self.enabled else None

    def on_tick(self, ecu, now: float, loop) -> None:
        rl = self.rerun_log
        if ecu.run_id is None:
            return
        if ecu.run_id != self.run_id:
            self.close(wait=False)  # the last run's recording finishes on its own: not in the loop
            self.run_id = ecu.run_id
            rec_id = self.options.recording_id or rl.recording_id(self.bench, ecu.run_id)
            suffix = f"-run{len(self.recording_ids) + 1}" if self.recording_ids else ""
            self.rec = rl.start(self.options, rec_id, self.context, save_suffix=suffix)
            self.log = rl.ControllerLog(self.rec)
            self.recording_ids.append(rec_id)
        if ecu.run_state == "running" and ecu.ticks:
            t = loop.timing
            # In lockstep the plant's ticks set the pace: period and wake-up lateness mean nothing there,
            # and 0, 0 tells the viewer so (mr_hil.recording.scene: no timing plot, the pace instead)
            period, late = (0.0, 0.0) if ecu.lockstep else (t.last("period"), t.last("lateness"))
            self.log.add(ecu.sim_time(now), time.time(), ecu.voltages, ecu.failsafe_mask, period, late, t.last("step"))

    def close(self, hurry: bool = False, wait: bool = True) -> None:
        if self.log is not None:
            self.log.close(hurry, wait)
            self.rerun_log.stop(self.rec)
            self.log = self.rec = None


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
