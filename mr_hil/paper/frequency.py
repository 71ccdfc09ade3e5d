"""Sine-dwell frequency response of the closed loop (the paper's Figure 10; docs/design.md §7).

A nonlinear loop has no transfer function; as semi-active control papers do, drive all four
wheels in phase with a sine of fixed amplitude at each frequency of a log grid, drop the
transient, and take RMS(output) / RMS(input) over whole periods: heave in m/m, pitch and roll
in rad/m. All frequencies of one law run as one batch.

The RMS ratio counts everything the output does: an offset, a slow wander, harmonics. Beside it
each point gets the fundamental (the least-squares projection on sin, cos and a constant at the
dwell frequency over the same window: gain and phase against the road's own fundamental), the
distortion (RMS of what is not the fundamental over the RMS of the output, so that
gain = RMS ratio * sqrt(1 - distortion^2) for a pure sine input), the largest other component
of the spectrum once the offset is removed (frequency, amplitude over the fundamental's), the offset
(mean over the window, over the fundamental's amplitude) and how much the last period
differs from the one before (0 for a periodic response). docs/guide/fidelity.md says why.
"""

from __future__ import annotations

import math

import numpy as np

from mr_hil.controller.config import Calibration
from mr_hil.offline.closed_loop import DEFAULT_RATE_HZ, run_law
from mr_hil.plant.params import CarParameters
from mr_hil.plant.roads import Road
from mr_hil.plant.simulate import DEFAULT_DT_S, simulate

DEFAULT_AMPLITUDE_M = 0.01
DEFAULT_FREQUENCIES_HZ = tuple(np.round(np.logspace(np.log10(0.5), np.log10(20), 17), 3))
SETTLE_S = 3.0  # transient dropped (body modes decay well within it)
MIN_WINDOW_S, MIN_CYCLES = 2.0, 5
OUTPUTS = {"heave_m_per_m": 4, "pitch_rad_per_m": 5, "roll_rad_per_m": 6}  # gain -> its row of the kernel's q
# What analyse() returns for one output at one frequency, besides the RMS ratio.
MEASURES = ("gain", "phase_deg", "distortion", "offset_rel", "other_hz", "other_rel", "period_change")
ZERO_PAD = 8  # the spectrum of the residual is read on a grid at least 8x finer than 1 / window


def dwell_road(frequency_hz: float, amplitude_m: float, duration_s: float, speed_mps: float) -> Road:
    t = np.arange(0, duration_s + 0.01, min(1e-3, 1 / (frequency_hz * 200)))
    h = amplitude_m * np.sin(2 * np.pi * frequency_hz * t)
    x = t * speed_mps
    return Road(f"dwell-{frequency_hz:g}Hz", x, h, h.copy(), duration_s, description=f"sine dwell {frequency_hz:g} Hz",
                in_phase=True)


def window(frequency_hz: float) -> float:
    """Whole periods, at least MIN_CYCLES and MIN_WINDOW_S."""
    return max(MIN_CYCLES, math.ceil(MIN_WINDOW_S * frequency_hz)) / frequency_hz


def phasor(t: np.ndarray, y: np.ndarray, frequency_hz: float) -> tuple[complex, np.ndarray]:
    """y's fundamental at frequency_hz as a phasor P (y1 = Re(P) sin + Im(P) cos, i.e. |P| sin(wt + arg P))
    and y1 itself, by least squares on sin, cos and a constant (exact projection over whole periods)."""
    w = 2 * np.pi * frequency_hz * t
    basis = np.column_stack([np.sin(w), np.cos(w), np.ones_like(t)])
    (a, b, _), *_ = np.linalg.lstsq(basis, y, rcond=None)
    return complex(a, b), a * basis[:, 0] + b * basis[:, 1]


