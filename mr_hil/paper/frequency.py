"""Sine-dwell frequency response of the closed loop (the paper's Figure 10; docs/design.md §7).

A nonlinear loop has no transfer function; as semi-active control papers do, drive all four
wheels in phase with a sine of fixed amplitude at each frequency of a log grid, drop the
transient, and take RMS(output) / RMS(input) over whole periods: heave in m/m, pitch and roll
in rad/m. All frequencies of one law run as one batch.
"""

from __future__ import annotations

import math

import numpy as np

from mr_hil.controller.config import Calibration
from mr_hil.offline.closed_loop import DEFAULT_RATE_HZ, run_law
from mr_hil.plant.params import CarParameters
from mr_hil.plant.roads import Road
from mr_hil.plant.simulate import simulate

DEFAULT_AMPLITUDE_M = 0.01
DEFAULT_FREQUENCIES_HZ = tuple(np.round(np.logspace(np.log10(0.5), np.log10(20), 17), 3))
SETTLE_S = 3.0  # transient dropped (body modes decay well within it)
MIN_WINDOW_S, MIN_CYCLES = 2.0, 5
OUTPUTS = {"heave_m_per_m": 4, "pitch_rad_per_m": 5, "roll_rad_per_m": 6}  # gain -> its row of the kernel's q


def dwell_road(frequency_hz: float, amplitude_m: float, duration_s: float, speed_mps: float) -> Road:
    t = np.arange(0, duration_s + 0.01, min(1e-3, 1 / (frequency_hz * 200)))
    h = amplitude_m * np.sin(2 * np.pi * frequency_hz * t)
    x = t * speed_mps
    return Road(f"dwell-{frequency_hz:g}Hz", x, h, h.copy(), duration_s, description=f"sine dwell {frequency_hz:g} Hz",
                in_phase=True)


def window(frequency_hz: float) -> float:
    """Whole periods, at least MIN_CYCLES and MIN_WINDOW_S."""
    return max(MIN_CYCLES, math.ceil(MIN_WINDOW_S * frequency_hz)) / frequency_hz


def sine_dwell(params: CarParameters, law: str | None, cal: Calibration | None = None, *,
               frequencies_hz=DEFAULT_FREQUENCIES_HZ, amplitude_m: float = DEFAULT_AMPLITUDE_M,
               rate_hz: float = DEFAULT_RATE_HZ) -> dict:
    """Gains per frequency for one law (None: the passive car). Returns arrays keyed by output."""
    freqs = np.asarray(frequencies_hz, dtype=float)
    duration = SETTLE_S + max(window(f) for f in freqs)
    speed = params.speed_kmh / 3.6
    roads = [dwell_road(f, amplitude_m, duration, speed) for f in freqs]
    if law is None:
        run = simulate(params, roads, damper="passive", duration_s=duration)
    else:
        run, _ = run_law(params, roads, law, cal, rate_hz=rate_hz, duration_s=duration)
    sel = [run.t >= run.t[-1] - window(f) - 1e-9 for f in freqs]  # whole periods at the end, per frequency
    rms_in = [np.sqrt(np.mean(run.zr[s, b, 0] ** 2)) for b, s in enumerate(sel)]
    return {"frequency_hz": freqs, **{key: np.asarray([np.sqrt(np.mean(run.q[s, b, dof] ** 2)) / rms_in[b]
                                                       for b, s in enumerate(sel)]) for key, dof in OUTPUTS.items()}}
