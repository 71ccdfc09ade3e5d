"""Ride and handling metrics, the same names in every run's summary.json.

Includes the ISO 2631-1 Wk weighting (ISO 8041 parameters) as an analog filter discretized
with the bilinear transform at the run's sample rate (>= 1 kHz keeps it within 0.5 % of the
analog magnitude below 20 Hz), run by a compiled section cascade (wk_kernel): no scipy at run
time (importing scipy.signal alone takes over a second).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from mr_hil.dbc import CORNERS
from mr_hil.settings import flatten

from .model import HEAVE, PITCH, ROLL
from .wk_kernel import sos_filter

# ISO 2631-1 / ISO 8041 Wk parameters (Hz, quality factors).
WK = dict(f1=0.4, f2=100.0, f3=12.5, f4=12.5, q4=0.63, f5=2.37, q5=0.91, f6=3.35, q6=0.91)
SETTLING_BAND_M = 0.002
MIN_WK_RATE_HZ = 1000.0


def wk_sections() -> list[tuple[list[float], list[float]]]:
    """The Wk weighting as four analog sections (b, a), coefficients of s^2, s, 1; gain included:
    high-pass f1, low-pass f2, acceleration-velocity transition f3/f4, upward step f5/f6."""
    w = {k: 2 * np.pi * v for k, v in WK.items() if k.startswith("f")}
    q1 = 1 / np.sqrt(2)
    k = (w["f5"] / w["f6"]) ** 2
    return [
        ([1.0, 0.0, 0.0], [1.0, w["f1"] / q1, w["f1"] ** 2]),
        ([0.0, 0.0, w["f2"] ** 2], [1.0, w["f2"] / q1, w["f2"] ** 2]),
        ([0.0, 1 / w["f3"], 1.0], [1 / w["f4"] ** 2, 1 / (WK["q4"] * w["f4"]), 1.0]),
        ([k / w["f5"] ** 2, k / (WK["q5"] * w["f5"]), k], [1 / w["f6"] ** 2, 1 / (WK["q6"] * w["f6"]), 1.0]),
    ]


def wk_magnitude(freq_hz) -> np.ndarray:
    """|Wk| of the analog weighting at the given frequencies."""
    s = 2j * np.pi * np.asarray(freq_hz, dtype=float)
    h = np.ones_like(s)
    for b, a in wk_sections():
        h = h * np.polyval(b, s) / np.polyval(a, s)
    return np.abs(h)


def wk_sos(fs_hz: float) -> np.ndarray:
    """Digital Wk at fs_hz: each analog section through the bilinear transform s = 2 fs (z-1)/(z+1)
    (the transform of a product is the product of the transforms), as sosfilt rows."""
    K = 2.0 * fs_hz
    rows = []
    for b, a in wk_sections():
        def z_coefficients(c):  # c2 s^2 + c1 s + c0 -> coefficients of 1, z^-1, z^-2
            c2, c1, c0 = c
            return np.array([c2 * K**2 + c1 * K + c0, 2 * (c0 - c2 * K**2), c2 * K**2 - c1 * K + c0])
        bz, az = z_coefficients(b), z_coefficients(a)
        rows.append(np.concatenate([bz / az[0], az / az[0]]))
    return np.array(rows)


def wk_digital_magnitude(freq_hz, fs_hz: float) -> np.ndarray:
    """|Wk| of the digital filter wk_filter applies at fs_hz."""
    z1 = np.exp(-2j * np.pi * np.asarray(freq_hz, dtype=float) / fs_hz)
    h = np.ones_like(z1)
    for b0, b1, b2, a0, a1, a2 in wk_sos(fs_hz):
        h = h * (b0 + b1 * z1 + b2 * z1**2) / (a0 + a1 * z1 + a2 * z1**2)
    return np.abs(h)


def wk_filter(accel, fs_hz: float, axis: int = 0) -> np.ndarray:
    """Wk-weighted acceleration (time domain, bilinear transform at fs_hz), along `axis`."""
    if fs_hz < 0.999 * MIN_WK_RATE_HZ:
        raise ValueError(f"Wk weighting needs a sample rate of at least {MIN_WK_RATE_HZ:g} Hz, got {fs_hz:g}")
    x = np.moveaxis(np.asarray(accel, dtype=float), axis, 0)
    shape = x.shape
    x2 = np.ascontiguousarray(x.reshape(shape[0], -1))
    out = np.empty_like(x2)
    sos_filter(wk_sos(fs_hz), x2, out)
    return np.moveaxis(out.reshape(shape), 0, axis)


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


def longest_run(mask) -> np.ndarray:
    """Per column of a (time, corner) boolean array: the most consecutive True samples."""
    mask = np.asarray(mask, dtype=bool)
    edges = np.diff(np.pad(mask, ((1, 1), (0, 0))).astype(np.int8), axis=0)  # +1 where a run starts, -1 after it
    out = np.zeros(mask.shape[1], dtype=np.int64)
    for i in range(mask.shape[1]):
        starts, ends = np.flatnonzero(edges[:, i] == 1), np.flatnonzero(edges[:, i] == -1)
        if starts.size:
            out[i] = np.max(ends - starts)
    return out


class Tyres(NamedTuple):
    """The tyres over a run, for the metrics."""

    load_ratio: np.ndarray  # (time, corner) dynamic load over static: + more than static, -1 no contact force
    speed_m_s: float  # the car's speed: the distance travelled while a wheel is off the road


def compute_metrics(t, q, qdd, deflection_m, voltage_v, tyres: Tyres, *, settle_ref_s=None, dt_s=None) -> dict:
    """All metrics for one run (arrays have time as axis 0; corners as last axis); dt_s the sample
    step (default: from t)."""
    t = np.asarray(t)
    fs = 1.0 / (dt_s if dt_s is not None else float(np.median(np.diff(t))))
    heave, pitch, roll = q[:, HEAVE], q[:, PITCH], q[:, ROLL]
    heave_acc = qdd[:, HEAVE]
    weighted = wk_filter(heave_acc, fs)
    dt = 1.0 / fs
    # No contact force: the unilateral tyre's wheel flies (its ratio is -1 exactly); the linear
    # tyre's would pull the wheel down (below -1). Resolution: one sample.
    tyre_load_ratio = np.asarray(tyres.load_ratio)
    airborne = tyre_load_ratio <= -1.0
    lift_off_s = np.sum(airborne, axis=0) * dt
    per_corner = {
        "peak_deflection_m": np.max(np.abs(deflection_m), axis=0),
        "rms_deflection_m": _rms(deflection_m),
        "rms_dynamic_tyre_load_ratio": _rms(tyre_load_ratio),
        "peak_dynamic_tyre_load_ratio": np.max(np.abs(tyre_load_ratio), axis=0),
        "wheel_lift_off_s": lift_off_s,  # total time without contact force
        "wheel_lift_off_m": lift_off_s * tyres.speed_m_s,  # the distance travelled meanwhile
        "longest_wheel_lift_off_s": longest_run(airborne) * dt,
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


def flat_metrics(metrics: dict) -> dict:
    """compute_metrics' nested result as flat columns: corners.FL.peak_deflection_m, ... (sweep rows,
    campaign expectations)."""
    return {key: None if value is None else float(value) for key, value in flatten(metrics).items()}
