"""The sweep file (TOML): what to run, validated whole before anything runs, and its grid of scenarios.

    [sweep]
    name = "robustness"                      # required
    laws = ["passive-mr", "pid", "fuzzy"]    # required: built-in laws, "passive", or plug-in laws
    roads = ["bump1", "iso8608-C"]           # required: any --road value (a CSV path is relative to this file)
    seeds = [1, 2, 3]                        # optional, default [0]; only random (ISO 8608) roads use them
    speeds_kmh = [10, 30]                    # optional, default the parameter file's
    duration_s = 5                           # optional, default each road's (as plant-emulator)
    rate_hz = 500                            # optional, default 500
    dt_s = 0.001                             # optional, the plant step
    params_file = "my_car.toml"              # optional base files (--params, --calibration)
    calibration_file = "my_ecu.toml"
    sine_amplitude_m = 0.01                  # optional, for the sine road
    sine_frequency_hz = 1.0

    [sweep.params]                           # optional: parameters.toml keys, each a list
    "body.mass_kg" = [1000.0, 1100.0, 1300.0]

    [sweep.calibration]                      # optional: controller.toml keys, each a list
    "pid.p_v_per_m" = [50.0, 75.0, 100.0]

The grid is the product of every list. Four rules keep it free of repeated work: a road that is
not random is the same road whatever the seed, so it runs once (seed empty); the passive car
(law "passive", viscous dampers) runs once per car, road, seed and speed, whatever the
calibration, because every law is compared with it; a listed "passive" adds nothing more; and a
[sweep.calibration] key multiplies only the laws that read it (reads(): every law its [limits], a
built-in law its own section, skyhook and groundhook the [damper_model]; a plug-in law may read
its whole calibration, so every key multiplies it). A law's row leaves the keys it does not read
empty.
A bad file is refused with one line that names the key (SweepError).
"""

from __future__ import annotations

import hashlib
import itertools
import json
import sys
from collections import Counter
from dataclasses import dataclass, field, replace
from pathlib import Path

from mr_hil.controller.config import CalibrationError, load_calibration
from mr_hil.settings import Invalid, closest, parse_toml, read_text
from mr_hil.settings.kinds import DottedTable, ListOf, Number, Text, Whole
from mr_hil.settings.schema import Key, Table

PASSIVE = "passive"  # the passive car: viscous dampers, no law (plant-emulator without --law)
DEFAULT_RATE_HZ = 500.0
DEFAULT_DT_S = 1e-3
DEFAULT_SEEDS = (0,)

_MUST = "{label} = {value!r}: must be {what}"


def _positive(what: str) -> Number:
    return Number(0.0, strict=True, what=what, out_of_range=_MUST, not_number=_MUST, not_finite=_MUST)


SWEEP = Table({
    "name": Key(Text()),
    "laws": Key(ListOf("a non-empty list of law names")),
    "roads": Key(ListOf("a non-empty list of road names or CSV files")),
    "seeds": Key(ListOf("a non-empty list of integers >= 0", Whole(wrong="{label}: {value!r} is not an integer >= 0")),
                 DEFAULT_SEEDS),
    "speeds_kmh": Key(ListOf("a non-empty list of positive numbers", _positive("a positive number of km/h")), None),
    "duration_s": Key(_positive("a positive number"), None),
    "rate_hz": Key(_positive("a positive number of Hz"), DEFAULT_RATE_HZ),
    "dt_s": Key(_positive("a positive number of s"), DEFAULT_DT_S),
    "params_file": Key(Text("a path to a parameter file"), None),
    "calibration_file": Key(Text("a path to a calibration file"), None),
    "sine_amplitude_m": Key(_positive("a positive number"), 0.01),
    "sine_frequency_hz": Key(_positive("a positive number"), 1.0),
    "params": Key(DottedTable("a table of parameters.toml keys, each a list of values"), {}),
    "calibration": Key(DottedTable("a table of controller.toml keys, each a list of values"), {}),
}, label="{where} {key}", unknown="{where} {key}: unknown key; {hint}", missing="{label} is missing: it must be {what}",
    quote=str)
SWEPT_VALUES = ListOf("a non-empty list of values")  # each key of [sweep.params] and [sweep.calibration]


class SweepError(ValueError):
    """A sweep file that cannot be run (the message names the file and the key)."""


