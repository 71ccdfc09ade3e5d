"""Ride and handling metrics, the same names in every run's summary.json.

Includes the ISO 2631-1 Wk weighting (ISO 8041 parameters) as an analog filter discretized
with the bilinear transform at the run's sample rate (>= 1 kHz keeps it within 0.5 % of the
analog magnitude below 20 Hz), run by a compiled section cascade (wk_kernel): no scipy at run
time (importing scipy.signal alone takes over a second).

A run's metrics are one compiled pass over its signals (metrics_kernel, through MetricsPass), fed
in chunks: peaks, sums, the Wk filter and the lift-off runs in one loop, no temporary array per
metric (a 30-minute run has 1.8 M samples: numpy's way cost 0.8 GB of temporaries and 0.7 s).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from mr_hil.dbc import CORNERS
from mr_hil.settings import flatten

from . import metrics_kernel as mk
from .model import HEAVE, PITCH, ROLL
from .wk_kernel import sos_filter

# ISO 2631-1 / ISO 8041 Wk parameters (Hz, quality factors).
WK = dict(f1=0.4, f2=100.0, f3=12.5, f4=12.5, q4=0.63, f5=2.37, q5=0.91, f6=3.35, q6=0.91)
SETTLING_BAND_M = 0.002
MIN_WK_RATE_HZ = 1000.0
# Samples per call of the compiled pass: buffers that stay in the cache. Not a multiple of 512: the
# rows of a (N_SIG, samples) chunk 16 KiB apart would share their L1 cache sets (3x slower).
CHUNK_ROWS = 2000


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


def settling_time_s(t, heave_m, t_ref_s: float | None, band_m: float = SETTLING_BAND_M):
    """Time after t_ref until |heave| stays within band_m; None if undefined or never settles."""
    if t_ref_s is None:
        return None
    sig = np.zeros((mk.N_SIG, len(t)))
    sig[mk.SIG_T], sig[mk.SIG_HEAVE] = t, heave_m
    acc = start()
    mk.accumulate(sig, wk_sos(MIN_WK_RATE_HZ), float(t_ref_s), float(band_m), acc)
    return _settling(acc, t_ref_s)


class Tyres(NamedTuple):
    """The tyres over a run, for the metrics."""

    load_ratio: np.ndarray  # (time, corner) dynamic load over static: + more than static, -1 no contact force
    speed_m_s: float  # the car's speed: the distance travelled while a wheel is off the road


def start() -> np.ndarray:
    """A fresh accumulator of the compiled pass (metrics_kernel): nothing seen yet."""
    acc = np.zeros(mk.N_ACC)
    acc[mk.A_SETTLED_T] = np.nan
    acc[mk.A_CORNER + mk.C_PEAK_VOLTAGE :: mk.CORNER_STRIDE] = -np.inf  # a voltage's plain maximum
    return acc


def _settling(acc, t_ref_s):
    if t_ref_s is None:
        return None
    if acc[mk.A_ANY_OUTSIDE] == 0.0:
        return 0.0
    if acc[mk.A_OUTSIDE_PENDING] == 1.0:
        return None  # still outside the band at the end of the run
    return float(acc[mk.A_SETTLED_T] - t_ref_s)


_SOS: dict[float, np.ndarray] = {}  # wk_sos by sample rate (never written to)


class MetricsPass:
    """The metrics of one run, its signals added in chunks (N_SIG, samples), in time order, in
    metrics_kernel's layout (SIG_*); fs_hz the sample rate, settle_ref_s where the settling time counts from."""

    def __init__(self, fs_hz: float, settle_ref_s: float | None = None):
        if fs_hz < 0.999 * MIN_WK_RATE_HZ:
            raise ValueError(f"Wk weighting needs a sample rate of at least {MIN_WK_RATE_HZ:g} Hz, got {fs_hz:g}")
        self.fs, self.settle_ref_s = fs_hz, settle_ref_s
        if fs_hz not in _SOS:  # a sweep's thousand runs share one
            _SOS[fs_hz] = np.ascontiguousarray(wk_sos(fs_hz))
        self.sos = _SOS[fs_hz]
        self.t_ref = np.nan if settle_ref_s is None else float(settle_ref_s)
        self.acc = start()

    def add(self, sig: np.ndarray) -> None:
        mk.accumulate(sig, self.sos, self.t_ref, SETTLING_BAND_M, self.acc)

    def result(self, speed_m_s: float) -> dict:
        """The metrics dict (compute_metrics' form); speed_m_s: the distance travelled while a wheel flies."""
        acc, dt, n = self.acc, 1.0 / self.fs, self.acc[mk.A_ROWS]
        rms = lambda i: np.sqrt((acc[i] + acc[i + 1]) / n)  # noqa: E731 - a compensated sum's mean square
        corner = lambda c: acc[mk.A_CORNER + c :: mk.CORNER_STRIDE][: len(CORNERS)]  # noqa: E731
        # No contact force: the unilateral tyre's wheel flies (its ratio is -1 exactly); the linear
        # tyre's would pull the wheel down (below -1). Resolution: one sample.
        lift_off_s = corner(mk.C_AIRBORNE) * dt
        per_corner = {
            "peak_deflection_m": corner(mk.C_PEAK_DEFLECTION),
            "rms_deflection_m": np.sqrt(corner(mk.C_DEFLECTION2) / n),
            "rms_dynamic_tyre_load_ratio": np.sqrt(corner(mk.C_RATIO2) / n),
            "peak_dynamic_tyre_load_ratio": corner(mk.C_PEAK_RATIO),
            "wheel_lift_off_s": lift_off_s,  # total time without contact force
            "wheel_lift_off_m": lift_off_s * speed_m_s,  # the distance travelled meanwhile
            "longest_wheel_lift_off_s": corner(mk.C_LONGEST) * dt,
            "mean_voltage_v": corner(mk.C_VOLTAGE_SUM) / n,
            "peak_voltage_v": corner(mk.C_PEAK_VOLTAGE),
        }
        return {
            "peak_heave_m": float(acc[mk.A_PEAK_HEAVE]),
            "rms_heave_m": float(rms(mk.A_HEAVE2)),
            "peak_pitch_rad": float(acc[mk.A_PEAK_PITCH]),
            "peak_roll_rad": float(acc[mk.A_PEAK_ROLL]),
            "rms_heave_accel_m_s2": float(rms(mk.A_HEAVE_ACC2)),
            "wk_rms_heave_accel_m_s2": float(rms(mk.A_WK2)),
            "wk_vdv_heave_m_s1_75": float((acc[mk.A_WK4] + acc[mk.A_WK4 + 1]) * dt) ** 0.25,
            "settling_time_s": _settling(acc, self.settle_ref_s),
            "corners": {
                name: {key: float(values[i]) for key, values in per_corner.items()} for i, name in enumerate(CORNERS)
            },
        }


