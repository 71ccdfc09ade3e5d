"""`plant-emulator --bus ...`: the HIL plant process, from options to files and a verdict."""

from __future__ import annotations

import gc
import secrets
import signal
import time
from pathlib import Path

import numpy as np

from mr_hil.canbus.codec import ContractError, Parser
from mr_hil.dbc.contract import Contract, SECURED_DBC
from mr_hil.dbc import CORNERS
from mr_hil.canbus.bus import BusError, describe, open_bus
from mr_hil.canbus.busload import BUS_LOAD_LIMIT, bus_load, check_bus_load
from mr_hil.canbus.port import BenchInvalid, BusPort, open_can_log
from mr_hil.node.loop import CatchUp, Follow, Loop, RingStats, SkipMissed, realtime_tuning

from .faults import FaultInjector, parse_faults
from .runtime import (BODY, ControllerAbsent, Announce, LockstepPlant, PlantFrames, RealTimePlant, announce_end,
                      percentiles)
from .simulate import Stepper, control_every

# A real-time run is degraded when more than this share of its steps started a whole step late.
LATE_SHARE_LIMIT = 0.01
EXIT_DEGRADED, EXIT_INVALID = 3, 4


def run_on_bus(ap, args, params, road) -> int:
    from mr_hil.cli.plant_emulator import print_summary, summary_dict, write_outputs

    try:
        auth = authenticator(args.key)
        contract = Contract(args.dbc if args.dbc or auth is None else SECURED_DBC)
        load = bus_load(contract)
        check_bus_load(load, (args.bus_load_limit or 100 * BUS_LOAD_LIMIT) / 100)
        # the lockstep tick: --rate, else the command cycle of the contract (500 Hz; 250 Hz authenticated)
        rate = args.rate or 1.0 / contract["DamperCmd_FL"].cycle_time_s
        every = control_every(rate, args.dt) if args.lockstep else 1
        faults = parse_faults(args.fault)
    except (ContractError, ValueError) as exc:
        ap.error(str(exc))
    if args.lockstep and ({"delay", "jitter"} & set(faults)):
        ap.error("--fault delay/jitter apply in real time; in --lockstep the plant waits for every tick anyway")
    injector = FaultInjector(faults, seed=args.seed) if faults else None
    failsafe = params.passive_equal_voltage_v() if args.failsafe_voltage is None else args.failsafe_voltage
    if failsafe > params.lugre.voltage_max_v:
        ap.error(f"--failsafe-voltage {failsafe:g} exceeds the damper's V_max {params.lugre.voltage_max_v:g} V")
    roads = contract.choices("PlantStatus", "RoadId")
    road_id = next((v for v, name in roads.items() if name == road.name), 0)
    duration = args.duration if args.duration is not None else road.default_duration_s
    stepper = Stepper(params, [road], damper="mr", duration_s=duration, dt_s=args.dt, speed_kmh=params.speed_kmh)
    run_id = secrets.randbits(32)
    try:
        bus = open_bus(args, contract.bitrate)
    except BusError as exc:
        ap.error(str(exc))
    streamer = RerunStream(args, describe(args), run_id, params, road, stepper)
    can_log = None
    if args.can_log:
        can_log = open_can_log(args.can_log)
    try:
        port = BusPort(bus, contract, "PLANT", parser=Parser(contract, accept=contract.receives("PLANT"),
                                                             authenticator=auth), can_log=can_log)
    except ContractError as exc:
        bus.shutdown()
        ap.error(str(exc))
    frames = PlantFrames(port, road_id=road_id, lockstep=args.lockstep, run_id=run_id, duration_s=duration,
                         failsafe_voltage_v=failsafe, faults=injector, authenticator=auth)
    stepper.set_voltage(failsafe)
    out_dir = Path(args.out or f"results/{road.name}-hil")
    say = (lambda *a: None) if args.quiet else (lambda *a: print(*a, flush=True))

    def on_sigterm(signum, frame):
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, on_sigterm)
    tuning = realtime_tuning(args.rt_priority, args.cpu)
    mode = "lockstep" if args.lockstep else "real time"
    say(f"plant-emulator: {road.name} for {duration:g} s, {mode}, on the {describe(args)}; bus load "
        f"{100 * load.fraction:.1f} %; waiting for the controller (Ctrl-C to stop)")
    started = time.perf_counter()
    loop = {"mode": "lockstep" if args.lockstep else "realtime", "interrupted": True}
    waited = None
    code = 0
    node = runner = None
    invalid = None
    try:
        t0 = time.perf_counter()
        announce = Announce(frames, stepper, timeout_s=args.wait or 60.0)
        Loop(announce, SkipMissed(1.0 / contract[BODY[0]].cycle_time_s)).run()
        waited = time.perf_counter() - t0
        say(f"  controller found after {waited:.2f} s; running")
        after = (lambda now, loop: streamer.on_step(stepper.completed)) if streamer.log else None
        gc.collect()
        gc.freeze()  # start-up objects stay out of collections, and none runs during the run
        gc.disable()
        if args.lockstep:
            node = LockstepPlant(frames, stepper, every)
            policy = Follow(node.answered, node.timeout)
            node.begin(time.perf_counter())
        else:
            node = RealTimePlant(frames, stepper)
            policy = CatchUp(1.0 / args.dt)
        runner = Loop(node, policy, after=after, timing=RingStats(size=stepper.n_steps + 16))  # every step kept
        if not args.lockstep:
            streamer.timing = runner.timing
            node.drain_backlog(time.perf_counter)  # the commands sent while we set up: not in the first step's time
        runner.run()
        gc.enable()
        loop = {"interrupted": False}
        announce_end(frames, "finished", stepper.time(stepper.completed),
                     final_rows=stepper.sensor_rows(stepper.completed))
    except ControllerAbsent as exc:
        print(f"plant-emulator: {exc} on the {describe(args)}; is `controller --bus ...` running on the same bus?")
        code = 1
    except (BenchInvalid, KeyboardInterrupt) as exc:  # the end first, so the ECU sees no stale sensors
        gc.enable()
        try:
            announce_end(frames, "fault" if isinstance(exc, BenchInvalid) else "finished",
                         stepper.time(stepper.completed), repeats=1)
        except Exception:  # the bus may be gone
            pass
        if isinstance(exc, BenchInvalid):
            invalid = str(exc)
            frames.events.append((stepper.time(stepper.completed), f"run invalid: {invalid}"))
    finally:
        if can_log is not None:
            can_log.stop()
        bus.shutdown()
    if node is not None:
        loop = {**loop_statistics(node, runner, time.perf_counter() - started), **loop}
        node.finish()
    run = stepper.result(stepper.completed)
    if code:
        streamer.close(run)
        return code
    verdict = judge(loop, frames, invalid)
    extra = {
        "mode": "lockstep" if args.lockstep else "realtime",
        "bus": describe(args),
        "dbc": contract.path,
        "bus_load_pct": 100 * load.fraction,
        "failsafe_voltage_v": failsafe,
        "controller_wait_s": waited,
        "wall_time_s": time.perf_counter() - started,
        "realtime_tuning": tuning,
        "loop": loop,
        "verdict": verdict,
        "bus_statistics": frames.statistics(),
        "can_log": args.can_log,
        "run_id": run_id,
        "faults": {**injector.summary(), "controller_status_at_end": frames.controller_status()} if injector else None,
        "rerun_recording_id": streamer.recording_id,
    }
    summary = summary_dict(run, args, extra)
    write_outputs(run, out_dir, summary)
    streamer.close(run)  # after the outputs: a viewer that does not answer cannot cost them
    if not args.quiet:
        print_summary(summary, out_dir)
    print(f"plant-emulator: {verdict['line']}", flush=True)
    if invalid is not None:
        return EXIT_INVALID
    return 0 if verdict["clean"] or loop.get("interrupted") else EXIT_DEGRADED  # Ctrl-C is a clean stop


