"""Plant parameters: one human-editable TOML file, validated on load.

The shipped file (``data/parameters.toml``) holds Table 1 of the paper. A user passes their
own with ``--params``; every value is checked (present, numeric, finite, positive), a bad one
is reported by its key, and an unknown section or key is refused with the closest valid one,
so a typo never turns into a silently wrong car. Dotted overrides ("body.mass_kg") for
campaigns and sweeps go through the same checks.
"""

from __future__ import annotations

import difflib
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

DEFAULT_PARAMETERS = resources.files("mr_hil.plant") / "data" / "parameters.toml"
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
        """Lateral lever of each corner's body point (+ right of the COG, docs/design.md §2)."""
        return np.array([-self.c_m, self.d_m, -self.c_m, self.d_m])

    def static_tyre_load_n(self) -> np.ndarray:
        """Static tyre loads from the mass distribution (docs/design.md §6), wheel mass included."""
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


POSITIVE, NONNEGATIVE, PER_CORNER = "positive", "zero or positive", "per corner"

# Every key a parameter file may hold: section -> key -> what it must be. Anything else is an
# error (a typo must never give a different car without a word).
SCHEMA: dict[str, dict[str, str]] = {
    "body": {"mass_kg": POSITIVE, "pitch_inertia_kg_m2": POSITIVE, "roll_inertia_kg_m2": POSITIVE},
    "geometry": {"a_m": POSITIVE, "b_m": POSITIVE, "c_m": POSITIVE, "d_m": POSITIVE},
    "corners": {"wheel_mass_kg": PER_CORNER, "tyre_stiffness_n_per_m": PER_CORNER,
                "spring_stiffness_n_per_m": PER_CORNER, "passive_damping_n_s_per_m": PER_CORNER},
    "lugre": {"sigma_a_n_per_m": NONNEGATIVE, "sigma_0_n_per_m_v": NONNEGATIVE, "sigma_1_n_s_per_m": NONNEGATIVE,
              "sigma_2_n_s_per_m": NONNEGATIVE, "sigma_b_n_s_per_m_v": POSITIVE, "a0_per_m": POSITIVE,
              "voltage_max_v": POSITIVE},
    "vehicle": {"speed_kmh": POSITIVE, "gravity_m_per_s2": POSITIVE},
}
DEFAULTS = {("vehicle", "speed_kmh"): 10.0, ("vehicle", "gravity_m_per_s2"): 9.81}  # optional keys
OPTIONAL_SECTIONS = {s for s, _ in DEFAULTS}
DOTTED = tuple(f"{s}.{k}" for s, keys in SCHEMA.items() for k in keys)


def _closest(name: str, candidates) -> str | None:
    match = difflib.get_close_matches(name, list(candidates), n=1, cutoff=0.6)
    return match[0] if match else None


def _near_dotted(name: str) -> str | None:
    """The valid "section.key" closest to `name`; for a known key in the wrong section, that key."""
    key = name.rpartition(".")[2]
    same_key = [d for d in DOTTED if d.endswith("." + key)]
    return same_key[0] if len(same_key) == 1 else _closest(name, DOTTED)


def _file_tables(data: dict, where: str) -> dict:
    """The file's sections, every section and key known (else the error names the closest)."""
    for section, table in data.items():
        if not isinstance(table, dict):
            near = _near_dotted(section)
            hint = "; did you mean [{}] {}?".format(*near.split(".")) if near else ""
            raise ParameterError(f"{where}: {section}: unknown key outside any section{hint}")
        if section not in SCHEMA:
            near = _closest(section, SCHEMA)
            hint = f"did you mean [{near}]?" if near else "allowed: " + ", ".join(f"[{s}]" for s in SCHEMA)
            raise ParameterError(f"{where}: [{section}]: unknown section; {hint}")
        for key in table:
            if key not in SCHEMA[section]:
                near = _near_dotted(f"{section}.{key}")
                hint = "did you mean [{}] {}?".format(*near.split(".")) if near else \
                    "allowed: " + ", ".join(SCHEMA[section])
                raise ParameterError(f"{where}: [{section}] {key}: unknown key; {hint}")
    return data