def signals(flat: np.ndarray, samples: int) -> np.ndarray:
    """A (N_SIG, samples) chunk of signals, C-contiguous, in the buffer flat (N_SIG * at least samples)."""
    return flat[: mk.N_SIG * samples].reshape(mk.N_SIG, samples)


def compute_metrics(t, q, qdd, deflection_m, voltage_v, tyres: Tyres, *, settle_ref_s=None, dt_s=None) -> dict:
    """All metrics for one run (arrays have time as axis 0; corners as last axis); dt_s the sample
    step (default: from t). One compiled pass (MetricsPass), in chunks of CHUNK_ROWS."""
    t = np.asarray(t)
    fs = 1.0 / (dt_s if dt_s is not None else float(np.median(np.diff(t))))
    metrics = MetricsPass(fs, settle_ref_s)
    flat = np.empty(mk.N_SIG * min(CHUNK_ROWS, len(t)))
    four = lambda first: slice(first, first + len(CORNERS))  # noqa: E731
    sources = ((mk.SIG_T, t), (mk.SIG_HEAVE, q[:, HEAVE]), (mk.SIG_PITCH, q[:, PITCH]), (mk.SIG_ROLL, q[:, ROLL]),
               (mk.SIG_HEAVE_ACC, qdd[:, HEAVE]), (four(mk.SIG_DEFLECTION), deflection_m),
               (four(mk.SIG_LOAD_RATIO), tyres.load_ratio), (four(mk.SIG_VOLTAGE), voltage_v))
    for r0 in range(0, len(t), CHUNK_ROWS):
        r1 = min(r0 + CHUNK_ROWS, len(t))
        sig = signals(flat, r1 - r0)
        for row, values in sources:
            sig[row] = np.transpose(values[r0:r1])
        metrics.add(sig)
    return metrics.result(tyres.speed_m_s)


def flat_metrics(metrics: dict) -> dict:
    """compute_metrics' nested result as flat columns: corners.FL.peak_deflection_m, ... (sweep rows,
    campaign expectations)."""
    return {key: None if value is None else float(value) for key, value in flatten(metrics).items()}
