"""hil-test with DTC expectations: the ECU's diagnostics read over UDS (udsoncan) at the end of a
case, judged, and shown in junit.xml and report.md; an ECU of the user's (external) tested too."""

import json
import os
import signal
import subprocess
import sys
import textwrap
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

from mr_hil.campaign.file import Expectation
from mr_hil.campaign.runner import judge_dtc
from mr_hil.canbus.bus import free_port
from mr_hil.cli.hil_test import main

ROOT = Path(__file__).resolve().parents[2]
ENV = dict(os.environ, CI="true", PYTHONUNBUFFERED="1")


def campaign(tmp_path, text: str) -> Path:
    path = tmp_path / "campaign.toml"
    path.write_text(textwrap.dedent(text))
    return path


def junit(out: Path) -> dict:
    root = ET.parse(out / "junit.xml").getroot()
    return {c.get("name"): c for c in root.findall("testsuite/testcase")}


def test_the_shipped_diagnostics_campaign_finds_the_sensor_loss_and_nothing_in_a_clean_run(tmp_path, capsys):
    out = tmp_path / "out"
    assert main([str(ROOT / "campaigns" / "diagnostics.toml"), "--out", str(out)]) == 0
    cases = junit(out)
    loss = cases["sensor loss leaves its DTC"]
    assert loss.find("failure") is None
    text = loss.find("system-out").text
    assert "DTC C1201-87 = 0x2E (testFailedThisOperationCycle, pendingDTC, confirmedDTC" in text
    assert "DTC C1203-87 0x2E" in text  # every DTC read is listed, expected or not
    clean = cases["a clean run leaves no DTC"].find("system-out").text
    assert "DTC (any): failed, pending or confirmed: none; expected status absent" in clean
    report = (out / "report.md").read_text()
    assert "DTCs read from the ECU at the end of the case (UDS ReadDTCInformation, status mask 0xFF):" in report
    assert "- `C1204-87` 0x2E (" in report
    case = json.loads((out / "sensor-loss-leaves-its-dtc" / "case.json").read_text())
    assert case["dtcs"]["C1202-87"] == 0x2E
    assert "--uds --uds-ids 0x7E0,0x7E8" in case["commands"]["controller"]


def test_a_dtc_the_run_does_not_leave_fails_the_case_and_junit_names_it(tmp_path, capsys):
    path = campaign(tmp_path, """
        [campaign]
        name = "wrong"
        law = "pid"

        [[case]]
        name = "clean run, DTC expected"
        road = "bump1"
        duration_s = 1.0

        [[case.expect]]
        dtc = "C1201-87"
        status = "confirmed"
        """)
    out = tmp_path / "out"
    assert main([str(path), "--out", str(out)]) == 1
    failure = junit(out)["clean run, DTC expected"].find("failure")
    # tested and passed every tick: no status bit set, so a read by status mask does not report it
    assert failure.get("message") == "DTC C1201-87 = not reported (no status bit set); expected status confirmed"


def test_a_users_ecu_is_tested_for_its_diagnostics(tmp_path):
    """law = "external": an ECU already on the bus (here `controller --uds`, running for good), its
    DTCs cleared before the run and read after it."""
    port = str(free_port())
    ecu = subprocess.Popen([sys.executable, "-m", "mr_hil.cli.controller", "--bus", "virtual", "--port", port,
                            "--law", "skyhook", "--uds", "--out", str(tmp_path / "ecu")],
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=ENV, start_new_session=True)
    try:
        path = campaign(tmp_path, """
            [campaign]
            name = "my ECU's diagnostics"
            law = "external"

            [[case]]
            name = "a stall"
            road = "bump1"
            duration_s = 1.5
            fault = "stall=0.5:0.6"
            verdict = "degraded"

            [[case.expect]]
            dtc = "C1203-87"
            status = "confirmed"

            [[case]]
            name = "then a clean run"
            road = "bump1"
            duration_s = 1.0

            [[case.expect]]
            dtc = "*"
            status = "absent"      # the stall's DTCs were cleared before this case
            """)
        out = tmp_path / "out"
        assert main([str(path), "--out", str(out), "--port", port]) == 0, (out / "report.md").read_text()
    finally:
        os.killpg(ecu.pid, signal.SIGKILL)
        ecu.wait()


@pytest.mark.parametrize("expect, message", [
    ('dtc = "C1201-87"', "needs a status: confirmed, pending, failed, failed-since-clear, absent"),
    ('dtc = "C1201"\nstatus = "confirmed"', "is not of the form C1201-87"),
    ('dtc = "C1201-87"\nstatus = "lit"', "status"),
    ('dtc = "C1201-87"\nstatus = "confirmed"\nmax = 1', "takes a status, not min, max or relative_to"),
    ('metric = "peak_heave_m"\nmax = 1\nstatus = "confirmed"', "status applies to a dtc expectation"),
])
def test_a_bad_dtc_expectation_is_refused_with_one_line(tmp_path, capsys, expect, message):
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


def test_dtc_expectations_need_a_bus(tmp_path, capsys):
    path = campaign(tmp_path, """
        [campaign]
        name = "offline"
        law = "pid"
        mode = "offline"

        [[case]]
        name = "c"
        road = "bump1"

        [[case.expect]]
        dtc = "*"
        status = "absent"
        """)
    assert main([str(path), "--out", str(tmp_path / "out")]) == 2
    assert "mode 'offline' has no bus" in capsys.readouterr().err


@pytest.mark.parametrize("code, status, dtcs, passed", [
    ("C1201-87", "confirmed", {"C1201-87": 0x2E}, True),
    ("C1201-87", "confirmed", {"C1201-87": 0x50}, False),
    ("C1201-87", "failed", {"C1201-87": 0x2E}, False),  # recovered: testFailed no longer set
    ("C1201-87", "failed-since-clear", {"C1201-87": 0x2E}, True),
    ("C1201-87", "pending", {}, False),
    ("C1201-87", "absent", {}, True),
    ("C1201-87", "absent", {"C1201-87": 0x24}, False),
    ("*", "absent", {"C1201-87": 0x50, "C1300-56": 0x50}, True),  # not completed is not a fault
    ("*", "absent", {"C1201-87": 0x50, "C1300-56": 0x2F}, False),
    ("*", "confirmed", {"C1300-56": 0x2F}, True),
])
def test_judging_a_dtc_status(code, status, dtcs, passed):
    check = judge_dtc(Expectation(code, None, None, None, status=status), dtcs, None)
    assert check.passed is passed, check.text
    assert not judge_dtc(Expectation(code, None, None, None, status=status), None, "no answer").passed
