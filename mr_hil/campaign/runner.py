"""Running a test campaign on the bench and judging it: verdicts, junit.xml, report.md (`hil-test`,
whose command line is mr_hil.cli.hil_test).

A campaign (mr_hil.campaign.file) is a list of cases: a road, a law, a mode, settings, the verdict
it accepts and expectations on the metrics the run reports. Each case runs as the user would run it by hand:
in lockstep or real time, `controller --once` and `plant-emulator` as two processes on the bus
(only the plant when law = "external": the user's ECU is already on the bus); offline, the
closed loop in this process (`plant-emulator --law ... --quantize`). A reference an expectation
compares with (relative_to = "passive", or a law) runs offline: the same road, speed, duration,
seed and parameters (with the DBC quantization, so a law reference equals its lockstep run bit
for bit). Each case's files go to DIR/<case>/, the references' to DIR/<case>/reference-*/.

A case's first check is its runs' health: the worst of the plant's and the ECU's own verdicts
(summary.json and controller_stats.json "verdict"; a run without one counts as clean) against the
verdict the case accepts ("clean" unless it says "degraded").

A case with DTC expectations (`dtc = "C1201-87"`, `status = "confirmed"`) runs the ECU with `--uds`
(an external ECU must serve UDS itself, on the campaign's uds ids); hil-test is the tester
(udsoncan, mr_hil.diag.tester): it holds the extended session while the run goes on (so the ECU
stays up past the plant's end), reads every DTC by status mask 0xFF when the plant has exited,
and hands the session back.
"""

from __future__ import annotations

import difflib
import io
import json
import os
import shlex
import shutil
import signal
import sys
import time
from collections.abc import Callable
from contextlib import redirect_stderr, redirect_stdout
from dataclasses import dataclass, field, replace
from pathlib import Path

from mr_hil.canbus.bus import BusError, BusOptions, bus_config, describe, free_port
from mr_hil.controller.config import SCHEMA
from mr_hil.diag.dtc import status_words
from mr_hil.settings import flatten

from . import health as figures
from .file import (
    ANY_DTC,
    DTC_STATUS,
    EXTERNAL,
    MODES,
    PASSIVE,
    VERDICTS,
    Campaign,
    CampaignError,
    Case,
    Expectation,
    folder_name,
    law_label,
)
from .processes import Children, log_tail
from .report import WORDS, plot_case, status_counts, write_junit, write_report
from .tester import CaseTester

EXIT_PASSED, EXIT_FAILED, EXIT_INVALID, EXIT_INTERRUPTED = 0, 1, 2, 130
RAN_OK = (0, 3)  # the exit status of a clean or a degraded run (a fault case is degraded by design)
CONTROLLER_EXIT_S = 30.0  # after the plant's end, the controller (--once) writes its statistics and exits
OUTPUTS = ("junit.xml", "report.md")
CASE_KEYS = ("name", "road", "law", "mode", "verdict", "speed_kmh", "duration_s", "seed", "fault", "params",
             "calibration")  # case.json
VERDICT_FILES = (("plant-emulator", "summary.json"), ("controller", "controller_stats.json"))

@dataclass(frozen=True)
class HealthExpectation:
    """The verdict a case accepts, as a check beside its metric expectations."""

    accepts: str  # one of VERDICTS
    metric = "verdict"
    relative_to = min = max = None
    quantity = "run verdict"

    @property
    def limits(self) -> str:
        return "clean" if self.accepts == "clean" else "clean or degraded"


@dataclass
class Check:
    """One expectation against what was measured."""

    expectation: Expectation | HealthExpectation
    quantity: float | str | None  # the compared number: the metric, or metric / reference; a verdict word
    value: float | None  # the metric of the case
    reference: float | None  # the metric of the reference run (relative_to)
    passed: bool
    text: str

    def to_json(self) -> dict:
        e = self.expectation
        return {"metric": e.metric, "health": getattr(e, "health", False), "relative_to": e.relative_to,
                "min": e.min, "max": e.max,
                "measured": self.quantity, "value": self.value, "reference": self.reference,
                "passed": self.passed, "text": self.text}


