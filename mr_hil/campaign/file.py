"""The campaign file (TOML): test cases with expectations, validated whole before anything runs.

    [campaign]
    name = "ride comfort"          # required
    mode = "lockstep"              # lockstep (default) | realtime | offline: the cases' mode
    law = "pid"                    # the cases' ECU: a built-in name, MODULE:CLASS, FILE.py:CLASS, fmu:FILE.fmu, or
                                   # "external" (an ECU already on the bus; hil-test starts only the plant)
    rate_hz = 500                  # optional: the ECU's rate (and the lockstep tick)
    uds_request_id = 0x7E0         # optional: the ECU's ISO-TP ids for DTC expectations (these are the defaults)
    uds_response_id = 0x7E8

    [[case]]
    name = "pid beats passive on bump1"   # required, unique
    road = "bump1"                 # any --road value; a CSV path is relative to this file
    speed_kmh = 10                 # optional, as the command-line options
    duration_s = 5                 # optional
    seed = 1                       # optional
    law = "fuzzy"                  # optional: overrides the campaign's law
    mode = "offline"               # optional: overrides the campaign's mode
    fault = "loss=0.05"            # optional, as --fault (lockstep and realtime only)
    verdict = "clean"              # optional: the worst run verdict the case accepts: "clean" (default)
                                   # or "degraded" (what a fault case tolerates); "invalid" always fails
    params = { "body.mass_kg" = 1300.0 }        # optional: overrides of parameters.toml keys
    calibration = { "pid.p_v_per_m" = 50.0 }    # optional: overrides of controller.toml keys

    [[case.expect]]
    metric = "peak_heave_m"        # a dotted path in summary.json's "metrics"
    max = 0.040                    # max and/or min
    relative_to = "passive"        # optional: metric / the same case with passive dampers, or with a
                                   # law ("pid", a plug-in): metric / the same case under that law

    [[case.expect]]
    health = "controller.failsafe_ticks.FL"   # or a health figure of a process's file (campaign/health.py)
    max = 50

    [[case.expect]]
    dtc = "C1201-87"               # or a DTC the ECU reports over UDS at the end of the case ("*": any DTC)
    status = "confirmed"           # confirmed | pending | failed | failed-since-clear | absent

A case passes when its runs' verdicts (the plant's summary.json and the ECU's controller_stats.json
"verdict": law faults, fail-safe ticks, rejected frames, late steps, overruns) are no worse than
its `verdict` and every expectation holds. hil-test --mode M runs every case in M instead of its own
mode, except those that cannot run in M (a fault offline, law "external" offline, delay or jitter
in lockstep): they are left out as not run (refused only when --case names them).

A FILE.py:CLASS law and a CSV road are relative to the campaign file. Every key is checked
(unknown keys with the closest valid one, values by type and range, laws loaded, roads built,
params and calibration through the same checks as their files, metric paths against the
metrics a run reports); a bad file is refused with one line naming the key (CampaignError).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, replace
from pathlib import Path

from mr_hil.campaign import health
from mr_hil.controller.config import CalibrationError, load_calibration
from mr_hil.diag.dtc import CONFIRMED, FAILED_SINCE_CLEAR, PENDING, TEST_FAILED, dtc_number
from mr_hil.diag.transport import DEFAULT_REQUEST_ID, DEFAULT_RESPONSE_ID
from mr_hil.plant.faults import parse_faults
from mr_hil.settings import Invalid, closest, read_toml
from mr_hil.settings.kinds import Choice, DottedTable, Number, Text, Whole
from mr_hil.settings.schema import Key, Table

MODES = ("lockstep", "realtime", "offline")
VERDICTS = ("clean", "degraded")  # what a case accepts: a clean run only, or a degraded one too (never invalid)
EXTERNAL = "external"  # an ECU already on the bus, not started by hil-test
PASSIVE = "passive"  # the passive car (viscous dampers), the usual reference
MAX_RATE_HZ = 1000.0  # the controller's own limit
ANY_DTC = "*"
# A DTC expectation's status: the status bits (ISO 14229-1) it needs; "absent": none of these bits set
DTC_STATUS = {"confirmed": CONFIRMED, "pending": PENDING, "failed": TEST_FAILED, "failed-since-clear": FAILED_SINCE_CLEAR,
              "absent": CONFIRMED | PENDING | TEST_FAILED | FAILED_SINCE_CLEAR}


class CampaignError(ValueError):
    """A campaign file that cannot be run (one line: the file, the key, what is wrong, what is allowed)."""


@dataclass(frozen=True)
class Expectation:
    metric: str  # dotted path in summary.json's "metrics", or a health figure (mr_hil.campaign.health)
    min: float | None
    max: float | None
    relative_to: str | None  # None, PASSIVE, or a law spec (paths resolved)
    health: bool = False  # `metric` names a health figure of a process's file, not a metric
    status: str | None = None  # a DTC expectation: `metric` is the DTC ("C1201-87" or "*"), this its status

    @property
    def dtc(self) -> bool:
        return self.status is not None

    @property
    def quantity(self) -> str:
        """What is compared: "peak_heave_m" or "peak_heave_m / passive"."""
        if self.dtc:
            return f"DTC {'(any)' if self.metric == ANY_DTC else self.metric}"
        return self.metric if self.relative_to is None else f"{self.metric} / {law_label(self.relative_to)}"

    @property
    def limits(self) -> str:
        if self.dtc:
            return f"status {self.status}"
        return ", ".join(f"{name} {value:g}" for name, value in (("min", self.min), ("max", self.max))
                         if value is not None)


@dataclass(frozen=True)
class Case:
    index: int  # 1-based position in the file
    name: str
    folder: str  # the case's folder under --out (from its name)
    road: str  # a built-in road name or an absolute CSV path
    law: str  # a law spec (paths resolved) or EXTERNAL
    mode: str  # how it runs: its own mode, the campaign's, or hil-test --mode
    verdict: str  # the worst verdict it accepts (VERDICTS)
    speed_kmh: float | None
    duration_s: float | None
    seed: int | None
    fault: str | None
    params: dict  # dotted parameters.toml keys -> values
    calibration: dict  # dotted controller.toml keys -> values
    expect: tuple[Expectation, ...]
    run_duration_s: float  # duration_s, or the road's default
    unfit: str | None = None  # why it is not run in hil-test --mode (it cannot run in that mode)

    @property
    def diagnostics(self) -> bool:
        """It expects DTCs: the ECU serves UDS and hil-test reads them at the end of the case."""
        return any(e.dtc for e in self.expect)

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
    dbc: str | None = None  # the bus contract of every case (None: the shipped classic one)
    uds_ids: tuple[int, int] = (DEFAULT_REQUEST_ID, DEFAULT_RESPONSE_ID)  # the ECU's ISO-TP request, response ids



def law_label(spec: str) -> str:
    """A short name for a law spec: "pid", "plugin_law.py:HybridOnOff", "fmu:PidFmu.fmu"."""
    if spec.startswith("fmu:"):  # mr_hil.controller.fmu_law.PREFIX
        return f"fmu:{Path(spec.removeprefix('fmu:')).name}"
    source, sep, name = spec.rpartition(":")
    return f"{Path(source).name}:{name}" if sep and source.endswith(".py") else spec


def folder_name(case_name: str) -> str:
    return re.sub(r"[^a-z0-9]+", "-", case_name.lower()).strip("-") or "case"


_FINITE = "{label} = {value!r}: must be a finite number"
FINITE = Number(not_number=_FINITE, not_finite=_FINITE)
POSITIVE = Number(0.0, strict=True, what="a positive number", out_of_range="{label} = {value!r}: must be {what}",
                  not_number=_FINITE, not_finite=_FINITE)
TEXT = Text()
TOP = Table({"campaign": Key(None, None), "case": Key(None, None)}, unknown="unknown top-level key {key!r}; {hint}")
HEAD = Table({"name": Key(TEXT), "mode": Key(Choice(MODES), MODES[0]), "law": Key(TEXT, None),
              "rate_hz": Key(POSITIVE, None), "dbc": Key(TEXT, None), "uds_request_id": Key(Whole(), DEFAULT_REQUEST_ID),
              "uds_response_id": Key(Whole(), DEFAULT_RESPONSE_ID)})
CASE = Table({
    "name": Key(TEXT), "road": Key(TEXT), "speed_kmh": Key(POSITIVE, None), "duration_s": Key(POSITIVE, None),
    "seed": Key(Whole(), None), "law": Key(TEXT, None), "mode": Key(Choice(MODES), None),
    "verdict": Key(Choice(VERDICTS), VERDICTS[0]), "fault": Key(TEXT, None),
    "params": Key(DottedTable('a table of dotted keys, e.g. { "body.mass_kg" = 1300.0 }'), {}),
    "calibration": Key(DottedTable('a table of dotted keys, e.g. { "pid.p_v_per_m" = 50.0 }'), {}),
    "expect": Key(None, []),
})
EXPECT = Table({"metric": Key(TEXT, None), "health": Key(TEXT, None), "min": Key(FINITE, None),
                "max": Key(FINITE, None), "relative_to": Key(TEXT, None), "dtc": Key(TEXT, None),
                "status": Key(Choice(tuple(DTC_STATUS)), None)})


def _dtc_expectation(e: dict, here: str) -> Expectation:
    if e["metric"] is not None or e["health"] is not None:
        raise CampaignError(f"{here}: dtc, metric or health: one per expectation")
    if any(e[k] is not None for k in ("min", "max", "relative_to")):
        raise CampaignError(f"{here}: dtc {e['dtc']!r} takes a status, not min, max or relative_to")
    if e["status"] is None:
        raise CampaignError(f"{here}: dtc {e['dtc']!r} needs a status: {', '.join(DTC_STATUS)}")
    code = e["dtc"].strip().upper()
    if code != ANY_DTC:
        try:
            dtc_number(code)
        except ValueError as exc:
            raise CampaignError(f"{here}: {exc}, or \"{ANY_DTC}\" for any DTC") from None
    return Expectation(code, None, None, None, status=e["status"])


def _health_expectation(e: dict, here: str) -> Expectation:
    figure, figures = e["health"], health.paths()
    if figure not in figures:
        near = closest(figure, tuple(figures))
        hint = f"did you mean {near!r}?" if near else "e.g. 'controller.failsafe_ticks.FL' or 'plant.loop.late_steps' " \
                                                      "(docs/guide/campaigns.md lists them)"
        raise CampaignError(f"{here}: health = {figure!r}: unknown health figure; {hint}")
    if e["relative_to"] is not None:
        raise CampaignError(f"{here}: relative_to applies to a metric, not to a health figure ({figure!r})")
    if e["min"] is None and e["max"] is None:
        raise CampaignError(f"{here}: health {figure!r} needs min or max (or both)")
    if e["min"] is not None and e["max"] is not None and e["min"] > e["max"]:
        raise CampaignError(f"{here}: min = {e['min']:g} is above max = {e['max']:g}")
    return Expectation(figure, e["min"], e["max"], None, health=True)


def _law(spec: str, where: str, base: Path) -> str:
    """The law spec with a FILE.py or fmu:FILE.fmu path made absolute (relative to the campaign file), loaded once
    to check it (LawError names what is wrong)."""
    from mr_hil.controller.laws import LawError, law_class, relative_to  # lazy: the laws load numba (about 1 s)

    spec = relative_to(spec, base)
    try:
        law_class(spec)
    except LawError as exc:
        raise CampaignError(f"{where}: {exc}") from None
    return spec


def metric_paths() -> tuple[str, ...]:
    """Every dotted path of summary.json's "metrics", from the metrics code itself (a tiny run)."""
    # lazy: numpy and the metrics cost about 0.2 s; hil-test --help must not wait
    import numpy as np

    from mr_hil.plant.metrics import Tyres, compute_metrics, flat_metrics  # the sweep's columns are the same paths

    n = 8
    zeros4 = np.zeros((n, 4))
    metrics = compute_metrics(np.arange(n) * 1e-3, np.zeros((n, 7)), np.zeros((n, 7)), zeros4, zeros4,
                              Tyres(zeros4, 1.0), dt_s=1e-3)
    return tuple(flat_metrics(metrics))


