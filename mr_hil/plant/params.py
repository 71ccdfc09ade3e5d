"""Plant parameters: one human-editable TOML file, validated on load.

The shipped file (``data/parameters.toml``) holds Table 1 of the paper. A user passes their
own with ``--params``; every value is checked (present, numeric, finite, positive), a bad one
is reported by its key, and an unknown section or key is refused with the closest valid one,
so a typo never turns into a silently wrong car. Dotted overrides ("body.mass_kg") for
campaigns and sweeps go through the same checks.

[tyre] model chooses the tyre law (docs/guide/tyre.md): "unilateral" (the default: the contact
force static + k_t (z_r - x_w) never falls below zero, the wheel can leave the road) or "linear"
(the paper's spring, which can pull the wheel down).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from functools import cached_property
from importlib import resources
from pathlib import Path

import numpy as np

from mr_hil.settings import read_toml
from mr_hil.settings.kinds import Choice, Number, PerCorner
from mr_hil.settings.schema import Key, Sections

DEFAULT_PARAMETERS = resources.files("mr_hil.plant") / "data" / "parameters.toml"
TYRE_MODELS = ("unilateral", "linear")  # the first is the default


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
    tyre_model: str = TYRE_MODELS[0]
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

    @property
    def unilateral_tyre(self) -> bool:
        return self.tyre_model == "unilateral"

    def static_tyre_load_n(self) -> np.ndarray:
        """Static tyre loads (N, FL FR RL RR) from the car's own statics (docs/design.md §2):
        K q_s = gravity for the deflections q_s under the weights, the loads -k_t x_s.

        Four springs under a rigid body are one support too many for the lever rule: the product
        split front b/(a+b) × left d/(c+d) balances forces and moments but twists the body, and
        differs from these loads by 69 N a corner on Table 1. These are the loads at which the
        model's equilibrium (q = 0) sits, so the unilateral tyre lifts off exactly where its
        contact force reaches zero.
        """
        return self._statics.copy()

    @cached_property
    def _statics(self) -> np.ndarray:
        """static_tyre_load_n, solved once per car (every scenario vector needs it; 30 us a solve)."""
        levers = np.column_stack([np.ones(4), self.pitch_lever_m, self.roll_lever_m])
        T = np.hstack([-np.eye(4), levers])  # deflections s = T q (model.FullCarModel.T)
        K = T.T @ np.diag(self.spring_stiffness_n_per_m) @ T
        K[:4, :4] += np.diag(self.tyre_stiffness_n_per_m)
        weights = -self.gravity_m_per_s2 * np.concatenate([self.wheel_mass_kg, [self.body_mass_kg, 0.0, 0.0]])
        q_static = np.linalg.solve(K, weights)
        return -self.tyre_stiffness_n_per_m * q_static[:4]

    def tipping(self) -> str | None:
        """Why this car cannot stand on its wheels (a static tyre load not above zero), or None."""
        loads = self.static_tyre_load_n()
        if np.all(loads > 0):
            return None
        i = int(np.argmin(loads))
        return (f"the {('FL', 'FR', 'RL', 'RR')[i]} tyre's static load is {loads[i]:.0f} N: the car does not stand on "
                "its four wheels (its centre of gravity is outside them, or a spring is missing)")

    def passive_equal_voltage_v(self) -> float:
        """Voltage whose LuGre viscous slope equals the mean passive damping (about 0.76 V)."""
        return (float(np.mean(self.passive_damping_n_s_per_m)) - self.lugre.sigma_2) / self.lugre.sigma_b

    def replace(self, **changes) -> "CarParameters":
        return dataclasses.replace(self, **changes)


POSITIVE = Number(0.0, strict=True, what="positive")
NONNEGATIVE = Number(0.0, what="zero or positive")
PER_CORNER = PerCorner(POSITIVE)

# Every key a parameter file may hold: section -> key -> what it must be. Anything else is an
# error (a typo must never give a different car without a word).
SCHEMA = Sections({
    "body": {"mass_kg": Key(POSITIVE), "pitch_inertia_kg_m2": Key(POSITIVE), "roll_inertia_kg_m2": Key(POSITIVE)},
    "geometry": {"a_m": Key(POSITIVE), "b_m": Key(POSITIVE), "c_m": Key(POSITIVE), "d_m": Key(POSITIVE)},
    "corners": {"wheel_mass_kg": Key(PER_CORNER), "tyre_stiffness_n_per_m": Key(PER_CORNER),
                "spring_stiffness_n_per_m": Key(PER_CORNER), "passive_damping_n_s_per_m": Key(PER_CORNER)},
    "lugre": {"sigma_a_n_per_m": Key(NONNEGATIVE), "sigma_0_n_per_m_v": Key(NONNEGATIVE),
              "sigma_1_n_s_per_m": Key(NONNEGATIVE), "sigma_2_n_s_per_m": Key(NONNEGATIVE),
              "sigma_b_n_s_per_m_v": Key(POSITIVE), "a0_per_m": Key(POSITIVE), "voltage_max_v": Key(POSITIVE)},
    "vehicle": {"speed_kmh": Key(POSITIVE, 10.0), "gravity_m_per_s2": Key(POSITIVE, 9.81)},
    "tyre": {"model": Key(Choice(TYRE_MODELS), TYRE_MODELS[0])},
}, overrides_of="parameter")


def load_parameters(path: str | Path | None = None, overrides: dict | None = None) -> CarParameters:
    """Load and validate a parameter file (default: the shipped Table 1 file).

    `overrides` maps dotted "section.key" names of the file to values, e.g.
    {"body.mass_kg": 1300.0, "corners.wheel_mass_kg": [30, 30, 30, 31]}; they are checked like
    the file's own values (unknown names are refused with the closest valid one).
    """
    where = str(path) if path is not None else "parameters.toml (shipped)"
    data = read_toml(DEFAULT_PARAMETERS if path is None else Path(path), where, ParameterError, "parameter file")
    v = SCHEMA.read(data, where, overrides, ParameterError)
    car = _car(v, where, overrides)
    tipping = car.tipping()
    if tipping:
        raise ParameterError(f"{where}: {tipping}")
    return car


def _car(v: dict, where: str, overrides: dict | None) -> CarParameters:
    body, geometry, corners, lugre, vehicle = (v[s] for s in ("body", "geometry", "corners", "lugre", "vehicle"))
    return CarParameters(
        body_mass_kg=body["mass_kg"], pitch_inertia_kg_m2=body["pitch_inertia_kg_m2"],
        roll_inertia_kg_m2=body["roll_inertia_kg_m2"],
        **geometry,  # the [geometry] and [vehicle] keys are the field names
        **{k: np.array(corners[k]) for k in corners},
        lugre=LuGre(sigma_a=lugre["sigma_a_n_per_m"], sigma_0=lugre["sigma_0_n_per_m_v"],
                    sigma_1=lugre["sigma_1_n_s_per_m"], sigma_2=lugre["sigma_2_n_s_per_m"],
                    sigma_b=lugre["sigma_b_n_s_per_m_v"], a0=lugre["a0_per_m"], voltage_max_v=lugre["voltage_max_v"]),
        **vehicle, tyre_model=v["tyre"]["model"],
        source=where + (f" with overrides {dict(overrides)}" if overrides else ""),
    )
