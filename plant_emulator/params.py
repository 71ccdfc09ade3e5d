"""Plant parameters: one human-editable TOML file, validated on load.

The shipped file (``data/parameters.toml``) holds Table 1 of the paper. A user passes their
own with ``--params``; every value is checked (present, numeric, finite, positive) and a bad
one is reported by its key, so a typo never turns into a silently wrong car.
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass, field, fields
from importlib import resources
from pathlib import Path

import numpy as np

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib

DEFAULT_PARAMETERS = resources.files("plant_emulator") / "data" / "parameters.toml"
CORNERS = ("FL", "FR", "RL", "RR")


class ParameterError(ValueError):
    """A parameter file that cannot describe a car (message names file and key)."""


@dataclass(frozen=True)
class LuGre:
    """MR damper coefficients, paper eqs. (12)-(13)."""

    sigma_a: float
    sigma_0: float
    sigma_1: float
    sigma_2: float
    sigma_b: float
    a0: float
    voltage_max_v: float

    def yield_force_n(self, voltage_v):
        """Steady-sliding yield force (sigma_a + sigma_0 v) / a0."""
        return (self.sigma_a + self.sigma_0 * np.asarray(voltage_v)) / self.a0

    def viscous_n_s_per_m(self, voltage_v):
        """Steady-sliding viscous slope sigma_2 + sigma_b v."""
        return self.sigma_2 + self.sigma_b * np.asarray(voltage_v)

    def voltage_for_viscous(self, c_n_s_per_m: float) -> float:
        """Voltage whose viscous slope equals c (the passive-equal voltage)."""
        return (c_n_s_per_m - self.sigma_2) / self.sigma_b


@dataclass(frozen=True)
class CarParameters:
    body_mass_kg: float
    pitch_inertia_kg_m2: float
    roll_inertia_kg_m2: float
    a_m: float
    b_m: float
    c_m: float
    d_m: float
    wheel_mass_kg: np.ndarray = field(repr=False)
    tyre_stiffness_n_per_m: np.ndarray = field(repr=False)
    spring_stiffness_n_per_m: np.ndarray = field(repr=False)
    passive_damping_n_s_per_m: np.ndarray = field(repr=False)
    lugre: LuGre = field(repr=False)
    speed_kmh: float = 10.0
    gravity_m_per_s2: float = 9.81
    source: str = "<defaults>"

    @property
    def wheelbase_m(self) -> float:
        return self.a_m + self.b_m

    @property
    def pitch_lever_m(self) -> np.ndarray:
        """Longitudinal lever of each corner's body point (+ ahead of the COG)."""
        return np.array([self.a_m, self.a_m, -self.b_m, -self.b_m])

    @property
    def roll_lever_m(self) -> np.ndarray:
        """Lateral lever of each corner's body point (+ right of the COG, SPEC 2)."""
        return np.array([-self.c_m, self.d_m, -self.c_m, self.d_m])

    def static_tyre_load_n(self) -> np.ndarray:
        """Static tyre loads from the mass distribution (SPEC 7), wheel mass included."""
        front = self.b_m / self.wheelbase_m
        left = self.d_m / (self.c_m + self.d_m)
        share = np.array([front * left, front * (1 - left), (1 - front) * left, (1 - front) * (1 - left)])
        return (self.body_mass_kg * share + self.wheel_mass_kg) * self.gravity_m_per_s2

    def passive_equal_voltage_v(self) -> float:
        """Voltage whose LuGre viscous slope equals the mean passive damping (about 0.76 V)."""
        return self.lugre.voltage_for_viscous(float(np.mean(self.passive_damping_n_s_per_m)))

    def replace(self, **changes) -> "CarParameters":
        values = {f.name: getattr(self, f.name) for f in fields(self)}
        values.update(changes)
        return CarParameters(**values)


