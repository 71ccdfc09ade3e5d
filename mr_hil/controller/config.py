"""The ECU's calibration file (gains, limits, damper model), validated on load.

Every value is checked (present, a finite number, in range) and reported by its key; an unknown
section or key is refused with the closest valid one. Dotted overrides ("pid.p_v_per_m") for
campaigns and sweeps go through the same checks.
"""

from __future__ import annotations

from dataclasses import dataclass, field, make_dataclass, replace
from importlib import resources
from pathlib import Path

from mr_hil.settings import flatten, read_toml
from mr_hil.settings.kinds import Choice, Number
from mr_hil.settings.schema import Key, Sections

DEFAULT_CALIBRATION = resources.files("mr_hil.controller") / "data" / "controller.toml"
VOLTAGE_MAPS = ("abs", "one-sided")


class CalibrationError(ValueError):
    """A calibration file that cannot configure the ECU (message names file and key)."""


# The ECU's own model of the MR damper (LuGre, paper eqs. 12-13), for the force-demand laws' inverse map.
DamperModel = make_dataclass("DamperModel", [(name, float) for name in ("sigma_a", "sigma_0", "sigma_1", "sigma_2",
                                                                         "sigma_b", "a0")], frozen=True)


@dataclass(frozen=True)
class Calibration:
    voltage_max_v: float
    failsafe_voltage_v: float
    damper: DamperModel
    passive_mr_voltage_v: float
    pid_p: float
    pid_i: float
    pid_d: float
    pid_voltage_map: str
    fuzzy_ke: float
    fuzzy_kde: float
    fuzzy_kf: float
    fuzzy_voltage_map: str
    c_sky: float
    c_ground: float
    sh_add_alpha_rad_s: float
    source: str = "<defaults>"
    extra: dict = field(default_factory=dict)  # sections of plug-in laws: section -> key -> value

    def replace(self, **changes) -> "Calibration":
        return replace(self, **changes)

    def section(self, name: str) -> dict:
        """A plug-in law's own section (its declared keys, file values over the law's defaults)."""
        return dict(self.extra.get(name, {}))


_NUMBER_WORDS = dict(not_number="{label} = {value!r} is not a finite number",
                     not_finite="{label} = {value!r} is not a finite number")
NONNEGATIVE = Key(Number(0.0, what=">= 0", **_NUMBER_WORDS))
POSITIVE = Key(Number(0.0, strict=True, what="> 0", **_NUMBER_WORDS))
VOLTAGE_MAP = Key(Choice(VOLTAGE_MAPS), "abs")  # optional
LAW_NUMBER = Number(**_NUMBER_WORDS)  # a plug-in law's own key: any finite number (it may be negative)

# Every key a calibration file may hold: section -> key -> what it must be. Anything else is an
# error naming the closest valid key (a typo must never calibrate a different ECU silently).
SCHEMA = {
    "limits": {"voltage_max_v": POSITIVE, "failsafe_voltage_v": NONNEGATIVE},
    "damper_model": {"sigma_a_n_per_m": NONNEGATIVE, "sigma_0_n_per_m_v": NONNEGATIVE,
                     "sigma_1_n_s_per_m": NONNEGATIVE, "sigma_2_n_s_per_m": NONNEGATIVE,
                     "sigma_b_n_s_per_m_v": POSITIVE, "a0_per_m": POSITIVE},
    "passive_mr": {"voltage_v": NONNEGATIVE},
    "pid": {"p_v_per_m": NONNEGATIVE, "i_v_per_m_s": NONNEGATIVE, "d_v_s_per_m": NONNEGATIVE,
            "voltage_map": VOLTAGE_MAP},
    "fuzzy": {"ke_per_m": POSITIVE, "kde_s_per_m": POSITIVE, "kf_v": POSITIVE, "voltage_map": VOLTAGE_MAP},
    "skyhook": {"c_sky_n_s_per_m": NONNEGATIVE},
    "groundhook": {"c_ground_n_s_per_m": NONNEGATIVE},
    "sh_add": {"alpha_rad_s": POSITIVE},
}
CALIBRATION = Sections(SCHEMA, overrides_of="calibration")
# Calibration's fields: which key of the file each one holds
CALIBRATION_KEYS = {
    "voltage_max_v": "limits.voltage_max_v", "failsafe_voltage_v": "limits.failsafe_voltage_v",
    "passive_mr_voltage_v": "passive_mr.voltage_v",
    "pid_p": "pid.p_v_per_m", "pid_i": "pid.i_v_per_m_s", "pid_d": "pid.d_v_s_per_m",
    "pid_voltage_map": "pid.voltage_map",
    "fuzzy_ke": "fuzzy.ke_per_m", "fuzzy_kde": "fuzzy.kde_s_per_m", "fuzzy_kf": "fuzzy.kf_v",
    "fuzzy_voltage_map": "fuzzy.voltage_map",
    "c_sky": "skyhook.c_sky_n_s_per_m", "c_ground": "groundhook.c_ground_n_s_per_m",
    "sh_add_alpha_rad_s": "sh_add.alpha_rad_s",
}
DAMPER_KEYS = {"sigma_a": "sigma_a_n_per_m", "sigma_0": "sigma_0_n_per_m_v", "sigma_1": "sigma_1_n_s_per_m",
               "sigma_2": "sigma_2_n_s_per_m", "sigma_b": "sigma_b_n_s_per_m_v", "a0": "a0_per_m"}  # [damper_model]


def with_key(cal: Calibration, key: str, value) -> Calibration:
    """`cal` with one key of the file changed ("pid.p_v_per_m", "pid.voltage_map"), unchecked: the
    caller checked it (XCP against its A2L limits). KeyError for a key that is no Calibration field."""
    field = {dotted: name for name, dotted in CALIBRATION_KEYS.items()}[key]
    return cal.replace(**{field: value})


def load_calibration(path: str | Path | None = None, overrides: dict | None = None,
                     extra: dict | None = None) -> Calibration:
    """Load and validate a calibration file (default: the shipped one).

    `overrides` maps dotted "section.key" names of the file to values, e.g. {"pid.p_v_per_m": 50.0};
    they are checked like the file's own values (unknown names are refused with the closest).
    `extra` declares the sections of plug-in laws: {section: {key: default}}; those keys are
    then allowed in the file and the overrides (Calibration.section(name) has their values).
    """
    where = "controller.toml (shipped)" if path is None else str(path)
    data = read_toml(DEFAULT_CALIBRATION if path is None else Path(path), where, CalibrationError, "calibration file")
    laws = {s: {k: Key(LAW_NUMBER, d) for k, d in keys.items()} for s, keys in (extra or {}).items()}
    v = CALIBRATION.with_sections(laws).read(data, where, overrides, CalibrationError)
    flat = flatten(v)
    cal = Calibration(
        damper=DamperModel(**{name: flat[f"damper_model.{key}"] for name, key in DAMPER_KEYS.items()}),
        **{name: flat[dotted] for name, dotted in CALIBRATION_KEYS.items()},
        source=where + (f" with overrides {dict(overrides)}" if overrides else ""),
        extra={section: v[section] for section in laws},
    )
    for label, value in (("[limits] failsafe_voltage_v", cal.failsafe_voltage_v),
                         ("[passive_mr] voltage_v", cal.passive_mr_voltage_v)):
        if value > cal.voltage_max_v:
            raise CalibrationError(f"{cal.source}: {label} = {value} exceeds voltage_max_v = {cal.voltage_max_v}")
    return cal
