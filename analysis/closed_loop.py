"""The closed loop offline: plant and law in one process, the law at its own rate (ZOH)."""

from __future__ import annotations


import numpy as np

from controller.config import Calibration
from controller.laws import Law, make_law
from controller.runtime import SIGNAL_OF_INPUT
from dbc import CORNERS
from plant_emulator.params import CarParameters
from plant_emulator.roads import Road
from plant_emulator.simulate import DEFAULT_DT_S, RunResult, control_every, simulate

DEFAULT_RATE_HZ = 500.0


def run_law(
    params: CarParameters,
    roads: Road | list[Road],
    law: str | Law,
    cal: Calibration,
    *,
    rate_hz: float = DEFAULT_RATE_HZ,
    duration_s: float | None = None,
    dt_s: float = DEFAULT_DT_S,
    speed_kmh: float | None = None,
    contract=None,
    progress=None,
) -> tuple[RunResult, Law]:
    """Run MR dampers under a law over one road or a batch (one scenario per road).

    With a contract (dbc.Contract), sensors and commands go through the DBC quantization
    (encode, decode) as they would on the bus, so the run equals a lockstep run over CAN.
    """
    roads = [roads] if isinstance(roads, Road) else list(roads)
    every = control_every(rate_hz, dt_s)
    if isinstance(law, str):
        law = make_law(law, cal, batch=len(roads))
    law.reset()
    period = every * dt_s

    def step(t_s, sensors):
        if contract is None:
            return law.update(period, sensors)
        return quantize_commands(contract, law.update(period, quantize_sensors(contract, sensors)))

    run = simulate(params, roads, damper="mr", voltage_v=cal.failsafe_voltage_v, duration_s=duration_s,
                   dt_s=dt_s, speed_kmh=speed_kmh, law=step, control_every=every, progress=progress)
    return run, law


def quantize_sensors(contract, sensors: dict) -> dict:
    """The law's inputs as the ECU decodes them from the BodySensor frames."""
    out = {}
    for key, signal in SIGNAL_OF_INPUT.items():
        x = sensors[key]
        out[key] = np.stack([contract.quantize(f"BodySensor_{c}", signal, x[:, i]) for i, c in enumerate(CORNERS)], axis=1)
    return out


def quantize_commands(contract, voltages) -> np.ndarray:
    """Voltages as the plant decodes them from the DamperCmd frames."""
    v = np.asarray(voltages, dtype=float)
    return np.stack([contract.quantize(f"DamperCmd_{c}", "Voltage", v[:, i]) for i, c in enumerate(CORNERS)], axis=1)
