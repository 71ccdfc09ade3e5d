"""`controller` on a bus: the ECU process from typed settings to its statistics, verdict and exit
code (the command line, mr_hil.cli.controller, only parses). The ECU node and its loops are
controller.runtime; opening and closing the bench is node.process."""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

from mr_hil import __version__, jit
from mr_hil.node.life import (
    EXIT_NO_PEER,
    SECOND_NODE_HINT,
    NodeSettings,
    SetupError,
    exit_code,
    freeze_gc,
    law_failed,
    realtime_hint,
    say_unless,
    steal_ms,
    verdict,
)
from mr_hil.node.process import NodeProcess
from mr_hil.recording import rerun_log
from mr_hil.recording.options import RerunOptions, RunContext
from mr_hil.xcp.a2l import CanIds

from .config import CalibrationError, load_calibration
from .diagnostics import EcuDiagnostics, UdsOptions
from .laws import LawError, calibration_sections, make_law, warm
from .runtime import ECU, NO_PLANT, ONCE_WAIT_S, run_ecu
from .xcp_ecu import EcuXcp, XcpSetupError

OVERRUN_SHARE_LIMIT = 0.01  # a run is degraded when more of its fixed-rate ticks overran


@dataclass(frozen=True)
class ControllerRun:
    """The ECU process as the command line asked for it."""

    node: NodeSettings
    law: str = "fuzzy"
    rate_hz: float | None = None  # None: the contract's command cycle
    calibration: str | None = None
    overrides: dict = field(default_factory=dict)
    once: bool = False
    wait_s: float = ONCE_WAIT_S  # with once: how long to wait for a plant to appear
    out_dir: Path = Path("results/controller")
    quiet: bool = False
    rerun: RerunOptions = field(default_factory=RerunOptions)
    xcp: tuple[int, int] | None = None  # XCP on CAN (master -> slave, slave -> master ids); None: off
    a2l: Path | None = None  # with xcp: where the A2L goes (default out_dir/ecu.a2l)
    uds: UdsOptions | None = None  # --uds: diagnostics over ISO-TP (off by default)


def run_controller(run: ControllerRun) -> int:
    """The ECU process: bench opened (SetupError before anything runs), the law run, stats and verdict."""
    process = NodeProcess(run.node)
    rate = run.rate_hz or process.command_rate_hz
    load = process.check_bus_load(controller_rate_hz=rate)
    try:
        cal = load_calibration(run.calibration, overrides=run.overrides, extra=calibration_sections(run.law))
        law = make_law(run.law, cal)  # before the bench opens: an FMU law's parameters are checked here
    except (CalibrationError, LawError, ValueError) as exc:
        raise SetupError(str(exc)) from None
    with process:
        port = process.open()
        jit.warm(warm, "controller")
        run.out_dir.mkdir(parents=True, exist_ok=True)
        say = say_unless(run.quiet)
        ecu = ECU(process.contract, law, cal, rate, port=port)
        if run.xcp is not None:
            ecu.xcp = start_xcp(ecu, run, rate, say)
        if run.uds is not None:
            try:
                ecu.diag = EcuDiagnostics(ecu, run.uds)
            except ValueError as exc:
                raise SetupError(str(exc)) from None
            say(f"controller: UDS diagnostics on ISO-TP, requests 0x{run.uds.request_id:X}, responses "
                f"0x{run.uds.response_id:X}")
        calibration_dtc(ecu)
        rt = process.start()
        freeze_gc()
        say(f"controller: {run.law} at {rate:g} Hz on the {process.bench}; bus load {100 * load.fraction:.1f} % "
            f"of {process.contract.bitrate / 1e3:g} kbit/s; waiting for the plant (Ctrl-C to stop)")
        stream = ControllerStream(run.rerun, process.bench, RunContext(law=run.law, bus=run.node.bus.interface))
        steal0 = steal_ms()
        stats = run_ecu(ecu, rate_hz=rate, once=run.once, after=EventLines(ecu, say, stream.after(ecu)),
                        wait_s=run.wait_s)
        steal1 = steal_ms()
    stats["steal_ms"] = None if steal0 is None or steal1 is None else round(steal1 - steal0, 1)
    stats["authenticated"] = run.node.key_file is not None
    if ecu.diag is not None:
        stats["diagnostics"] = ecu.diag.statistics()
    judged = judge(stats, process.bench)
    stats.update({"tool": "controller", "version": __version__, "law": law.describe(), "bus": process.bench,
                  "dbc": process.contract.path, "calibration": cal.source, "realtime": rt, "verdict": judged,
                  "bus_load_pct": 100 * load.fraction, "can_log": run.node.can_log,
                  "rerun_recording_ids": stream.recording_ids})
    path = run.out_dir / "controller_stats.json"
    path.write_text(json.dumps(stats, indent=2) + "\n", encoding="utf-8")
    stream.close(hurry=stats["stopped_by"] == "interrupted")  # after the outputs: a viewer cannot cost them
    say(f"controller: {summary_line(stats)}; stopped ({stats['stopped_by']}); wrote {path}")
    print(f"controller: {judged['line']}", flush=True)
    if judged.get("no_peer"):
        return EXIT_NO_PEER
    return exit_code(judged, interrupted=stats["stopped_by"] == "interrupted")