def largest_component(residual: np.ndarray, dt_s: float) -> tuple[float, float]:
    """(frequency, amplitude) of the largest sinusoid in a residual of zero mean: Hann window, zero-padded
    spectrum (a sinusoid's amplitude is 2 |X| / sum(window))."""
    taper = np.hanning(len(residual))
    n_fft = 1 << (ZERO_PAD * len(residual) - 1).bit_length()  # a power of two (the report: 0.9 s -> 0.3 s)
    spectrum = np.abs(np.fft.rfft(residual * taper, n_fft)) * 2 / taper.sum()
    k = int(np.argmax(spectrum))
    return float(np.fft.rfftfreq(n_fft, dt_s)[k]), float(spectrum[k])


def analyse(t: np.ndarray, u: np.ndarray, y: np.ndarray, frequency_hz: float) -> dict:
    """One dwell point over whole periods (t uniform, step t[1] - t[0]): input u, output y. Keys:
    rms_ratio and MEASURES (phase in degrees, output against input, in (-180, 180]; the distortion
    counts the offset, the largest other component does not)."""
    pu, _ = phasor(t, u, frequency_hz)
    py, y1 = phasor(t, y, frequency_hz)
    rms_y = float(np.sqrt(np.mean(y**2)))
    residual = y - y1
    offset = float(np.mean(residual))
    other_hz, other_amp = largest_component(residual - offset, t[1] - t[0])
    period = 1.0 / frequency_hz
    last = t >= t[-1] - period  # the last period against the one before it
    change = np.max(np.abs(y[last] - np.interp(t[last] - period, t, y))) if t[-1] - t[0] >= 2 * period else math.nan
    scale = abs(py) if abs(py) > 0 else math.inf  # relative to the fundamental's amplitude
    return {"rms_ratio": rms_y / float(np.sqrt(np.mean(u**2))), "gain": abs(py / pu),
            "phase_deg": math.degrees(np.angle(py / pu)),
            "distortion": float(np.sqrt(np.mean(residual**2))) / rms_y if rms_y > 0 else 0.0,
            "offset_rel": offset / scale, "other_hz": other_hz, "other_rel": other_amp / scale,
            "period_change": float(change) / scale}


def sine_dwell(params: CarParameters, law: str | None, cal: Calibration | None = None, *,
               frequencies_hz=DEFAULT_FREQUENCIES_HZ, amplitude_m: float = DEFAULT_AMPLITUDE_M,
               rate_hz: float = DEFAULT_RATE_HZ, dt_s: float = DEFAULT_DT_S, duration_s: float | None = None) -> dict:
    """Gains per frequency for one law (None: the passive car). Returns arrays: "frequency_hz", the RMS
    ratio keyed by output (OUTPUTS), and "analysis": {output: {measure: array}} (MEASURES).

    duration_s: the run's length (default SETTLE_S + the longest window: every frequency's window ends
    with the run, so a frequency's transient is the run less its window)."""
    freqs = np.asarray(frequencies_hz, dtype=float)
    duration = duration_s or SETTLE_S + max(window(f) for f in freqs)
    speed = params.speed_kmh / 3.6
    roads = [dwell_road(f, amplitude_m, duration, speed) for f in freqs]
    if law is None:
        run = simulate(params, roads, damper="passive", duration_s=duration, dt_s=dt_s)
    else:
        run, _ = run_law(params, roads, law, cal, rate_hz=rate_hz, duration_s=duration, dt_s=dt_s)
    points = []
    for b, f in enumerate(freqs):
        sel = run.t >= run.t[-1] - window(f) - 1e-9  # whole periods at the end
        points.append({key: analyse(run.t[sel], run.zr[sel, b, 0], run.q[sel, b, dof], f) for key, dof in OUTPUTS.items()})
    return {"frequency_hz": freqs,
            **{key: np.asarray([p[key]["rms_ratio"] for p in points]) for key in OUTPUTS},
            "analysis": {key: {m: np.asarray([p[key][m] for p in points]) for m in MEASURES} for key in OUTPUTS}}
