"""The ECU at run time: read -> update -> write at a fixed rate, over any python-can bus.

Two parts, kept apart so each is testable without the other:
- `ECU` turns received frames and a time into command frames. It owns the sensor freshness
  per corner (stale after `stale_cycles` sensor periods, counted in ticks, without a valid
  frame, or a frame missing in a lockstep tick), the fail-safe voltage with recovery
  hysteresis, the law and
  the status frame. It never reads a clock: callers pass `now`.
- `run_ecu` is the loop: absolute deadlines on a monotonic clock (next = next + period, so
  errors never accumulate), missed ticks skipped and counted (never replayed in a burst),
  measured period, wake-up lateness and read/update/write time. When the plant announces
  lockstep, the loop follows the plant's clock instead: one update per plant tick.
"""

from __future__ import annotations

import gc
import math
import os
import time
from dataclasses import dataclass, field

import numpy as np

from dbc import CORNERS, Contract, Packer, Parser

from .config import Calibration
from .laws import Law

BODY = tuple(f"BodySensor_{c}" for c in CORNERS)
COMMANDS = tuple(f"DamperCmd_{c}" for c in CORNERS)
SIGNAL_OF_INPUT = {
    "body_disp_m": "BodyDisplacement",
    "body_vel_m_s": "BodyVelocity",
    "body_accel_m_s2": "BodyAccel",
    "deflection_rate_m_s": "DeflectionRate",
}
RUN_STATES = ("init", "running", "finished", "fault")
RECOVER_AFTER_FRAMES = 3  # valid frames in a row before a faulted corner leaves fail-safe
LOCKSTEP_IDLE_S = 0.5  # no lockstep tick for this long: back to the fixed-rate loop


class Ratekeeper:
    """Absolute fixed-rate schedule on a monotonic clock (openpilot's Ratekeeper pattern)."""

    def __init__(self, rate_hz: float, clock=time.perf_counter, sleep=time.sleep):
        self.period = 1.0 / rate_hz
        self.clock, self.sleep = clock, sleep
        self.next = clock() + self.period
        self.skipped = 0

    def wait(self) -> float:
        """Sleep to the next deadline; returns the wake-up lateness in s."""
        remaining = self.next - self.clock()
        if remaining > 0:
            self.sleep(remaining)
        now = self.clock()
        late = now - self.next
        self.next += self.period
        if now >= self.next:  # overran a whole period: skip the missed ticks, do not replay them
            missed = math.floor((now - self.next) / self.period) + 1
            self.skipped += missed
            self.next += missed * self.period
        return late

    def restart(self) -> None:
        self.next = self.clock() + self.period


class RingStats:
    """Fixed-size ring of per-tick samples; percentiles over the last `size` ticks."""

    def __init__(self, names, size: int = 1 << 20):
        self.names = tuple(names)
        self.data = np.zeros((size, len(self.names)))
        self.n = 0

    def add(self, *values) -> None:
        self.data[self.n % len(self.data)] = values
        self.n += 1

    def summary(self, scale: float = 1e6, unit: str = "us") -> dict:
        rows = self.data[: min(self.n, len(self.data))]
        out = {"samples": int(self.n)}
        if len(rows) == 0:
            return out
        for i, name in enumerate(self.names):
            col = rows[:, i] * scale
            out[name] = {f"mean_{unit}": float(col.mean()), f"p50_{unit}": float(np.percentile(col, 50)),
                         f"p99_{unit}": float(np.percentile(col, 99)), f"max_{unit}": float(col.max())}
        return out


@dataclass
class CornerState:
    values: dict = field(default_factory=dict)
    received_at: float = -math.inf
    counter: int = 0
    faulted: bool = False  # lost its data once; needs RECOVER_AFTER_FRAMES to come back
    good_in_row: int = 0
    fresh: bool = False  # a frame arrived since the last tick
    missed: int = 0  # ticks in a row without a new frame


