"""The ECU's XCP on CAN slave (controller --xcp): its memory map, its A2L file, its place in the tick.

- Calibration: every key of the active law's section of the calibration file is a characteristic
  (FLOAT64, or UBYTE for a voltage map), with the unit and the limits of XCP_LIMITS (the file only
  bounds gains below; these are the ECU's range). A write the slave accepts reaches the law at the
  next tick boundary (`serve`, at the start of the tick's update: the law never runs half-changed),
  through CompiledLaw.set_calibration (the one way a change reaches the kernels' calibration
  vector), and is logged with the tick it took effect. A write outside the limits gets
  ERR_OUT_OF_RANGE, changes nothing, and is kept in `rejected` (and passed to `on_rejected`).
- Measurements, per corner: the law's four inputs (NaN where the corner is in fail-safe), the
  control error e = -body displacement (the set point is the static ride height), the output
  voltage, the fail-safe flag; the ECU's ticks, fixed-rate overruns, law faults and this tick's
  compute time (read, update and write up to the DAQ sample, on the loop's clock).
- DAQ: one event channel, the control tick; its timestamp is the tick's time `now` (what the loop
  passes), in us since the first tick the slave saw.

Nothing is done while no master is connected but taking its frames: a bench without a master
pays one dictionary look-up per foreign frame.
"""

from __future__ import annotations

import math
from collections import deque
from pathlib import Path

import numpy as np

from mr_hil import __version__
from mr_hil.dbc import CORNERS, LAW_INPUTS
from mr_hil.xcp import protocol
from mr_hil.xcp.a2l import CanIds, a2l_text
from mr_hil.xcp.memory import MemoryMap, Variable
from mr_hil.xcp.slave import Slave

from .config import CALIBRATION_KEYS, SCHEMA, VOLTAGE_MAPS
from .laws import CompiledLaw

MAX_COMMANDS_PER_TICK = 8  # a flood of commands waits for later ticks: XCP never holds up the loop
DEFAULT_IDS = CanIds(master=0x7F0, slave=0x7F1)  # outside the contract's ids; low priority on the wire
EVENT_NAME = "tick"
# A characteristic per key of a built-in law's section: unit, lower and upper limit, what it is. The
# upper limits are the ECU's engineering range; a write outside [lower, upper] is refused.
XCP_LIMITS = {
    "passive_mr.voltage_v": ("V", 0.0, None, "constant damper voltage (upper: limits.voltage_max_v)"),
    "pid.p_v_per_m": ("V/m", 0.0, 1000.0, "P gain"),
    "pid.i_v_per_m_s": ("V/(m s)", 0.0, 10000.0, "I gain"),
    "pid.d_v_s_per_m": ("V s/m", 0.0, 100.0, "D gain"),
    "fuzzy.ke_per_m": ("1/m", 0.01, 100.0, "error scaling"),
    "fuzzy.kde_s_per_m": ("s/m", 0.01, 100.0, "error-rate scaling"),
    "fuzzy.kf_v": ("V", 0.01, 100.0, "output scaling"),
    "skyhook.c_sky_n_s_per_m": ("N s/m", 0.0, 20000.0, "skyhook damping"),
    "groundhook.c_ground_n_s_per_m": ("N s/m", 0.0, 20000.0, "groundhook damping"),
    "sh_add.alpha_rad_s": ("rad/s", 0.1, 100.0, "SH/ADD crossover frequency"),
}
INPUT_UNITS = ("m", "m/s", "m/s^2", "m/s")
FLOATS_PER_CORNER = len(LAW_INPUTS) + 2  # the inputs, the error, the voltage
COUNTERS = ("ticks", "overruns", "law_faults")


class XcpSetupError(ValueError):
    """--xcp cannot serve this law or these ids (the message says why)."""


