"""The campaign file (TOML): test cases with expectations, validated whole before anything runs.

    [campaign]
    name = "ride comfort"          # required
    mode = "lockstep"              # lockstep (default) | realtime | offline
    law = "pid"                    # the cases' ECU: a built-in name, MODULE:CLASS, FILE.py:CLASS, or
                                   # "external" (an ECU already on the bus; hil-test starts only the plant)
    rate_hz = 500                  # optional: the ECU's rate (and the lockstep tick)

    [[case]]
    name = "pid beats passive on bump1"   # required, unique
    road = "bump1"                 # any --road value; a CSV path is relative to this file
    speed_kmh = 10                 # optional, as the command-line options
    duration_s = 5                 # optional
    seed = 1                       # optional
    law = "fuzzy"                  # optional: overrides the campaign's law
    fault = "loss=0.05"            # optional, as --fault (lockstep and realtime only)
    params = { "body.mass_kg" = 1300.0 }        # optional: overrides of parameters.toml keys
    calibration = { "pid.p_v_per_m" = 50.0 }    # optional: overrides of controller.toml keys

    [[case.expect]]
    metric = "peak_heave_m"        # a dotted path in summary.json's "metrics"
    max = 0.040                    # max and/or min
    relative_to = "passive"        # optional: metric / the same case with passive dampers, or with a
                                   # law ("pid", a plug-in): metric / the same case under that law

A FILE.py:CLASS law and a CSV road are relative to the campaign file. Every key is checked
(unknown keys with the closest valid one, values by type and range, laws loaded, roads built,
params and calibration through the same checks as their files, metric paths against the
metrics a run reports); a bad file is refused with one line naming the key (CampaignError).
"""

from __future__ import annotations

import difflib
import math
import re
import sys
from dataclasses import dataclass
from pathlib import Path

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib

MODES = ("lockstep", "realtime", "offline")
EXTERNAL = "external"  # an ECU already on the bus, not started by hil-test
PASSIVE = "passive"  # the passive car (viscous dampers), the usual reference
TOP_KEYS = ("campaign", "case")
CAMPAIGN_KEYS = ("name", "mode", "law", "rate_hz")
CASE_KEYS = ("name", "road", "speed_kmh", "duration_s", "seed", "law", "fault", "params", "calibration", "expect")
EXPECT_KEYS = ("metric", "min", "max", "relative_to")
MAX_RATE_HZ = 1000.0  # the controller's own limit


class CampaignError(ValueError):
    """A campaign file that cannot be run (one line: the file, the key, what is wrong, what is allowed)."""


@dataclass(frozen=True)
class Expectation:
    metric: str  # dotted path in summary.json's "metrics"
    min: float | None
    max: float | None
    relative_to: str | None  # None, PASSIVE, or a law spec (paths resolved)

    @property
    def quantity(self) -> str:
        """What is compared: "peak_heave_m" or "peak_heave_m / passive"."""
        return self.metric if self.relative_to is None else f"{self.metric} / {law_label(self.relative_to)}"

    @property
    def limits(self) -> str:
        return ", ".join(f"{name} {value:g}" for name, value in (("min", self.min), ("max", self.max))
                         if value is not None)


@dataclass(frozen=True)
class Case:
    index: int  # 1-based position in the file
    name: str
    folder: str  # the case's folder under --out (from its name)
    road: str  # a built-in road name or an absolute CSV path
    law: str  # a law spec (paths resolved) or EXTERNAL
    speed_kmh: float | None
    duration_s: float | None
    seed: int | None
    fault: str | None
    params: dict  # dotted parameters.toml keys -> values
    calibration: dict  # dotted controller.toml keys -> values
    expect: tuple[Expectation, ...]
    run_duration_s: float  # duration_s, or the road's default

    @property
    def references(self) -> tuple[str, ...]:
        """The reference runs its expectations need (PASSIVE always first: the report shows it)."""
        refs = [PASSIVE] + [e.relative_to for e in self.expect if e.relative_to not in (None, PASSIVE)]
        return tuple(dict.fromkeys(refs))


