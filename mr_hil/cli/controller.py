"""`controller`: the ECU process. Reads sensor frames, runs a law at a fixed rate, writes the
four damper commands and its status, over any python-can bus (default: host-local virtual).

Building the parser imports nothing heavy, so `--help` answers at once."""

from __future__ import annotations

import argparse
import json
import signal
import sys
import time
from pathlib import Path

from mr_hil import __version__

from .options import calibration_override, positive_float

MAX_RATE_HZ = 1000.0
LAW_NAMES = ("passive-mr", "pid", "fuzzy", "skyhook", "skyhook-onoff", "groundhook", "sh-add")
EXIT_DEGRADED, EXIT_INVALID = 3, 4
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
    from mr_hil.canbus.bus import add_bus_arguments
    from mr_hil.recording.flags import add_rerun_arguments

    ap = argparse.ArgumentParser(prog="controller", description=__doc__.split("\n")[0] + " " + __doc__.split("\n")[1],
                                 epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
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
    ap.add_argument("--dbc", metavar="FILE", default=None,
                    help="bus contract (default: the shipped DBC; with --key, its authenticated variant)")
    ap.add_argument("--key", metavar="FILE", default=None,
                    help="authenticate the damper commands (AES-CMAC, SecOC) with this key file, the plant's too; "
                         "make one with: python -m mr_hil.canbus.secoc --new-key FILE (it must be private: chmod 600)")
    ap.add_argument("--bus-load-limit", type=positive_float, default=50.0, metavar="PCT",
                    help="refuse to start above this bus load, worst-case stuffing (default 50)")
    add_bus_arguments(ap, "; default: python-can's configuration if it names an interface, else virtual")
    ap.add_argument("--once", action="store_true", help="exit after the plant announces the end of its run")
    ap.add_argument("--out", metavar="DIR", default="results/controller", help="where controller_stats.json goes")
    ap.add_argument("--can-log", metavar="FILE", default=None,
                    help="log all frames with python-can (.blf, .asc, .log, ...; by extension)")
    ap.add_argument("--rt-priority", type=int, metavar="N", default=None,
                    help="SCHED_FIFO priority where the OS allows (skipped quietly where not)")
    ap.add_argument("--cpu", type=int, metavar="N", default=None, help="pin to this CPU where the OS allows")
    ap.add_argument("--quiet", action="store_true", help="print only errors and the last line")
    add_rerun_arguments(ap)
    return ap


def main(argv: list[str] | None = None) -> int:
    from mr_hil.recording.flags import check_arguments as check_rerun_arguments

    ap = build_parser()
    args = ap.parse_args(argv)
    check_rerun_arguments(ap, args)
    if args.rate is not None and args.rate > MAX_RATE_HZ:
        ap.error(f"--rate {args.rate:g} Hz is above the supported {MAX_RATE_HZ:g} Hz")
    import gc

    from mr_hil import jit
    from mr_hil.canbus.codec import ContractError, Packer, Parser
    from mr_hil.dbc.contract import Contract, SECURED_DBC
    from mr_hil.canbus.bus import BusError, describe, open_bus
    from mr_hil.canbus.busload import bus_load, check_bus_load
    from mr_hil.canbus.port import BusPort, open_can_log
    from mr_hil.node.loop import realtime_tuning

    from mr_hil.controller.config import CalibrationError, load_calibration
    from mr_hil.controller.laws import LawError, calibration_sections, make_law, warm
    from mr_hil.controller.runtime import ECU, run_ecu

    try:
        auth = None
        if args.key is not None:
            from mr_hil.canbus.secoc import Authenticator, load_key

            auth = Authenticator(load_key(args.key))
        contract = Contract(args.dbc if args.dbc or auth is None else SECURED_DBC)
        rate = args.rate or 1.0 / contract["DamperCmd_FL"].cycle_time_s
        load = bus_load(contract, controller_rate_hz=rate)
        check_bus_load(load, args.bus_load_limit / 100)
        cal = load_calibration(args.calibration, overrides=dict(args.overrides or ()),
                               extra=calibration_sections(args.law))
        packer = Packer(contract, authenticator=auth)
        parser = Parser(contract, accept=contract.receives("ECU"), authenticator=auth)
    except (ContractError, CalibrationError, LawError, ValueError) as exc:
        ap.error(str(exc))
    try:
        bus = open_bus(args, contract.bitrate)
    except BusError as exc:
        ap.error(str(exc))
    jit.warm(warm, "controller")
    law = make_law(args.law, cal)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    say = (lambda *a: None) if args.quiet else (lambda *a: print(*a, flush=True))
    can_log = None
    if args.can_log:
        can_log = open_can_log(args.can_log)
    ecu = ECU(contract, law, cal, rate, port=BusPort(bus, contract, "ECU", packer=packer, parser=parser, can_log=can_log))

    def on_sigterm(signum, frame):
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, on_sigterm)
    rt = realtime_tuning(args.rt_priority, args.cpu)
    gc.collect()
    gc.freeze()  # start-up objects stay out of collections: the loop allocates little
    say(f"controller: {args.law} at {rate:g} Hz on the {describe(args)}; bus load {100 * load.fraction:.1f} % "
        f"of {contract.bitrate / 1e3:g} kbit/s; waiting for the plant (Ctrl-C to stop)")
    stream = ControllerStream(args, describe(args))
    record = stream.after(ecu)
    printed = [0]

    def after(now, loop):
        """Run-level events as lines (a plant run starting or ending: readiness for scripts); the
        corners' stale episodes go in the verdict, not one line each."""
        events = ecu.events
        while printed[0] < len(events):
            text = events[printed[0]][1]
            if text.startswith(("plant ", "a second", "run invalid", "law error")):
                say(f"  {text}")
            printed[0] += 1
        if record is not None:
            record(now, loop)

    try:
        stats = run_ecu(ecu, rate_hz=rate, once=args.once, after=after)
    finally:
        if can_log is not None:
            can_log.stop()
        bus.shutdown()
    verdict = judge(stats)
    stats.update({"tool": "controller", "version": __version__, "law": law.describe(), "bus": describe(args),
                  "dbc": contract.path, "calibration": cal.source, "realtime": rt, "verdict": verdict,
                  "bus_load_pct": 100 * load.fraction, "can_log": args.can_log,
                  "rerun_recording_ids": stream.recording_ids})
    path = out / "controller_stats.json"
    path.write_text(json.dumps(stats, indent=2) + "\n", encoding="utf-8")
    stream.close(hurry=stats["stopped_by"] == "interrupted")  # after the outputs: a viewer cannot cost them
    say(f"controller: {summary_line(stats)}; stopped ({stats['stopped_by']}); wrote {path}")
    print(f"controller: {verdict['line']}", flush=True)
    if stats["invalid"]:
        return EXIT_INVALID
    if verdict["clean"] or stats["stopped_by"] == "interrupted":
        return 0
    return EXIT_DEGRADED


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
    if stats["invalid"]:
        return {"clean": False, "invalid": True, "reasons": [stats["invalid"]],
                "line": f"run INVALID, stopped: {stats['invalid']}; give each bench its own port "
                        "(python -m mr_hil.canbus.bus --free-port)"}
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
    line = "run clean" if not reasons else "run DEGRADED: " + "; ".join(reasons)
    return {"clean": not reasons, "invalid": False, "reasons": reasons, "line": line}


class ControllerStream:
    """rerun for the ECU: one recording per plant run (id from the plant's RunInfo), when enabled."""

    def __init__(self, args, bench: str):
        from mr_hil.recording import rerun_log

        self.rerun_log = rerun_log
        self.args, self.bench = args, bench
        self.enabled = rerun_log.enabled(args)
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
            rec_id = self.args.recording_id or rl.recording_id(self.bench, ecu.run_id)
            suffix = f"-run{len(self.recording_ids) + 1}" if self.recording_ids else ""
            self.rec = rl.start(self.args, rec_id, save_suffix=suffix)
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
            self.rerun_log.stop(self.args, self.rec)
            self.log = self.rec = None


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
