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

The grid is the product of every list. Three rules keep it free of repeated work: a road that is
not random is the same road whatever the seed, so it runs once (seed empty); the passive car
(law "passive", viscous dampers) runs once per car, road, seed and speed, whatever the
calibration, because every law is compared with it; and a listed "passive" adds nothing more.
A bad file is refused with one line that names the key (SweepError).
"""

from __future__ import annotations

import difflib
import hashlib
import itertools
import json
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib

PASSIVE = "passive"  # the passive car: viscous dampers, no law (plant-emulator without --law)
DEFAULT_RATE_HZ = 500.0
DEFAULT_DT_S = 1e-3
DEFAULT_SEEDS = (0,)

# key -> (required, what it must be)
SWEEP_KEYS = {
    "name": (True, "a non-empty string"),
    "laws": (True, "a non-empty list of law names"),
    "roads": (True, "a non-empty list of road names or CSV files"),
    "seeds": (False, "a non-empty list of integers >= 0"),
    "speeds_kmh": (False, "a non-empty list of positive numbers"),
    "duration_s": (False, "a positive number"),
    "rate_hz": (False, "a positive number of Hz"),
    "dt_s": (False, "a positive number of s"),
    "params_file": (False, "a path to a parameter file"),
    "calibration_file": (False, "a path to a calibration file"),
    "sine_amplitude_m": (False, "a positive number"),
    "sine_frequency_hz": (False, "a positive number"),
    "params": (False, "a table of parameters.toml keys, each a list of values"),
    "calibration": (False, "a table of controller.toml keys, each a list of values"),
}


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
    text: str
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
        out: dict[str, int] = {}
        for s in self.scenarios:
            out[s.law] = out.get(s.law, 0) + 1
        return out


def _closest(name, candidates) -> str | None:
    match = difflib.get_close_matches(str(name), list(candidates), n=1, cutoff=0.6)
    return match[0] if match else None


def _number(where: str, value, what: str, minimum_exclusive: float | None = 0.0) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise SweepError(f"{where} = {value!r}: must be {what}")
    if minimum_exclusive is not None and value <= minimum_exclusive:
        raise SweepError(f"{where} = {value!r}: must be {what}")
    return float(value)


def _list(where: str, value, what: str) -> list:
    if not isinstance(value, list):
        raise SweepError(f"{where} = {value!r}: must be {what}")
    if not value:
        raise SweepError(f"{where} is empty: must be {what}")
    seen = []
    for item in value:
        if item in seen:
            raise SweepError(f"{where}: {item!r} is listed twice")
        seen.append(item)
    return value


def _as_float(value):
    """Whole numbers as floats (1000 and 1000.0 are one car: one id, one column type)."""
    if isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if isinstance(value, list):
        return [_as_float(v) for v in value]
    return value


def _dotted(table: dict, prefix: str = "") -> dict:
    """{"body": {"mass_kg": [...]}} and {"body.mass_kg": [...]} alike -> {"body.mass_kg": [...]}."""
    out = {}
    for key, value in table.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            out.update(_dotted(value, name + "."))
        else:
            out[name] = value
    return out


def is_random_road(name: str) -> bool:
    """Roads whose profile depends on the seed (the ISO 8608 classes)."""
    from mr_hil.plant.roads import ISO_CLASSES

    lower = name.strip().lower()
    return len(lower) == 9 and lower.startswith("iso8608-") and lower[-1].upper() in ISO_CLASSES


def resolve_law(where: str, name, base: Path) -> str:
    """The law spec a sweep runs for a listed name: "passive", a built-in law, or a plug-in law as
    mr_hil.controller.laws finds it (MODULE:CLASS, path/to/file.py:CLASS relative to the sweep file, or
    an entry-point name)."""
    from mr_hil.controller.laws import LAW_FORMS, LAWS, LawError, law_class

    if not isinstance(name, str) or not name:
        raise SweepError(f"{where}: {name!r} is not a law name")
    if name == PASSIVE:
        return name
    source, sep, cls = name.rpartition(":")
    spec = f"{(base / source).resolve()}:{cls}" if sep and source.endswith(".py") and not Path(source).is_absolute() \
        else name
    try:
        law_class(spec)
    except LawError as exc:
        if ":" in name:
            raise SweepError(f"{where}: {exc}") from None
        near = _closest(name, [PASSIVE, *LAWS])
        hint = f"did you mean {near!r}? " if near else ""
        raise SweepError(f"{where}: unknown law {name!r}; {hint}allowed: {PASSIVE}, {', '.join(LAWS)}, "
                         f"or {LAW_FORMS}") from None
    return spec


def law_digest(spec: str) -> str | None:
    """Hash of a plug-in law's source file (None for the built-in laws, covered by code_version)."""
    from mr_hil.controller.laws import LAWS, law_class

    if spec == PASSIVE or spec in LAWS:
        return None
    module = sys.modules.get(law_class(spec).__module__)
    path = getattr(module, "__file__", None)
    return hashlib.sha256(Path(path).read_bytes()).hexdigest() if path else None


