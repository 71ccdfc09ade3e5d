"""hil-test: campaigns run on the bench and judged; junit.xml and report.md; bad files refused by key."""

import json
import os
import shlex
import shutil
import signal
import subprocess
import sys
import textwrap
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

from mr_hil.campaign.runner import toml_value
from mr_hil.canbus.bus import free_port
from mr_hil.cli.hil_test import main
from mr_hil.controller.config import load_calibration
from mr_hil.controller.laws import calibration_sections
from mr_hil.dbc.contract import Contract
from mr_hil.offline.closed_loop import run_law
from mr_hil.plant.params import load_parameters
from mr_hil.plant.roads import make_road
from mr_hil.plant.simulate import simulate

ROOT = Path(__file__).resolve().parents[2]
ENV = dict(os.environ, CI="true", PYTHONUNBUFFERED="1")


def campaign(tmp_path, text: str, name: str = "campaign.toml") -> Path:
    path = tmp_path / name
    path.write_text(textwrap.dedent(text))
    return path


def junit_cases(out: Path) -> list:
    root = ET.parse(out / "junit.xml").getroot()
    assert root.tag == "testsuites" and len(root.findall("testsuite")) == 1
    return root.findall("testsuite/testcase")


def summary(folder: Path) -> dict:
    return json.loads((folder / "summary.json").read_text())


