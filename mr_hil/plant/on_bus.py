"""The HIL plant process on a bus, from typed settings to files and a verdict (mr_hil.node.life opens
and closes the bench; this module runs the road on it)."""

from __future__ import annotations

import gc
import secrets
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mr_hil.canbus.port import BenchInvalid
from mr_hil.dbc import CORNERS
from mr_hil.node.life import (
    EXIT_NO_PEER,
    SECOND_NODE_HINT,
    NodeSettings,
    SetupError,
    exit_code,
    freeze_gc,
    realtime_hint,
    say_unless,
    steal_ms,
    verdict,
)
from mr_hil.node.loop import CatchUp, Follow, Loop, RingStats, SkipMissed
from mr_hil.node.process import NodeProcess
from mr_hil.recording import rerun_log
from mr_hil.recording.options import RerunOptions, RunContext

from .faults import FaultInjector, parse_faults
from .outputs import print_summary, summary_dict, write_outputs
from .runtime import (
    AUTH_REJECTS,
    Announce,
    CommandsNotAuthentic,
    ControllerAbsent,
    LockstepPlant,
    PlantFrames,
    PlantRun,
    RealTimePlant,
    announce_end,
    percentiles,
)
from .simulate import Stepper, control_every

# A real-time run is degraded when more than this share of its steps started a whole step late.
LATE_SHARE_LIMIT = 0.01
DEFAULT_WAIT_S = 60.0


@dataclass(frozen=True)
class BusRun:
    """A plant run on a bus, as the command line asked for it."""

    node: NodeSettings
    out_dir: Path
    lockstep: bool = False
    rate_hz: float | None = None  # the lockstep tick (None: the contract's command cycle)
    dt_s: float = 1e-3
    duration_s: float | None = None
    seed: int | None = None
    fault: str | None = None
    failsafe_voltage_v: float | None = None
    wait_s: float | None = None
    timeseries: str = "csv"
    quiet: bool = False
    rerun: RerunOptions = field(default_factory=RerunOptions)


@dataclass
class Outcome:
    """What the loop phases left: how long the controller took to come, the loop, how it ended."""

    loop: dict
    waited_s: float | None = None
    node: object = None  # LockstepPlant or RealTimePlant once the road started
    runner: Loop | None = None
    invalid: str | None = None
    invalid_hint: str = ""  # what to do about it (a second node: a port of its own)
    no_peer: bool = False


def run_on_bus(run: BusRun, params, road) -> int:
    """The whole plant process; SetupError (a usage error) before anything runs."""
    node = NodeProcess(run.node)
    load = node.check_bus_load()
    rate = run.rate_hz or node.command_rate_hz
    try:
        every = control_every(rate, run.dt_s) if run.lockstep else 1
    except ValueError as exc:
        raise SetupError(str(exc)) from None
    injector = fault_injector(run)
    failsafe = failsafe_voltage(run, params)
    road_id = next((v for v, name in node.contract.choices("PlantStatus", "RoadId").items() if name == road.name), 0)
    duration = run.duration_s if run.duration_s is not None else road.default_duration_s
    stepper = Stepper(params, [road], damper="mr", duration_s=duration, dt_s=run.dt_s, speed_kmh=params.speed_kmh)
    run_id = secrets.randbits(32)
    say = say_unless(run.quiet)
    with node:
        port = node.open()
        streamer = RerunStream(run, node.bench, run_id, params, road, stepper)
        frames = PlantFrames(port, PlantRun(road_id, run.lockstep, run_id, duration),
                             failsafe_voltage_v=failsafe, faults=injector, authenticator=node.auth)
        stepper.set_voltage(failsafe)
        tuning = node.start()
        say(f"plant-emulator: {road.name} for {duration:g} s, {'lockstep' if run.lockstep else 'real time'}, on the {node.bench}; bus load "
            f"{100 * load.fraction:.1f} %; waiting for the controller (Ctrl-C to stop)")
        started, steal0 = time.perf_counter(), steal_ms()
        outcome = drive(run, frames, stepper, streamer, every, node.bench, say)
    if outcome.node is not None:
        outcome.loop = {**loop_statistics(outcome.node, outcome.runner, time.perf_counter() - started), **outcome.loop}
        steal1 = steal_ms()
        outcome.loop["steal_ms"] = None if steal0 is None or steal1 is None else round(steal1 - steal0, 1)
        outcome.node.finish()
    result = stepper.result(stepper.completed)
    if outcome.no_peer:
        streamer.close(result)
        return EXIT_NO_PEER
    judged = judge(outcome.loop, frames, outcome.invalid, outcome.invalid_hint)
    extra = {"mode": "lockstep" if run.lockstep else "realtime", "bus": node.bench, "dbc": node.contract.path,
             "bus_load_pct": 100 * load.fraction, "failsafe_voltage_v": failsafe, "controller_wait_s": outcome.waited_s,
             "wall_time_s": time.perf_counter() - started, "realtime_tuning": tuning, "loop": outcome.loop,
             "verdict": judged, "controller_report": frames.report.summary() if frames.report is not None else None,
             "bus_statistics": frames.statistics(), "can_log": run.node.can_log, "run_id": run_id,
             "faults": {**injector.summary(), "controller_status_at_end": frames.controller_status()}
             if injector else None, "rerun_recording_id": streamer.recording_id}
    summary = summary_dict(result, run.seed, run.timeseries, extra)
    write_outputs(result, run.out_dir, summary)
    streamer.close(result)  # after the outputs: a viewer that does not answer cannot cost them
    if not run.quiet:
        print_summary(summary, run.out_dir)
    print(f"plant-emulator: {judged['line']}", flush=True)
    return exit_code(judged, interrupted=bool(outcome.loop.get("interrupted")))