def _number(table: dict, section: str, key: str, where: str, *, allow_zero: bool = False) -> float:
    if key not in table:
        raise ParameterError(f"{where}: missing [{section}] {key}")
    value = table[key]
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ParameterError(f"{where}: [{section}] {key} = {value!r} is not a number")
    if not math.isfinite(value):
        raise ParameterError(f"{where}: [{section}] {key} = {value!r} is not finite")
    if value < 0 or (value == 0 and not allow_zero):
        allowed = "zero or positive" if allow_zero else "positive"
        raise ParameterError(f"{where}: [{section}] {key} = {value!r} must be {allowed}")
    return float(value)


def _corner_list(table: dict, section: str, key: str, where: str) -> np.ndarray:
    if key not in table:
        raise ParameterError(f"{where}: missing [{section}] {key}")
    value = table[key]
    if not isinstance(value, list) or len(value) != 4:
        raise ParameterError(f"{where}: [{section}] {key} must be a list of 4 numbers ({', '.join(CORNERS)})")
    items = {f"{key}[{i}]": v for i, v in enumerate(value)}
    return np.array([_number(items, section, k, where) for k in items])


def _section(data: dict, name: str, where: str) -> dict:
    table = data.get(name)
    if not isinstance(table, dict):
        raise ParameterError(f"{where}: missing section [{name}]")
    return table


def load_parameters(path: str | Path | None = None) -> CarParameters:
    """Load and validate a parameter file (default: the shipped Table 1 file)."""
    source = DEFAULT_PARAMETERS if path is None else Path(path)
    where = str(path) if path is not None else "parameters.toml (shipped)"
    try:
        data = tomllib.loads(source.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ParameterError(f"{where}: no such parameter file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ParameterError(f"{where}: not valid TOML: {exc}") from None

    body = _section(data, "body", where)
    geo = _section(data, "geometry", where)
    corners = _section(data, "corners", where)
    lug = _section(data, "lugre", where)
    vehicle = data.get("vehicle", {})
    num = lambda t, s, k, **kw: _number(t, s, k, where, **kw)  # noqa: E731
    lugre = LuGre(
        sigma_a=num(lug, "lugre", "sigma_a_n_per_m", allow_zero=True),
        sigma_0=num(lug, "lugre", "sigma_0_n_per_m_v", allow_zero=True),
        sigma_1=num(lug, "lugre", "sigma_1_n_s_per_m", allow_zero=True),
        sigma_2=num(lug, "lugre", "sigma_2_n_s_per_m", allow_zero=True),
        sigma_b=num(lug, "lugre", "sigma_b_n_s_per_m_v"),
        a0=num(lug, "lugre", "a0_per_m"),
        voltage_max_v=num(lug, "lugre", "voltage_max_v"),
    )
    return CarParameters(
        body_mass_kg=num(body, "body", "mass_kg"),
        pitch_inertia_kg_m2=num(body, "body", "pitch_inertia_kg_m2"),
        roll_inertia_kg_m2=num(body, "body", "roll_inertia_kg_m2"),
        a_m=num(geo, "geometry", "a_m"),
        b_m=num(geo, "geometry", "b_m"),
        c_m=num(geo, "geometry", "c_m"),
        d_m=num(geo, "geometry", "d_m"),
        wheel_mass_kg=_corner_list(corners, "corners", "wheel_mass_kg", where),
        tyre_stiffness_n_per_m=_corner_list(corners, "corners", "tyre_stiffness_n_per_m", where),
        spring_stiffness_n_per_m=_corner_list(corners, "corners", "spring_stiffness_n_per_m", where),
        passive_damping_n_s_per_m=_corner_list(corners, "corners", "passive_damping_n_s_per_m", where),
        lugre=lugre,
        speed_kmh=num(vehicle, "vehicle", "speed_kmh") if "speed_kmh" in vehicle else 10.0,
        gravity_m_per_s2=num(vehicle, "vehicle", "gravity_m_per_s2") if "gravity_m_per_s2" in vehicle else 9.81,
        source=where,
    )