@dataclass
class CaseResult:
    case: Case
    folder: Path
    status: str = "not run"  # passed, failed, error, interrupted, not run
    checks: list[Check] = field(default_factory=list)
    error: str | None = None
    wall_s: float = 0.0
    commands: dict = field(default_factory=dict)  # what a user would type to run it again
    exit_status: dict = field(default_factory=dict)
    verdicts: dict = field(default_factory=dict)  # the processes' own verdict lines
    health: dict = field(default_factory=dict)  # the processes' verdict words: clean, degraded, invalid
    files: dict = field(default_factory=dict)  # plant/controller -> its summary.json/controller_stats.json
    summary: dict | None = None  # the case's summary.json
    references: dict = field(default_factory=dict)  # relative_to -> (folder, summary)
    figure: Path | None = None
    dtcs: dict | None = None  # DTC code -> status byte, read from the ECU over UDS at the end (DTC expectations)
    dtc_error: str | None = None  # why they could not be read

    def fail(self, error: str) -> bool:
        """The case could not run (False, for the runner to return)."""
        self.status, self.error = "error", error
        return False

    def to_json(self, campaign: Campaign) -> dict:
        return {"campaign": campaign.name, "mode": self.case.mode,
                "case": {key: getattr(self.case, key) for key in CASE_KEYS},
                "status": self.status, "error": self.error, "wall_s": round(self.wall_s, 3),
                "checks": [k.to_json() for k in self.checks], "commands": self.commands,
                "exit_status": self.exit_status, "verdicts": self.verdicts, "health": self.health,
                "dtcs": self.dtcs, "dtc_error": self.dtc_error,
                "references": {ref: str(folder) for ref, (folder, _) in self.references.items()}}


