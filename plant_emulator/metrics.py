"""Ride and handling metrics (SPEC 7), the same names in every run's summary.json.

Includes the ISO 2631-1 Wk weighting (ISO 8041 parameters) as an analog filter discretized
with the bilinear transform at the run's sample rate (>= 1 kHz keeps it within 0.5 % of the
analog magnitude below 20 Hz).
"""

from __future__ import annotations

import numpy as np
from scipy import signal

from .model import HEAVE, PITCH, ROLL
from .params import CORNERS

# ISO 2631-1 / ISO 8041 Wk parameters (Hz, quality factors).
WK = dict(f1=0.4, f2=100.0, f3=12.5, f4=12.5, q4=0.63, f5=2.37, q5=0.91, f6=3.35, q6=0.91)
SETTLING_BAND_M = 0.002
MIN_WK_RATE_HZ = 1000.0


def wk_analog() -> tuple[np.ndarray, np.ndarray]:
    """Numerator and denominator (in s) of the Wk weighting, gain included."""
    w = {k: 2 * np.pi * v for k, v in WK.items() if k.startswith("f")}
    q1 = 1 / np.sqrt(2)
    high = ([1, 0, 0], [1, w["f1"] / q1, w["f1"] ** 2])
    low = ([w["f2"] ** 2], [1, w["f2"] / q1, w["f2"] ** 2])
    transition = ([1 / w["f3"], 1], [1 / w["f4"] ** 2, 1 / (WK["q4"] * w["f4"]), 1])
    k = (w["f5"] / w["f6"]) ** 2
    upward = (
        [k / w["f5"] ** 2, k / (WK["q5"] * w["f5"]), k],
        [1 / w["f6"] ** 2, 1 / (WK["q6"] * w["f6"]), 1],
    )
    num, den = np.array([1.0]), np.array([1.0])
    for b, a in (high, low, transition, upward):
        num, den = np.polymul(num, b), np.polymul(den, a)
    return num, den


def wk_magnitude(freq_hz) -> np.ndarray:
    """|Wk| of the analog weighting at the given frequencies."""
    num, den = wk_analog()
    _, h = signal.freqs(num, den, worN=2 * np.pi * np.asarray(freq_hz, dtype=float))
    return np.abs(h)


def wk_filter(accel, fs_hz: float, axis: int = 0) -> np.ndarray:
    """Wk-weighted acceleration (time domain, bilinear transform at fs_hz)."""
    if fs_hz < 0.999 * MIN_WK_RATE_HZ:
        raise ValueError(f"Wk weighting needs a sample rate of at least {MIN_WK_RATE_HZ:g} Hz, got {fs_hz:g}")
    num, den = wk_analog()
    sos = signal.zpk2sos(*signal.bilinear_zpk(*signal.tf2zpk(num, den), fs_hz))
    return signal.sosfilt(sos, accel, axis=axis)


def _rms(x, axis=0):
    return np.sqrt(np.mean(np.square(x), axis=axis))


def settling_time_s(t, heave_m, t_ref_s: float | None, band_m: float = SETTLING_BAND_M):
    """Time after t_ref until |heave| stays within band_m; None if undefined or never settles."""
    if t_ref_s is None:
        return None
    after = t >= t_ref_s
    outside = np.nonzero(after & (np.abs(heave_m) > band_m))[0]
    if outside.size == 0:
        return 0.0
    last = outside[-1]
    if last >= len(t) - 1:
        return None  # still outside the band at the end of the run
    return float(t[last + 1] - t_ref_s)


def compute_metrics(
    t, q, qdd, deflection_m, voltage_v, tyre_dynamic_load_n, static_tyre_load_n, *, settle_ref_s=None
) -> dict:
    """All SPEC 7 metrics for one run (arrays have time as axis 0; corners as last axis)."""
    t = np.asarray(t)
    fs = 1.0 / float(np.median(np.diff(t)))
    heave, pitch, roll = q[:, HEAVE], q[:, PITCH], q[:, ROLL]
    heave_acc = qdd[:, HEAVE]
    weighted = wk_filter(heave_acc, fs)
    dt = 1.0 / fs
    rel_tyre = tyre_dynamic_load_n / static_tyre_load_n  # + = more load than static
    per_corner = {
        "peak_deflection_m": np.max(np.abs(deflection_m), axis=0),
        "rms_deflection_m": _rms(deflection_m),
        "rms_dynamic_tyre_load_ratio": _rms(rel_tyre),
        "peak_dynamic_tyre_load_ratio": np.max(np.abs(rel_tyre), axis=0),
        # Unloading beyond the static load: the (linear) tyre would leave the road.
        "wheel_lift_off_s": np.sum(rel_tyre < -1.0, axis=0) * dt,
        "mean_voltage_v": np.mean(voltage_v, axis=0),
        "peak_voltage_v": np.max(voltage_v, axis=0),
    }
    return {
        "peak_heave_m": float(np.max(np.abs(heave))),
        "rms_heave_m": float(_rms(heave)),
        "peak_pitch_rad": float(np.max(np.abs(pitch))),
        "peak_roll_rad": float(np.max(np.abs(roll))),
        "rms_heave_accel_m_s2": float(_rms(heave_acc)),
        "wk_rms_heave_accel_m_s2": float(_rms(weighted)),
        "wk_vdv_heave_m_s1_75": float(np.sum(weighted**4) * dt) ** 0.25,
        "settling_time_s": settling_time_s(t, heave, settle_ref_s),
        "corners": {
            name: {key: float(values[i]) for key, values in per_corner.items()} for i, name in enumerate(CORNERS)
        },
    }
