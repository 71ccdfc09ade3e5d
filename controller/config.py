"""The ECU's calibration file (gains, limits, damper model), validated on load."""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass, replace
from importlib import resources
from pathlib import Path

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib

DEFAULT_CALIBRATION = resources.files("controller") / "data" / "controller.toml"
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

    def replace(self, **changes) -> "Calibration":
        return replace(self, **changes)


def load_calibration(path: str | Path | None = None) -> Calibration:
    source = DEFAULT_CALIBRATION if path is None else Path(path)
    where = "controller.toml (shipped)" if path is None else str(path)
    try:
        data = tomllib.loads(source.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise CalibrationError(f"{where}: no such calibration file") from None
    except tomllib.TOMLDecodeError as exc:
        raise CalibrationError(f"{where}: not valid TOML: {exc}") from None

    def num(section: str, key: str, *, allow_zero: bool = True) -> float:
        table = data.get(section)
        if not isinstance(table, dict) or key not in table:
            raise CalibrationError(f"{where}: missing [{section}] {key}")
        value = table[key]
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise CalibrationError(f"{where}: [{section}] {key} = {value!r} is not a finite number")
        if value < 0 or (value == 0 and not allow_zero):
            raise CalibrationError(f"{where}: [{section}] {key} = {value!r} must be {'>= 0' if allow_zero else '> 0'}")
        return float(value)

    def vmap(section: str) -> str:
        value = data.get(section, {}).get("voltage_map", "abs")
        if value not in VOLTAGE_MAPS:
            raise CalibrationError(f"{where}: [{section}] voltage_map = {value!r}; allowed: {', '.join(VOLTAGE_MAPS)}")
        return value

    cal = Calibration(
        voltage_max_v=num("limits", "voltage_max_v", allow_zero=False),
        failsafe_voltage_v=num("limits", "failsafe_voltage_v"),
        damper=DamperModel(
            sigma_a=num("damper_model", "sigma_a_n_per_m"),
            sigma_0=num("damper_model", "sigma_0_n_per_m_v"),
            sigma_1=num("damper_model", "sigma_1_n_s_per_m"),
            sigma_2=num("damper_model", "sigma_2_n_s_per_m"),
            sigma_b=num("damper_model", "sigma_b_n_s_per_m_v", allow_zero=False),
            a0=num("damper_model", "a0_per_m", allow_zero=False),
        ),
        passive_mr_voltage_v=num("passive_mr", "voltage_v"),
        pid_p=num("pid", "p_v_per_m"),
        pid_i=num("pid", "i_v_per_m_s"),
        pid_d=num("pid", "d_v_s_per_m"),
        pid_voltage_map=vmap("pid"),
        fuzzy_ke=num("fuzzy", "ke_per_m", allow_zero=False),
        fuzzy_kde=num("fuzzy", "kde_s_per_m", allow_zero=False),
        fuzzy_kf=num("fuzzy", "kf_v", allow_zero=False),
        fuzzy_voltage_map=vmap("fuzzy"),
        c_sky=num("skyhook", "c_sky_n_s_per_m"),
        c_ground=num("groundhook", "c_ground_n_s_per_m"),
        sh_add_alpha_rad_s=num("sh_add", "alpha_rad_s", allow_zero=False),
        source=where,
    )
    for label, value in (("[limits] failsafe_voltage_v", cal.failsafe_voltage_v),
                         ("[passive_mr] voltage_v", cal.passive_mr_voltage_v)):
        if value > cal.voltage_max_v:
            raise CalibrationError(f"{where}: {label} = {value} exceeds voltage_max_v = {cal.voltage_max_v}")
    return cal