def fault_injector(run: BusRun) -> FaultInjector | None:
    try:
        faults = parse_faults(run.fault)
    except ValueError as exc:
        raise SetupError(str(exc)) from None
    if run.lockstep and ({"delay", "jitter"} & set(faults)):
        raise SetupError("--fault delay/jitter apply in real time; in --lockstep the plant waits for every tick anyway")
    return FaultInjector(faults, seed=run.seed) if faults else None


def failsafe_voltage(run: BusRun, params) -> float:
    """--failsafe-voltage, or the passive-equal voltage; never above the damper's V_max."""
    failsafe = params.passive_equal_voltage_v() if run.failsafe_voltage_v is None else run.failsafe_voltage_v
    if failsafe > params.lugre.voltage_max_v:
        raise SetupError(f"--failsafe-voltage {failsafe:g} exceeds the damper's V_max {params.lugre.voltage_max_v:g} V")
    return failsafe


def drive(run: BusRun, frames: PlantFrames, stepper: Stepper, streamer: RerunStream, every: int, bench: str,
          say) -> Outcome:
    """Wait for the controller, run the road, announce the end; Ctrl-C, SIGTERM or a second node end it early."""
    outcome = Outcome(loop={"mode": "lockstep" if run.lockstep else "realtime", "interrupted": True})
    try:
        t0 = time.perf_counter()
        announce = Announce(frames, stepper, timeout_s=run.wait_s or DEFAULT_WAIT_S)
        Loop(announce, SkipMissed(1.0 / frames.contract.sensor_cycle_s), flush=frames.port.flush).run()
        outcome.waited_s = time.perf_counter() - t0
        say(f"  controller found after {outcome.waited_s:.2f} s; running")
        after = (lambda now, loop: streamer.on_step(stepper.completed)) if streamer.log else None
        freeze_gc()
        gc.disable()  # and no collection runs during the run
        if run.lockstep:
            outcome.node = LockstepPlant(frames, stepper, every, startup_markers=announce.rounds)
            policy = Follow(outcome.node.answered, outcome.node.timeout, polling=frames.port.send_at_once)
            outcome.node.begin(time.perf_counter())
            frames.port.flush()
        else:
            outcome.node = RealTimePlant(frames, stepper)
            policy = CatchUp(1.0 / run.dt_s)
        outcome.runner = Loop(outcome.node, policy, after=after, timing=RingStats(size=stepper.n_steps + 16),
                              flush=frames.port.flush)
        if not run.lockstep:
            streamer.timing = outcome.runner.timing
            outcome.node.drain_backlog(time.perf_counter)  # the commands sent while we set up: not in the first step
        outcome.runner.run()
        gc.enable()
        outcome.loop = {"interrupted": False}
        announce_end(frames, "finished", stepper.time(stepper.completed),
                     final_rows=stepper.sensor_rows(stepper.completed))
    except ControllerAbsent as exc:
        print(f"plant-emulator: {exc} on the {bench}; is `controller --bus ...` running on the same bus?")
        outcome.no_peer = True
    except CommandsNotAuthentic as exc:  # a peer is there, but it cannot drive the dampers: say so, files written
        announce_end(frames, "fault", 0.0)
        outcome.loop, outcome.invalid = {"mode": outcome.loop["mode"], "interrupted": False}, str(exc)
        frames.events.append((0.0, f"run invalid: {exc}"))
    except (BenchInvalid, KeyboardInterrupt) as exc:  # the end first, so the ECU sees no stale sensors
        gc.enable()
        try:
            announce_end(frames, "fault" if isinstance(exc, BenchInvalid) else "finished",
                         stepper.time(stepper.completed), repeats=1)
        except Exception:  # the bus may be gone
            pass
        if isinstance(exc, BenchInvalid):
            outcome.invalid, outcome.invalid_hint = str(exc), SECOND_NODE_HINT
            frames.events.append((stepper.time(stepper.completed), f"run invalid: {outcome.invalid}"))
    return outcome


