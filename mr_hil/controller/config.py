"""The ECU's calibration file (gains, limits, damper model), validated on load.

Every value is checked (present, a finite number, in range) and reported by its key; an unknown
section or key is refused with the closest valid one. Dotted overrides ("pid.p_v_per_m") for
campaigns and sweeps go through the same checks.
"""

from __future__ import annotations

import difflib
import math
import sys
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib

DEFAULT_CALIBRATION = resources.files("mr_hil.controller") / "data" / "controller.toml"
VOLTAGE_MAPS = ("abs", "one-sided")


class CalibrationError(ValueError):
    """A calibration file that cannot configure the ECU (message names file and key)."""


@dataclass(frozen=True)
class DamperModel:
    sigma_a: float
    sigma_0: float
    sigma_1: float
    sigma_2: float
    sigma_b: float
    a0: float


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


NONNEGATIVE, POSITIVE, VOLTAGE_MAP = ">= 0", "> 0", "voltage map"

# Every key a calibration file may hold: section -> key -> what it must be. Anything else is an
# error naming the closest valid key (a typo must never calibrate a different ECU silently).
SCHEMA: dict[str, dict[str, str]] = {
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
DEFAULT_VOLTAGE_MAP = "abs"  # voltage_map keys are optional
DOTTED = tuple(f"{s}.{k}" for s, keys in SCHEMA.items() for k in keys)


def _closest(name: str, candidates) -> str | None:
    match = difflib.get_close_matches(name, list(candidates), n=1, cutoff=0.6)
    return match[0] if match else None


def _near_dotted(name: str) -> str | None:
    """The valid "section.key" closest to `name`; for a known key in the wrong section, that key."""
    key = name.rpartition(".")[2]
    same_key = [d for d in DOTTED if d.endswith("." + key)]
    return same_key[0] if len(same_key) == 1 else _closest(name, DOTTED)


def _check_file_keys(data: dict, where: str, schema: dict = SCHEMA) -> None:
    for section, table in data.items():
        if not isinstance(table, dict):
            near = _near_dotted(section)
            hint = "; did you mean [{}] {}?".format(*near.split(".")) if near else ""
            raise CalibrationError(f"{where}: {section}: unknown key outside any section{hint}")
        if section not in schema:
            near = _closest(section, schema)
            hint = f"did you mean [{near}]?" if near else "allowed: " + ", ".join(f"[{s}]" for s in schema)
            raise CalibrationError(f"{where}: [{section}]: unknown section; {hint}")
        for key in table:
            if key not in schema[section]:
                near = _near_dotted(f"{section}.{key}") if section in SCHEMA else _closest(key, schema[section])
                if near and section not in SCHEMA:
                    near = f"{section}.{near}"
                hint = "did you mean [{}] {}?".format(*near.split(".")) if near else \
                    "allowed: " + ", ".join(schema[section])
                raise CalibrationError(f"{where}: [{section}] {key}: unknown key; {hint}")


def _override_tables(overrides, schema: dict = SCHEMA) -> dict:
    tables: dict = {}
    dotted = tuple(f"{s}.{k}" for s, keys in schema.items() for k in keys)
    for name, value in dict(overrides or {}).items():
        section, _, key = str(name).partition(".")
        if section not in schema or key not in schema[section]:
            near = _near_dotted(str(name)) if section in SCHEMA or section not in schema else None
            near = near or _closest(str(name), dotted)
            hint = f"did you mean '{near}'?" if near else "allowed: " + ", ".join(dotted)
            raise CalibrationError(f"calibration override '{name}': unknown key; {hint}")
        tables.setdefault(section, {})[key] = value
    return tables


def _extra_values(data: dict, where: str, over: dict, extra: dict) -> dict:
    """Plug-in law sections: each declared key from the overrides, the file or its default; any
    finite number (a law's own parameters may be negative)."""
    out: dict = {}
    for section, defaults in extra.items():
        values = {}
        for key, default in defaults.items():
            if key in over.get(section, {}):
                value, label = over[section][key], f"calibration override '{section}.{key}'"
            else:
                value, label = data.get(section, {}).get(key, default), f"{where}: [{section}] {key}"
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise CalibrationError(f"{label} = {value!r} is not a finite number")
            values[key] = float(value)
        out[section] = values
    return out


def _values(data: dict, where: str, overrides, extra: dict | None = None) -> dict:
    """(section, key) -> validated value, from the file with the overrides applied."""
    schema = {**SCHEMA, **{s: dict.fromkeys(keys, "number") for s, keys in (extra or {}).items()}}
    _check_file_keys(data, where, schema)
    over = _override_tables(overrides, schema)
    out = {}
    for section, keys in SCHEMA.items():
        for key, kind in keys.items():
            if key in over.get(section, {}):
                value, label = over[section][key], f"calibration override '{section}.{key}'"
            elif key in data.get(section, {}):
                value, label = data[section][key], f"{where}: [{section}] {key}"
            elif kind == VOLTAGE_MAP:
                value, label = DEFAULT_VOLTAGE_MAP, ""
            else:
                raise CalibrationError(f"{where}: missing [{section}] {key}")
            if kind == VOLTAGE_MAP:
                if value not in VOLTAGE_MAPS:
                    raise CalibrationError(f"{label} = {value!r}; allowed: {', '.join(VOLTAGE_MAPS)}")
                out[section, key] = value
                continue
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise CalibrationError(f"{label} = {value!r} is not a finite number")
            if value < 0 or (value == 0 and kind == POSITIVE):
                raise CalibrationError(f"{label} = {value!r} must be {kind}")
            out[section, key] = float(value)
    return out


def load_calibration(path: str | Path | None = None, overrides: dict | None = None,
                     extra: dict | None = None) -> Calibration:
    """Load and validate a calibration file (default: the shipped one).

    `overrides` maps dotted "section.key" names of the file to values, e.g. {"pid.p_v_per_m": 50.0};
    they are checked like the file's own values (unknown names are refused with the closest).
    `extra` declares the sections of plug-in laws: {section: {key: default}}; those keys are
    then allowed in the file and the overrides (Calibration.section(name) has their values).
    """
    source = DEFAULT_CALIBRATION if path is None else Path(path)
    where = "controller.toml (shipped)" if path is None else str(path)
    try:
        data = tomllib.loads(source.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise CalibrationError(f"{where}: no such calibration file") from None
    except tomllib.TOMLDecodeError as exc:
        raise CalibrationError(f"{where}: not valid TOML: {exc}") from None
    v = _values(data, where, overrides, extra)
    schema = {s: dict.fromkeys(keys) for s, keys in (extra or {}).items()}
    extra_values = _extra_values(data, where, _override_tables(overrides, {**SCHEMA, **schema}), extra or {})
    cal = Calibration(
        voltage_max_v=v["limits", "voltage_max_v"],
        failsafe_voltage_v=v["limits", "failsafe_voltage_v"],
        damper=DamperModel(
            sigma_a=v["damper_model", "sigma_a_n_per_m"],
            sigma_0=v["damper_model", "sigma_0_n_per_m_v"],
            sigma_1=v["damper_model", "sigma_1_n_s_per_m"],
            sigma_2=v["damper_model", "sigma_2_n_s_per_m"],
            sigma_b=v["damper_model", "sigma_b_n_s_per_m_v"],
            a0=v["damper_model", "a0_per_m"],
        ),
        passive_mr_voltage_v=v["passive_mr", "voltage_v"],
        pid_p=v["pid", "p_v_per_m"],
        pid_i=v["pid", "i_v_per_m_s"],
        pid_d=v["pid", "d_v_s_per_m"],
        pid_voltage_map=v["pid", "voltage_map"],
        fuzzy_ke=v["fuzzy", "ke_per_m"],
        fuzzy_kde=v["fuzzy", "kde_s_per_m"],
        fuzzy_kf=v["fuzzy", "kf_v"],
        fuzzy_voltage_map=v["fuzzy", "voltage_map"],
        c_sky=v["skyhook", "c_sky_n_s_per_m"],
        c_ground=v["groundhook", "c_ground_n_s_per_m"],
        sh_add_alpha_rad_s=v["sh_add", "alpha_rad_s"],
        source=where + (f" with overrides {dict(overrides)}" if overrides else ""),
        extra=extra_values,
    )
    for label, value in (("[limits] failsafe_voltage_v", cal.failsafe_voltage_v),
                         ("[passive_mr] voltage_v", cal.passive_mr_voltage_v)):
        if value > cal.voltage_max_v:
            raise CalibrationError(f"{cal.source}: {label} = {value} exceeds voltage_max_v = {cal.voltage_max_v}")
    return cal