def authenticator(key_file: str | None):
    """The SecOC authenticator of --key FILE (None without a key); KeyFileError names the problem."""
    if key_file is None:
        return None
    from mr_hil.canbus.secoc import Authenticator, load_key

    return Authenticator(load_key(key_file))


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
            "failsafe_s": dict(zip(CORNERS, (failsafe.sum(axis=0) * st.dt_s).round(6).tolist()))}


def judge(loop: dict, frames: PlantFrames, invalid: str | None = None) -> dict:
    """Clean, degraded or invalid, with the figures: what a user must see before trusting the numbers."""
    if invalid is not None:
        return {"clean": False, "invalid": True, "reasons": [invalid],
                "line": f"run INVALID, stopped: {invalid}; give each bench its own port "
                        "(python -m mr_hil.canbus.bus --free-port)"}
    reasons = []
    rejected = {k: v for k, v in frames.parser.rejected.items() if k in ("mac", "replayed", "stale")}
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
    hint = "; on a loaded machine try --lockstep" if loop.get("mode") == "realtime" and reasons else ""
    line = "run clean" if not reasons else "run DEGRADED: " + "; ".join(reasons) + hint
    if loop.get("interrupted"):
        line = "run interrupted before the end of the road; " + line
    return {"clean": not reasons, "invalid": False, "reasons": reasons, "line": line}


class RerunStream:
    """Streams the running plant into rerun in windows of STREAM_STEPS (when rerun is on)."""

    STREAM_STEPS = 100

    def __init__(self, args, bench: str, run_id: int, params, road, stepper):
        from mr_hil.recording import rerun_log

        self.args, self.stepper, self.sent = args, stepper, 0
        self.log = self.rec = self.recording_id = None
        self.timing = None  # real time: the loop's timing, for the per-step lateness
        if rerun_log.enabled(args):
            self.recording_id = args.recording_id or rerun_log.recording_id(bench, run_id)
            self.rec = rerun_log.start(args, self.recording_id)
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
        from mr_hil.recording import rerun_log

        if len(run.t) > self.sent:  # the rest of the run, final sample included (result() set it)
            self._send(len(run.t))
        self.log.close(hurry=run.interrupted)
        rerun_log.stop(self.args, self.rec)