def toml_value(value) -> str:
    """A value of the campaign file as the TOML text --set reads back (floats exactly, via repr)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value)  # a JSON string is a TOML basic string
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    raise TypeError(f"{value!r} cannot be passed on the command line")


def calibration_for(law: str, overrides: dict) -> dict:
    """The case's calibration keys that a law knows: the built-in sections and its own (a reference
    law runs with the case's calibration, minus the case law's plug-in section)."""
    from mr_hil.controller.laws import calibration_sections  # lazy: it loads numba (0.3 s); --help must not wait

    known = {*SCHEMA, *calibration_sections(law)}
    return {k: v for k, v in overrides.items() if k.partition(".")[0] in known}


def as_typed(name: str) -> str:
    """How a user types `name` here: the script beside this Python (a venv's bin/, as the quick start
    leaves it: `.venv/bin/controller`), relative to the working folder where it is inside it."""
    script = Path(sys.executable).parent / name
    if not script.exists():
        return name
    try:
        return str(script.relative_to(Path.cwd()))
    except ValueError:
        return str(script)


def _options(*pairs: tuple[str, object]) -> list[str]:
    """(flag, value) pairs as command-line options, None left out; numbers exactly (repr)."""
    return [arg for flag, value in pairs if value is not None
            for arg in (flag, value if isinstance(value, str) else repr(value))]


def _sets(flag: str, overrides: dict) -> list[str]:
    return [arg for key, value in overrides.items() for arg in (flag, f"{key}={toml_value(value)}")]


def _format(x: float, limit: float | None = None) -> str:
    """Enough digits that a value beside its limit never prints as the limit itself."""
    for digits in (4, 6, 9, 12, 17):
        text = f"{x:.{digits}g}"
        if limit is None or x == limit or float(text) != limit:
            return text
    return repr(x)


def judge(e: Expectation, metrics: dict, reference: dict | None) -> Check:
    """The expectation's verdict on a run's metrics (and its reference's)."""
    value = flatten(metrics)[e.metric]
    ref = flatten(reference)[e.metric] if e.relative_to is not None else None
    if value is None or (e.relative_to is not None and ref is None):
        who = e.metric if value is None else f"{e.metric} of the {law_label(e.relative_to)} reference"
        return Check(e, None, value, ref, False, f"{e.quantity}: not measured ({who} is undefined for this run, "
                                                  "e.g. the body never settled); limit " + e.limits)
    if e.relative_to is not None and ref == 0:
        return Check(e, None, value, ref, False, f"{e.quantity}: the {law_label(e.relative_to)} reference "
                                                 f"measures 0, so the ratio is undefined; limit {e.limits}")
    quantity = value if e.relative_to is None else value / ref
    low = e.min is not None and quantity < e.min
    high = e.max is not None and quantity > e.max
    limit = e.min if low else e.max if high else None
    shown = _format(quantity, limit)
    ratio = f" ({_format(value)} / {_format(ref)})" if e.relative_to is not None else ""
    verdict = f"{'below min' if low else 'above max'} {limit:g}" if low or high else f"within {e.limits}"
    return Check(e, quantity, value, ref, not (low or high), f"{e.quantity} = {shown}{ratio}, {verdict}")


def judge_figure(e: Expectation, files: dict) -> Check:
    """A health expectation's verdict on the figure in the processes' files."""
    value, why = figures.value(e.metric, files)
    if value is None:
        return Check(e, None, None, None, False, f"{e.metric}: {why}; limit {e.limits}")
    low, high = e.min is not None and value < e.min, e.max is not None and value > e.max
    limit = e.min if low else e.max if high else None
    verdict = f"{'below min' if low else 'above max'} {limit:g}" if low or high else f"within {e.limits}"
    return Check(e, value, value, None, not (low or high), f"{e.metric} = {_format(value, limit)}, {verdict}")


def judge_dtc(e: Expectation, dtcs: dict | None, error: str | None) -> Check:
    """A DTC expectation's verdict on the DTCs read from the ECU (code -> status byte)."""
    if dtcs is None:
        return Check(e, None, None, None, False, f"{e.quantity}: not read ({error or 'no UDS answer'}); "
                                                 f"expected {e.limits}")
    bits = DTC_STATUS[e.status]
    found = dtcs if e.metric == ANY_DTC else {e.metric: dtcs.get(e.metric, 0)}
    having = {code: s for code, s in found.items() if s & bits}
    passed = not having if e.status == "absent" else bool(having)
    if e.metric == ANY_DTC:
        shown = ", ".join(f"{code} 0x{s:02X}" for code, s in having.items()) or "none"
        text = f"{e.quantity}: {'with' if e.status != 'absent' else 'failed, pending or confirmed'}: {shown}"
        return Check(e, shown, None, None, passed, f"{text}; expected {e.limits}")
    status = found[e.metric]
    shown = f"0x{status:02X} ({', '.join(status_words(status)) or 'no bit set'})" if e.metric in dtcs else \
        "not reported (no status bit set)"
    return Check(e, shown, None, None, passed, f"{e.quantity} = {shown}; expected {e.limits}")


def verdict_word(verdict: dict | None) -> str:
    """A process's verdict (node.life.verdict) as one word; a run without one (offline) is clean."""
    if not verdict:
        return "clean"
    return "invalid" if verdict.get("invalid") else "clean" if verdict.get("clean", True) else "degraded"


def judge_health(accepts: str, health: dict, lines: dict) -> Check:
    """The worst of the processes' verdicts against the verdict the case accepts."""
    e = HealthExpectation(accepts)
    ranks = (*VERDICTS, "invalid")
    worst = max(health.values(), key=ranks.index, default="clean")
    passed = ranks.index(worst) <= ranks.index(accepts)
    bad = [f"{name}: {lines.get(name, word)}" for name, word in health.items() if ranks.index(word) > ranks.index(accepts)]
    text = f"run verdict {worst}, accepted: {e.limits}" + ("" if passed else " (" + "; ".join(bad) + ")")
    return Check(e, worst, None, None, passed, text)


@dataclass(frozen=True)
class RunOptions:
    """How the cases run, from hil-test's command line."""

    bus: BusOptions = BusOptions()  # interface None: not given (a free port of the virtual bus per case)
    wait_s: float | None = None  # how long each plant waits for the ECU (None: plant-emulator's default)
    timeseries: str = "csv"  # the time-series format of every plant run (plant-emulator --timeseries)


PlantMain = Callable[[list[str]], int]  # plant-emulator's main(argv): the offline runs, in this process


class CaseRunner:
    """Runs one case after another: the case (processes or in process), its references, the checks."""

    def __init__(self, campaign: Campaign, options: RunOptions, plant_main: PlantMain):
        self.campaign, self.options, self.plant_main = campaign, options, plant_main
        self.children = Children(env=dict(os.environ, PYTHONUNBUFFERED="1"))  # unbuffered: whole logs however they end
        self.python = [sys.executable, "-m"]

    # -- what to run -----------------------------------------------------------------------------
    def case_bus(self) -> BusOptions:
        """The bus of a case: the options given, else a free port of the host-local bus per case."""
        b = self.options.bus
        if not given(b) and not external(self.campaign.cases):
            b = replace(b, port=free_port())
        return b

    def bus_arguments(self, b: BusOptions) -> list[str]:
        return ["--bus", b.interface or "virtual"] + _options(("--channel", b.channel), ("--port", b.port),
                                                             ("--hop-limit", b.hop_limit or None))

    def dbc_arguments(self) -> list[str]:
        """The campaign's contract (dbc = "..."), for both processes and the quantized offline runs."""
        return ["--dbc", self.campaign.dbc] if self.campaign.dbc else []

    def plant_arguments(self, case: Case, out: Path) -> list[str]:
        argv = ["--road", case.road, "--out", str(out)]
        argv += _options(("--speed", case.speed_kmh), ("--duration", case.duration_s), ("--seed", case.seed),
                         ("--timeseries", None if self.options.timeseries == "csv" else self.options.timeseries))
        return argv + _sets("--set", case.params)

    def offline_arguments(self, case: Case, law: str, out: Path) -> list[str]:
        """plant-emulator with the law in the same process, quantized as on the bus."""
        argv = self.plant_arguments(case, out) + ["--law", law, "--quantize", "--quiet"] + self.dbc_arguments()
        argv += ["--rate", repr(self.campaign.rate_hz)] if self.campaign.rate_hz else []
        return argv + _sets("--set-calibration", calibration_for(law, case.calibration))

    # -- running ---------------------------------------------------------------------------------
    def run(self, result: CaseResult) -> CaseResult:
        """Run result.case, filling in `result` (also when interrupted: KeyboardInterrupt goes on)."""
        case, folder = result.case, result.folder
        if folder.exists():
            shutil.rmtree(folder)  # an earlier run of this case (checked: it has hil-test's case.json)
        folder.mkdir(parents=True)
        started = time.perf_counter()
        try:
            ok = self.run_offline(case, result) if case.mode == "offline" else self.run_on_bus(case, result)
            if ok:
                result.summary = read_summary(folder)
                ok = self.run_references(case, result)
            if ok:
                self.read_verdicts(result)
                result.checks = [judge_health(case.verdict, result.health, result.verdicts)]
                result.checks += [judge_dtc(e, result.dtcs, result.dtc_error) if e.dtc else
                                  judge_figure(e, result.files) if e.health else
                                  judge(e, result.summary["metrics"],
                                        result.references[e.relative_to][1]["metrics"] if e.relative_to else None)
                                  for e in case.expect]
                result.status = "passed" if all(k.passed for k in result.checks) else "failed"
        except KeyboardInterrupt:
            result.status, result.error = "interrupted", "interrupted (Ctrl-C or SIGTERM); the partial run's files " \
                                                         "are in " + str(folder)
            raise
        finally:
            self.children.stop_all()
            result.wall_s = time.perf_counter() - started
            self.write_case(result)
        return result

    def write_case(self, result: CaseResult) -> None:
        if result.status in ("passed", "failed"):
            try:
                result.figure = plot_case(result)
            except Exception as exc:  # a figure must not cost the verdicts
                print(f"hil-test: no figure for {result.case.name!r}: {exc!r}", file=sys.stderr)
        (result.folder / "case.json").write_text(json.dumps(result.to_json(self.campaign), indent=2) + "\n",
                                                 encoding="utf-8")

    def in_process(self, result: CaseResult, command: str, argv: list[str], folder: Path) -> int:
        """plant-emulator's own main() in this process (its output to folder/plant.log, its command line
        to result.commands[command]); its exit status."""
        result.commands[command] = shlex.join([as_typed("plant-emulator"), *argv])
        text = io.StringIO()
        with redirect_stdout(text), redirect_stderr(text):
            try:
                code = self.plant_main(argv)
            except SystemExit as exc:
                code = exc.code if isinstance(exc.code, int) else 2
        (folder / "plant.log").write_text(text.getvalue(), encoding="utf-8")
        return code

    def run_offline(self, case: Case, result: CaseResult) -> bool:
        argv = self.offline_arguments(case, case.law, result.folder)
        code = result.exit_status["plant-emulator"] = self.in_process(result, "plant-emulator", argv, result.folder)
        if code != 0:
            return result.fail(f"plant-emulator exited with {code}: {log_tail(result.folder / 'plant.log')}")
        return True

    def run_on_bus(self, case: Case, result: CaseResult) -> bool:
        folder, case_bus, rate = result.folder, self.case_bus(), self.campaign.rate_hz
        bus = self.bus_arguments(case_bus) + self.dbc_arguments()
        lockstep = case.mode == "lockstep"
        plant_argv = self.plant_arguments(case, folder) + bus + (["--lockstep"] if lockstep else [])
        plant_argv += _options(("--rate", rate if lockstep else None), ("--fault", case.fault),
                               ("--wait", self.options.wait_s))
        controller = None
        if case.law != EXTERNAL:
            argv = ["--law", case.law, "--once", "--out", str(folder)] + bus + _options(("--wait", self.options.wait_s))
            argv += (["--rate", repr(rate)] if rate else []) + _sets("--set", case.calibration)
            argv += ["--uds", "--uds-ids", "0x{:X},0x{:X}".format(*self.campaign.uds_ids)] if case.diagnostics else []
            result.commands["controller"] = shlex.join([as_typed("controller"), *argv])
            controller = self.children.start([*self.python, "mr_hil.cli.controller", *argv], folder / "controller.log")
        result.commands["plant-emulator"] = shlex.join([as_typed("plant-emulator"), *plant_argv])
        code = result.exit_status["plant-emulator"] = self.run_plant(case, plant_argv, case_bus, result, controller)
        timeout = plant_timeout(case)
        if code is None:
            return result.fail(f"plant-emulator did not finish within {timeout:g} s")
        if controller is not None:
            if code not in RAN_OK:
                controller.stop()  # the plant gave up: --once would wait for the next run
            c_code = result.exit_status["controller"] = controller.wait(CONTROLLER_EXIT_S)
            if c_code is None:
                return result.fail(f"the controller did not exit {CONTROLLER_EXIT_S:g} s after the plant's end")
        self.read_verdicts(result)
        if code not in RAN_OK:
            hint = " (is your ECU running on this bus? it must serve one run per case)" \
                if case.law == EXTERNAL and code == 1 else ""
            return result.fail(f"plant-emulator exited with {code}: {log_tail(folder / 'plant.log')}{hint}")
        if controller is not None and result.exit_status["controller"] not in RAN_OK:
            return result.fail(f"controller exited with {result.exit_status['controller']}: {log_tail(controller.log)}")
        return True

    def run_plant(self, case: Case, argv: list[str], bus: BusOptions, result: CaseResult, controller=None) -> int | None:
        """The plant of a case to its end (its exit status; None when it did not finish in time), with
        the ECU's DTCs read at the end over UDS where the case expects DTCs (campaign.tester)."""
        log = result.folder / "plant.log"
        if not case.diagnostics:
            return self.children.start([*self.python, "mr_hil.cli.plant_emulator", *argv], log).wait(plant_timeout(case))
        tester = CaseTester(resolved(bus), self.campaign.uds_ids)
        try:
            alive = (lambda: controller.popen.poll() is None) if controller is not None else (lambda: True)
            if not tester.prepare(clear=case.law == EXTERNAL, alive=alive):
                result.dtc_error = tester.error
            plant = self.children.start([*self.python, "mr_hil.cli.plant_emulator", *argv], log)
            code = tester.hold(plant, plant_timeout(case))
            result.dtcs, result.dtc_error = tester.dtcs, result.dtc_error or tester.error
        finally:
            tester.close()
        return code

    def read_verdicts(self, result: CaseResult) -> None:
        """The processes' verdicts (lines and words) from the files they wrote."""
        for (name, file), process in zip(VERDICT_FILES, figures.FILES):
            try:
                data = json.loads((result.folder / file).read_text(encoding="utf-8"))
            except (OSError, ValueError):
                continue
            result.files[process] = data
            verdict = data.get("verdict")
            result.health[name] = verdict_word(verdict)
            if verdict and verdict.get("line"):
                result.verdicts[name] = verdict["line"]

    def run_references(self, case: Case, result: CaseResult) -> bool:
        for ref in case.references:
            label = law_label(ref)
            folder = result.folder / f"reference-{folder_name(label)}"
            argv = self.plant_arguments(case, folder) + ["--quiet"] if ref == PASSIVE else \
                self.offline_arguments(case, ref, folder)
            folder.mkdir()
            code = self.in_process(result, f"reference {label}", argv, folder)
            if code != 0:
                return result.fail(f"the {label} reference run exited with {code}: {log_tail(folder / 'plant.log')}")
            result.references[ref] = (folder, read_summary(folder))
        return True


def plant_timeout(case: Case) -> float:
    return 300.0 + 10.0 * case.run_duration_s  # start-up on a loaded machine, then the run


def read_summary(folder: Path) -> dict:
    """A run's summary.json; KeyboardInterrupt if that run was interrupted (Ctrl-C goes on)."""
    summary = json.loads((folder / "summary.json").read_text(encoding="utf-8"))
    if summary.get("interrupted"):
        raise KeyboardInterrupt
    return summary


def given(bus: BusOptions) -> bool:
    """Whether hil-test was given a bus (--bus, --channel or --port)."""
    return bus.interface is not None or bus.channel is not None or bus.port is not None


def resolved(bus: BusOptions) -> BusOptions:
    """The bus the options name: virtual where --bus is not given."""
    return replace(bus, interface=bus.interface or "virtual")


def selected(campaign: Campaign, names: list[str] | None) -> list[Case]:
    """The cases named (all without names) that can run in their mode; an unknown name is refused with
    the nearest one, and so is a named case that cannot run in --mode."""
    known = {c.name: c for c in campaign.cases}
    for name in names or []:
        if name not in known:
            near = difflib.get_close_matches(name, known, n=1, cutoff=0.5)
            raise CampaignError(f"--case {name!r}: no such case in {campaign.path}"
                                + (f"; did you mean {near[0]!r}?" if near else f"; cases: {', '.join(known)}"))
        if known[name].unfit:
            raise CampaignError(f"--case {name!r}: {known[name].unfit}")
    return [c for c in campaign.cases if (not names or c.name in names) and c.unfit is None]


def external(cases) -> bool:
    return any(c.law == EXTERNAL for c in cases)


def check_options(options: RunOptions, cases: list[Case]) -> None:
    """Bus options and --wait only where there is a bus, and a bus that resolves."""
    if all(c.mode == "offline" for c in cases):
        if given(options.bus) or options.bus.hop_limit or options.wait_s is not None:
            raise CampaignError("bus options and --wait do not apply to mode 'offline' (no bus: every case to run "
                                "is offline)")
        return
    try:
        bus_config(resolved(options.bus))
    except BusError as exc:
        raise CampaignError(str(exc)) from None


def bus_phrase(bus: BusOptions, cases: list[Case]) -> str:
    """How the cases run: "lockstep, on the host-local virtual bus (...)", "offline (...)" or both."""
    modes = [m for m in MODES if any(c.mode == m for c in cases)]
    on_bus = [m for m in modes if m != "offline"]
    where = "host-local virtual bus (a free port per case)" if not given(bus) and not external(cases) \
        else describe(resolved(bus))
    phrases = [f"{' and '.join(on_bus)}, on the {where}"] if on_bus else []
    return "; ".join(phrases + (["offline (in this process, DBC quantization)"] if "offline" in modes else []))


def check_folders(out: Path, cases: list[Case]) -> None:
    """A case folder hil-test did not write (no case.json) is never replaced."""
    for case in cases:
        folder = out / case.folder
        if folder.exists() and (not folder.is_dir() or (any(folder.iterdir()) and not (folder / "case.json").exists())):
            raise CampaignError(f"--out {out}: {folder} exists and was not written by hil-test (no case.json); "
                                "choose another --out")


def checked_cases(campaign: Campaign, names: list[str] | None, options: RunOptions, out: Path) -> list[Case]:
    """The cases to run (named, or all), checked with the options and the output folder (CampaignError)."""
    cases = selected(campaign, names)
    check_options(options, cases)
    check_folders(out, cases)
    return cases


def run_campaign(campaign: Campaign, cases: list[Case], out: Path, runner: CaseRunner, progress) -> int:
    """Run `cases` (from checked_cases) into `out`; the exit status.
    progress: advance(n, note), message(note), finish(note), e.g. mr_hil.cli.progress.Progress."""
    # lazy: the kernels load numba (0.3 s), node.life python-can and cantools; hil-test --help and a refused
    # file must not wait
    from mr_hil import jit
    from mr_hil.controller import laws
    from mr_hil.node.life import interrupt_on_sigterm
    from mr_hil.offline import closed_loop
    from mr_hil.plant import simulate

    jit.warm(lambda: (simulate.warm(), laws.warm(), closed_loop.warm()), "hil-test")  # once, for every process
    out.mkdir(parents=True, exist_ok=True)
    unfit = sum(c.unfit is not None for c in campaign.cases)
    print(f"hil-test: {campaign.name!r} ({campaign.path}): {len(cases)} of {len(campaign.cases)} cases"
          + (f" ({unfit} cannot run in --mode {campaign.mode})" if unfit else "")
          + f", {bus_phrase(runner.options.bus, cases)}; outputs in {out}", flush=True)
    results = {c.name: CaseResult(c, out / c.folder, error=c.unfit) for c in campaign.cases}
    previous = interrupt_on_sigterm()
    interrupted = False
    started = time.perf_counter()
    try:
        for i, case in enumerate(cases, start=1):
            progress.message(f"case {i}/{len(cases)}: {case.name} ({law_label(case.law)}, {Path(case.road).name}, "
                             f"{case.run_duration_s:g} s)")
            result = runner.run(results[case.name])
            progress.advance(1, f"{result.status} {case.name}")
            print_result(result)
    except KeyboardInterrupt:
        interrupted = True
    finally:
        runner.children.stop_all()
        signal.signal(signal.SIGTERM, previous)
    wall = time.perf_counter() - started
    progress.finish("interrupted" if interrupted else "done")
    everything = list(results.values())
    write_junit(campaign, everything, out / "junit.xml", wall)
    write_report(campaign, everything, out / "report.md", wall)
    n = status_counts(everything)
    print(f"hil-test: {n['passed']} passed, {n['failed']} failed, {n['error']} could not run"
          f" of {len(everything) - n['not run']} cases" + (" (INTERRUPTED)" if interrupted else "")
          + f" in {wall:.1f} s; wrote " + " and ".join(str(out / f) for f in OUTPUTS), flush=True)
    if interrupted:
        return EXIT_INTERRUPTED
    return EXIT_PASSED if n["failed"] == n["error"] == 0 else EXIT_FAILED


def print_result(result: CaseResult) -> None:
    """A case's verdict on the terminal (a case that ran: passed, failed or error)."""
    lines = [f"{WORDS[result.status]:<5} {result.case.name}  ({result.wall_s:.1f} s)"]
    lines += [f"      {'ok  ' if k.passed else 'FAIL'} {k.text}" for k in result.checks]
    lines += [f"      {result.error}"] if result.error else []
    lines += [f"      {name}: {line}" for name, line in result.verdicts.items() if line != "run clean"]
    print("\n".join(lines), flush=True)