def _expectations(raw, where: str, base: Path, metrics: tuple[str, ...]) -> tuple[Expectation, ...]:
    if isinstance(raw, dict):  # a single [case.expect] table
        raw = [raw]
    if not isinstance(raw, list) or not all(isinstance(e, dict) for e in raw):
        raise CampaignError(f"{where}: expect must be an array of tables ([[case.expect]] with metric, min/max)")
    return tuple(_expectation(table, f"{where}: expect {j}", base, metrics) for j, table in enumerate(raw, start=1))


def _expectation(table: dict, here: str, base: Path, metrics: tuple[str, ...]) -> Expectation:
    e = EXPECT.read(table, here, CampaignError)
    if e["dtc"] is not None:
        return _dtc_expectation(e, here)
    if e["status"] is not None:
        raise CampaignError(f"{here}: status applies to a dtc expectation (dtc = \"C1201-87\", status = \"confirmed\")")
    metric, low, high, ref = e["metric"], e["min"], e["max"], e["relative_to"]
    if (metric is None) == (e["health"] is None):
        raise CampaignError(f"{here}: metric or health, not both (a metric of summary.json, or a health figure)"
                            if metric else f"{here}: an expectation needs metric or health (with min and/or max)")
    if e["health"] is not None:
        return _health_expectation(e, here)
    if metric not in metrics:
        near = closest(metric, metrics)
        hint = f"did you mean {near!r}?" if near else "a dotted path in summary.json's metrics, e.g. " \
                                                      "peak_heave_m or corners.FL.peak_deflection_m"
        raise CampaignError(f"{here}: metric = {metric!r}: unknown metric; {hint}")
    if low is None and high is None:
        raise CampaignError(f"{here}: metric {metric!r} needs min or max (or both)")
    if low is not None and high is not None and low > high:
        raise CampaignError(f"{here}: min = {low:g} is above max = {high:g}")
    if ref == EXTERNAL:
        raise CampaignError(f"{here}: relative_to = 'external': a reference runs offline; allowed: "
                            f"'{PASSIVE}' or a law")
    if ref is not None and ref != PASSIVE:
        ref = _law(ref, f"{here}: relative_to", base)
    return Expectation(metric, low, high, ref)


