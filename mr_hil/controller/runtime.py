"""The ECU at run time: a node (read frames -> update the law -> write commands) in a loop.

- `ECU` is the node. read() takes what the bus delivered (the port's parser keeps each
  message's latest values and when they came); update() applies the fail-safe policy per
  corner and runs the law; write() sends the four damper commands and, at its cycle, the
  status frame. It never reads a clock: the loop passes `now`.
- `run_ecu` chooses how the loop waits, from what the plant announces: a fixed-rate loop on
  absolute deadlines (node.loop.SkipMissed: missed ticks skipped and counted, never replayed), or,
  while the plant runs lockstep, one update per plant tick marker (node.loop.Follow). In lockstep
  the ECU never sends a command that does not answer a marker.

Fail-safe policy: a corner whose sensor frames are stale (no new frame for `stale_cycles`
sensor periods, counted in controller ticks, so a busy machine that skips ticks cannot stretch
the detection; in lockstep, no frame this tick) or invalid gets the fail-safe voltage and its
bit in ControllerStatus.FailSafeMask; it recovers after RECOVER_AFTER_FRAMES valid frames in a
row. A law that raises or returns a non-finite voltage gets the fail-safe voltage for that tick,
counted; it never stops the ECU.
"""

from __future__ import annotations

import math
import time

import numpy as np

from mr_hil.canbus.port import BenchInvalid, BusPort
from mr_hil.dbc import CONTROLLER_STATUS, CORNERS, LAW_INPUTS, RUN_INFO, RUN_STATES, SENSOR_SIGNALS, STATUS
from mr_hil.dbc.contract import Contract
from mr_hil.node.loop import Follow, Loop, SkipMissed

from .config import Calibration
from .laws import CompiledLaw, Law

NO_INPUTS = dict.fromkeys(SENSOR_SIGNALS, math.nan)  # the law inputs of a corner whose frame is not usable this tick
RECOVER_AFTER_FRAMES = 3  # valid frames in a row before a faulted corner leaves fail-safe
LOCKSTEP_IDLE_S = 0.5  # lockstep: how long one wait for a marker lasts before the ECU looks around
# A second controller seen: go on for this many ticks before stopping, so the plant sees the two
# interleave too and stops its run as well (alone it would take the other sender for the
# controller). Counted in ticks, not seconds: a loaded machine delays both processes alike.
INVALID_GRACE_TICKS = 100
PLANT_GONE_S = 2.0  # lockstep: no plant status for this long and the ECU stops following it
ONCE_GONE_S = 10.0  # with once: a plant that was seen and then went silent this long is gone (its end lost)
NO_PLANT = "no plant within"  # stopped_by when no plant came (once)
ONCE_WAIT_S = 60.0  # with once: how long to wait for a plant to appear (its PlantStatus) before giving up