@dataclass(frozen=True)
class Campaign:
    name: str
    path: Path
    mode: str
    rate_hz: float | None
    cases: tuple[Case, ...]

    @property
    def external(self) -> bool:
        return any(c.law == EXTERNAL for c in self.cases)


def law_label(spec: str) -> str:
    """A short name for a law spec: "pid", "plugin_law.py:HybridOnOff"."""
    source, sep, name = spec.rpartition(":")
    return f"{Path(source).name}:{name}" if sep and source.endswith(".py") else spec


def folder_name(case_name: str) -> str:
    return re.sub(r"[^a-z0-9]+", "-", case_name.lower()).strip("-") or "case"


def _closest(name: str, allowed) -> str:
    near = difflib.get_close_matches(str(name), list(allowed), n=1, cutoff=0.6)
    return f"did you mean {near[0]!r}?" if near else "allowed: " + ", ".join(allowed)


def _check_keys(table: dict, allowed, where: str) -> None:
    for key in table:
        if key not in allowed:
            raise CampaignError(f"{where}: unknown key {key!r}; {_closest(key, allowed)}")


def _string(table: dict, key: str, where: str, required: bool = False) -> str | None:
    if key not in table:
        if required:
            raise CampaignError(f"{where}: missing key {key!r} (required)")
        return None
    value = table[key]
    if not isinstance(value, str) or not value.strip():
        raise CampaignError(f"{where}: {key} = {value!r}: must be a non-empty string")
    return value.strip()


def _number(table: dict, key: str, where: str, positive: bool = True) -> float | None:
    if key not in table:
        return None
    value = table[key]
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise CampaignError(f"{where}: {key} = {value!r}: must be a finite number")
    if positive and value <= 0:
        raise CampaignError(f"{where}: {key} = {value!r}: must be a positive number")
    return float(value)


def _dotted(table, key: str, where: str) -> dict:
    """A table of dotted keys ({"body.mass_kg" = 1300}; nested tables {body = {mass_kg = 1300}} too)."""
    if key not in table:
        return {}
    if not isinstance(table[key], dict):
        raise CampaignError(f"{where}: {key} = {table[key]!r}: must be a table of dotted keys, e.g. "
                            + ('{ "body.mass_kg" = 1300.0 }' if key == "params" else '{ "pid.p_v_per_m" = 50.0 }'))
    out: dict = {}

    def walk(prefix: str, t: dict) -> None:
        for k, v in t.items():
            name = f"{prefix}.{k}" if prefix else k
            if isinstance(v, dict):
                walk(name, v)
            else:
                out[name] = v

    walk("", table[key])
    return out


def _law(spec: str, where: str, base: Path) -> str:
    """The law spec with a FILE.py path made absolute (relative to the campaign file), loaded once
    to check it (LawError names what is wrong)."""
    from mr_hil.controller.laws import LawError, law_class

    source, sep, name = spec.rpartition(":")
    if sep and source.endswith(".py") and not Path(source).is_absolute():
        spec = f"{(base / source).resolve()}:{name}"
    try:
        law_class(spec)
    except LawError as exc:
        raise CampaignError(f"{where}: {exc}") from None
    return spec


def metric_paths() -> tuple[str, ...]:
    """Every dotted path of summary.json's "metrics", from the metrics code itself (a tiny run)."""
    import numpy as np

    from mr_hil.plant.metrics import compute_metrics

    from mr_hil.sweep.chunks import flat_metrics  # the sweep's columns are the same paths

    n = 8
    zeros4 = np.zeros((n, 4))
    metrics = compute_metrics(np.arange(n) * 1e-3, np.zeros((n, 7)), np.zeros((n, 7)), zeros4, zeros4, zeros4,
                              np.ones(4), dt_s=1e-3)
    return tuple(flat_metrics(metrics))


def metric_value(metrics: dict, path: str):
    """The value at a dotted path of a summary's "metrics" (KeyError if absent)."""
    value = metrics
    for part in path.split("."):
        value = value[part]
    return value