def _case_law(law: str | None, where: str, base: Path) -> str:
    """The case's law spec (its own or the campaign's), or EXTERNAL."""
    if law is None:
        raise CampaignError(f"{where}: missing key 'law' (and [campaign] names no law for its cases)")
    return law if law == EXTERNAL else _law(law, f"{where}: law", base)


def _check_fault(fault: str | None, where: str) -> None:
    try:
        parse_faults(fault) if fault is not None else None
    except ValueError as exc:
        raise CampaignError(f"{where}: fault = {fault!r}: {exc}") from None


def mode_conflict(law: str, fault: str | None, mode: str, diagnostics: bool = False) -> str | None:
    """Why a case with this law and fault (checked) cannot run in `mode`; None where it can."""
    if diagnostics and mode == "offline":
        return "dtc expectations read the ECU's DTCs over UDS on the bus; mode 'offline' has no bus"
    if law == EXTERNAL and mode == "offline":
        return "law = 'external' needs a bus; mode 'offline' runs the law in this process"
    if fault is not None and mode == "offline":
        return "fault: faults are injected on the bus; mode 'offline' has none"
    if fault is not None and mode == "lockstep" and {"delay", "jitter"} & set(parse_faults(fault)):
        return (f"fault = {fault!r}: delay and jitter apply in real time (mode 'realtime'); in lockstep the "
                "plant waits for every tick anyway")
    return None