def _override_tables(overrides) -> dict:
    """Dotted "section.key" overrides as tables, every name known (else the error names the closest)."""
    tables: dict = {}
    for name, value in dict(overrides or {}).items():
        section, _, key = str(name).partition(".")
        if section not in SCHEMA or key not in SCHEMA[section]:
            near = _near_dotted(str(name))
            hint = f"did you mean '{near}'?" if near else "allowed: " + ", ".join(DOTTED)
            raise ParameterError(f"parameter override '{name}': unknown key; {hint}")
        tables.setdefault(section, {})[key] = list(value) if isinstance(value, (tuple, np.ndarray)) else value
    return tables


def _checked(value, kind: str, label: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ParameterError(f"{label} = {value!r} is not a number")
    if not math.isfinite(value):
        raise ParameterError(f"{label} = {value!r} is not finite")
    if value < 0 or (value == 0 and kind == POSITIVE):
        raise ParameterError(f"{label} = {value!r} must be {kind}")
    return float(value)


def _values(data: dict, where: str, overrides) -> dict:
    """(section, key) -> validated value, from the file with the overrides applied."""
    file_tables = _file_tables(data, where)
    over = _override_tables(overrides)
    out = {}
    for section, keys in SCHEMA.items():
        if section not in OPTIONAL_SECTIONS and section not in file_tables and section not in over:
            raise ParameterError(f"{where}: missing section [{section}]")
        for key, kind in keys.items():
            if key in over.get(section, {}):
                value, label = over[section][key], f"parameter override '{section}.{key}'"
            elif key in file_tables.get(section, {}):
                value, label = file_tables[section][key], f"{where}: [{section}] {key}"
            elif (section, key) in DEFAULTS:
                out[section, key] = DEFAULTS[section, key]
                continue
            else:
                raise ParameterError(f"{where}: missing [{section}] {key}")
            if kind == PER_CORNER:
                if not isinstance(value, list) or len(value) != 4:
                    raise ParameterError(f"{label} must be a list of 4 numbers ({', '.join(CORNERS)})")
                out[section, key] = np.array([_checked(v, POSITIVE, f"{label}[{i}]") for i, v in enumerate(value)])
            else:
                out[section, key] = _checked(value, kind, label)
    return out


def load_parameters(path: str | Path | None = None, overrides: dict | None = None) -> CarParameters:
    """Load and validate a parameter file (default: the shipped Table 1 file).

    `overrides` maps dotted "section.key" names of the file to values, e.g.
    {"body.mass_kg": 1300.0, "corners.wheel_mass_kg": [30, 30, 30, 30]}; they are checked like
    the file's own values (unknown names are refused with the closest valid one).
    """
    source = DEFAULT_PARAMETERS if path is None else Path(path)
    where = str(path) if path is not None else "parameters.toml (shipped)"
    try:
        data = tomllib.loads(source.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ParameterError(f"{where}: no such parameter file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ParameterError(f"{where}: not valid TOML: {exc}") from None
    v = _values(data, where, overrides)
    lugre = LuGre(
        sigma_a=v["lugre", "sigma_a_n_per_m"], sigma_0=v["lugre", "sigma_0_n_per_m_v"],
        sigma_1=v["lugre", "sigma_1_n_s_per_m"], sigma_2=v["lugre", "sigma_2_n_s_per_m"],
        sigma_b=v["lugre", "sigma_b_n_s_per_m_v"], a0=v["lugre", "a0_per_m"], voltage_max_v=v["lugre", "voltage_max_v"],
    )
    return CarParameters(
        body_mass_kg=v["body", "mass_kg"],
        pitch_inertia_kg_m2=v["body", "pitch_inertia_kg_m2"],
        roll_inertia_kg_m2=v["body", "roll_inertia_kg_m2"],
        a_m=v["geometry", "a_m"], b_m=v["geometry", "b_m"], c_m=v["geometry", "c_m"], d_m=v["geometry", "d_m"],
        wheel_mass_kg=v["corners", "wheel_mass_kg"],
        tyre_stiffness_n_per_m=v["corners", "tyre_stiffness_n_per_m"],
        spring_stiffness_n_per_m=v["corners", "spring_stiffness_n_per_m"],
        passive_damping_n_s_per_m=v["corners", "passive_damping_n_s_per_m"],
        lugre=lugre,
        speed_kmh=v["vehicle", "speed_kmh"],
        gravity_m_per_s2=v["vehicle", "gravity_m_per_s2"],
        source=where + (f" with overrides {dict(overrides)}" if overrides else ""),
    )
