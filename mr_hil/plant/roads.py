"""Road inputs (docs/design.md §3): track profiles along the road and the four corners' heights in time.

A road is a pair of track profiles, left and right, as functions of distance. The car drives
at constant speed; the front wheels are at distance V·t, the rear wheels (a + b) behind.
Corners 1 and 3 (left) see the left track, corners 2 and 4 (right) the right track.
"""

from __future__ import annotations

import csv
import math
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ISO_CLASSES = "ABCDEFGH"
ISO_N0 = 0.1  # cycles/m, ISO 8608 reference spatial frequency
ISO_BAND = (0.011, 2.83)  # cycles/m, the synthesis band
ISO_COMPONENTS = 1000
ISO_FADE_IN_M = 2.0  # random roads start flat and fade in, so the car starts at rest
ISO_SPACING_M = 0.01  # grid of the synthesized tracks
BLOCK = 1 << 14  # points per chirp-z block (iso8608_profile)
THREADS_FROM_BLOCKS = 4  # a road of this many blocks (650 m) is built on two threads
BUILTIN_ROADS = ("bump1", "bump2", "step", "sine", *(f"iso8608-{c}" for c in ISO_CLASSES))
CSV_HEADER = ["distance_m", "left_m", "right_m"]


class RoadError(ValueError):
    """A road that cannot be built (unknown name, bad file: message says where and why)."""


def iso8608_gd0(road_class: str) -> float:
    """Geometric-mean displacement PSD Gd(n0) of an ISO 8608 class, m^3."""
    k = ISO_CLASSES.index(road_class.upper())
    return 16e-6 * 4.0**k


@dataclass(frozen=True)
class Road:
    """Tabulated left/right track heights along the road, linearly interpolated."""

    name: str
    distance_m: np.ndarray
    left_m: np.ndarray
    right_m: np.ndarray
    default_duration_s: float
    feature_end_m: float | None = None  # where the last bump/step ends (for settling time)
    description: str = ""
    in_phase: bool = False  # all four wheels see the same input at once (sine-dwell tests)

    def tracks(self, distance_m):
        """(left, right) heights at the given distances; flat before the start, held after."""
        x = np.asarray(distance_m, dtype=float)
        return np.interp(x, self.distance_m, self.left_m), np.interp(x, self.distance_m, self.right_m)

    def corner_heights(self, t_s, speed_mps: float, wheelbase_m: float) -> np.ndarray:
        """Road height under each corner (FL, FR, RL, RR) at times t_s: shape (..., 4)."""
        front = speed_mps * np.asarray(t_s, dtype=float)
        lf, rf = self.tracks(front)
        lr, rr = (lf, rf) if self.in_phase else self.tracks(front - wheelbase_m)
        return np.stack([lf, rf, lr, rr], axis=-1)

    def rear_exit_time_s(self, speed_mps: float, wheelbase_m: float) -> float | None:
        """When the rear axle leaves the last feature (the settling-time reference)."""
        if self.feature_end_m is None:
            return None
        return (self.feature_end_m + wheelbase_m) / speed_mps


def _grid(length_m: float, spacing_m: float) -> np.ndarray:
    return np.arange(-spacing_m, length_m + 2 * spacing_m, spacing_m)


def bump_profile(x, start_m=1.0, length_m=1.0, height_m=0.10):
    """One 1 - cos bump: zero outside [start, start + length]."""
    x = np.asarray(x, dtype=float)
    inside = (x >= start_m) & (x <= start_m + length_m)
    return np.where(inside, 0.5 * height_m * (1 - np.cos(2 * np.pi * (x - start_m) / length_m)), 0.0)


def step_profile(x, start_m=1.0, rise_m=0.05, height_m=0.10):
    """A step smoothed by a half cosine over rise_m, so the input stays differentiable."""
    x = np.asarray(x, dtype=float)
    u = np.clip((x - start_m) / rise_m, 0.0, 1.0)
    return height_m * 0.5 * (1 - np.cos(np.pi * u))


def iso8608_components(road_class: str, seed: int | None, n_components: int = ISO_COMPONENTS):
    """Spatial frequencies n_i (cycles/m), amplitudes sqrt(2 Gd(n_i) dn) and the two tracks' phases."""
    gd0 = iso8608_gd0(road_class)
    lo, hi = ISO_BAND
    dn = (hi - lo) / n_components
    n = lo + (np.arange(n_components) + 0.5) * dn
    amp = np.sqrt(2 * gd0 * (n / ISO_N0) ** -2 * dn)
    phases = np.random.default_rng(seed).uniform(0, 2 * np.pi, size=(2, n_components))
    return n, amp, phases