def _check_calibration(overrides: dict, law: str, expect: tuple[Expectation, ...], where: str) -> None:
    """The case's calibration overrides, checked with the sections of every law it runs."""
    from mr_hil.controller.laws import calibration_sections  # lazy: the laws load numba (about 1 s)

    if overrides and law == EXTERNAL:
        raise CampaignError(f"{where}: calibration: law 'external' is your own ECU, with its own calibration")
    sections = {key: value for spec in (law, *(e.relative_to for e in expect)) if spec not in (None, PASSIVE, EXTERNAL)
                for key, value in calibration_sections(spec).items()}
    try:
        load_calibration(overrides=overrides, extra=sections)
    except CalibrationError as exc:
        raise CampaignError(f"{where}: calibration: {exc}") from None


def _road(case: dict, where: str, base: Path, params: dict) -> tuple[str, float]:
    """The case's road (a CSV path made absolute, relative to the campaign file), built once to
    check it, and how long the case runs."""
    # lazy: the car and the roads need numpy (about 0.1 s); hil-test --help must not wait
    from mr_hil.plant.params import ParameterError, load_parameters
    from mr_hil.plant.roads import BUILTIN_ROADS, RoadError, make_road

    try:
        car = load_parameters(overrides=params)
    except ParameterError as exc:
        raise CampaignError(f"{where}: params: {exc}") from None
    road, beside = case["road"], base / case["road"]
    if road.lower() not in BUILTIN_ROADS and not Path(road).is_absolute() and \
            (beside.suffix.lower() == ".csv" or beside.exists()):
        road = str(beside.resolve())
    try:
        built = make_road(road, speed_kmh=case["speed_kmh"] or car.speed_kmh, duration_s=case["duration_s"],
                          seed=case["seed"], wheelbase_m=car.wheelbase_m)
    except RoadError as exc:
        raise CampaignError(f"{where}: road: {exc}") from None
    return road, case["duration_s"] or built.default_duration_s


