"""The loop both processes run: read -> update -> write, and how it waits, chosen once outside.

In the style of ros2_control's controller manager (read, update, write every cycle; the
sleeping policy picked once, outside the loop body) and openpilot's card.py with its
Ratekeeper (a process is a node whose step is three named methods; the loop is step, then
wait). A node never reads a clock: the loop passes `now`, so a test drives it by hand.

How the loop waits (a policy):
- SkipMissed(rate): absolute deadlines on a monotonic clock (next = next + period, so errors
  never accumulate); a step that starts more than a period late skips the missed ticks,
  counted, never replayed in a burst. The ECU's fixed-rate loop.
- CatchUp(rate): absolute deadlines; steps that fell behind run back to back until the
  schedule is met, so simulated time keeps pace with the wall clock. The plant's physics.
- Follow(ready, timeout): no deadline: waits until `ready(now)` says the peer's tick has come
  (the node drains the bus while it asks), or `timeout()` seconds pass. Lockstep, both sides.
The clock policies sleep until SPIN_S before a deadline and spin for the rest: a sleep alone
wakes up tens to hundreds of microseconds late.
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass, field

import numpy as np

SPIN_S = 200e-6  # the last part of a wait is a spin on the clock
TIMING = ("period", "lateness", "read", "update", "write", "step", "log")


class RingStats:
    """Fixed-size ring of per-step samples; percentiles over the last `size` steps."""

    def __init__(self, names=TIMING, size: int = 1 << 18):
        self.names = tuple(names)
        self.data = np.zeros((size, len(self.names)))
        self.n = 0

    def add(self, *values) -> None:
        self.data[self.n % len(self.data)] = values
        self.n += 1

    def last(self, name: str) -> float:
        """The latest sample of `name` (0 before any)."""
        return float(self.data[(self.n - 1) % len(self.data), self.names.index(name)]) if self.n else 0.0

    def column(self, name: str) -> np.ndarray:
        return self.data[: min(self.n, len(self.data)), self.names.index(name)]

    def summary(self, scale: float = 1e6, unit: str = "us") -> dict:
        rows = self.data[: min(self.n, len(self.data))]
        out = {"samples": int(self.n)}
        for i, name in enumerate(self.names if len(rows) else ()):
            col = rows[:, i] * scale
            out[name] = {f"mean_{unit}": float(col.mean()), f"p50_{unit}": float(np.percentile(col, 50)),
                         f"p99_{unit}": float(np.percentile(col, 99)), f"max_{unit}": float(col.max())}
        return out


class Policy:
    """How the loop waits before each step. `wait()` returns the step's time, or None: no step."""

    period = 0.0
    skipped = 0  # ticks given up (SkipMissed) or steps run late to catch up (CatchUp)
    _late = 0.0

    def start(self, now: float) -> None:
        pass

    def wait(self) -> float | None:
        raise NotImplementedError

    def lateness(self) -> float:
        """How late the step that wait() just released started (clock policies) or how long it waited
        for its tick (Follow)."""
        return self._late


class _Clocked(Policy):
    def __init__(self, rate_hz: float, clock=time.perf_counter, sleep=time.sleep, spin_s: float = SPIN_S):
        self.period = 1.0 / rate_hz
        self.clock, self.sleep, self.spin_s = clock, sleep, spin_s
        self.next = math.nan

    def start(self, now: float) -> None:
        self.next = now

    def _sleep_until(self, deadline: float) -> float:
        remaining = deadline - self.clock()
        if remaining > self.spin_s:
            self.sleep(remaining - self.spin_s)
        now = self.clock()
        while now < deadline:
            now = self.clock()
        return now


class SkipMissed(_Clocked):
    def wait(self) -> float:
        now = self._sleep_until(self.next)
        self._late = now - self.next
        self.next += self.period
        if now >= self.next:  # overran whole periods: skip them, do not replay them
            missed = math.floor((now - self.next) / self.period) + 1
            self.skipped += missed
            self.next += missed * self.period
        return now


class CatchUp(_Clocked):
    def wait(self) -> float:
        now = self.clock()
        if now < self.next:
            now = self._sleep_until(self.next)
        else:
            self.skipped += now - self.next > self.period  # a step more than a period behind
        self._late = now - self.next
        self.next += self.period
        return now


class Follow(Policy):
    """Wait for the peer: `ready(now, timeout)` (which drains the bus, blocking up to `timeout`)
    until true or `timeout()` s pass.

    It blocks at once (in the bus's one `select`) for the time left. It used to poll without
    blocking for its first 2 ms: on a machine busy with other work, a spinning process took the
    CPU its peer needed to answer, and lockstep ran up to 3 times slower (8 alternating pairs:
    1.2x real time with the spin, 3.2x without); with the drain no longer paying a `select` per
    frame, a wake-up a tick is all the block costs. `spin_s` > 0 polls for that long first.
    """

    def __init__(self, ready, timeout, clock=time.perf_counter, spin_s: float = 0.0):
        self.ready, self.timeout, self.clock, self.spin_s = ready, timeout, clock, spin_s

    def wait(self) -> float | None:
        clock, ready, spin_s = self.clock, self.ready, self.spin_s
        started = now = clock()
        limit = self.timeout()
        while not ready(now, 0.0 if now - started < spin_s else max(0.0, limit - (now - started))):
            now = clock()
            if now - started >= limit:
                self._late = now - started
                return None
        now = clock()
        self._late = now - started
        return now


@dataclass
class Loop:
    """Run `node` (read, update, write, a `done` flag) under `policy` until done or `stop()`.

    A policy that returns None (Follow's timeout) calls node.on_timeout(now) instead of a step.
    `flush()`, when given, ends each write (a BusPort's: a unix bus sends the step's frames then).
    `after(now, loop)`, when given, runs after each step (recording; the step's timing is in
    loop.timing already), timed apart from it.
    """

    node: object
    policy: Policy
    clock: object = time.perf_counter
    after: object = None
    timing: RingStats = field(default_factory=RingStats)
    steps: int = 0
    flush: object = None

    def run(self, stop=lambda: False) -> None:
        node, policy, clock, after = self.node, self.policy, self.clock, self.after
        flush = self.flush or (lambda: None)
        policy.start(clock())
        last = None
        while not node.done and not stop():
            now = policy.wait()
            if now is None:
                node.on_timeout(clock())
                flush()
                continue
            node.read(now)
            t1 = clock()
            node.update(now)
            t2 = clock()
            node.write(now)
            flush()
            t3 = clock()
            period = now - last if last is not None else policy.period
            last = now
            self.steps += 1
            self.timing.add(period, policy.lateness(), t1 - now, t2 - t1, t3 - t2, t3 - now, 0.0)
            if after is not None:
                after(now, self)
                self.timing.data[(self.timing.n - 1) % len(self.timing.data), -1] = clock() - t3


def realtime_tuning(priority: int | None, cpu: int | None) -> dict:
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
    return applied