@dataclass(frozen=True)
class Scenario:
    """One row of the sweep: its inputs (columns of results.parquet) and what runs it."""

    index: int  # position in the grid (results.parquet order)
    id: str  # hash of every input and of the code that computes the row
    plant_id: str  # the same without law and calibration: the row's passive reference shares it
    law: str
    road: str
    seed: int | None
    speed_kmh: float
    params_values: tuple  # (key, value) of the swept parameters
    calibration_values: tuple  # (key, value) of the swept calibration keys; () for the passive car
    params: object = field(repr=False, compare=False)  # CarParameters
    calibration: object = field(repr=False, compare=False)  # Calibration, None for the passive car
    road_object: object = field(default=None, repr=False, compare=False)  # a CSV road, loaded here


@dataclass
class Sweep:
    name: str
    path: Path
    laws: list[str]
    roads: list[str]
    seeds: list[int]
    speeds_kmh: list[float] | None
    duration_s: float | None
    rate_hz: float
    dt_s: float
    sine_amplitude_m: float
    sine_frequency_hz: float
    params_file: Path | None
    calibration_file: Path | None
    params: dict[str, list]
    calibration: dict[str, list]
    scenarios: list[Scenario]
    calibrations: list = field(default_factory=list)  # [(swept values, Calibration)] of the grid
    law_specs: dict = field(default_factory=dict)  # a listed law -> what mr_hil.controller.laws runs

    @property
    def road_settings(self) -> dict:
        """make_road's keywords besides name, speed, seed and wheelbase (as plant-emulator passes them)."""
        return {"duration_s": self.duration_s, "sine_amplitude_m": self.sine_amplitude_m,
                "sine_frequency_hz": self.sine_frequency_hz}

    def counts(self) -> dict[str, int]:
        return dict(Counter(s.law for s in self.scenarios))


def _as_float(value):
    """Whole numbers as floats (1000 and 1000.0 are one car: one id, one column type)."""
    if isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if isinstance(value, list):
        return [_as_float(v) for v in value]
    return value


def resolve_law(where: str, name, base: Path) -> str:
    """The law spec a sweep runs for a listed name: "passive", a built-in law, or a plug-in law as
    mr_hil.controller.laws finds it (MODULE:CLASS, path/to/file.py:CLASS or fmu:PATH.fmu relative to the
    sweep file, or an entry-point name)."""
    from mr_hil.controller.laws import LAW_FORMS, LAWS, LawError, law_class, relative_to  # lazy: numba, about 1 s

    if not isinstance(name, str) or not name:
        raise SweepError(f"{where}: {name!r} is not a law name")
    if name == PASSIVE:
        return name
    spec = relative_to(name, base)
    try:
        law_class(spec)
    except LawError as exc:
        if ":" in name:
            raise SweepError(f"{where}: {exc}") from None
        near = closest(name, [PASSIVE, *LAWS])
        hint = f"did you mean {near!r}? " if near else ""
        raise SweepError(f"{where}: unknown law {name!r}; {hint}allowed: {PASSIVE}, {', '.join(LAWS)}, "
                         f"or {LAW_FORMS}") from None
    return spec


def law_digest(spec: str) -> str | None:
    """Hash of a plug-in law's source file, or of its FMU (None for the built-in laws, covered by code_version)."""
    from mr_hil.controller.laws import LAWS, law_class  # lazy: the laws load numba

    if spec == PASSIVE or spec in LAWS:
        return None
    cls = law_class(spec)
    path = cls.source_file or getattr(sys.modules.get(cls.__module__), "__file__", None)
    return hashlib.sha256(Path(path).read_bytes()).hexdigest() if path else None


def calibration_sections(specs) -> dict:
    """The calibration sections the sweep's plug-in laws declare (load_calibration's extra)."""
    from mr_hil.controller.laws import calibration_sections as sections  # lazy: the laws load numba

    return {k: v for spec in specs if spec != PASSIVE for k, v in sections(spec).items()}


FORCE_DEMAND_LAWS = ("skyhook", "groundhook")  # the laws that invert the ECU's damper model


def reads(spec: str, key: str) -> bool:
    """Whether the law `spec` reads the calibration key "section.key" (mr_hil.controller.law_kernel:
    the clamp and fail-safe of every law are [limits]; a built-in law's gains are its own section; only
    the force-demand laws run the damper observer). A plug-in law is handed the whole Calibration, so
    it may read any key (tests/sweep/sweep_plugin_law.py reads pid_p)."""
    from mr_hil.controller.laws import LAWS  # lazy: the laws load numba

    law, section = LAWS.get(spec), key.partition(".")[0]
    if law is None:
        return spec != PASSIVE
    return section == "limits" or section == law.gains_section or \
        (section == "damper_model" and spec in FORCE_DEMAND_LAWS)