def _case(table, index: int, campaign: dict, base: Path, metrics: tuple[str, ...]) -> Case:
    """One [[case]], checked whole (in its own mode); `campaign` has the [campaign] mode and law."""
    if not isinstance(table, dict):
        raise CampaignError(f"[[case]] {index}: must be a table (name, road, law, expect, ...)")
    if "name" not in table:
        raise CampaignError(f"[[case]] {index}: missing key 'name' (required)")
    name = TEXT.check(table["name"], f"[[case]] {index}: name")
    where = f"[[case]] {index} {name!r}"
    v = CASE.read(table, where, CampaignError)
    law, mode = _case_law(v["law"] or campaign["law"], where, base), v["mode"] or campaign["mode"]
    _check_fault(v["fault"], where)
    conflict = mode_conflict(law, v["fault"], mode)
    if conflict:
        raise CampaignError(f"{where}: {conflict}")
    road, run_duration_s = _road(v, where, base, v["params"])
    expect = _expectations(v["expect"], where, base, metrics)
    conflict = mode_conflict(law, v["fault"], mode, any(e.dtc for e in expect))
    if conflict:
        raise CampaignError(f"{where}: {conflict}")
    _check_calibration(v["calibration"], law, expect, where)
    return Case(index, name, folder_name(name), road, law, mode, v["verdict"], v["speed_kmh"], v["duration_s"],
                v["seed"], v["fault"], v["params"], v["calibration"], expect, run_duration_s)


def _dbc(dbc: str | None, base: Path) -> str | None:
    """The campaign's contract file, relative to the campaign file (or the shipped one of that name), checked."""
    from mr_hil.canbus.codec import ContractError  # lazy: cantools (0.2 s); hil-test --help must not wait
    from mr_hil.dbc.contract import DEFAULT_DBC, Contract

    if dbc is None:
        return None
    path = base / dbc if (base / dbc).exists() or not (DEFAULT_DBC.parent / dbc).exists() else DEFAULT_DBC.parent / dbc
    try:
        Contract(path)
    except ContractError as exc:
        raise CampaignError(f"[campaign]: dbc = {dbc!r}: {exc}") from None
    return str(path.resolve())