def loop_statistics(node, runner: Loop, wall_s: float) -> dict:
    """What the run's loop did, in the terms that mean something for its mode."""
    st = node.stepper
    k = st.completed
    timing = runner.timing
    if isinstance(node, LockstepPlant):
        return {"mode": "lockstep", "ticks": node.tick, "control_every_steps": node.every, "wall_s": wall_s,
                "realtime_factor": st.time(k) / max(wall_s, 1e-9),
                "unanswered_ticks": dict(zip(CORNERS, map(int, node.lost_ticks))),
                "tick_wait_ms": percentiles(timing.column("lateness"), 1e3),
                "tick_compute_us": percentiles(timing.column("update") + timing.column("write"), 1e6)}
    late = timing.column("lateness")
    failsafe = node.failsafe[:k]
    return {"mode": "realtime", "steps": int(k), "wall_s": wall_s,
            "late_steps": int(np.sum(late > st.dt_s)), "late_share": float(np.mean(late > st.dt_s)) if k else 0.0,
            "step_lateness_us": percentiles(late, 1e6),
            "step_compute_us": percentiles(timing.column("step"), 1e6),
            "recording_us": percentiles(timing.column("log"), 1e6),
            "command_age_ms": percentiles(node.age[:k], 1e3),
            "failsafe_s": dict(zip(CORNERS, (failsafe.sum(axis=0) * st.dt_s).round(6).tolist())),
            "by_minute": by_minute(late, failsafe, st.dt_s)}


def by_minute(late: np.ndarray, failsafe: np.ndarray, dt_s: float) -> list[dict]:
    """A long run's timing minute by minute (simulated minutes): whether it held all along."""
    per = int(round(60.0 / dt_s))
    out = []
    for start in range(0, len(late), per):
        window = late[start:start + per]
        out.append({"minute": start // per, "late_steps": int(np.sum(window > dt_s)),
                    "step_lateness_us": percentiles(window, 1e6),
                    "failsafe_steps": int(failsafe[start:start + per].any(axis=1).sum())})
    return out