def start_xcp(ecu: ECU, run: ControllerRun, rate: float, say) -> EcuXcp:
    """The ECU's XCP slave, its A2L written before the first tick (SetupError when it cannot serve)."""
    path = run.a2l or run.out_dir / "ecu.a2l"
    try:
        slave = EcuXcp(ecu, CanIds(*run.xcp), path, time.perf_counter, rate)
    except (XcpSetupError, OSError) as exc:
        raise SetupError(f"--xcp: {exc}") from None
    say(f"controller: XCP on CAN, master->slave 0x{run.xcp[0]:X}, slave->master 0x{run.xcp[1]:X}; "
        f"{len(slave.memory.characteristics)} characteristics, {len(slave.memory.measurements)} measurements "
        f"in {path}")
    return slave


def calibration_dtc(ecu) -> None:
    """With XCP and UDS both on: an XCP calibration write refused as out of range fails the
    calibration DTC; one that takes effect passes its test."""
    if ecu.xcp is not None and ecu.diag is not None:
        store = ecu.diag.store
        ecu.xcp.on_rejected = lambda entry: store.report_calibration_rejected(entry["key"], entry["value"])
        ecu.xcp.on_accepted = store.report_calibration_accepted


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


def judge(stats: dict, bench: str = "bench") -> dict:
    """Clean, degraded with the figures (stale or invalid sensors, overruns, plant runs that never
    started on our commands), invalid, or no plant at all (with once)."""
    if stats["invalid"]:
        return verdict([], stats["invalid"], SECOND_NODE_HINT)  # the ECU stops as invalid on a second node only
    if stats["stopped_by"].startswith(NO_PLANT):
        why = f"{stats['stopped_by'].replace('within', 'came within')} on the {bench}"
        return {**verdict([why]), "no_peer": True,
                "line": f"{why}; is `plant-emulator --bus ...` running on the same bus? (--wait S waits longer)"}
    reasons = []
    if stats["plant_runs_not_started"]:
        n = stats["plant_runs_not_started"]
        ended = f"{n} plant run{'s' * (n > 1)} ended before starting"
        if stats.get("authenticated") and not stats["secoc_synced"]:
            reasons.append(f"no SecOcSync from the plant, so none of our authenticated commands went out ({ended}): "
                           "--key on this side only? give both the same --key file, or neither")
        else:
            key = "; the keys differ? give both the same --key file" if stats.get("authenticated") else ""
            reasons.append(f"no plant accepted our commands ({ended}{key})")
    episodes = {c: n for c, n in stats["stale_episodes"].items() if n}
    if episodes:
        ticks = stats["failsafe_ticks"]
        reasons.append("corners in fail-safe: " + ", ".join(f"{c} {n} episode{'s' * (n > 1)} ({ticks[c]} ticks)"
                                                          for c, n in episodes.items()))
    rejected = sum(stats["frames_rejected"].values())
    if rejected:
        reasons.append(f"{rejected} frames rejected ({', '.join(f'{k} {v}' for k, v in stats['frames_rejected'].items())})")
    if stats["law_faults"]:
        reasons.append(law_failed(stats["law_faults"]))
    fixed = stats["loops"]["fixed_rate"]
    ticks, over = fixed["ticks_while_running"], fixed["overruns_while_running"]
    if ticks and over > OVERRUN_SHARE_LIMIT * ticks:
        reasons.append(f"{over} of {ticks} fixed-rate ticks of the run overran (limit {100 * OVERRUN_SHARE_LIMIT:g} %)")
    stalled = ticks and (episodes or over > OVERRUN_SHARE_LIMIT * ticks)  # in real time: what a stalled machine causes
    return verdict(reasons, hint=realtime_hint(stats.get("steal_ms")) if stalled else "")


class ControllerStream:
    """rerun for the ECU: one recording per plant run (id from the plant's RunInfo), when enabled."""

    def __init__(self, options: RerunOptions, bench: str, context: RunContext):
        self.options, self.bench, self.context = options, bench, context
        self.enabled = options.enabled
        self.run_id = self.rec = self.log = None
        self.recording_ids: list[str] = []

    def after(self, ecu):
        """The loop's after-step hook (None when rerun is off): log this tick."""
        return (lambda now, loop: self.on_tick(ecu, now, loop)) if self.enabled else None

    def on_tick(self, ecu, now: float, loop) -> None:
        rl = rerun_log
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
            rerun_log.stop(self.rec)
            self.log = self.rec = None