def _rate(rate: float | None, on_bus: bool, dbc: str | None = None) -> float | None:
    # lazy: the plant's step and the contract need numpy and cantools; hil-test --help must not wait
    from mr_hil.canbus.busload import check_bus_load
    from mr_hil.dbc.contract import Contract
    from mr_hil.plant.simulate import control_every

    if rate is None:
        return None
    if rate > MAX_RATE_HZ:
        raise CampaignError(f"[campaign]: rate_hz = {rate:g}: above the controller's {MAX_RATE_HZ:g} Hz")
    try:
        control_every(rate)
        if on_bus:  # the controller refuses a rate whose commands overload the bus
            check_bus_load(Contract(dbc).bus_load(rate))
    except ValueError as exc:
        raise CampaignError(f"[campaign]: rate_hz = {rate:g}: {exc}") from None
    return rate


def load_campaign(path: str | Path, mode: str | None = None) -> Campaign:
    """Read and check a campaign file whole; `mode` (hil-test --mode) overrides every case's mode where
    the case can run in it (else the case is unfit: not run, with the reason)."""
    path = Path(path)
    data = read_toml(path, str(path), CampaignError, "campaign file")
    try:
        return _campaign(data, path, mode)
    except (CampaignError, Invalid) as exc:
        raise CampaignError(f"{path}: {exc}") from None


def _campaign(data: dict, path: Path, mode_override: str | None) -> Campaign:
    top = TOP.read(data, "", CampaignError)
    if not isinstance(top["campaign"], dict):
        raise CampaignError("missing [campaign] table (with at least name = \"...\")")
    head = HEAD.read(top["campaign"], "[campaign]", CampaignError)
    law = head["law"] if head["law"] in (None, EXTERNAL) else _law(head["law"], "[campaign]: law", path.parent)
    raw = top["case"]
    if isinstance(raw, dict):
        raise CampaignError("case must be an array of tables: write [[case]], not [case]")
    if not raw:
        raise CampaignError("no cases: add at least one [[case]] with name, road and expectations")
    metrics = metric_paths()
    cases = [_case(t, i, {"mode": head["mode"], "law": law}, path.parent, metrics) for i, t in enumerate(raw, start=1)]
    _check_names_unique(cases)
    if mode_override is not None:
        cases = [in_mode(c, mode_override) for c in cases]
    dbc = _dbc(head["dbc"], path.parent)
    rate = _rate(head["rate_hz"], any(c.mode != "offline" for c in cases if c.unfit is None), dbc)
    uds = (head["uds_request_id"], head["uds_response_id"])
    if not all(0 <= i <= 0x7FF for i in uds) or uds[0] == uds[1]:
        raise CampaignError(f"[campaign]: uds_request_id, uds_response_id = 0x{uds[0]:X}, 0x{uds[1]:X}: must be two "
                            "different 11-bit CAN ids (0x000..0x7FF)")
    return Campaign(head["name"], path, mode_override or head["mode"], rate, tuple(cases), dbc, uds)


def in_mode(case: Case, mode: str) -> Case:
    """The case run in `mode` (hil-test --mode), or left out with the reason it cannot be."""
    conflict = mode_conflict(case.law, case.fault, mode, case.diagnostics)
    return replace(case, unfit=f"not run in --mode {mode}: {conflict}") if conflict else replace(case, mode=mode)


def _check_names_unique(cases: list[Case]) -> None:
    names, folders = {}, {}
    for c in cases:
        where = f"[[case]] {c.index} {c.name!r}: name"
        if c.name in names:
            raise CampaignError(f"{where}: already used by [[case]] {names[c.name].index}; case names must be unique")
        if c.folder in folders:
            other = folders[c.folder]
            raise CampaignError(f"{where}: its folder {c.folder!r} is that of [[case]] {other.index} {other.name!r}; "
                                "names must differ in more than case and punctuation")
        names[c.name] = folders[c.folder] = c