def _expectations(table: dict, where: str, base: Path, metrics: tuple[str, ...]) -> tuple[Expectation, ...]:
    raw = table.get("expect", [])
    if isinstance(raw, dict):  # a single [case.expect] table
        raw = [raw]
    if not isinstance(raw, list) or not all(isinstance(e, dict) for e in raw):
        raise CampaignError(f"{where}: expect must be an array of tables ([[case.expect]] with metric, min/max)")
    out = []
    for j, e in enumerate(raw, start=1):
        here = f"{where}: expect {j}"
        _check_keys(e, EXPECT_KEYS, here)
        metric = _string(e, "metric", here, required=True)
        if metric not in metrics:
            near = difflib.get_close_matches(metric, metrics, n=1, cutoff=0.6)
            hint = f"did you mean {near[0]!r}?" if near else "a dotted path in summary.json's metrics, e.g. " \
                                                             "peak_heave_m or corners.FL.peak_deflection_m"
            raise CampaignError(f"{here}: metric = {metric!r}: unknown metric; {hint}")
        low, high = _number(e, "min", here, positive=False), _number(e, "max", here, positive=False)
        if low is None and high is None:
            raise CampaignError(f"{here}: metric {metric!r} needs min or max (or both)")
        if low is not None and high is not None and low > high:
            raise CampaignError(f"{here}: min = {low:g} is above max = {high:g}")
        ref = _string(e, "relative_to", here)
        if ref == EXTERNAL:
            raise CampaignError(f"{here}: relative_to = 'external': a reference runs offline; allowed: "
                                f"'{PASSIVE}' or a law")
        if ref is not None and ref != PASSIVE:
            ref = _law(ref, f"{here}: relative_to", base)
        out.append(Expectation(metric, low, high, ref))
    return tuple(out)


def _case(table, index: int, defaults: dict, base: Path, metrics: tuple[str, ...]) -> Case:
    from mr_hil.controller.config import CalibrationError, load_calibration
    from mr_hil.controller.laws import calibration_sections
    from mr_hil.plant.faults import parse_faults
    from mr_hil.plant.params import ParameterError, load_parameters
    from mr_hil.plant.roads import BUILTIN_ROADS, RoadError, make_road

    if not isinstance(table, dict):
        raise CampaignError(f"[[case]] {index}: must be a table (name, road, law, expect, ...)")
    name = _string(table, "name", f"[[case]] {index}", required=True)
    where = f"[[case]] {index} {name!r}"
    _check_keys(table, CASE_KEYS, where)
    mode = defaults["mode"]
    law = _string(table, "law", where) or defaults["law"]
    if law is None:
        raise CampaignError(f"{where}: missing key 'law' (and [campaign] names no law for its cases)")
    if law == EXTERNAL and mode == "offline":
        raise CampaignError(f"{where}: law = 'external' needs a bus; mode 'offline' runs the law in this process")
    if law != EXTERNAL:
        law = _law(law, f"{where}: law", base)
    speed, duration = _number(table, "speed_kmh", where), _number(table, "duration_s", where)
    seed = table.get("seed")
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int) or seed < 0):
        raise CampaignError(f"{where}: seed = {seed!r}: must be a whole number >= 0")
    fault = _string(table, "fault", where)
    if fault is not None:
        if mode == "offline":
            raise CampaignError(f"{where}: fault: faults are injected on the bus; mode 'offline' has none")
        try:
            kinds = parse_faults(fault)
        except ValueError as exc:
            raise CampaignError(f"{where}: fault = {fault!r}: {exc}") from None
        if mode == "lockstep" and {"delay", "jitter"} & set(kinds):
            raise CampaignError(f"{where}: fault = {fault!r}: delay and jitter apply in real time (mode "
                                "'realtime'); in lockstep the plant waits for every tick anyway")
    params = _dotted(table, "params", where)
    calibration = _dotted(table, "calibration", where)
    try:
        car = load_parameters(overrides=params)
    except ParameterError as exc:
        raise CampaignError(f"{where}: params: {exc}") from None
    expect = _expectations(table, where, base, metrics)
    if calibration and law == EXTERNAL:
        raise CampaignError(f"{where}: calibration: law 'external' is your own ECU, with its own calibration")
    sections: dict = {}
    for spec in (law, *(e.relative_to for e in expect)):
        if spec not in (None, PASSIVE, EXTERNAL):
            sections.update(calibration_sections(spec))
    try:
        load_calibration(overrides=calibration, extra=sections)
    except CalibrationError as exc:
        raise CampaignError(f"{where}: calibration: {exc}") from None
    road = _string(table, "road", where, required=True)
    beside = base / road  # a road file is relative to the campaign file
    if road.lower() not in BUILTIN_ROADS and not Path(road).is_absolute() and \
            (beside.suffix.lower() == ".csv" or beside.exists()):
        road = str(beside.resolve())
    try:
        built = make_road(road, speed_kmh=speed or car.speed_kmh, duration_s=duration, seed=seed,
                          wheelbase_m=car.wheelbase_m)
    except RoadError as exc:
        raise CampaignError(f"{where}: road: {exc}") from None
    return Case(index, name, folder_name(name), road, law, speed, duration, seed, fault, params, calibration, expect,
                duration or built.default_duration_s)