def iso8608_profile(x0: float, dx: float, count: int, road_class: str, seed: int | None,
                    n_components: int = ISO_COMPONENTS):
    """Left and right ISO 8608 tracks at x0 + j dx (j < count): a sum of cosines with independent
    random phases, Gd(n) = Gd(n0) (n / n0)^-2 over ISO_BAND.

    The frequencies are equally spaced, so on an equally spaced grid the sum is a chirp-z
    transform (Bluestein: i j = (i^2 + j^2 - (j - i)^2) / 2, a convolution done by FFT): O(L log L)
    instead of components x points cosines (seconds for a long road). Blocks of BLOCK points keep
    the chirp angles small, so it agrees with the direct sum to about 1e-12 of the amplitude.
    """
    n, amp, phases = iso8608_components(road_class, seed, n_components)
    dn = n[1] - n[0] if n_components > 1 else 1.0
    out = np.empty((2, count))
    k = np.arange(n_components)
    alpha = dn * dx
    size = 1 << int(np.ceil(np.log2(BLOCK + n_components - 1)))
    lag = np.concatenate([np.arange(BLOCK), np.arange(-(n_components - 1), 0)])  # v's indices j - i
    v = np.zeros(size, dtype=complex)
    v[lag] = np.exp(-1j * np.pi * alpha * lag**2)  # the negative lags wrap to v's end
    v_hat = np.fft.fft(v)
    j = np.arange(BLOCK)
    chirp_k = np.exp(1j * np.pi * alpha * k**2)  # a factor that depends on neither block nor track, once

    def blocks(starts):
        u = np.zeros(size, dtype=complex)  # beyond n_components it stays zero
        for start in starts:
            m = min(BLOCK, count - start)
            xb = x0 + start * dx
            carrier = np.exp(2j * np.pi * n[0] * (xb + j[:m] * dx))
            for track in range(2):
                b = amp * np.exp(1j * (phases[track] + 2 * np.pi * k * dn * xb))
                u[:n_components] = b * chirp_k
                # (this chirp computed once for all blocks is not the same to the last bit: numpy multiplies
                # into a temporary of 256 KiB or more, operands swapped, and its complex product is not
                # commutative to the last bit; so it stays here)
                inner = np.fft.ifft(np.fft.fft(u) * v_hat)[:m] * np.exp(1j * np.pi * alpha * j[:m] ** 2)
                out[track, start : start + m] = np.real(carrier * inner)

    starts = range(0, count, BLOCK)
    if len(starts) < THREADS_FROM_BLOCKS:
        blocks(starts)
    else:  # a long road: half the blocks on another thread (numpy's FFT and ufuncs release the GIL)
        with ThreadPoolExecutor(1) as pool:
            other = pool.submit(blocks, starts[1::2])
            blocks(starts[0::2])
            other.result()
    return out[0], out[1]


def iso8608_direct(x, road_class: str, seed: int | None, n_components: int = ISO_COMPONENTS):
    """The same tracks at any points x by the plain sum of cosines (the check of iso8608_profile)."""
    n, amp, phases = iso8608_components(road_class, seed, n_components)
    arg = 2 * np.pi * np.outer(np.asarray(x, dtype=float), n)
    return np.cos(arg + phases[0]) @ amp, np.cos(arg + phases[1]) @ amp


def is_random_road(name: str) -> bool:
    """Roads whose profile depends on the seed (the ISO 8608 classes)."""
    lower = name.strip().lower()
    return len(lower) == 9 and lower.startswith("iso8608-") and lower[-1].upper() in ISO_CLASSES


def _fade_in(x):
    return 0.5 * (1 - np.cos(np.pi * np.clip(np.asarray(x) / ISO_FADE_IN_M, 0.0, 1.0)))