def characteristics(law) -> list[Variable]:
    """The active law's calibration section as characteristics (none for a plug-in law or an FMU)."""
    section = getattr(law, "gains_section", None) if isinstance(law, CompiledLaw) else None
    out = []
    for key in SCHEMA.get(section, {}):
        dotted = f"{section}.{key}"
        value = getattr(law.cal, next(f for f, d in CALIBRATION_KEYS.items() if d == dotted))
        if key == "voltage_map":
            out.append(Variable(dotted, "UBYTE", "", 0, len(VOLTAGE_MAPS) - 1, f"voltage map (law {law.name})",
                                law.name, VOLTAGE_MAPS))
            continue
        unit, lower, upper, what = XCP_LIMITS[dotted]
        upper = law.cal.voltage_max_v if upper is None else upper
        if not lower <= value <= upper:
            raise XcpSetupError(f"calibration {dotted} = {value:g} is outside the XCP range [{lower:g}, {upper:g}]")
        out.append(Variable(dotted, "FLOAT64_IEEE", unit, lower, upper, f"{what} (law {law.name})", law.name))
    return out


def measurements(voltage_max_v: float) -> list[Variable]:
    """The measurement area, in the order EcuXcp's views expect: floats per corner, then the compute
    time, then the counters (ULONG), then the fail-safe flags (UBYTE)."""
    out = []
    for c in CORNERS:
        out += [Variable(f"{name}_{c}", "FLOAT32_IEEE", unit, -1e3, 1e3, f"law input {name}, corner {c}", c)
                for name, unit in zip(LAW_INPUTS, INPUT_UNITS)]
        out += [Variable(f"error_m_{c}", "FLOAT32_IEEE", "m", -1e3, 1e3, f"control error -body_disp_m, corner {c}", c),
                Variable(f"voltage_v_{c}", "FLOAT32_IEEE", "V", 0.0, voltage_max_v, f"damper command, corner {c}", c)]
    out.append(Variable("compute_time_us", "FLOAT32_IEEE", "us", 0.0, 1e6, "this tick's read+update+write", "ecu"))
    out += [Variable(name, "ULONG", "", 0, 2**32 - 1, f"ECU {name.replace('_', ' ')}", "ecu") for name in COUNTERS]
    out += [Variable(f"failsafe_{c}", "UBYTE", "", 0, 1, f"corner {c} in fail-safe", c) for c in CORNERS]
    return out


