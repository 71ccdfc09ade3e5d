"""Which message and signal carries each of the model's quantities, per corner: the signal map of
a contract, as its DBC lays it out (light: plain data, no cantools).

The two contracts share the names of the sensor frames (BodySensor_XX) and of the status frames,
and differ in two places, which `SignalMap.of` reads from the signals the messages carry, so the
plant and the ECU run unchanged on either (dbc.contract.Contract.signal_map):
- a corner's suspension deflection: classic (suspension.dbc), the four share one monitoring frame,
  SuspensionDeflection.Deflection_XX, at its own cycle; CAN FD (suspension_fd.dbc), each corner's
  frame carries all of its sensors, the deflection as BodySensor_XX.Deflection;
- the damper commands: classic, one frame per corner, DamperCmd_XX.Voltage (SensorCounterEcho,
  FailSafe); CAN FD, one frame for the four, DamperCmd.Voltage_XX (SensorCounterEcho_XX,
  FailSafe_XX): one E2E header and one MAC for the four corners.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

from . import (
    BODY,
    COMMAND_SIGNAL,
    COMMANDS,
    CONTROLLER_STATUS,
    CORNERS,
    DEFLECTION_MESSAGE,
    DEFLECTION_SIGNALS,
    REQUIRED_SIGNALS,
    RUN_INFO,
    SENSOR_SIGNALS,
    STATUS,
)

DEFLECTION_SIGNAL = "Deflection"  # a corner's deflection inside its own sensor frame (CAN FD contract)
COMMAND_SIGNALS = (COMMAND_SIGNAL, "SensorCounterEcho", "FailSafe")


@dataclass(frozen=True)
class SignalMap:
    """Per corner (CORNERS order): the sensor frame (its SENSOR_SIGNALS are the law inputs), the
    damper command frame, and the (message, signal) of the suspension deflection."""

    sensors: tuple[str, ...] = BODY
    commands: tuple[str, ...] = COMMANDS  # per corner its command frame (one frame may serve several)
    command_signals: tuple[tuple[str, str, str], ...] = (COMMAND_SIGNALS,) * len(CORNERS)  # voltage, echo, fail-safe
    deflection: tuple[tuple[str, str], ...] = tuple((DEFLECTION_MESSAGE, s) for s in DEFLECTION_SIGNALS)

    @classmethod
    def of(cls, signals: dict[str, set[str]]) -> SignalMap:
        """The map of a contract whose messages carry `signals` (message name -> its signal names):
        the deflection in each corner's sensor frame when every sensor frame has a Deflection signal;
        the commands in one frame when no DamperCmd_XX exists and a message carries every corner's
        Voltage_XX, SensorCounterEcho_XX and FailSafe_XX. Else the classic map (whose `required`
        then names what is missing)."""
        fields = {}
        if all(DEFLECTION_SIGNAL in signals.get(name, ()) for name in BODY):
            fields["deflection"] = tuple((name, DEFLECTION_SIGNAL) for name in BODY)
        suffixed = tuple(tuple(f"{s}_{c}" for s in COMMAND_SIGNALS) for c in CORNERS)
        shared = [m for m, have in signals.items() if all(set(names) <= have for names in suffixed)]
        if not any(name in signals for name in COMMANDS) and len(shared) == 1:
            fields.update(commands=(shared[0],) * len(CORNERS), command_signals=suffixed)
        return cls(**fields)

    @property
    def required(self) -> dict[str, tuple[str, ...]]:
        """What the two processes need of the contract file (dbc.REQUIRED_SIGNALS for the classic map)."""
        out: dict[str, tuple[str, ...]] = {}
        for message, names in zip(self.commands, self.command_signals):
            out[message] = out.get(message, ()) + names
        out.update({**{n: SENSOR_SIGNALS for n in self.sensors},
                    **{k: v for k, v in REQUIRED_SIGNALS.items() if k in (STATUS, RUN_INFO, CONTROLLER_STATUS)}})
        for message, signal in self.deflection:
            out[message] = out.get(message, ()) + (signal,)
        return out

    @property
    def command_messages(self) -> tuple[str, ...]:
        """The command frames, each once, in corner order."""
        return tuple(dict.fromkeys(self.commands))

    @cached_property
    def _command_corners(self) -> dict[str, tuple[int, ...]]:
        return {name: tuple(i for i, n in enumerate(self.commands) if n == name) for name in self.commands}

    def corners_of(self, message: str) -> tuple[int, ...]:
        """The corners whose command `message` carries (none for another message)."""
        return self._command_corners.get(message, ())

    def command_label(self, corner: int) -> str:
        """The command of a corner as a person reads it: DamperCmd_FL, or DamperCmd (FL)."""
        name = self.commands[corner]
        return name if self.commands.count(name) == 1 else f"{name} ({CORNERS[corner]})"

    @property
    def deflection_frames(self) -> dict[str, tuple[tuple[int, str], ...]]:
        """Messages of their own that carry deflections: message -> ((corner, signal), ...)."""
        out: dict[str, tuple[tuple[int, str], ...]] = {}
        for i, (message, signal) in enumerate(self.deflection):
            if message != self.sensors[i]:
                out[message] = out.get(message, ()) + ((i, signal),)
        return out

    def deflection_in_sensor_frame(self, corner: int) -> str | None:
        """The signal of corner's sensor frame that carries its deflection, or None (sent apart)."""
        message, signal = self.deflection[corner]
        return signal if message == self.sensors[corner] else None