def calibration_sections(specs) -> dict:
    """The calibration sections the sweep's plug-in laws declare (load_calibration's extra)."""
    from mr_hil.controller.laws import calibration_sections as sections

    out: dict = {}
    for spec in specs:
        if spec != PASSIVE:
            out.update(sections(spec))
    return out


def code_version() -> str:
    """Hash of the source that computes a row (plant, laws, closed loop, kernels) and of the
    numerical libraries: a row computed by other code is never taken for this code's."""
    import numba
    import numpy

    root = Path(__file__).resolve().parent.parent
    files = sorted([*(root / "plant").glob("*.py"), *(root / "controller").glob("*.py"), *(root / "offline").glob("*.py"),
                    *(root / "dbc").glob("*.py"), root / "jit" / "__init__.py"])
    h = hashlib.sha256()
    for path in files:
        h.update(path.name.encode())
        h.update(path.read_bytes())
    h.update(f"{numba.__version__}|{numpy.__version__}|{sys.version_info[:2]}".encode())
    return h.hexdigest()[:16]


def _digest(payload: dict) -> str:
    return hashlib.sha256(json.dumps(payload, sort_keys=True, default=repr).encode()).hexdigest()[:20]


def load_sweep(path: str | Path) -> Sweep:
    """Read and validate a sweep file; build every car and calibration of the grid (so a bad value
    anywhere is reported now, by key, and not by a worker an hour later)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise SweepError(f"{path}: no such sweep file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise SweepError(f"{path}: cannot read: {exc}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SweepError(f"{path}: not valid TOML: {exc}") from None
    for key in data:
        if key != "sweep":
            near = "; did you mean [sweep]?" if _closest(key, ["sweep"]) else ""
            raise SweepError(f"{path}: [{key}]: unknown table; a sweep file has one [sweep] table{near}")
    table = data.get("sweep")
    if not isinstance(table, dict):
        raise SweepError(f"{path}: no [sweep] table")
    for key in table:
        if key not in SWEEP_KEYS:
            near = _closest(key, SWEEP_KEYS)
            hint = f"did you mean {near}?" if near else "allowed: " + ", ".join(SWEEP_KEYS)
            raise SweepError(f"{path}: [sweep] {key}: unknown key; {hint}")
    for key, (required, what) in SWEEP_KEYS.items():
        if required and key not in table:
            raise SweepError(f"{path}: [sweep] {key} is missing: it must be {what}")
    where = lambda key: f"{path}: [sweep] {key}"  # noqa: E731

    name = table["name"]
    if not isinstance(name, str) or not name.strip():
        raise SweepError(f"{where('name')} = {name!r}: must be {SWEEP_KEYS['name'][1]}")
    listed = _list(where("laws"), table["laws"], SWEEP_KEYS["laws"][1])
    law_specs = {law: resolve_law(where("laws"), law, path.parent) for law in listed}
    laws = list(law_specs)
    road_names = _list(where("roads"), table["roads"], SWEEP_KEYS["roads"][1])
    seeds = _list(where("seeds"), table.get("seeds", list(DEFAULT_SEEDS)), SWEEP_KEYS["seeds"][1])
    for seed in seeds:
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise SweepError(f"{where('seeds')}: {seed!r} is not an integer >= 0")
    speeds = None
    if "speeds_kmh" in table:
        speeds = [_number(where("speeds_kmh"), v, "a positive number of km/h")
                  for v in _list(where("speeds_kmh"), table["speeds_kmh"], SWEEP_KEYS["speeds_kmh"][1])]
    scalars = {}
    for key, default in (("duration_s", None), ("rate_hz", DEFAULT_RATE_HZ), ("dt_s", DEFAULT_DT_S),
                         ("sine_amplitude_m", 0.01), ("sine_frequency_hz", 1.0)):
        scalars[key] = default if key not in table else _number(where(key), table[key], SWEEP_KEYS[key][1])
    from mr_hil.plant.simulate import control_every

    try:
        control_every(scalars["rate_hz"], scalars["dt_s"])
    except ValueError as exc:
        raise SweepError(f"{where('rate_hz')}: {exc}") from None
    files = {}
    for key in ("params_file", "calibration_file"):
        value = table.get(key)
        if value is not None and (not isinstance(value, str) or not value):
            raise SweepError(f"{where(key)} = {value!r}: must be {SWEEP_KEYS[key][1]}")
        files[key] = None if value is None else (path.parent / value)
    swept = {}
    for key in ("params", "calibration"):
        sub = table.get(key, {})
        if not isinstance(sub, dict):
            raise SweepError(f"{where(key)} = {sub!r}: must be {SWEEP_KEYS[key][1]}")
        swept[key] = {k: [_as_float(x) for x in _list(f"{path}: [sweep.{key}] '{k}'", v, "a non-empty list of values")]
                      for k, v in _dotted(sub).items()}
    if speeds is not None and "vehicle.speed_kmh" in swept["params"]:
        raise SweepError(f"{where('speeds_kmh')}: give the speed in speeds_kmh or in [sweep.params] "
                         f"'vehicle.speed_kmh', not both")

    sweep = Sweep(name=name.strip(), path=path, text=text, laws=laws, roads=list(road_names), seeds=list(seeds),
                  speeds_kmh=speeds, duration_s=scalars["duration_s"], rate_hz=scalars["rate_hz"],
                  dt_s=scalars["dt_s"], sine_amplitude_m=scalars["sine_amplitude_m"],
                  sine_frequency_hz=scalars["sine_frequency_hz"], params_file=files["params_file"],
                  calibration_file=files["calibration_file"], params=swept["params"],
                  calibration=swept["calibration"], scenarios=[], law_specs=law_specs)
    sweep.scenarios = _grid(sweep)
    return sweep


def _file_digest(p: Path | None) -> str | None:
    return None if p is None else hashlib.sha256(p.read_bytes()).hexdigest()


def _combinations(sweep: Sweep, section: str) -> list[tuple[tuple, object]]:
    """Every combination of the values swept in [sweep.params] or [sweep.calibration], loaded and
    checked like a file's own values: [(((key, value), ...), CarParameters or Calibration)]."""
    from mr_hil.controller.config import CalibrationError, load_calibration
    from mr_hil.plant.params import ParameterError, load_parameters

    swept, load, base, error = {
        "params": (sweep.params, load_parameters, sweep.params_file, ParameterError),
        "calibration": (sweep.calibration, load_calibration, sweep.calibration_file, CalibrationError),
    }[section]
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
    from mr_hil.plant.roads import BUILTIN_ROADS

    where = f"{sweep.path}: [sweep] roads"
    if not isinstance(name, str) or not name.strip():
        raise SweepError(f"{where}: {name!r} is not a road name")
    if name.strip().lower() in {r.lower() for r in BUILTIN_ROADS}:
        return None
    csv_path = Path(name) if Path(name).is_absolute() else sweep.path.parent / name
    if Path(name).suffix.lower() != ".csv" and not csv_path.exists():
        near = _closest(name.strip(), BUILTIN_ROADS)
        hint = f"did you mean {near!r}? " if near else ""
        raise SweepError(f"{where}: unknown road {name!r}; {hint}allowed: {', '.join(BUILTIN_ROADS)}, "
                         f"or a CSV file (relative to the sweep file)")
    if not csv_path.is_file():
        raise SweepError(f"{where}: {csv_path}: no such road file")
    return csv_path