def judge(loop: dict, frames: PlantFrames, invalid: str | None = None, invalid_hint: str = "") -> dict:
    """Clean, degraded or invalid, with the figures: what a user must see before trusting the numbers."""
    if invalid is not None:
        return verdict([], invalid, invalid_hint)
    reasons = []
    rejected = {k: v for k, v in frames.parser.rejected.items() if k in AUTH_REJECTS}
    if rejected:
        reasons.append("commands rejected as not authentic: " + ", ".join(f"{k} {v}" for k, v in rejected.items()))
    if loop.get("mode") == "realtime" and "steps" in loop:
        if loop["late_share"] > LATE_SHARE_LIMIT:
            reasons.append(f"{100 * loop['late_share']:.1f} % of the plant's steps started late (limit "
                           f"{100 * LATE_SHARE_LIMIT:g} %; lateness p99 {loop['step_lateness_us']['p99']:.0f} us, "
                           f"max {loop['step_lateness_us']['max']:.0f} us)")
        fs = {c: s for c, s in loop["failsafe_s"].items() if s > 0}
        if fs:
            reasons.append("dampers in fail-safe " + ", ".join(f"{c} {s:.3f} s" for c, s in fs.items()))
    elif loop.get("mode") == "lockstep" and "ticks" in loop:
        missed = {c: n for c, n in loop["unanswered_ticks"].items() if n}
        if missed:
            reasons.append("ticks without a command (fail-safe) " + ", ".join(f"{c} {n}" for c, n in missed.items()))
    reasons += controller_reasons(frames, lockstep=loop.get("mode") == "lockstep")
    return verdict(reasons, hint=realtime_hint(loop.get("steal_ms")) if loop.get("mode") == "realtime" else "",
                   interrupted=bool(loop.get("interrupted")))


def controller_reasons(frames: PlantFrames, lockstep: bool) -> list[str]:
    """What the ECU reported of its own health that degrades the run: a law fault always; in lockstep
    without injected faults (where a healthy ECU never has them) also corners in fail-safe and stale
    or invalid sensor frames. In real time the plant's own fail-safe figures say it; with --fault the
    ECU's fail-safe is the injection's effect (summary.json's controller_report has every count)."""
    report = frames.report.summary() if frames.report is not None else None
    if report is None:
        return []
    reasons = []
    if report["law_faults"]:
        reasons.append(f"the controller reported law faults (FaultInternal in {report['law_faults']} of "
                       f"{report['status_frames']} ControllerStatus frames)")
    if lockstep and frames.faults is None:
        corners = {c: n for c, n in report["failsafe"].items() if n}
        if corners:
            reasons.append("the controller reported corners in fail-safe (status frames) "
                           + ", ".join(f"{c} {n}" for c, n in corners.items()))
        for key, what in (("stale_sensors", "stale sensor frames"), ("invalid_frames", "invalid sensor frames")):
            if report[key]:
                reasons.append(f"the controller reported {what} in {report[key]} status frames")
    return reasons


class RerunStream:
    """Streams the running plant into rerun in windows of STREAM_STEPS (when rerun is on)."""

    STREAM_STEPS = 100

    def __init__(self, run: BusRun, bench: str, run_id: int, params, road, stepper):
        self.stepper, self.sent = stepper, 0
        self.log = self.rec = self.recording_id = None
        self.timing = None  # real time: the loop's timing, for the per-step lateness
        if run.rerun.enabled:
            self.recording_id = run.rerun.recording_id or rerun_log.recording_id(bench, run_id)
            context = RunContext(lockstep=run.lockstep, dt_s=run.dt_s, duration_s=run.duration_s,
                                 bus=run.node.bus.interface)
            self.rec = rerun_log.start(run.rerun, self.recording_id, context)
            self.log = rerun_log.PlantLog(self.rec, params, road, params.speed_kmh / 3.6)

    def on_step(self, completed: int) -> None:
        if completed - self.sent >= self.STREAM_STEPS:
            self._send(completed)

    def _send(self, stop: int) -> None:
        st = self.stepper
        window = st.window(self.sent, stop)
        n = len(window.t)
        failsafe = getattr(st, "failsafe", None)
        fs = failsafe[self.sent : self.sent + n].astype(float) if failsafe is not None else None
        signals = window.signals(failsafe=fs)
        if self.timing is not None:
            late = np.full(n, np.nan)
            known = self.timing.column("lateness")[self.sent : self.sent + n] * 1e6
            late[: len(known)] = known
            signals["/plant/loop"] = late
        self.log.add(window.t, signals)
        self.sent += n

    def close(self, run) -> None:
        if self.log is None:
            return
        if len(run.t) > self.sent:  # the rest of the run, final sample included (result() set it)
            self._send(len(run.t))
        self.log.close(hurry=run.interrupted)
        rerun_log.stop(self.rec)
