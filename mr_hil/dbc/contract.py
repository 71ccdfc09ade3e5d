"""The suspension's contract loaded: a DBC file as canbus.codec.Contract, checked for what this
car's plant and ECU need, with the facts they read from it (cycle times, enums, quantization,
bus load).

`python -m mr_hil.cli.busload [--dbc FILE] [--controller-rate HZ]` prints the bus load table.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

import numpy as np

from mr_hil.canbus.busload import BusLoad, bus_load
from mr_hil.canbus.codec import Contract as CanContract
from mr_hil.canbus.codec import ContractError

from . import CORNERS, Q_COLUMNS, Q_COMMAND, RUN_STATES, SENSOR_SIGNALS, STATUS
from .signals import SignalMap

DEFAULT_DBC = resources.files("mr_hil.dbc") / "suspension.dbc"
SECURED_DBC = resources.files("mr_hil.dbc") / "suspension_secoc.dbc"  # the same, damper commands authenticated
FD_DBC = resources.files("mr_hil.dbc") / "suspension_fd.dbc"  # CAN FD: one frame per corner, E2E Profile 4
FD_SECURED_DBC = resources.files("mr_hil.dbc") / "suspension_fd_secoc.dbc"  # ... commands with a 64-bit MAC


def secured_variant(contract: CanContract) -> str:
    """The file name of the authenticated contract of the same kind (classic or CAN FD)."""
    return (FD_SECURED_DBC if contract.is_fd else SECURED_DBC).name


class Contract(CanContract):
    """The bus contract of this car: a DBC with every message and signal its signal map needs
    (`signal_map`: dbc.signals.SignalMap.of the DBC; classic or CAN FD)."""

    def __init__(self, path: str | Path | None = None, secured: bool = False):
        def required(signals: dict) -> dict:
            self.signal_map = SignalMap.of(signals)
            return self.signal_map.required

        super().__init__((SECURED_DBC if secured else DEFAULT_DBC) if path is None else path, required=required)
        states = self.choices(STATUS, "RunState")
        if tuple(states.get(i) for i in range(len(RUN_STATES))) != RUN_STATES:
            raise ContractError(f"{self.path}: {STATUS}.RunState must name the values "
                                + ", ".join(f"{i} {s}" for i, s in enumerate(RUN_STATES)))
        self.run_state_value = {name: i for i, name in enumerate(RUN_STATES)}

    @property
    def sensor_cycle_s(self) -> float:
        """The sensor frames' cycle time (GenMsgCycleTime of BodySensor_FL)."""
        return self[self.signal_map.sensors[0]].cycle_time_s

    @property
    def command_cycle_s(self) -> float:
        """The damper commands' cycle time (GenMsgCycleTime of DamperCmd_FL): the ECU's default rate."""
        return self[self.signal_map.commands[0]].cycle_time_s

    def bus_load(self, controller_rate_hz: float | None = None, *, bitrate: int | None = None,
                 data_bitrate: int | None = None) -> BusLoad:
        """The load at the DBC cycle times; the damper commands at the controller rate when given;
        at the DBC's bit rates unless given (CAN FD: arbitration and data phase)."""
        commands = self.signal_map.commands
        return bus_load(self, {name: 1.0 / controller_rate_hz for name in commands} if controller_rate_hz else None,
                        bitrate=bitrate, data_bitrate=data_bitrate)

    def quantization(self) -> np.ndarray:
        """The DBC scaling of the law inputs and the damper command per corner, as the table
        offline.loop_kernel.quantize reads: (corner, row, column), see dbc.Q_*."""
        q = np.zeros((len(CORNERS), Q_COMMAND + 1, Q_COLUMNS))
        for i in range(len(CORNERS)):
            m = self.signal_map
            rows = [(m.sensors[i], s) for s in SENSOR_SIGNALS] + [(m.commands[i], m.command_signals[i][0])]
            for row, (message, signal) in enumerate(rows):
                s = self[message].signals[signal]
                q[i, row] = (*s.bounds, s.scale, s.offset, *s.raw_range)
        return q