class ECU:
    """The controller's logic between frames in and frames out; time is an argument."""

    def __init__(self, contract: Contract, law: Law, cal: Calibration, rate_hz: float, *, port: BusPort,
                 stale_cycles: int = 3):
        self.contract, self.law, self.cal, self.port = contract, law, cal, port
        self.parser = port.parser
        self.map = contract.signal_map  # which frame and signal carries what (classic or CAN FD)
        # per command frame: (name, ((corner, voltage, echo, fail-safe signal), ...))
        self._commands = tuple((name, tuple((i, *self.map.command_signals[i]) for i in self.map.corners_of(name)))
                               for name in self.map.command_messages)
        self._exclusive = self.map.sensors + (STATUS,)  # messages only the plant sends (check_bench)
        self.period = 1.0 / rate_hz
        # Stale after `stale_cycles` sensor periods without a new frame, counted in ticks.
        self.stale_ticks = max(1, math.ceil(stale_cycles * contract.sensor_cycle_s * rate_hz - 1e-9))
        self.status_every = max(1, int(round(contract[CONTROLLER_STATUS].cycle_time_s * rate_hz)))
        self.seen = [0] * 4  # parser seq of each corner's BodySensor at the last tick
        self.missed = [0] * 4  # ticks in a row without a new frame
        self.faulted = [False] * 4  # lost its data once; needs RECOVER_AFTER_FRAMES to come back
        self.good_in_row = [0] * 4
        self.ever = [False] * 4  # a frame of this corner has ever come
        self.inputs = np.zeros((4, 4))  # [law input, corner]
        self._inputs_flat = self.inputs.reshape(-1)  # the same numbers, input by input
        self.voltages = np.full(4, cal.failsafe_voltage_v)
        self.failsafe_mask = np.ones(4, dtype=bool)
        self.lockstep = False
        self.run_state = "init"
        self.ticks = 0
        self.failsafe_ticks = np.zeros(4, dtype=int)
        self.stale_episodes = np.zeros(4, dtype=int)
        self.law_faults = 0  # ticks the law raised or returned a non-finite voltage
        self.events: list[tuple[float, str]] = []
        self.law_id = contract.choice_value(CONTROLLER_STATUS, "Law", law.name) if law.name in \
            contract.choices(CONTROLLER_STATUS, "Law").values() else 15
        self.invalid_since_status = False
        self.internal_fault = False  # the law raised on the last tick (an event once per episode)
        self.law_fault_since_status = False  # the law failed (raised or NaN) since the last ControllerStatus
        self.overruns = 0
        self.overrun_since_status = False
        self.running_ticks = self.running_overruns = 0  # fixed-rate ticks while the plant runs (the verdict)
        self._rejected = 0
        self.run_ids: list[int] = []  # RunIds in the order they came (a second plant alternates them)
        self.seen_running = False
        self.runs_not_started = 0  # plant runs that ended (finished/fault) before running: it took none of our commands
        self.secoc_synced = False  # with a key: the plant's SecOcSync came, so commands went out
        self.invalid: str | None = None
        self._invalid_since: int | None = None  # the tick a second controller was first seen
        self._invalid_why: str | None = None
        self.done = False
        self.xcp = None  # controller.xcp_ecu.EcuXcp with --xcp: served at each tick boundary, sampled after write
        self.diag = None  # controller.diagnostics.EcuDiagnostics with --uds: monitors each tick, served at its end

    # -- read --------------------------------------------------------------------------------
    def is_marker(self, name: str, values: dict) -> bool:
        """A lockstep tick marker: a PlantStatus frame announcing lockstep."""
        return name == STATUS and bool(values["Lockstep"])

    def read(self, now: float) -> None:
        """Take what the bus delivered (in lockstep, up to the tick marker)."""
        taken = self.port.taken
        self.port.drain(now, until=self.is_marker if self.lockstep else None)
        if not self.lockstep or self.port.taken != taken:  # (in lockstep tick_arrived has looked at the same frames)
            self._plant_state(now)

    def tick_arrived(self, now: float, timeout: float) -> bool:
        """node.loop.Follow's ready(): drain (up to `timeout`) until a tick marker came."""
        taken = self.port.taken
        marker = self.port.drain(now, timeout=timeout, until=self.is_marker)
        if self.port.taken != taken:  # (a poll that found nothing has nothing new to look at)
            self._plant_state(now)
        if not marker and self.diag is not None:  # idle between ticks: a request need not wait for the next one
            self.diag.serve(now)
            self.port.flush()  # the answer goes now, not at the next drain
        return marker

    def check_bench(self, now: float) -> None:
        """Stop when the bench holds a second controller or a second plant. With authenticated
        commands a second sender of commands cannot drive the dampers (the plant rejects them)."""
        secured = self.port.packer.authenticator is not None
        why = self.port.intruder(self._exclusive, impostors_fatal=not secured)
        if why is not None:
            who = "controller" if why.startswith("frames with this node's ids") else "plant"
            if who == "controller":
                if self._invalid_since is None:
                    self._invalid_since, self._invalid_why = self.ticks, f"a second {who} is on this bench ({why})"
                    self.events.append((now, f"a second controller is on this bench ({why}); stopping in "
                                             f"{INVALID_GRACE_TICKS} ticks"))
                if self.ticks - self._invalid_since < INVALID_GRACE_TICKS:
                    return
            raise BenchInvalid(f"a second {who} is on this bench ({why})")
        info = self.parser.values.get(RUN_INFO)
        if info is not None and (not self.run_ids or self.run_ids[-1] != int(info["RunId"])):
            run_id = int(info["RunId"])
            if run_id in self.run_ids:  # back to an earlier run: two plants take turns
                raise BenchInvalid(f"a second plant is on this bench (RunInfo alternates between runs "
                                   f"{self.run_ids[-1]} and {run_id})")
            self.run_ids.append(run_id)

    def _plant_state(self, now: float) -> None:
        self.check_bench(now)
        status = self.parser.values.get(STATUS)
        rejected = sum(self.parser.rejected.values())
        if rejected != self._rejected:
            self.invalid_since_status, self._rejected = True, rejected
        if status is None:
            return
        previous = self.run_state
        self.run_state = RUN_STATES[int(status["RunState"])]
        self.lockstep = bool(status["Lockstep"]) and self.run_state in ("init", "running")
        if previous != "running" and self.run_state == "running":
            self.seen_running = True
            self.law.reset()  # a new run starts: forget the last one
            self.events.append((now, f"plant running (lockstep={bool(status['Lockstep'])})"))
        if self.run_state != previous and self.run_state in ("finished", "fault"):
            before = previous == "init"  # never ran: it took none of our commands
            self.runs_not_started += before
            self.events.append((now, f"plant {self.run_state}" + " before its run started" * before))

    @property
    def run_id(self) -> int | None:
        info = self.parser.values.get(RUN_INFO)
        return int(info["RunId"]) if info else None

    def sim_time(self, now: float) -> float:
        """The plant's simulated time now: exact in lockstep, extrapolated in real time."""
        status = self.parser.values.get(STATUS, {})
        t = float(status.get("SimTime", 0.0))
        return t if self.lockstep else t + max(0.0, self.parser.age(STATUS, now))

    # -- update -------------------------------------------------------------------------------
    def _usable(self, i: int, now: float) -> bool:
        seq = self.parser.seq[self.map.sensors[i]]
        fresh = seq != self.seen[i]
        self.good_in_row[i] += seq - self.seen[i]  # (0 when nothing new came)
        self.seen[i] = seq
        self.ever[i] = self.ever[i] or fresh
        self.missed[i] = 0 if fresh else self.missed[i] + 1
        ok = fresh if self.lockstep else (self.ever[i] and self.missed[i] < self.stale_ticks)
        if not ok:
            if not self.faulted[i] and self.ever[i] and self.run_state == "running":  # not the plant's end
                self.stale_episodes[i] += 1
                self.events.append((now, f"corner {CORNERS[i]} {'missing this tick' if self.lockstep else 'stale'}: fail-safe"))
            self.faulted[i] = self.faulted[i] or self.ever[i]
            self.good_in_row[i] = 0
            return False
        if self.faulted[i]:
            if self.good_in_row[i] < RECOVER_AFTER_FRAMES:
                return False
            self.faulted[i] = False
            self.events.append((now, f"corner {CORNERS[i]} recovered"))
        return True

    def update(self, now: float) -> None:
        """Voltages for this tick (fail-safe per corner where the inputs are not usable)."""
        if self.xcp is not None:
            self.xcp.serve(now)  # XCP commands answered, accepted calibration applied: before the law runs
        flags = [self._usable(i, now) for i in range(4)]
        values, sensors = self.parser.values, self.map.sensors  # corner i's law inputs from its BodySensor frame
        frames = [values[sensors[i]] if flags[i] else NO_INPUTS for i in range(4)]
        self._inputs_flat[:] = [frame[s] for s in SENSOR_SIGNALS for frame in frames]  # inputs[j, i]; NaN where not usable
        usable = np.array(flags)
        data_ok = usable.copy()  # the inputs' own state, whatever the law does (the diagnostics' monitors)
        all_usable = all(flags)
        v = self.voltages
        try:
            if isinstance(self.law, CompiledLaw):
                self.law.update_corners(self.period, self.inputs, v)
            else:  # a plug-in law: Law.update puts the fail-safe voltage where it gave NaN, and counts
                before = self.law.nonfinite_ticks
                v[:] = self.law.update(self.period, {key: self.inputs[None, j] for j, key in enumerate(LAW_INPUTS)})[0]
                failed = self.law.nonfinite_ticks != before
                self.law_faults += failed
                self.law_fault_since_status |= failed
            self.internal_fault = False
        except Exception as exc:  # a law must never take the ECU down: fail-safe, flag, go on
            v[:] = self.cal.failsafe_voltage_v
            usable[:] = False
            all_usable = False
            self.law_faults += 1
            self.law_fault_since_status = True
            if not self.internal_fault:
                self.events.append((now, f"law error: {exc!r}"))
            self.internal_fault = True
        self.failsafe_mask = ~usable
        if not all_usable:
            v[~usable] = self.cal.failsafe_voltage_v
            if self.run_state == "running":  # before the plant runs (and after) fail-safe is the rule, not a fault
                self.failsafe_ticks += self.failsafe_mask
        if self.diag is not None:
            self.diag.on_update(now, data_ok)
        self.ticks += 1

    # -- write --------------------------------------------------------------------------------
    def write(self, now: float) -> None:
        self.send_commands(now)
        if self.xcp is not None:
            self.xcp.event(now)  # the DAQ event channel: this tick's measurements, after its commands
        if self.diag is not None:  # at the tick boundary, after the commands: a request never delays them
            self.diag.serve(now)

    def send_commands(self, now: float) -> None:
        auth = self.port.packer.authenticator
        if auth is not None and not auth.ready:  # authenticated commands need the plant's freshness (SecOcSync)
            if self.ticks % self.status_every == 0:
                self.send_status()  # first; a plant without a key, which sends none, sees an ECU that commands nothing
            return
        self.secoc_synced |= auth is not None
        values, sensors, send = self.parser.values, self.map.sensors, self.port.send
        volts, mask = self.voltages.tolist(), self.failsafe_mask.tolist()
        for name, corners in self._commands:
            frame = {}
            for i, voltage, echo, failsafe in corners:
                frame[voltage] = volts[i]
                frame[echo] = int(values[sensors[i]]["AliveCounter"]) if sensors[i] in values else 0
                frame[failsafe] = int(mask[i])
            send(name, frame)
        if self.ticks % self.status_every == 0:
            self.send_status()

    def send_status(self) -> None:
        mask = sum(1 << i for i in range(4) if self.failsafe_mask[i])
        self.port.send(CONTROLLER_STATUS, {
            "Law": self.law_id, "FailSafeMask": mask, "FaultStaleSensor": int(any(self.faulted)),
            "FaultInvalidFrame": int(self.invalid_since_status), "FaultOverrun": int(self.overrun_since_status),
            "FaultInternal": int(self.internal_fault or self.law_fault_since_status),
            "Overruns": min(self.overruns, 65535)})
        self.invalid_since_status = self.overrun_since_status = self.law_fault_since_status = False

    def on_timeout(self, now: float) -> None:
        """Lockstep, no marker for a while: nothing is sent (the plant holds); see if it is gone."""
        self._plant_state(now)
        if self.xcp is not None:
            self.xcp.serve(now)  # a master is answered while the plant holds
        if self.diag is not None:
            self.diag.serve(now)

    def statistics(self, origin: float = 0.0) -> dict:
        """Counters and events (event times in s since `origin`, on the caller's clock)."""
        return {
            "ticks": self.ticks,
            **self.port.statistics(),
            "failsafe_ticks": dict(zip(CORNERS, map(int, self.failsafe_ticks))),
            "stale_episodes": dict(zip(CORNERS, map(int, self.stale_episodes))),
            "law_faults": self.law_faults,
            "plant_runs_not_started": self.runs_not_started,
            "secoc_synced": self.secoc_synced,
            "invalid": self.invalid,
            "events": [{"t_s": round(t - origin, 6), "event": e} for t, e in self.events],
            **({"xcp": self.xcp.statistics()} if self.xcp is not None else {}),
        }


