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
FOLLOW_SPIN_S = 500e-6  # Follow polls this long before it blocks (see Follow)
# ... unless a poll longer than SPIN_JUDGED_S had less than SPIN_SHARE of the CPU: then it blocks at
# once for the next SPIN_PAUSE_TICKS waits (the machine is busy)
SPIN_JUDGED_S, SPIN_SHARE, SPIN_PAUSE_TICKS = 50e-6, 0.5, 500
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

    It first polls for up to `spin_s` (FOLLOW_SPIN_S), yielding the CPU between looks, then blocks
    (in the bus's one `select`) for the time left. A peer that answers within the poll finds this
    process awake: on this 2-core KVM guest waking a process blocked in `select` cost its peer's
    send about 35 us a tick, and the woken process ran its tick slower (caches and a halted vCPU
    cold): bump1 over the virtual bus went 5.5x -> 8-9x real time. The poll yields: a 2 ms poll
    that did not (an earlier version) took the CPU its peer needed on a busy machine and ran up to
    3 times slower; yielding, others' work runs first (A/B at load 5: no loss).
    """

    def __init__(self, ready, timeout, clock=time.perf_counter, spin_s: float | None = None, polling=None):
        """`polling(bool)`, when given, is told whether the waits poll, at the start and as it changes
        (a BusPort's send_at_once: frames one by one to a peer that polls too)."""
        spin_s = FOLLOW_SPIN_S if spin_s is None else spin_s
        self.spin_paused = self.spin_pauses = 0  # ticks left without polling; how often it paused
        self.ready, self.timeout, self.clock, self.spin_s = ready, timeout, clock, spin_s
        self.polling = polling or (lambda on: None)
        self.polling(spin_s > 0)

    def wait(self) -> float | None:
        clock, ready, limit = self.clock, self.ready, self.timeout()
        spin_s = min(self.spin_s, limit) if not self.spin_paused else 0.0
        if self.spin_paused:
            self.spin_paused -= 1
            if not self.spin_paused:
                self.polling(self.spin_s > 0)
        started = now = clock()
        if spin_s:  # poll, giving the CPU to whoever else wants it between looks
            cpu = time.thread_time()
            while now - started < spin_s:
                if ready(now, 0.0):
                    self._spun(cpu, clock() - started)
                    return self._released(started)
                os.sched_yield()
                now = clock()
            self._spun(cpu, now - started)
        while not ready(now, max(0.0, limit - (now - started))):
            now = clock()
            if now - started >= limit:
                self._late = now - started
                return None
        return self._released(started)

    def _released(self, started: float) -> float:
        now = self.clock()
        self._late = now - started
        return now

    def _spun(self, cpu_started: float, waited: float) -> None:
        """After a poll of `waited` s: pause polling when it did not have the CPU to itself (others
        ran on it meanwhile: the machine is busy, and polling would spend the time they need)."""
        if waited > SPIN_JUDGED_S and time.thread_time() - cpu_started < SPIN_SHARE * waited:
            self.spin_paused = SPIN_PAUSE_TICKS
            self.spin_pauses += 1
            self.polling(False)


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