class ECU:
    """The controller's logic between frames in and frames out; time is an argument."""

    def __init__(self, contract: Contract, law: Law, cal: Calibration, rate_hz: float, *, stale_cycles: int = 3):
        self.contract, self.law, self.cal = contract, law, cal
        self.period = 1.0 / rate_hz
        self.packer = Packer(contract)
        self.parser = Parser(contract, accept=contract.receives("ECU"))
        # Stale after `stale_cycles` sensor periods without a new frame, counted in controller
        # ticks (a busy machine that skips ticks cannot stretch the detection).
        self.stale_ticks = max(1, math.ceil(stale_cycles * contract[BODY[0]].cycle_time_s * rate_hz - 1e-9))
        self.corners = [CornerState() for _ in CORNERS]
        self.plant: dict = {}
        self.plant_rx = -math.inf  # when the last PlantStatus arrived (caller's clock)
        self.run_id: int | None = None
        self.last_timing = (0.0,) * 6  # period, lateness, read, update, write, compute of the last tick
        self.lockstep = False
        self.run_state = "init"
        self.ticks = 0
        self.failsafe_ticks = np.zeros(4, dtype=int)
        self.stale_episodes = np.zeros(4, dtype=int)
        self.failsafe_mask = np.ones(4, dtype=bool)
        self.events: list[tuple[float, str]] = []
        self.law_id = contract.choice_value("ControllerStatus", "Law", law.name) if law.name in \
            contract.choices("ControllerStatus", "Law").values() else 15
        self.invalid_since_status = False
        self.known_ids = set(contract.by_id)
        self.foreign_frames = 0  # ids outside the contract: other nodes' traffic (or a flood)
        self.internal_fault = False
        self.overruns = 0
        self.overrun_since_status = False

    # -- read --------------------------------------------------------------------------------
    def on_frame(self, frame_id: int, data: bytes, now: float) -> str | None:
        """Take one received frame. Returns 'tick' when a lockstep tick marker arrived."""
        if frame_id not in self.known_ids:
            self.foreign_frames += 1
            return None
        parsed = self.parser.parse(frame_id, data)
        if parsed is None:
            if not self.parser.is_for_others(frame_id):
                self.invalid_since_status = True
            return None
        name, values = parsed
        if name in BODY:
            c = self.corners[BODY.index(name)]
            c.values, c.received_at, c.counter, c.fresh = values, now, values["AliveCounter"], True
            c.good_in_row += 1
            return None
        if name == "RunInfo":
            self.run_id = int(values["RunId"])
            return None
        if name == "PlantStatus":
            previous = self.run_state
            self.plant, self.plant_rx = values, now
            self.run_state = RUN_STATES[int(values["RunState"])]
            self.lockstep = bool(values["Lockstep"])
            if previous != "running" and self.run_state == "running":
                self.law.reset()  # a new run starts: forget the last one
                self.events.append((now, f"plant running (lockstep={self.lockstep})"))
            if self.run_state != previous and self.run_state in ("finished", "fault"):
                self.events.append((now, f"plant {self.run_state}"))
            return "tick" if self.lockstep else None
        return None

    def sim_time(self, now: float) -> float:
        """The plant's simulated time now: exact in lockstep, extrapolated in real time."""
        t = float(self.plant.get("SimTime", 0.0))
        return t if self.lockstep else t + max(0.0, now - self.plant_rx)

    # -- update -------------------------------------------------------------------------------
    def _usable(self, i: int, now: float) -> bool:
        c = self.corners[i]
        c.missed = 0 if c.fresh else c.missed + 1
        ok = c.fresh if self.lockstep else (c.received_at > -math.inf and c.missed < self.stale_ticks)
        if not ok:
            if not c.faulted and c.received_at > -math.inf:
                self.stale_episodes[i] += 1
                self.events.append((now, f"corner {CORNERS[i]} {'missing this tick' if self.lockstep else 'stale'}: fail-safe"))
            c.faulted = c.faulted or c.received_at > -math.inf
            c.good_in_row = 0
            return False
        if c.faulted and c.good_in_row < RECOVER_AFTER_FRAMES:
            return False
        if c.faulted:
            c.faulted = False
            self.events.append((now, f"corner {CORNERS[i]} recovered"))
        return True

    def update(self, now: float) -> np.ndarray:
        """Voltages for this tick (fail-safe per corner where the inputs are not usable)."""
        usable = np.array([self._usable(i, now) for i in range(len(self.corners))])
        m = {}
        for key, signal in SIGNAL_OF_INPUT.items():
            row = [c.values.get(signal, math.nan) if u else math.nan for c, u in zip(self.corners, usable)]
            m[key] = np.array([row])
        try:
            v = self.law.update(self.period, m)[0]
            self.internal_fault = False
        except Exception as exc:  # a law must never take the ECU down: fail-safe, flag, go on
            v = np.full(4, self.cal.failsafe_voltage_v)
            usable[:] = False
            if not self.internal_fault:
                self.events.append((now, f"law error: {exc!r}"))
            self.internal_fault = True
        self.failsafe_mask = ~usable
        self.failsafe_ticks += self.failsafe_mask
        self.last_voltages, self.last_update_at = v, now
        for c in self.corners:
            c.fresh = False
        self.ticks += 1
        return v

    # -- write --------------------------------------------------------------------------------
    def command_frames(self, voltages) -> list[tuple[int, bytes]]:
        frames = []
        for i, name in enumerate(COMMANDS):
            frames.append(self.packer.pack(name, {
                "Voltage": float(voltages[i]),
                "SensorCounterEcho": self.corners[i].counter,
                "FailSafe": int(self.failsafe_mask[i]),
            }))
        return frames

    def status_frame(self) -> tuple[int, bytes]:
        mask = sum(1 << i for i in range(4) if self.failsafe_mask[i])
        frame = self.packer.pack("ControllerStatus", {
            "Law": self.law_id,
            "FailSafeMask": mask,
            "FaultStaleSensor": int(any(c.faulted for c in self.corners)),
            "FaultInvalidFrame": int(self.invalid_since_status),
            "FaultOverrun": int(self.overrun_since_status),
            "FaultInternal": int(self.internal_fault),
            "Overruns": min(self.overruns, 65535),
        })
        self.invalid_since_status = self.overrun_since_status = False
        return frame

    def statistics(self, origin: float = 0.0) -> dict:
        """Counters and events (event times in s since `origin`, on the caller's clock)."""
        p = self.parser
        return {
            "ticks": self.ticks,
            "frames_sent": dict(self.packer.sent),
            "frames_received": dict(p.accepted),
            "frames_rejected": dict(p.rejected),
            "frames_lost": dict(p.lost),
            "frames_ignored": p.ignored,
            "frames_foreign": self.foreign_frames,
            "failsafe_ticks": dict(zip(CORNERS, map(int, self.failsafe_ticks))),
            "stale_episodes": dict(zip(CORNERS, map(int, self.stale_episodes))),
            "events": [{"t_s": round(t - origin, 6), "event": e} for t, e in self.events],
        }