class ECULoops:
    """The loops of one ECU process: fixed rate or following the plant's ticks, switched by what
    the plant announces; each keeps its own timing (what it measures means something)."""

    def __init__(self, ecu: ECU, rate_hz: float, clock=time.perf_counter, after=None):
        self.ecu, self.clock = ecu, clock
        self.following = self.polls = False  # in the follow loop; its Follow polls (see _polling)
        flush = ecu.port.flush
        self.fixed = Loop(ecu, SkipMissed(rate_hz, clock=clock), clock=clock, after=after, flush=flush)
        self.follow = Loop(ecu, Follow(ecu.tick_arrived, lambda: LOCKSTEP_IDLE_S, clock=clock,
                                       polling=self._polling), clock=clock,
                           after=after, flush=flush)

    def _polling(self, on: bool) -> None:
        """Follow polls (or stopped): frames one by one while it follows (BusPort.send_at_once)."""
        self.polls = on
        if self.following:
            self.ecu.port.send_at_once(on)

    def run(self, once: bool = False, max_ticks: int | None = None, wait_s: float = ONCE_WAIT_S) -> str:
        """Run until Ctrl-C (KeyboardInterrupt), max_ticks, or with once the plant's end or no plant
        within wait_s (stopped_by then starts with NO_PLANT)."""
        ecu, clock = self.ecu, self.clock
        period = self.fixed.policy.period
        started = clock()

        def finished() -> bool:
            now = clock()
            if max_ticks is not None and ecu.ticks >= max_ticks:
                ecu.done, self.stopped_by = True, "max ticks"
            elif once and ecu.run_state in ("finished", "fault") and not (ecu.diag and ecu.diag.awake):
                ecu.done, self.stopped_by = True, f"plant {ecu.run_state}"
            elif once and ecu.parser.seq[STATUS] and ecu.parser.age(STATUS, now) > ONCE_GONE_S:
                ecu.done, self.stopped_by = True, f"plant gone (no status for {ONCE_GONE_S:g} s)"
            elif once and not ecu.parser.seq[STATUS] and now - started > wait_s:
                ecu.done, self.stopped_by = True, f"{NO_PLANT} {wait_s:g} s"
            return ecu.done

        def fixed_stop() -> bool:
            if ecu.lockstep:
                return True
            if self.fixed.steps:
                over = self.fixed.timing.last("step") > period
                running = ecu.run_state == "running"
                ecu.overruns += over
                ecu.overrun_since_status |= over
                ecu.running_ticks += running
                ecu.running_overruns += over and running
            return finished()

        def follow_stop() -> bool:
            gone = ecu.parser.age(STATUS, clock()) > PLANT_GONE_S
            return not ecu.lockstep or gone or finished()

        self.stopped_by = "interrupted"
        while not finished():
            if ecu.lockstep and ecu.parser.age(STATUS, clock()) <= PLANT_GONE_S:
                self.following = True
                ecu.port.send_at_once(self.polls)
                try:
                    self.follow.run(stop=follow_stop)
                finally:
                    self.following = False
                    ecu.port.send_at_once(False)  # the fixed-rate loop sends a step's frames together
            else:
                self.fixed.run(stop=fixed_stop)
        return self.stopped_by

    def statistics(self) -> dict:
        fixed, follow = self.fixed, self.follow
        ecu = self.ecu
        out = {"fixed_rate": {"ticks": fixed.steps, "overruns": ecu.overruns, "skipped_ticks": fixed.policy.skipped,
                              "ticks_while_running": ecu.running_ticks, "overruns_while_running": ecu.running_overruns,
                              "timing": fixed.timing.summary()}}
        if follow.steps:
            t = follow.timing
            out["lockstep"] = {"ticks": follow.steps, "timing": {
                k: v for k, v in t.summary().items() if k in ("samples", "read", "update", "write", "step", "log")},
                "wait_for_tick": t.summary()["lateness"]}
        return out