def _csv_road(sweep: Sweep, csv_path: Path, car):
    """A CSV road for this car's speed and wheelbase (as plant-emulator loads it)."""
    from mr_hil.plant.roads import RoadError, load_road_csv

    try:
        return load_road_csv(csv_path, speed_kmh=car.speed_kmh, wheelbase_m=car.wheelbase_m)
    except RoadError as exc:
        raise SweepError(f"{sweep.path}: [sweep] roads: {exc}") from None


def _grid(sweep: Sweep) -> list[Scenario]:
    """The scenarios in results order: road, seed, speed, car, then the passive car and each law
    with each calibration."""
    from dataclasses import replace

    cars, cals = _combinations(sweep, "params"), _combinations(sweep, "calibration")
    sweep.calibrations = cals
    version = code_version()
    shared = {"code": version, "dt_s": sweep.dt_s, "duration_s": sweep.duration_s,
              "params_file": _file_digest(sweep.params_file), "calibration_file": _file_digest(sweep.calibration_file)}
    files = {road: _road_file(sweep, road) for road in sweep.roads}  # every name checked before any run
    digests = {road: _file_digest(f) for road, f in files.items()}
    laws = [PASSIVE] + [law for law in sweep.laws if law != PASSIVE]
    law_sources = {law: law_digest(sweep.law_specs.get(law, law)) for law in laws}
    out: list[Scenario] = []
    for road in sweep.roads:
        seeds = sweep.seeds if is_random_road(road) else [None]
        for seed, speed_index, (car_values, car) in itertools.product(seeds, range(len(sweep.speeds_kmh or [0])),
                                                                     cars):
            if sweep.speeds_kmh is not None:
                car = replace(car, speed_kmh=sweep.speeds_kmh[speed_index])
            csv_road = None if files[road] is None else _csv_road(sweep, files[road], car)
            road_input = {"name": road, "file": digests[road]}
            if road.strip().lower() == "sine":
                road_input.update(amplitude_m=sweep.sine_amplitude_m, frequency_hz=sweep.sine_frequency_hz)
            plant = {**shared, "road": road_input, "seed": seed, "speed_kmh": car.speed_kmh, "params": car_values}
            plant_id = _digest(plant)
            for law in laws:
                for cal_values, cal in ([((), None)] if law == PASSIVE else cals):
                    rid = _digest({**plant, "law": law, "law_source": law_sources[law],
                                   "rate_hz": None if law == PASSIVE else sweep.rate_hz, "calibration": cal_values})
                    out.append(Scenario(len(out), rid, plant_id, law, road, seed, car.speed_kmh, car_values,
                                        cal_values, car, cal, csv_road))
    return out