def test_passing_lockstep_campaign_runs_controller_and_plant_with_the_cases_settings(tmp_path, capsys):
    path = campaign(tmp_path, """
        [campaign]
        name = "passing"
        law = "pid"

        [[case]]
        name = "pid, heavier car, softer gain"
        road = "bump1"
        duration_s = 1.5
        params = { "body.mass_kg" = 1300.0 }
        calibration = { pid = { p_v_per_m = 50.0 } }   # a nested table is the same dotted key

        [[case.expect]]
        metric = "peak_heave_m"
        max = 1.0
        relative_to = "passive"

        [[case]]
        name = "skyhook on-off on bump2"
        road = "bump2"
        duration_s = 1.0
        law = "skyhook-onoff"

        [[case.expect]]
        metric = "corners.FL.peak_deflection_m"
        min = 0.001
        max = 0.2
        """)
    out = tmp_path / "out"
    assert main([str(path), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "PASS  pid, heavier car, softer gain" in printed and "2 passed, 0 failed" in printed

    cases = junit_cases(out)
    assert [c.get("name") for c in cases] == ["pid, heavier car, softer gain", "skyhook on-off on bump2"]
    assert not any(c.find(kind) is not None for c in cases for kind in ("failure", "error", "skipped"))

    folder = out / "pid-heavier-car-softer-gain"
    run, stats = summary(folder), json.loads((folder / "controller_stats.json").read_text())
    assert run["mode"] == "lockstep" and run["verdict"]["clean"] and stats["verdict"]["clean"]
    assert stats["law"]["gains"]["p_v_per_m"] == 50.0  # the calibration reached the ECU process
    # The lockstep run is the offline run of the same car and gains with the DBC quantization, bit for bit:
    # the parameters reached the plant process too.
    car = load_parameters(overrides={"body.mass_kg": 1300.0})
    road = make_road("bump1", duration_s=1.5, wheelbase_m=car.wheelbase_m)
    offline, _ = run_law(car, road, "pid", load_calibration(overrides={"pid.p_v_per_m": 50.0}), duration_s=1.5,
                         contract=Contract())
    assert run["states_sha256"] == offline.fingerprint()
    # The reference is the passive car with the same parameters, and the check is the ratio of the two.
    passive = simulate(car, road, damper="passive", duration_s=1.5).metrics()["peak_heave_m"]
    reference = summary(folder / "reference-passive")
    assert reference["metrics"]["peak_heave_m"] == passive
    health, check = json.loads((folder / "case.json").read_text())["checks"]
    assert health["measured"] == "clean" and health["passed"]  # both processes said "run clean"
    assert check["measured"] == run["metrics"]["peak_heave_m"] / passive and check["passed"]

    report = (out / "report.md").read_text()
    assert "**2 of 2 cases passed**" in report
    assert "| pid, heavier car, softer gain | lockstep | `pid` | bump1 | clean | **PASS** |" in report
    assert "![pid, heavier car, softer gain](pid-heavier-car-softer-gain/figure.png)" in report
    assert (folder / "figure.png").stat().st_size > 10_000
    assert {"timeseries.csv", "plant.log", "controller.log", "case.json"} <= {p.name for p in folder.iterdir()}
    # "Run by hand" as a user types it here: the commands beside this Python (the venv's), which exist
    commands = json.loads((folder / "case.json").read_text())["commands"]
    for line in commands.values():
        assert (Path.cwd() / shlex.split(line)[0]).is_file() and shlex.split(line)[0] in report, line


def test_failing_campaign_exits_1_and_junit_names_metric_limit_and_measured_value(tmp_path, capsys):
    path = campaign(tmp_path, """
        [campaign]
        name = "failing"
        mode = "offline"
        law = "fuzzy"

        [[case]]
        name = "fuzzy, paper gains, bump1"
        road = "bump1"

        [[case.expect]]
        metric = "peak_heave_m"
        max = 1.0
        relative_to = "passive"

        [[case.expect]]
        metric = "peak_heave_m"
        min = 0.1

        [[case]]
        name = "pid passes"
        road = "bump1"
        law = "pid"
        duration_s = 2

        [[case.expect]]
        metric = "peak_heave_m"
        max = 0.04
        """)
    out = tmp_path / "out"
    assert main([str(path), "--out", str(out)]) == 1
    assert "1 passed, 1 failed" in capsys.readouterr().out
    cases = junit_cases(out)
    assert len(cases) == 2 and cases[1].find("failure") is None
    failure = cases[0].find("failure")
    case, passive = summary(out / "fuzzy-paper-gains-bump1"), summary(out / "fuzzy-paper-gains-bump1/reference-passive")
    value, ref = case["metrics"]["peak_heave_m"], passive["metrics"]["peak_heave_m"]
    assert value / ref > 1.0  # the paper's fuzzy gains are worse than passive on bump1 (README)
    message = failure.get("message")
    assert f"peak_heave_m / passive = {value / ref:.4g}" in message and "above max 1" in message
    assert f"peak_heave_m = {value:.4g}, below min 0.1" in message
    root = ET.parse(out / "junit.xml").getroot()
    assert root.get("tests") == "2" and root.get("failures") == "1" and root.get("errors") == "0"
    assert "**FAIL**" in (out / "report.md").read_text()


BASE = """
    [campaign]
    name = "base"
    mode = "offline"
    law = "pid"

    [[case]]
    name = "one"
    road = "bump1"
    duration_s = 1

    [[case.expect]]
    metric = "peak_heave_m"
    max = 1.0
    relative_to = "passive"
    """


@pytest.mark.parametrize("old,new,message", [
    ('[campaign]', '[campaigns]', "unknown top-level key 'campaigns'; did you mean 'campaign'?"),
    ('law = "pid"\n', 'law = "pid"\nrate = 500\n', "[campaign]: unknown key 'rate'; did you mean 'rate_hz'?"),
    ('duration_s = 1', 'duraton_s = 1', "[[case]] 1 'one': unknown key 'duraton_s'; did you mean 'duration_s'?"),
    ('max = 1.0', 'maximum = 1.0', "expect 1: unknown key 'maximum'; did you mean 'max'?"),
    ('"peak_heave_m"', '"corners.FL.peak_deflection"',
     "metric = 'corners.FL.peak_deflection': unknown metric; did you mean 'corners.FL.peak_deflection_m'?"),
    ('"peak_heave_m"', '"corners.XX.peak_deflection_m"', "metric = 'corners.XX.peak_deflection_m': unknown metric"),
    ('duration_s = 1', 'duration_s = "long"', "duration_s = 'long': must be a finite number"),
    ('duration_s = 1', 'duration_s = -1', "duration_s = -1: must be a positive number"),
    ('duration_s = 1', 'seed = 1.5', "seed = 1.5: must be a whole number >= 0"),
    ('max = 1.0', 'max = "low"', "max = 'low': must be a finite number"),
    ('max = 1.0', 'min = 2.0\nmax = 1.0', "min = 2 is above max = 1"),
    ('max = 1.0\n', '', "metric 'peak_heave_m' needs min or max (or both)"),
    ('relative_to = "passive"', 'relative_to = "external"', "relative_to = 'external'"),
    ('mode = "offline"', 'mode = "fast"', "mode = 'fast'; allowed: lockstep, realtime, offline"),
    ('law = "pid"', 'law = "fuzy"', "[campaign]: law: unknown law 'fuzy'"),
    ('law = "pid"', 'law = "no_such_file.py:Law"', "no_such_file.py"),
    ('duration_s = 1', 'duration_s = 1\nparams = { "body.mas_kg" = 1300.0 }',
     "params: parameter override 'body.mas_kg': unknown key; did you mean 'body.mass_kg'?"),
    ('duration_s = 1', 'duration_s = 1\ncalibration = { "pid.p_v_per_m" = -5.0 }',
     "calibration: calibration override 'pid.p_v_per_m' = -5.0 must be >= 0"),
    ('duration_s = 1', 'duration_s = 1\nparams = 1300', "params = 1300: must be a table of dotted keys"),
    ('duration_s = 1', 'duration_s = 1\nfault = "loss=0.05"', "fault: faults are injected on the bus"),
    ('road = "bump1"', 'road = "bump9"', "road: unknown road 'bump9'"),
    ('road = "bump1"', 'road = "missing.csv"', "missing.csv: no such road file"),
    ('road = "bump1"\n', '', "missing key 'road' (required)"),
    ('name = "one"', 'name = ""', "name = '': must be a non-empty string"),
    ('[[case]]', '[case]', "write [[case]], not [case]"),
    ('duration_s = 1', 'duration_s = 1\nmode = "fast"', "[[case]] 1 'one': mode = 'fast'; allowed: lockstep, realtime"),
    ('duration_s = 1', 'duration_s = 1\nverdict = "dirty"', "verdict = 'dirty'; allowed: clean, degraded"),
    ('duration_s = 1', 'duration_s = 1\nmode = "lockstep"\nfault = "delay=5"', "delay and jitter apply in real time"),
    ('max = 1.0', 'max = 1.0 = 2', "not valid TOML"),
])
def test_invalid_campaign_exits_2_with_one_line_naming_the_key(tmp_path, capsys, old, new, message):
    assert old in BASE
    path = campaign(tmp_path, BASE.replace(old, new, 1))
    assert main([str(path), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and err.count("\n") == 0, err
    assert err.startswith(f"hil-test: {path}")
    assert not (tmp_path / "out").exists()  # nothing ran


MIXED = BASE + """
    [[case]]
    name = "lossy bus"
    road = "bump1"
    mode = "lockstep"
    fault = "loss=0.05"
    verdict = "degraded"

    [[case]]
    name = "jittery bus"
    road = "bump1"
    mode = "realtime"
    fault = "jitter=2"
    verdict = "degraded"
    """


def test_mode_filters_the_cases_that_can_run_in_it_without_refusing_the_others(tmp_path, capsys):
    path, out = campaign(tmp_path, MIXED), tmp_path / "out"
    assert main([str(path), "--mode", "offline", "--out", str(out), "--quiet"]) == 0  # BASE's offline case "one"
    printed = capsys.readouterr().out
    assert "1 of 3 cases (2 cannot run in --mode offline)" in printed and "1 passed, 0 failed" in printed
    cases = {c.get("name"): c for c in junit_cases(out)}
    assert cases["one"].find("skipped") is None and cases["one"].find("failure") is None
    assert "not run in --mode offline: fault: faults are injected on the bus" in \
        cases["lossy bus"].find("skipped").get("message")
    assert json.loads((out / "one" / "case.json").read_text())["mode"] == "offline"
    assert not (out / "lossy-bus").exists()
    # --case filters without --mode: the fault cases are not refused, they are just not selected
    assert main([str(path), "--case", "one", "--out", str(tmp_path / "one"), "--quiet"]) == 0
    # a case named with --case that cannot run in --mode is refused, naming why
    assert main([str(path), "--mode", "offline", "--case", "lossy bus", "--out", str(tmp_path / "no")]) == 2
    err = capsys.readouterr().err.strip()
    assert err == "hil-test: --case 'lossy bus': not run in --mode offline: fault: faults are injected on the bus; " \
                  "mode 'offline' has none"
    assert main([str(path), "--mode", "lockstep", "--case", "jittery bus", "--out", str(tmp_path / "no")]) == 2
    assert "delay and jitter apply in real time" in capsys.readouterr().err
    assert not (tmp_path / "no").exists()


BROKEN_LAW = """
import numpy as np
from mr_hil.controller.laws import Law

class SometimesRaises(Law):  # on-off skyhook that raises on every 100th call (fail-safe for those ticks)
    name = "sometimes-raises"
    calls = 0
    def voltage(self, dt_s, m, ok):
        self.calls += 1
        if self.calls % 100 == 0:
            raise RuntimeError("boom")
        return np.where(m["body_vel_m_s"] * m["deflection_rate_m_s"] > 0, self.cal.voltage_max_v, 0.0)
"""


def test_a_case_expects_a_clean_run_unless_it_says_what_it_tolerates(tmp_path, capsys):
    """A law that fails now and then: the ECU says DEGRADED, the plant "run clean"; the case fails on the
    ECU's verdict unless it accepts a degraded run. Cases of two modes in one campaign."""
    (tmp_path / "broken.py").write_text(BROKEN_LAW)
    path = campaign(tmp_path, """
        [campaign]
        name = "health"
        mode = "offline"
        law = "broken.py:SometimesRaises"

        [[case]]
        name = "pid offline"
        road = "bump1"
        duration_s = 1
        law = "pid"

        [[case]]
        name = "broken law"
        road = "bump1"
        duration_s = 1
        mode = "lockstep"

        [[case.expect]]
        metric = "peak_heave_m"
        max = 1.0

        [[case]]
        name = "broken law, degraded accepted"
        road = "bump1"
        duration_s = 1
        mode = "lockstep"
        verdict = "degraded"
        """)
    out = tmp_path / "out"
    assert main([str(path), "--out", str(out), "--quiet"]) == 1
    printed = capsys.readouterr().out
    assert "2 passed, 1 failed" in printed
    assert summary(out / "pid-offline")["mode"] != "lockstep" and summary(out / "broken-law")["mode"] == "lockstep"
    stats = json.loads((out / "broken-law" / "controller_stats.json").read_text())
    assert not stats["verdict"]["clean"] and stats["law_faults"] > 0
    cases = {c.get("name"): c for c in junit_cases(out)}
    message = cases["broken law"].find("failure").get("message")
    assert message.startswith("run verdict degraded, accepted: clean (plant-emulator: run DEGRADED: the controller "
                              "reported law faults")  # the plant takes the ECU's report, and so does the case
    assert "controller: run DEGRADED: the law failed on" in message
    assert "peak_heave_m" not in message  # the metric held: only the health failed
    assert cases["broken law, degraded accepted"].find("failure") is None
    assert cases["pid offline"].find("failure") is None
    record = json.loads((out / "broken-law" / "case.json").read_text())
    assert record["mode"] == "lockstep" and record["health"]["controller"] == "degraded"
    assert record["checks"][0]["measured"] == "degraded" and not record["checks"][0]["passed"]
    report = (out / "report.md").read_text()
    assert "modes **offline** 1, **lockstep** 2" in report
    assert "| broken law | lockstep | `broken.py:SometimesRaises` | bump1 | degraded | **FAIL** |" in report


def test_a_case_can_limit_single_health_figures_of_either_process(tmp_path, capsys):
    """A fault case that tolerates a degraded run but not just any: limits on the ECU's fail-safe ticks
    and rejected frames (one held, one not), on the plant's unanswered ticks; a real-time figure in a
    lockstep case is a failed check that says so."""
    path = campaign(tmp_path, """
        [campaign]
        name = "health figures"
        law = "pid"

        [[case]]
        name = "loss tolerated within limits"
        road = "bump1"
        duration_s = 1
        fault = "loss=0.05,corrupt=0.01"
        seed = 1
        verdict = "degraded"

        [[case.expect]]
        health = "controller.failsafe_ticks.FL"
        max = 1000

        [[case.expect]]
        health = "controller.frames_rejected.crc"
        max = 2

        [[case.expect]]
        health = "controller.frames_rejected.range"
        max = 0

        [[case.expect]]
        health = "plant.loop.unanswered_ticks.RR"
        max = 0

        [[case.expect]]
        health = "plant.loop.late_steps"
        max = 0
        """)
    out = tmp_path / "out"
    assert main([str(path), "--out", str(out), "--quiet"]) == 1
    checks = {c["metric"]: c for c in json.loads((out / "loss-tolerated-within-limits" / "case.json")
                                                   .read_text())["checks"][1:]}
    stats = json.loads((out / "loss-tolerated-within-limits" / "controller_stats.json").read_text())
    assert checks["controller.failsafe_ticks.FL"]["passed"]
    assert checks["controller.failsafe_ticks.FL"]["measured"] == stats["failsafe_ticks"]["FL"] > 0
    assert not checks["controller.frames_rejected.crc"]["passed"]  # the injected bit flips: more than 2
    assert checks["controller.frames_rejected.range"]["passed"]  # none rejected: a counter absent is 0
    assert checks["controller.frames_rejected.range"]["measured"] == 0
    assert checks["plant.loop.unanswered_ticks.RR"]["passed"]
    late = checks["plant.loop.late_steps"]
    assert not late["passed"] and "not in the plant's summary.json" in late["text"] and "real time" in late["text"]


@pytest.mark.parametrize("expect, message", [
    ('health = "controller.failsafe_tick.FL"\nmax = 1', "did you mean 'controller.failsafe_ticks.FL'?"),
    ('health = "controller.law_faults"', "needs min or max"),
    ('health = "controller.law_faults"\nmetric = "peak_heave_m"\nmax = 1', "metric or health, not both"),
    ('health = "controller.law_faults"\nmax = 1\nrelative_to = "passive"', "relative_to applies to a metric"),
])
def test_a_bad_health_expectation_is_refused_with_one_line(tmp_path, capsys, expect, message):
    path = campaign(tmp_path, f"""
        [campaign]
        name = "bad"
        law = "pid"

        [[case]]
        name = "c"
        road = "bump1"

        [[case.expect]]
        {expect}
        """.replace("\n", "\n        "))
    assert main([str(path), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0] and "expect 1" in err[0], err


def test_duplicate_case_names_and_folders_are_refused(tmp_path, capsys):
    case = BASE[BASE.index("[[case]]"):]
    path = campaign(tmp_path, BASE + case)
    assert main([str(path)]) == 2
    assert "[[case]] 2 'one': name: already used by [[case]] 1" in capsys.readouterr().err
    path = campaign(tmp_path, BASE + case.replace('"one"', '"One!"'))
    assert main([str(path)]) == 2
    assert "its folder 'one' is that of [[case]] 1 'one'" in capsys.readouterr().err


def test_options_that_do_not_fit_are_refused(tmp_path, capsys):
    path = campaign(tmp_path, BASE)
    assert main([str(path), "--case", "onee"]) == 2
    assert "--case 'onee': no such case" in capsys.readouterr().err and True
    assert main([str(path), "--port", "47001"]) == 2
    assert "bus options and --wait do not apply to mode 'offline'" in capsys.readouterr().err
    assert main([str(path), "--mode", "lockstep", "--bus", "nosuchbus"]) == 2
    assert "--bus 'nosuchbus' is not a python-can interface" in capsys.readouterr().err
    foreign = tmp_path / "out" / "one"
    foreign.mkdir(parents=True)
    (foreign / "notes.txt").write_text("mine")
    assert main([str(path), "--out", str(tmp_path / "out")]) == 2
    assert "was not written by hil-test" in capsys.readouterr().err and (foreign / "notes.txt").exists()


def test_plugin_law_from_a_file_relative_to_the_campaign_with_its_own_calibration(tmp_path):
    (tmp_path / "laws").mkdir()
    shutil.copy(ROOT / "examples" / "plugin_law.py", tmp_path / "laws" / "hybrid.py")
    path = campaign(tmp_path, """
        [campaign]
        name = "plug-in"
        law = "laws/hybrid.py:HybridOnOff"

        [[case]]
        name = "hybrid as pure skyhook"
        road = "bump1"
        duration_s = 1.0
        calibration = { "hybrid.alpha" = 1.0 }

        [[case.expect]]   # alpha = 1 is on-off skyhook: the same car as the built-in law
        metric = "peak_heave_m"
        min = 1.0
        max = 1.0
        relative_to = "skyhook-onoff"
        """)
    out = tmp_path / "out"
    assert main([str(path), "--out", str(out)]) == 0
    folder = out / "hybrid-as-pure-skyhook"
    stats = json.loads((folder / "controller_stats.json").read_text())
    assert stats["law"]["name"] == "hybrid-onoff" and stats["law"]["settings"] == {"hybrid": {"alpha": 1.0,
                                                                                              "low_voltage_v": 0.0}}
    law = f"{tmp_path / 'laws' / 'hybrid.py'}:HybridOnOff"
    cal = load_calibration(overrides={"hybrid.alpha": 1.0}, extra=calibration_sections(law))
    offline, _ = run_law(load_parameters(), make_road("bump1", duration_s=1.0), law, cal, duration_s=1.0,
                         contract=Contract())
    assert summary(folder)["states_sha256"] == offline.fingerprint()
    assert summary(folder / "reference-skyhook-onoff")["law"]["name"] == "skyhook-onoff"


def test_external_ecu_on_the_campaigns_port(tmp_path):
    port = str(free_port())
    ecu = subprocess.Popen([sys.executable, str(ROOT / "examples" / "external_ecu.py"), "--port", port, "--wait", "120"],
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=ENV, start_new_session=True)
    try:
        path = campaign(tmp_path, """
            [campaign]
            name = "my ECU"
            law = "external"

            [[case]]
            name = "my skyhook ECU on bump1"
            road = "bump1"
            duration_s = 1.0

            [[case.expect]]   # the example ECU is on-off skyhook: exactly the built-in law's car
            metric = "peak_heave_m"
            min = 1.0
            max = 1.0
            relative_to = "skyhook-onoff"
            """)
        out = tmp_path / "out"
        assert main([str(path), "--out", str(out), "--port", port]) == 0
        ecu_out, _ = ecu.communicate(timeout=60)
        assert ecu.returncode == 0 and "plant finished" in ecu_out
    finally:
        os.killpg(ecu.pid, signal.SIGKILL) if ecu.poll() is None else None
        ecu.wait()
    folder = out / "my-skyhook-ecu-on-bump1"
    run = summary(folder)
    assert run["mode"] == "lockstep" and f":{port}," in run["bus"] and run["verdict"]["clean"]
    assert not (folder / "controller_stats.json").exists()  # hil-test started no ECU of its own
    assert "controller" not in json.loads((folder / "case.json").read_text())["commands"]


def test_the_papers_claims_and_the_verdicts_this_bench_measures(tmp_path, capsys):
    out = tmp_path / "paper"
    assert main([str(ROOT / "campaigns" / "paper.toml"), "--mode", "offline", "--out", str(out), "--quiet"]) == 1
    verdicts = {c.get("name"): c.find("failure") is None for c in junit_cases(out)}
    assert verdicts == {
        "PID better than passive on bump1": True, "PID better than passive on bump2": True,
        "fuzzy better than passive on bump1": False,  # +2.2 %: the paper's gains saturate the FLC
        "fuzzy better than passive on bump2": True,
        "fuzzy better than PID on bump1": False, "fuzzy better than PID on bump2": False,
    }
    assert "campaigns/paper.toml" in (ROOT / "docs" / "guide" / "laws.md").read_text()


def test_values_reach_the_command_line_exactly():
    from mr_hil.cli.options import override

    for value in (1300.0, 1e-05, 2.5e6, 0.1 + 0.2, 7, [25.0, 25.0, 30.5, 25.0], "one-sided", 'a "quoted" one'):
        assert override(f"a.b={toml_value(value)}") == ("a.b", value)


def test_set_options_override_single_keys_on_both_commands(tmp_path, capsys):
    from mr_hil.cli.controller import main as controller_main
    from mr_hil.cli.plant_emulator import main as plant_main

    assert plant_main(["--road", "bump1", "--duration", "0.2", "--set", "body.mass_kg=1300", "--law", "pid",
                       "--set-calibration", "pid.voltage_map=one-sided", "--out", str(tmp_path), "--quiet"]) == 0
    run = summary(tmp_path)
    assert "'body.mass_kg': 1300" in run["parameters"] and "'pid.voltage_map': 'one-sided'" in run["law"]["calibration"]
    assert run["law"]["gains"]["voltage_map"] == "one-sided"
    for command, argv, message in (
            (plant_main, ["--road", "bump1", "--set", "body.mas_kg=1"], "did you mean 'body.mass_kg'?"),
            (plant_main, ["--road", "bump1", "--set", "mass"], "expected SECTION.KEY=VALUE"),
            (plant_main, ["--road", "bump1", "--set-calibration", "pid.p_v_per_m=1"], "--set-calibration does not apply"),
            (controller_main, ["--set", "pid.p_v_per_m=-1"], "calibration override 'pid.p_v_per_m' = -1 must be >= 0")):
        with pytest.raises(SystemExit) as exc:
            command(argv)
        assert exc.value.code == 2 and message in capsys.readouterr().err


def _processes_with(text: str) -> list[int]:
    """Pids whose command line contains `text`."""
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                if text in (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace"):
                    found.append(int(entry.name))
            except OSError:
                pass
    return found


def test_ctrl_c_stops_the_processes_and_writes_what_was_run(tmp_path):
    port = str(free_port())
    path = campaign(tmp_path, """
        [campaign]
        name = "long"
        law = "pid"

        [[case]]
        name = "long run"
        road = "iso8608-C"
        duration_s = 120

        [[case]]
        name = "never reached"
        road = "bump1"
        """)
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "mr_hil.cli.hil_test", str(path), "--out", str(out), "--port", port],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=ENV,
                            start_new_session=True)
    try:
        log = out / "long-run" / "plant.log"
        deadline = time.monotonic() + 180
        while not (log.exists() and "controller found" in log.read_text()):  # the run is under way
            assert proc.poll() is None and time.monotonic() < deadline, proc.stdout.read() if proc.poll() else "slow"
            time.sleep(0.05)
        proc.send_signal(signal.SIGINT)
        printed, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 130, printed
    assert "INTERRUPTED" in printed
    assert _processes_with(f"--port {port}") == []  # the controller and the plant are gone
    run = summary(out / "long-run")  # the plant wrote what it had run
    assert run["interrupted"] and run["duration_s"] < 120
    cases = junit_cases(out)
    assert [c.find("skipped") is not None for c in cases] == [True, True]
    assert "interrupted" in cases[0].find("skipped").get("message")


@pytest.mark.realtime
def test_realtime_campaign(tmp_path):
    path = campaign(tmp_path, """
        [campaign]
        name = "real time"
        mode = "realtime"
        law = "pid"

        [[case]]
        name = "pid on bump1 in real time"
        road = "bump1"
        duration_s = 2
        verdict = "degraded"   # a loaded machine makes real-time steps late; the verdict rule is tested in lockstep

        [[case.expect]]
        metric = "peak_heave_m"
        max = 0.9
        relative_to = "passive"
        """)
    out = tmp_path / "out"
    assert main([str(path), "--out", str(out)]) == 0
    run = summary(out / "pid-on-bump1-in-real-time")
    assert run["mode"] == "realtime" and run["loop"]["steps"] == 2000