def run_ecu(ecu: ECU, *, rate_hz: float, once: bool = False, max_ticks: int | None = None, after=None,
            clock=time.perf_counter, wait_s: float = ONCE_WAIT_S) -> dict:
    """The ECU's loops until Ctrl-C/SIGTERM (KeyboardInterrupt), max_ticks, or with once the plant's
    end or no plant within wait_s."""
    loops = ECULoops(ecu, rate_hz, clock, after)
    started, cpu_started = clock(), time.process_time()
    try:
        stopped_by = loops.run(once, max_ticks, wait_s)
    except KeyboardInterrupt:
        stopped_by = "interrupted"
    except BenchInvalid as exc:
        ecu.invalid = str(exc)
        ecu.events.append((clock(), f"run invalid: {exc}"))
        stopped_by = "invalid bench"
    finally:
        try:
            ecu.send_status()
            ecu.port.flush()
        except Exception:  # the bus may be gone already
            pass
    if ecu.invalid is None and ecu._invalid_why is not None:  # stopped (the plant's end) within the grace
        ecu.invalid = ecu._invalid_why
    stats = ecu.statistics(origin=started)
    stats.update({"stopped_by": stopped_by, "wall_time_s": clock() - started, "rate_hz": rate_hz,
                  "cpu_us_per_tick": 1e6 * (time.process_time() - cpu_started) / max(ecu.ticks, 1),
                  "loops": loops.statistics()})
    return stats