def code_version() -> str:
    """Hash of the source that computes a row (plant, laws, closed loop, kernels) and of the
    numerical libraries: a row computed by other code is never taken for this code's."""
    import numpy  # lazy: --help and a refused sweep file must not wait for numpy

    from mr_hil.jit import numba_version  # lazy, as the laws: numba's version without importing numba (0.5 s)

    root = Path(__file__).resolve().parent.parent
    files = sorted([*(root / "plant").glob("*.py"), *(root / "controller").glob("*.py"), *(root / "offline").glob("*.py"),
                    *(root / "dbc").glob("*.py"), root / "jit" / "__init__.py"])
    h = hashlib.sha256()
    for path in files:
        h.update(path.name.encode())
        h.update(path.read_bytes())
    h.update(f"{numba_version()}|{numpy.__version__}|{sys.version_info[:2]}".encode())
    return h.hexdigest()[:16]


def _digest(payload: dict) -> str:
    return hashlib.sha256(json.dumps(payload, sort_keys=True, default=repr).encode()).hexdigest()[:20]


def load_sweep(path: str | Path) -> Sweep:
    """Read and validate a sweep file; build every car and calibration of the grid (so a bad value
    anywhere is reported now, by key, and not by a worker an hour later)."""
    path = Path(path)
    text = read_text(path, str(path), SweepError, "sweep file")
    data = parse_toml(text, str(path), SweepError)
    for key in data:
        if key != "sweep":
            near = "; did you mean [sweep]?" if closest(key, ["sweep"]) else ""
            raise SweepError(f"{path}: [{key}]: unknown table; a sweep file has one [sweep] table{near}")
    if not isinstance(data.get("sweep"), dict):
        raise SweepError(f"{path}: no [sweep] table")
    try:
        sweep = _sweep(SWEEP.read(data["sweep"], f"{path}: [sweep]", SweepError), path)
    except Invalid as exc:
        raise SweepError(str(exc)) from None
    sweep.scenarios = _grid(sweep)
    return sweep


def _sweep(v: dict, path: Path) -> Sweep:
    """The Sweep of a checked [sweep] table `v` (its laws loaded, rate and plant step checked)."""
    from mr_hil.plant.simulate import control_every  # lazy: the plant's step loads numba (about 1 s)

    where = f"{path}: [sweep]"
    law_specs = {law: resolve_law(f"{where} laws", law, path.parent) for law in v["laws"]}
    try:
        control_every(v["rate_hz"], v["dt_s"])
    except ValueError as exc:
        raise SweepError(f"{where} rate_hz: {exc}") from None
    swept = {key: {k: [_as_float(x) for x in SWEPT_VALUES.check(values, f"{path}: [sweep.{key}] '{k}'")]
                   for k, values in v[key].items()} for key in ("params", "calibration")}
    if v["speeds_kmh"] is not None and "vehicle.speed_kmh" in swept["params"]:
        raise SweepError(f"{where} speeds_kmh: give the speed in speeds_kmh or in [sweep.params] "
                         f"'vehicle.speed_kmh', not both")
    files = {key: None if v[key] is None else path.parent / v[key] for key in ("params_file", "calibration_file")}
    same = ("name", "speeds_kmh", "duration_s", "rate_hz", "dt_s", "sine_amplitude_m", "sine_frequency_hz")
    return Sweep(path=path, laws=list(law_specs), roads=list(v["roads"]), seeds=list(v["seeds"]), scenarios=[],
                 law_specs=law_specs, **{k: v[k] for k in same}, **files, **swept)


def _file_digest(p: Path | None) -> str | None:
    return None if p is None else hashlib.sha256(p.read_bytes()).hexdigest()


def _combinations(sweep: Sweep, section: str, keys=None) -> list[tuple[tuple, object]]:
    """Every combination of the values swept in [sweep.params] or [sweep.calibration] (only `keys`
    where given), loaded and checked like a file's own values: [(((key, value), ...), CarParameters
    or Calibration)]."""
    from mr_hil.plant.params import ParameterError, load_parameters  # lazy: the car needs numpy (about 0.1 s)

    swept, load, base, error = {
        "params": (sweep.params, load_parameters, sweep.params_file, ParameterError),
        "calibration": (sweep.calibration, load_calibration, sweep.calibration_file, CalibrationError),
    }[section]
    swept = {k: v for k, v in swept.items() if keys is None or k in keys}
    extra = {} if section == "params" else {"extra": calibration_sections(sweep.law_specs.values())}
    out = []
    for combo in itertools.product(*swept.values()):
        values = tuple(zip(swept, combo))
        try:
            out.append((values, load(base, overrides=dict(values), **extra)))
        except error as exc:
            raise SweepError(f"{sweep.path}: [sweep{'.' + section if values else ''}] {exc}") from None
    return out