def _rate(head: dict, mode: str) -> float | None:
    from mr_hil.plant.simulate import control_every

    rate = _number(head, "rate_hz", "[campaign]")
    if rate is None:
        return None
    if rate > MAX_RATE_HZ:
        raise CampaignError(f"[campaign]: rate_hz = {rate:g}: above the controller's {MAX_RATE_HZ:g} Hz")
    try:
        control_every(rate)
        if mode != "offline":  # the controller refuses a rate whose commands overload the bus
            from mr_hil.dbc.contract import Contract
            from mr_hil.canbus.busload import bus_load, check_bus_load

            check_bus_load(bus_load(Contract(), controller_rate_hz=rate))
    except ValueError as exc:
        raise CampaignError(f"[campaign]: rate_hz = {rate:g}: {exc}") from None
    return rate


def load_campaign(path: str | Path, mode: str | None = None) -> Campaign:
    """Read and check a campaign file whole; `mode` overrides its [campaign] mode."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise CampaignError(f"{path}: no such campaign file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise CampaignError(f"{path}: cannot read: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise CampaignError(f"{path}: not valid TOML: {exc}") from None
    try:
        return _campaign(data, path, mode)
    except CampaignError as exc:
        raise CampaignError(f"{path}: {exc}") from None


def _campaign(data: dict, path: Path, mode_override: str | None) -> Campaign:
    for key in data:
        if key not in TOP_KEYS:
            raise CampaignError(f"unknown top-level key {key!r}; {_closest(key, TOP_KEYS)}")
    head = data.get("campaign")
    if not isinstance(head, dict):
        raise CampaignError("missing [campaign] table (with at least name = \"...\")")
    _check_keys(head, CAMPAIGN_KEYS, "[campaign]")
    name = _string(head, "name", "[campaign]", required=True)
    mode = mode_override or _string(head, "mode", "[campaign]") or MODES[0]
    if mode not in MODES:
        raise CampaignError(f"[campaign]: mode = {mode!r}; allowed: {', '.join(MODES)}")
    law = _string(head, "law", "[campaign]")
    if law not in (None, EXTERNAL):
        law = _law(law, "[campaign]: law", path.parent)
    rate = _rate(head, mode)
    raw = data.get("case")
    if isinstance(raw, dict):
        raise CampaignError("case must be an array of tables: write [[case]], not [case]")
    if not raw:
        raise CampaignError("no cases: add at least one [[case]] with name, road and expectations")
    metrics = metric_paths()
    cases = [_case(t, i, {"mode": mode, "law": law}, path.parent, metrics) for i, t in enumerate(raw, start=1)]
    names: dict = {}
    folders: dict = {}
    for c in cases:
        where = f"[[case]] {c.index} {c.name!r}: name"
        if c.name in names:
            raise CampaignError(f"{where}: already used by [[case]] {names[c.name].index}; case names must be unique")
        if c.folder in folders:
            other = folders[c.folder]
            raise CampaignError(f"{where}: its folder {c.folder!r} is that of [[case]] {other.index} {other.name!r}; "
                                "names must differ in more than case and punctuation")
        names[c.name] = folders[c.folder] = c
    return Campaign(name, path, mode, rate, tuple(cases))