class EcuXcp:
    """The slave in one ECU (runtime.ECU): `serve(now)` at each tick boundary, `event(now)` after the
    tick's commands. `clock` times the tick (the loop's clock); the A2L goes to `a2l_path`."""

    def __init__(self, ecu, ids: CanIds, a2l_path: Path, clock, rate_hz: float):
        self.ecu, self.port, self.ids, self.clock, self.a2l_path = ecu, ecu.port, ids, clock, Path(a2l_path)
        for frame_id in (ids.master, ids.slave):
            if frame_id in ecu.contract.by_id:
                raise XcpSetupError(f"--xcp-ids: 0x{frame_id:X} is the contract's {ecu.contract.by_id[frame_id].name}")
        self.memory = MemoryMap(characteristics(ecu.law), measurements(ecu.cal.voltage_max_v), self._refused)
        for v in self.memory.characteristics:
            value = self._current(v)
            self.memory.set(v.name, v.choices.index(value) if v.choices else value)
        text = a2l_text(Slave(self.memory, {}, self._events(rate_hz)), ids, project="mr_hil", module="mr_hil_ecu",
                        version=__version__, bitrate=ecu.contract.bitrate)
        ident = {protocol.ID_ASCII: f"mr_hil ECU {__version__} ({ecu.law.name})".encode(),
                 protocol.ID_A2L_NAME: self.a2l_path.stem.encode(), protocol.ID_A2L_PATH: self.a2l_path.name.encode(),
                 protocol.ID_A2L_FILE: text.encode("latin-1")}
        self.slave = Slave(self.memory, ident, self._events(rate_hz))
        self.a2l_path.parent.mkdir(parents=True, exist_ok=True)
        self.a2l_path.write_text(text, encoding="latin-1")
        n = len(CORNERS) * FLOATS_PER_CORNER + 1
        self.floats = np.frombuffer(self.memory.measurement, np.float32, n, 0)
        self.counters = np.frombuffer(self.memory.measurement, np.uint32, len(COUNTERS), 4 * n)
        self.flags = np.frombuffer(self.memory.measurement, np.uint8, len(CORNERS), 4 * (n + len(COUNTERS)))
        self.inbox: deque[bytes] = deque()
        self.origin: float | None = None
        self.daq_frames = 0
        self.changes: list[dict] = []  # calibration changes: key, value, previous, tick, sim_time_s, run_id
        self.rejected: list[dict] = []  # refused writes: key, value, lower, upper, tick
        self.on_rejected = None  # called with each refused write's dict (for a diagnostic trouble code)
        self.on_accepted = None  # called with the key of each change that took effect
        self.port.taps[ids.master] = self._received
        self.port.taps[ids.slave] = lambda msg: False  # our own frames, echoed by a multicast bus: not logged again

    @staticmethod
    def _events(rate_hz: float) -> list[tuple[str, int]]:
        return [(EVENT_NAME, max(1, min(255, round(1e4 / rate_hz))))]  # cycle in 100 us units

    def _current(self, v: Variable):
        return getattr(self.ecu.law.cal, next(f for f, d in CALIBRATION_KEYS.items() if d == v.name))

    def _received(self, msg) -> bool:
        self.inbox.append(bytes(msg.data))
        return True  # taken: the port logs it

    def _refused(self, why: dict) -> None:
        value = why["value"]
        entry = {"key": why["name"], "value": value if math.isfinite(value) else repr(value),  # JSON has no NaN
                 "lower": why["lower"], "upper": why["upper"], "tick": self.ecu.ticks}
        self.rejected.append(entry)
        if self.on_rejected is not None:
            self.on_rejected(entry)

    def serve(self, now: float) -> None:
        """At a tick boundary: answer the commands that came (MAX_COMMANDS_PER_TICK at most; a master sends
        one and waits for its answer), then apply the accepted writes."""
        for _ in range(min(len(self.inbox), MAX_COMMANDS_PER_TICK)):
            for packet in self.slave.command(self.inbox.popleft()):
                self.port.send_frame(self.ids.slave, packet)
        for v, raw in self.memory.take_accepted():
            value = v.choices[raw] if v.choices else float(raw)
            previous = self._current(v)
            self.ecu.law.set_calibration(v.name, value)
            self.changes.append({"key": v.name, "value": value, "previous": previous, "tick": self.ecu.ticks,
                                 "sim_time_s": self.ecu.sim_time(now), "run_id": self.ecu.run_id})
            if self.on_accepted is not None:
                self.on_accepted(v.name)

    def event(self, now: float) -> None:
        """After the tick's commands: the measurements of this tick, and its DAQ packets."""
        if not self.slave.connected:
            return
        ecu = self.ecu
        if self.origin is None:
            self.origin = now
        block = self.floats[:-1].reshape(len(CORNERS), FLOATS_PER_CORNER)
        block[:, : len(LAW_INPUTS)] = ecu.inputs.T
        block[:, len(LAW_INPUTS)] = -ecu.inputs[0]
        block[:, -1] = ecu.voltages
        self.counters[:] = (ecu.ticks, ecu.overruns, ecu.law_faults)
        self.flags[:] = ecu.failsafe_mask
        self.floats[-1] = (self.clock() - now) * 1e6
        for packet in self.slave.event(0, round((now - self.origin) * 1e6)):
            self.port.send_frame(self.ids.slave, packet)
            self.daq_frames += 1

    def statistics(self) -> dict:
        return {"can_ids": {"master_to_slave": f"0x{self.ids.master:X}", "slave_to_master": f"0x{self.ids.slave:X}"},
                "a2l": str(self.a2l_path), "commands": self.slave.commands, "errors": self.slave.errors,
                "daq_frames": self.daq_frames, "calibration_changes": self.changes, "rejected_writes": self.rejected}


def parse_ids(text: str) -> CanIds:
    """--xcp-ids MASTER,SLAVE (hex with 0x, or decimal), 11-bit ids; ValueError with what is allowed."""
    parts = text.split(",")
    try:
        master, slave = (int(x, 0) for x in parts)
    except ValueError:
        raise ValueError(f"--xcp-ids {text!r}: expected MASTER,SLAVE, e.g. 0x7F0,0x7F1") from None
    if not (0 <= master <= 0x7FF and 0 <= slave <= 0x7FF) or master == slave:
        raise ValueError(f"--xcp-ids {text!r}: two different 11-bit ids (0..0x7FF)")
    return CanIds(master, slave)