def _road_file(sweep: Sweep, name) -> Path | None:
    """None for a built-in road name; the path of a CSV road (relative to the sweep file)."""
    from mr_hil.plant.roads import BUILTIN_ROADS  # lazy: the roads need numpy (about 0.1 s)

    where = f"{sweep.path}: [sweep] roads"
    if not isinstance(name, str) or not name.strip():
        raise SweepError(f"{where}: {name!r} is not a road name")
    if name.strip().lower() in {r.lower() for r in BUILTIN_ROADS}:
        return None
    csv_path = Path(name) if Path(name).is_absolute() else sweep.path.parent / name
    if Path(name).suffix.lower() != ".csv" and not csv_path.exists():
        near = closest(name.strip(), BUILTIN_ROADS)
        hint = f"did you mean {near!r}? " if near else ""
        raise SweepError(f"{where}: unknown road {name!r}; {hint}allowed: {', '.join(BUILTIN_ROADS)}, "
                         f"or a CSV file (relative to the sweep file)")
    if not csv_path.is_file():
        raise SweepError(f"{where}: {csv_path}: no such road file")
    return csv_path


def _csv_road(sweep: Sweep, csv_path: Path, car):
    """A CSV road for this car's speed and wheelbase (as plant-emulator loads it)."""
    from mr_hil.plant.roads import RoadError, load_road_csv  # lazy: the roads need numpy

    try:
        return load_road_csv(csv_path, speed_kmh=car.speed_kmh, wheelbase_m=car.wheelbase_m)
    except RoadError as exc:
        raise SweepError(f"{sweep.path}: [sweep] roads: {exc}") from None


def _grid(sweep: Sweep) -> list[Scenario]:
    """The scenarios in results order: road, seed, speed, car, then the passive car and each law
    with each calibration."""
    from mr_hil.plant.roads import is_random_road  # lazy: the roads need numpy (about 0.1 s)

    cars, sweep.calibrations = _combinations(sweep, "params"), _combinations(sweep, "calibration")
    read = {law: tuple(k for k in sweep.calibration if reads(sweep.law_specs.get(law, law), k)) for law in sweep.laws}
    cals = {keys: _combinations(sweep, "calibration", keys) for keys in set(read.values())}
    shared = {"code": code_version(), "dt_s": sweep.dt_s, "duration_s": sweep.duration_s,
              "params_file": _file_digest(sweep.params_file), "calibration_file": _file_digest(sweep.calibration_file)}
    files = {road: _road_file(sweep, road) for road in sweep.roads}  # every name checked before any run
    digests = {road: _file_digest(f) for road, f in files.items()}
    laws = [PASSIVE] + [law for law in sweep.laws if law != PASSIVE]
    law_sources = {law: law_digest(sweep.law_specs.get(law, law)) for law in laws}
    out: list[Scenario] = []
    for road in sweep.roads:
        seeds = sweep.seeds if is_random_road(road) else [None]
        for seed, speed, (car_values, car) in itertools.product(seeds, sweep.speeds_kmh or [None], cars):
            if speed is not None:
                car = replace(car, speed_kmh=speed)
            csv_road = None if files[road] is None else _csv_road(sweep, files[road], car)
            road_input = {"name": road, "file": digests[road]}
            if road.strip().lower() == "sine":
                road_input.update(amplitude_m=sweep.sine_amplitude_m, frequency_hz=sweep.sine_frequency_hz)
            plant = {**shared, "road": road_input, "seed": seed, "speed_kmh": car.speed_kmh, "params": car_values}
            plant_id = _digest(plant)
            for law in laws:
                for cal_values, cal in ([((), None)] if law == PASSIVE else cals[read[law]]):
                    rid = _digest({**plant, "law": law, "law_source": law_sources[law],
                                   "rate_hz": None if law == PASSIVE else sweep.rate_hz, "calibration": cal_values})
                    out.append(Scenario(len(out), rid, plant_id, law, road, seed, car.speed_kmh, car_values,
                                        cal_values, car, cal, csv_road))
    return out