def make_road(
    name: str,
    *,
    speed_kmh: float = 10.0,
    duration_s: float | None = None,
    seed: int | None = None,
    sine_amplitude_m: float = 0.01,
    sine_frequency_hz: float = 1.0,
    wheelbase_m: float = 2.6,
) -> Road:
    """Build a named road (see BUILTIN_ROADS) or load a CSV file given by its path."""
    speed = speed_kmh / 3.6
    if not (math.isfinite(speed) and speed > 0):
        raise RoadError(f"speed must be a positive number of km/h, got {speed_kmh!r}")
    key = name.strip()
    lower = key.lower()
    if lower in ("bump1", "bump2", "step"):
        length = speed * (duration_s or 5.0) + wheelbase_m + 1.0
        x = _grid(max(length, 4.0), 0.002)
        profile = step_profile(x) if lower == "step" else bump_profile(x)
        right = np.zeros_like(x) if lower == "bump2" else profile
        desc = {
            "bump1": "0.10 m 1-cos bump, 1.0 m long, both tracks, at 1.0 m",
            "bump2": "0.10 m 1-cos bump, 1.0 m long, left track only, at 1.0 m",
            "step": "0.10 m step at 1.0 m, half-cosine over 0.05 m",
        }[lower]
        end = 1.05 if lower == "step" else 2.0
        return Road(lower, x, profile, right, 5.0, feature_end_m=end, description=desc)
    if lower == "sine":
        for label, value in (("sine amplitude", sine_amplitude_m), ("sine frequency", sine_frequency_hz)):
            if not (math.isfinite(value) and value > 0):
                raise RoadError(f"{label} must be a positive number, got {value!r}")
        duration = duration_s or 10.0
        wavelength = speed / sine_frequency_hz
        x = _grid(speed * duration + wheelbase_m + 1.0, min(0.01, wavelength / 200))
        h = np.where(x >= 0, sine_amplitude_m * np.sin(2 * np.pi * x / wavelength), 0.0)
        desc = f"sine {sine_amplitude_m} m at {sine_frequency_hz} Hz ({wavelength:.3g} m wavelength)"
        return Road("sine", x, h, h.copy(), 10.0, description=desc)
    if is_random_road(lower):
        cls = lower[-1].upper()
        duration = duration_s or 10.0
        x = _grid(speed * duration + wheelbase_m + 1.0, ISO_SPACING_M)
        left, right = iso8608_profile(x[0], ISO_SPACING_M, len(x), cls, seed)
        ramp = int(np.searchsorted(x, ISO_FADE_IN_M))  # beyond the fade-in its factor is 1.0 exactly
        fade = _fade_in(x[:ramp])
        left[:ramp] *= fade
        right[:ramp] *= fade
        desc = f"ISO 8608 class {cls}, Gd(n0) = {iso8608_gd0(cls) * 1e6:g}e-6 m^3, seed {seed}"
        return Road(f"iso8608-{cls}", x, left, right, 10.0, description=desc)
    path = Path(key)
    if path.suffix.lower() == ".csv" or path.exists():
        return load_road_csv(path, speed_kmh=speed_kmh, wheelbase_m=wheelbase_m)
    raise RoadError(f"unknown road {name!r}; allowed: {', '.join(BUILTIN_ROADS)}, or a CSV file path")


def load_road_csv(path: str | Path, *, speed_kmh: float = 10.0, wheelbase_m: float = 2.6) -> Road:
    """Read a road file: header distance_m,left_m,right_m; distance strictly increasing."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise RoadError(f"{path}: no such road file") from None
    except (UnicodeDecodeError, OSError) as exc:
        raise RoadError(f"{path}: cannot read road file: {exc}") from None
    rows = csv.reader(text.splitlines())
    header = next(rows, None)
    if header is None or [h.strip() for h in header] != CSV_HEADER:
        raise RoadError(f"{path}:1: header must be {','.join(CSV_HEADER)}, got {','.join(header or [])!r}")
    data = []
    for line_no, row in enumerate(rows, start=2):
        if not row or all(not c.strip() for c in row):
            continue
        if len(row) != 3:
            raise RoadError(f"{path}:{line_no}: expected 3 values (distance_m,left_m,right_m), got {len(row)}")
        try:
            values = [float(c) for c in row]
        except ValueError:
            raise RoadError(f"{path}:{line_no}: not a number in {','.join(row)!r}") from None
        if not all(math.isfinite(v) for v in values):
            raise RoadError(f"{path}:{line_no}: NaN or infinite value in {','.join(row)!r}")
        if data and values[0] <= data[-1][0]:
            raise RoadError(f"{path}:{line_no}: distance {values[0]} is not greater than {data[-1][0]} (must increase)")
        data.append(values)
    if len(data) < 2:
        raise RoadError(f"{path}: needs at least 2 data rows, found {len(data)}")
    arr = np.array(data)
    speed = speed_kmh / 3.6
    duration = max(1.0, (arr[-1, 0] + wheelbase_m) / speed)
    return Road(path.stem, arr[:, 0], arr[:, 1], arr[:, 2], duration, description=f"file {path}")
