"""The plant on the bus: a node (read commands -> update physics -> write sensors) in a loop.

Three phases, one node each, all run by node.loop.Loop:
- Announce: the car at rest, RunState init, until all four dampers are commanded.
- Plant in real time: the 1 kHz physics on absolute wall-clock deadlines (node.loop.CatchUp), frames
  at their DBC cycle times, the latest valid command per damper held (zero-order hold), the
  fail-safe voltage for a damper whose command is stale (older than `stale_cycles` periods).
- Plant in lockstep: it sends the sensors of tick k and a PlantStatus tick marker, waits for
  the four commands that answer it (node.loop.Follow), then integrates to tick k + 1. Both ends
  compute on the same numbers, so a run is repeatable bit for bit and equals the offline run
  with the DBC quantization applied.
The send schedule comes from the DBC's GenMsgCycleTime (Schedule). Nothing here reads a clock:
the loop passes `now`.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from mr_hil.canbus.port import BenchInvalid, BusPort
from mr_hil.dbc import CONTROLLER_STATUS, CORNERS, RUN_INFO, SENSOR_SIGNALS, STATUS, SYNC

from .kernel import DEFLECTION
from .simulate import Stepper

LOCKSTEP_FIRST_WAIT_S = 2.0  # waiting for a tick's commands before the controller counts as lost
LOCKSTEP_LOST_WAIT_S = 0.02  # per tick once it is lost (keeps polling so it can come back)
ANNOUNCE_ROUNDS = 10  # sensor rounds at rest (and RunInfo) before a run may start
# Lockstep: commands that answer no marker of this run (their echo is not this tick's counter, though
# this tick's sensor frame went out intact) come from an ECU still working through the start-up's
# markers, or after a tick it missed; beyond those, and this many more, they come from a second sender.
UNMATCHED_MARGIN = 8
# Announce: commands rejected as not authentic, none accepted, for this long and this many: an ECU
# with another key (one that has only just adopted this run's freshness is accepted within a round).
NOT_AUTHENTIC_S = 1.0
NOT_AUTHENTIC_FRAMES = 4 * ANNOUNCE_ROUNDS
NOT_AUTHENTIC_STATUS = 4  # ControllerStatus frames of an ECU that sends no command (it waits for a SecOcSync)
AUTH_REJECTS = ("mac", "replayed", "stale")  # the parser's reasons for a frame that is not authentic


class ControllerAbsent(RuntimeError):
    """No controller answered within the wait time."""


class CommandsNotAuthentic(RuntimeError):
    """Commands came while the plant waited, but none could be taken (not authentic, or of another
    contract's length): the run cannot start."""


class Schedule:
    """Which messages are due at step k of a grid of `step_s`, from the DBC's cycle times."""

    def __init__(self, contract, names, step_s: float):
        self.every = {n: max(1, int(round(contract[n].cycle_time_s / step_s))) for n in names}

    def due(self, name: str, k: int) -> bool:
        return k % self.every[name] == 0


@dataclass(frozen=True)
class PlantRun:
    """What the plant announces of its run (PlantStatus and RunInfo)."""

    road_id: int
    lockstep: bool
    run_id: int
    duration_s: float


class ControllerReport:
    """What the ECU said of its own health during the run, from every ControllerStatus frame: how
    many reported a law fault (FaultInternal), each corner in fail-safe (FailSafeMask), stale or
    invalid sensor frames, overruns."""

    FLAGS = {"law_faults": "FaultInternal", "stale_sensors": "FaultStaleSensor", "invalid_frames": "FaultInvalidFrame",
             "overruns": "FaultOverrun"}

    def __init__(self):
        self.frames = 0
        self.flagged = dict.fromkeys(self.FLAGS, 0)  # status frames with that flag set
        self.failsafe = np.zeros(4, dtype=int)  # status frames with that corner in fail-safe

    def take(self, values: dict) -> None:
        self.frames += 1
        for key, signal in self.FLAGS.items():
            self.flagged[key] += int(values[signal])
        mask = int(values["FailSafeMask"])
        self.failsafe += [(mask >> i) & 1 for i in range(4)]

    def summary(self) -> dict:
        return {"status_frames": self.frames, **self.flagged, "failsafe": dict(zip(CORNERS, map(int, self.failsafe)))}


class PlantFrames:
    """The plant's frames out and the commands in, over one BusPort (shared by the phases)."""

    def __init__(self, port: BusPort, run: PlantRun, *, failsafe_voltage_v: float, faults=None, authenticator=None):
        self.port, self.contract = port, port.contract  # a dbc.contract.Contract
        self.map = port.contract.signal_map  # which frame and signal carries what (classic or CAN FD)
        self._deflection_in_sensor_frame = [self.map.deflection_in_sensor_frame(i) for i in range(4)]
        # the map's derived tuples, computed once (they are properties: a loop's worth of work a call)
        self._deflection_frames = tuple(self.map.deflection_frames.items())
        self._command_messages = self.map.command_messages
        self.auth = authenticator  # mr_hil.canbus.secoc.Authenticator with a key: the plant is the freshness master
        if self.auth is not None:
            self.auth.start_trip(run.run_id)
        self.run = run
        self.failsafe_voltage_v = failsafe_voltage_v
        self.faults = faults  # a FaultInjector, or None
        self._delayed: list[tuple[float, int, bytes]] = []  # (release time, id, payload)
        self.sensor_counters = np.full(4, -1)  # the alive counter of each corner's last BodySensor frame
        self.sensor_intact = np.zeros(4, dtype=bool)  # ... and whether it went out unaltered (no fault)
        self.counters_sent, self.intact_sent = [-1] * 4, [False] * 4  # the same two, as lists
        self.failsafe = np.ones(4, dtype=bool)
        self._mask, self._mask_of = 0, None  # PlantStatus.FailSafeMask of the array `failsafe` was when computed
        self.events: list[tuple[float, str]] = []
        self.report: ControllerReport | None = None  # the ECU's reports, counted once the run started
        self._until = None  # the stop test of the drain under way

    def drain(self, now: float, timeout: float = 0.0, until=None) -> bool:
        """BusPort.drain, every ControllerStatus frame counted in `report` on the way."""
        self._until = until
        return self.port.drain(now, timeout=timeout, until=self._take)

    def _take(self, name: str, values: dict) -> bool:
        """drain's stop test (bound once: the drain runs every step)."""
        if name == CONTROLLER_STATUS and self.report is not None:
            self.report.take(values)
        return self._until is not None and self._until(name, values)

    @property
    def parser(self):
        return self.port.parser

    def command_voltage(self) -> np.ndarray:
        values, m, fallback = self.parser.values, self.map, self.failsafe_voltage_v
        return np.array([values[n][signals[0]] if n in values else fallback
                         for n, signals in zip(m.commands, m.command_signals)])

    def send_sensors(self, rows: np.ndarray, sim_time_s: float = 0.0, now: float = 0.0, *, faults: bool = True) -> None:
        """The four BodySensor frames from the kernel's sensor rows (5, 4) (with the deflection
        where the map puts it in the corner's frame); faults applied here, unless faults=False (the
        announcements before and after a run stay clean)."""
        columns = rows.T.tolist()  # Python floats, corner by corner (each the same double as float(rows[j, i]))
        pack, in_frame, send = self.port.packer.pack_counted, self._deflection_in_sensor_frame, self.port.send_frame
        counters, intact = [-1] * 4, [True] * 4
        for i, name in enumerate(self.map.sensors):  # row j of the kernel's sensor rows is SENSOR_SIGNALS[j]
            values = dict(zip(SENSOR_SIGNALS, columns[i]))
            if in_frame[i] is not None:
                values[in_frame[i]] = columns[i][DEFLECTION]
            frame_id, data, counters[i] = pack(name, values)
            if faults and self.faults is not None:
                packed = data
                data, delay = self.faults.sensor_frame(self.contract[name], data, sim_time_s)
                intact[i] = data is not None and data == packed
                if data is None:
                    continue
                if delay > 0:
                    self._delayed.append((now + delay, frame_id, data))
                    continue
            send(frame_id, data)
        self.counters_sent, self.intact_sent = counters, intact  # as lists, for the per-command sorting
        self.sensor_counters[:], self.sensor_intact[:] = counters, intact

    def release_delayed(self, now: float) -> None:
        """Send the delayed frames that are due (real time)."""
        due = sorted(d for d in self._delayed if d[0] <= now)
        if due:
            self._delayed = [d for d in self._delayed if d[0] > now]
        for _, frame_id, data in due:
            self.port.send_frame(frame_id, data)

    def flood(self, dt_s: float) -> None:
        if self.faults is not None:
            for frame_id, data in self.faults.flood_frames(dt_s):
                self.port.send_frame(frame_id, data)

    def send_deflection(self, rows: np.ndarray, due=lambda name: True) -> None:
        """The deflection frames of their own (classic: SuspensionDeflection) that are `due`."""
        for name, corners in self._deflection_frames:
            if due(name):
                self.port.send(name, {s: float(rows[DEFLECTION, i]) for i, s in corners})

    def send_status(self, run_state: str, sim_time_s: float) -> None:
        if self._mask_of is not self.failsafe:  # a new mask (set_failsafe, a phase) since the last status
            self._mask, self._mask_of = sum(1 << i for i in range(4) if self.failsafe[i]), self.failsafe
        mask = self._mask
        self.port.send(STATUS, {"RunState": self.contract.run_state_value[run_state], "Lockstep": int(self.run.lockstep),
                                "RoadId": self.run.road_id, "SimTime": sim_time_s, "FailSafeMask": mask})

    def send_run_info(self) -> None:
        self.port.send(RUN_INFO, {"RunId": self.run.run_id, "Duration": self.run.duration_s})

    def send_sync(self) -> None:
        """SecOcSync (authenticated commands only): the freshness the ECU must use from now."""
        if self.auth is not None:
            self.port.send(SYNC, self.auth.sync_values())

    def sync_schedule(self, schedule_names: tuple[str, ...]) -> tuple[str, ...]:
        return schedule_names + tuple(self.map.deflection_frames) + ((SYNC,) if self.auth is not None else ())

    def check_bench(self) -> None:
        """Stop the run when the bench holds a second plant or a second controller."""
        why = self.port.intruder(self._command_messages)
        if why is not None:
            who = "plant" if why.startswith("frames with this node's ids") else "controller"
            raise BenchInvalid(f"a second {who} is on this bench ({why})")

    def set_failsafe(self, failsafe, sim_time_s: float, why: str) -> None:
        """Take the new per-damper fail-safe mask, recording every change as an event."""
        failsafe = np.asarray(failsafe, dtype=bool)
        for i in np.nonzero(failsafe != self.failsafe)[0]:
            what = f"{why}: fail-safe" if failsafe[i] else "commanded again"
            self.events.append((sim_time_s, f"damper {CORNERS[i]} {what}"))
        self.failsafe = failsafe

    def controller_status(self) -> dict:
        return dict(self.parser.values.get(CONTROLLER_STATUS, {}))

    def statistics(self) -> dict:
        return {**self.port.statistics(), "events": [{"t_s": round(t, 6), "event": e} for t, e in self.events]}


class Announce:
    """Node: the car at rest, RunState init, until all four dampers are commanded."""

    def __init__(self, frames: PlantFrames, stepper: Stepper, *, timeout_s: float, stale_cycles: int = 3):
        self.frames, self.timeout_s, self.stale_cycles = frames, timeout_s, stale_cycles
        self.at_rest = stepper.sensor_rows(0).copy()
        self.schedule = Schedule(frames.contract, frames.sync_schedule((STATUS, RUN_INFO)), frames.contract.sensor_cycle_s)
        self.rounds = 0
        self.started = None
        self.done = False

    def read(self, now: float) -> None:
        # (An ECU still in its fixed-rate loop may answer one announcement round twice: counting
        # answers per marker is for the run, where the ECU follows the ticks.)
        f = self.frames
        f.port.drain(now)
        f.check_bench()
        if self.started is None:
            self.started = now

    def update(self, now: float) -> None:
        # Found: all four dampers commanded, after the ECU has had a few announcement rounds
        # (so it has synced the alive counters and seen RunInfo before the first run frame).
        parser = self.frames.parser
        commanded = all(parser.valid(n, now, self.stale_cycles) for n in self.frames.map.command_messages)
        if self.rounds >= ANNOUNCE_ROUNDS and commanded:
            self.done = True
            return
        self.check_authentic(now)
        if now - self.started > self.timeout_s:
            raise ControllerAbsent(f"no controller answered within {self.timeout_s:g} s")

    def check_authentic(self, now: float) -> None:
        """Stop with CommandsNotAuthentic when a sender's commands are all rejected as not authentic."""
        parser = self.frames.parser
        commands = self.frames.map.command_messages
        if any(parser.accepted[n] for n in commands) or now - self.started < NOT_AUTHENTIC_S:
            return
        if parser.rejected["length"] >= NOT_AUTHENTIC_FRAMES:  # a key on one side only, or another --dbc
            length = self.frames.contract[commands[0]].length
            raise CommandsNotAuthentic(
                f"{parser.rejected['length']} frames of the wrong length rejected (damper commands here are {length} "
                f"bytes), none accepted in {now - self.started:.1f} s: --key on one side only, or another --dbc? "
                "(give plant-emulator and controller the same --key file, or neither)")
        statuses = parser.accepted[CONTROLLER_STATUS]
        if self.frames.auth is None and not any(parser.rejected[k] for k in ("length", *AUTH_REJECTS)) \
                and statuses >= NOT_AUTHENTIC_STATUS:
            raise CommandsNotAuthentic(
                f"a controller is on the bench ({statuses} ControllerStatus frames in {now - self.started:.1f} s) but "
                "sends no damper commands: --key on the controller only? (it waits for the plant's SecOcSync, which "
                "a plant without --key does not send; give plant-emulator and controller the same --key file, or "
                "neither)")
        rejected = {k: parser.rejected[k] for k in AUTH_REJECTS if parser.rejected[k]}
        if sum(rejected.values()) >= NOT_AUTHENTIC_FRAMES:
            secured = [self.frames.contract[n] for n in commands if self.frames.contract[n].secured]
            raise CommandsNotAuthentic(
                f"{sum(rejected.values())} damper commands rejected as not authentic "
                f"({', '.join(f'{k} {v}' for k, v in rejected.items())}) on "
                f"{'/'.join(f'0x{c.frame_id:X}' for c in secured)} ({secured[0].name} ..), none accepted in "
                f"{now - self.started:.1f} s: the keys differ? (give plant-emulator and controller the same --key file)")

    def write(self, now: float) -> None:
        if self.done:
            return
        f = self.frames
        if f.auth is not None and self.schedule.due(SYNC, self.rounds):
            f.send_sync()  # first, so the ECU can authenticate its answer to this round already
        f.send_sensors(self.at_rest, faults=False)  # the car at rest; faults start with the run
        if f.run.lockstep or self.schedule.due(STATUS, self.rounds):
            f.send_status("init", 0.0)
        if f.run.lockstep or self.schedule.due(RUN_INFO, self.rounds):
            f.send_run_info()
        self.rounds += 1


class RealTimePlant:
    """Node: one 1 ms physics step per loop step, frames at their cycle times."""

    def __init__(self, frames: PlantFrames, stepper: Stepper, *, stale_cycles: int = 3):
        self.frames, self.stepper, self.stale_cycles = frames, stepper, stale_cycles
        dt = stepper.dt_s
        self.sensors = frames.map.sensors[0]
        self.schedule = Schedule(frames.contract, frames.sync_schedule((self.sensors, STATUS, RUN_INFO)), dt)
        n = stepper.n_steps
        self.age = np.full((n + 1, 4), np.inf)  # command age per step
        self.failsafe = np.ones((n + 1, 4), dtype=bool)
        self.k = 0
        self.rows = None
        frames.failsafe = np.zeros(4, dtype=bool)  # the controller was found: all dampers commanded
        frames.report = ControllerReport()
        self.done = n == 0

    def read(self, now: float) -> None:
        self.frames.drain(now)
        self.frames.check_bench()

    def drain_backlog(self, clock, slice_s: float = 5e-4, rounds: int = 1000) -> None:
        """Before the first step: take what the controller sent while the plant set up, in slices of
        slice_s, each stamped with its own time. One long read stamps every frame with its start,
        so the newest commands would look stale (6 ms at 1 kHz) to the first step."""
        for _ in range(rounds):
            started = clock()
            more = self.frames.drain(started, until=lambda *_: clock() - started > slice_s)
            self.frames.check_bench()
            if not more:
                break

    def update(self, now: float) -> None:
        f, st, k = self.frames, self.stepper, self.k
        parser = f.parser
        commands = f.map.commands
        fresh = np.array([parser.valid(n, now, self.stale_cycles) for n in commands])
        self.age[k] = [parser.age(n, now) for n in commands]
        f.set_failsafe(~fresh, st.time(k), "stale command")
        self.failsafe[k] = f.failsafe
        st.set_voltage(np.where(fresh, f.command_voltage(), f.failsafe_voltage_v))
        self.rows = st.sensor_rows(k) if self.schedule.due(self.sensors, k) else None
        st.step(k)

    def write(self, now: float) -> None:
        f, st, k = self.frames, self.stepper, self.k
        f.release_delayed(now)
        f.flood(st.dt_s)
        if self.rows is not None:
            f.send_sensors(self.rows, st.time(k), now)
            f.send_deflection(self.rows, lambda name: self.schedule.due(name, k))
        if self.schedule.due(STATUS, k):
            f.send_status("running", st.time(k))
        if self.schedule.due(RUN_INFO, k):
            f.send_run_info()
        if f.auth is not None and self.schedule.due(SYNC, k):
            f.send_sync()
        self.k = k + 1
        self.done = self.k >= st.n_steps

    def finish(self) -> None:
        """Per-step columns for the outputs (command ages, fail-safe flags), as long as the states:
        the stepper's count, which is one ahead of ours when Ctrl-C came between a step and its write."""
        st = self.stepper
        k = st.completed
        self.age[k], self.failsafe[k] = self.age[k - 1] if k else np.inf, self.failsafe[k - 1] if k else True
        st.extra_columns = {f"cmd_age_ms{i + 1}": self.age[: k + 1, i] * 1e3 for i in range(4)}
        st.extra_columns.update({f"failsafe{i + 1}": self.failsafe[: k + 1, i].astype(float) for i in range(4)})
        st.failsafe = self.failsafe


class LockstepPlant:
    """Node: per tick, the commands answering the last marker -> integrate -> next sensors + marker."""

    def __init__(self, frames: PlantFrames, stepper: Stepper, control_every: int, startup_markers: int = 0):
        self.frames, self.stepper, self.every = frames, stepper, control_every
        self.unmatched_allowed = startup_markers + UNMATCHED_MARGIN  # grows by one with every missed tick
        self.unmatched = np.zeros(4, dtype=int)
        tick_s = control_every * stepper.dt_s
        self.schedule = Schedule(frames.contract, frames.sync_schedule((RUN_INFO,)), tick_s)
        self.failsafe = np.zeros((stepper.n_steps + 1, 4), dtype=bool)
        frames.failsafe = np.zeros(4, dtype=bool)
        self.any_failsafe = False  # a damper in fail-safe (frames.failsafe.any(), kept as it changes)
        frames.report = ControllerReport()
        self.k = self.tick = 0
        self.wait_s = LOCKSTEP_FIRST_WAIT_S
        self.lost_ticks = np.zeros(4, dtype=int)
        self._answers = [0] * 4  # this tick's commands that echo its sensor frames' counters
        self._others = [0] * 4  # ... and that echo another (late answers to an earlier marker)
        self._corner_answered, self._corners_answered = [False] * 4, 0  # _answered() as the commands come
        self._twice, self._unmatched_max = False, 0  # a corner answered twice this tick; max(unmatched)
        self.done = stepper.n_steps == 0

    def begin(self, now: float) -> None:
        """Send tick 0 (the loop waits first, then reads, updates and writes the next tick)."""
        self._send_tick(now)

    def answered(self, now: float, timeout: float) -> bool:
        """Follow's ready(): drain (up to `timeout`) until all four commands of this tick came."""
        f = self.frames
        taken = f.port.taken
        if f.drain(now, timeout=timeout, until=self._take_command):  # stopped at the command that completed it
            f.drain(now, until=self._sort_command)  # and what else has come already (a second controller's)
        if f.port.taken != taken:  # (a poll that found nothing has nothing new to check)
            f.check_bench()
        if self._twice:  # the ECU answers a marker with one command per corner
            twice = ", ".join(f.map.command_label(i) for i, n in enumerate(self._answers) if n > 1)
            raise BenchInvalid(f"a second controller is on this bench ({twice} answered one tick marker more than once)")
        if self._unmatched_max > self.unmatched_allowed:
            extra = ", ".join(f"{f.map.command_label(i)} {n} commands" for i, n in enumerate(self.unmatched)
                              if n > self.unmatched_allowed)
            raise BenchInvalid(f"a second controller is on this bench ({extra} that answered no tick marker of this run)")
        return self._corners_answered == 4  # as _answered().all(), counted as the commands came

    def _take_command(self, name: str, values: dict) -> bool:
        """_sort_command, and stop the drain when the tick is answered (BusPort.drain then looks no
        further for the rest of a burst)."""
        self._sort_command(name, values)
        return self._corners_answered == 4

    def _sort_command(self, name: str, values: dict) -> bool:
        """Sort a command that came during this tick: an answer to this tick's sensors, or a late
        answer to an earlier marker (an ECU still working through the markers of the start-up)."""
        f = self.frames
        m, counters, intact, answers = f.map, f.counters_sent, f.intact_sent, self._answers
        for i in m.corners_of(name):
            if int(values[m.command_signals[i][1]]) == counters[i]:
                answers[i] += 1
                self._twice = self._twice or answers[i] > 1
            else:
                self._others[i] += 1
                if intact[i]:
                    self.unmatched[i] += 1
                    self._unmatched_max = max(self._unmatched_max, int(self.unmatched[i]))
            if not self._corner_answered[i] and (answers[i] or not intact[i]):  # as _answered()
                self._corner_answered[i] = True
                self._corners_answered += 1
        return False  # drain on

    def _answered(self) -> np.ndarray:
        """Per corner: a command answering this tick came. Where this tick's sensor frame was lost or
        altered (a fault), the ECU answers from an older one, and any command is the answer."""
        return np.array([a > 0 or (o > 0 and not ok) for a, o, ok in zip(self._answers, self._others,
                                                                          self.frames.intact_sent)])

    def timeout(self) -> float:
        return self.wait_s

    def read(self, now: float) -> None:
        pass  # answered() has drained the commands of this tick

    def update(self, now: float) -> None:
        self._integrate(None)

    def on_timeout(self, now: float) -> None:
        """Not all four commands came in time: fail-safe for the missing ones, and go on."""
        answered = self._answered()
        self.unmatched_allowed += 1  # the ECU may answer this tick's marker late
        if self.wait_s == LOCKSTEP_FIRST_WAIT_S:
            self.frames.events.append((self.stepper.time(self.k), "controller not answering: fail-safe"))
            self.wait_s = LOCKSTEP_LOST_WAIT_S
        self._integrate(answered)
        self.write(now)

    def _integrate(self, answered: np.ndarray | None) -> None:
        """One tick with the commands of the corners that `answered` (None: all four, the usual case,
        which skips the fail-safe bookkeeping when no damper was in fail-safe either)."""
        f, st = self.frames, self.stepper
        if answered is None and not self.any_failsafe and self.wait_s == LOCKSTEP_FIRST_WAIT_S:
            st.set_voltage(f.command_voltage())
        else:
            answered = np.ones(4, dtype=bool) if answered is None else answered
            if answered.all() and self.wait_s != LOCKSTEP_FIRST_WAIT_S:
                f.events.append((st.time(self.k), "controller answering again"))
                self.wait_s = LOCKSTEP_FIRST_WAIT_S
            self.lost_ticks += ~answered
            f.set_failsafe(~answered, st.time(self.k), "no command this tick")
            st.set_voltage(np.where(answered, f.command_voltage(), f.failsafe_voltage_v))
        n = min(self.every, st.n_steps - self.k)
        if answered is not None:  # (the usual case leaves the rows as they start: all False)
            self.failsafe[self.k : self.k + n] = f.failsafe
            self.any_failsafe = bool(f.failsafe.any())
        st.step(self.k, n)
        self.k += n
        self.tick += 1

    def write(self, now: float) -> None:
        self.done = self.k >= self.stepper.n_steps
        if not self.done:
            self._send_tick(now)

    def _send_tick(self, now: float) -> None:
        f, st = self.frames, self.stepper
        rows = st.sensor_rows(self.k)
        f.drain(now)  # commands that came late for the last tick must not answer this one
        self._answers, self._others = [0] * 4, [0] * 4
        self._corner_answered, self._corners_answered, self._twice = [False] * 4, 0, False
        f.send_sensors(rows, st.time(self.k))
        f.flood(self.every * st.dt_s)
        f.send_deflection(rows, lambda name: self.schedule.due(name, self.tick))
        if self.tick and self.schedule.due(RUN_INFO, self.tick):
            f.send_run_info()
        if f.auth is not None and self.schedule.due(SYNC, self.tick):
            f.send_sync()
        f.send_status("running", st.time(self.k))  # the tick marker

    def finish(self) -> None:
        st = self.stepper
        k = st.completed  # (see RealTimePlant.finish)
        self.failsafe[k] = self.failsafe[k - 1] if k else True
        st.extra_columns = {f"failsafe{i + 1}": self.failsafe[: k + 1, i].astype(float) for i in range(4)}
        st.failsafe = self.failsafe


def announce_end(frames: PlantFrames, state: str, sim_time_s: float, final_rows=None, repeats: int = 3) -> None:
    """RunState finished/fault, a few times; first the final sensors, fault-free (so a frame lost
    at the very end still shows as a counter gap at the receiver)."""
    if final_rows is not None:
        frames.send_sensors(final_rows, faults=False)
    for _ in range(repeats):
        frames.send_status(state, sim_time_s)
        frames.port.flush()
        time.sleep(frames.contract[STATUS].cycle_time_s)


def percentiles(values, scale: float = 1.0) -> dict:
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)] * scale
    if v.size == 0:
        return {"p50": math.nan, "p99": math.nan, "max": math.nan}
    return {"p50": float(np.percentile(v, 50)), "p99": float(np.percentile(v, 99)), "max": float(v.max())}