def apply_realtime_tuning(priority: int | None, cpu: int | None) -> dict:
    """SCHED_FIFO and CPU affinity where the OS allows; skipped quietly where it does not."""
    applied = {"sched_fifo": False, "cpu": None}
    if cpu is not None and hasattr(os, "sched_setaffinity"):
        try:
            os.sched_setaffinity(0, {cpu})
            applied["cpu"] = cpu
        except OSError:
            pass
    if priority is not None and hasattr(os, "sched_setscheduler"):
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            applied["sched_fifo"] = True
        except (OSError, PermissionError):
            pass
    gc.collect()
    gc.freeze()  # the loop allocates little; keep start-up objects out of collections
    return applied


def run_ecu(ecu: ECU, bus, *, rate_hz: float, once: bool = False, can_log=None, max_ticks: int | None = None,
            on_tick=None, clock=time.perf_counter) -> dict:
    """The loop. Returns loop statistics. Stops on KeyboardInterrupt, after the run with once."""
    import can

    keeper = Ratekeeper(rate_hz, clock=clock)
    timing = RingStats(("period", "lateness", "read", "update", "write", "compute", "log"))
    status_every = max(1, int(round(ecu.contract["ControllerStatus"].cycle_time_s * rate_hz)))
    own = set(ecu.contract.sends("ECU"))
    own_ids = {ecu.contract[n].frame_id for n in own}
    last_start = None
    last_lockstep_tick = -math.inf
    started = clock()
    cpu_started = time.process_time()
    stop_reason = "interrupted"

    def send(frames):
        for frame_id, data in frames:
            msg = can.Message(arbitration_id=frame_id, data=data, is_extended_id=False)
            bus.send(msg)
            if can_log is not None:
                msg.timestamp = time.time()
                can_log(msg)

    def receive(timeout: float) -> bool:
        """Drain the bus; True if a lockstep tick marker arrived (then stop draining)."""
        msg = bus.recv(timeout=timeout)
        while msg is not None:
            if msg.arbitration_id in own_ids and not msg.is_error_frame:
                msg = bus.recv(timeout=0)  # our own frame echoed by the bus
                continue
            if can_log is not None:
                can_log(msg)
            if ecu.on_frame(msg.arbitration_id, bytes(msg.data), clock()) == "tick":
                return True
            msg = bus.recv(timeout=0)
        return False

    def tick(t_read_start: float) -> float:
        """update -> write for one tick; returns when the write finished."""
        t1 = clock()
        v = ecu.update(t1)
        t2 = clock()
        send(ecu.command_frames(v))
        if ecu.ticks % status_every == 0:
            send([ecu.status_frame()])
        t3 = clock()
        timing_row[2:6] = (t1 - t_read_start, t2 - t1, t3 - t2, t3 - t_read_start)
        return t3

    timing_row = [0.0] * 7
    try:
        while max_ticks is None or ecu.ticks < max_ticks:
            if ecu.lockstep and clock() - last_lockstep_tick < LOCKSTEP_IDLE_S:
                # Follow the plant's clock: one update per tick marker, no fixed-rate sleep.
                t0 = clock()
                if not receive(timeout=0.05):
                    continue
                last_lockstep_tick = tick(t0)
                timing_row[0:2] = (0.0, 0.0)
                keeper.restart()
            else:
                late = keeper.wait()
                t0 = clock()
                timing_row[0:2] = (t0 - last_start if last_start is not None else keeper.period, late)
                last_start = t0
                marker = receive(timeout=0)
                t3 = tick(t0)
                if marker and ecu.lockstep:
                    last_lockstep_tick = t3  # the plant switched to lockstep: follow it from here
                elif t3 - t0 > keeper.period:
                    ecu.overruns += 1
                    ecu.overrun_since_status = True
            ecu.last_timing = timing_row
            if on_tick is not None:
                t_log = clock()
                on_tick(ecu)
                timing_row[6] = clock() - t_log
            timing.add(*timing_row)
            if once and ecu.run_state in ("finished", "fault"):
                stop_reason = f"plant {ecu.run_state}"
                break
        else:
            stop_reason = "max ticks"
    except KeyboardInterrupt:
        pass
    finally:
        try:
            send([ecu.status_frame()])
        except Exception:  # the bus may be gone already
            pass
    stats = ecu.statistics(origin=started)
    stats.update({
        "stopped_by": stop_reason,
        "wall_time_s": clock() - started,
        "rate_hz": rate_hz,
        "overruns": ecu.overruns,
        "skipped_ticks": keeper.skipped,
        "cpu_us_per_tick": 1e6 * (time.process_time() - cpu_started) / max(ecu.ticks, 1),
        "timing": timing.summary(),
    })
    return stats
