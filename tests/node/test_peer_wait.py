"""What each process says when its peer cannot be reached: keys that differ stop the plant at
once with the reason and its files; `controller --once` gives up on a plant that never comes."""

import json
import time

import pytest

from mr_hil.canbus.secoc import new_key_file
from mr_hil.cli import controller as controller_cli
from mr_hil.controller import runtime


def last_line(text: str) -> str:
    return text.strip().splitlines()[-1]


@pytest.mark.parametrize("mode", [("--lockstep",), ()], ids=["lockstep", "realtime"])
def test_keys_that_differ_stop_the_plant_at_once_with_the_reason_and_its_files(bench, tmp_path, mode):
    ecu_key, plant_key = new_key_file(tmp_path / "ecu.key"), new_key_file(tmp_path / "plant.key")
    ctrl = bench.controller("--once", "--key", ecu_key)
    plant = bench.plant(*mode, "--key", plant_key, "--duration", 2, "--wait", 60)
    plant.wait_for("waiting for the controller")
    waiting = time.monotonic()
    code, text = plant.finish(timeout=30)  # without the check it waits the whole 60 s for a controller
    waited = time.monotonic() - waiting
    line = last_line(text)
    assert code == 4, text
    assert "rejected as not authentic" in line and "the keys differ?" in line and "0x100/0x101/0x102/0x103 (DamperCmd_FL" in line, line
    assert waited < 30
    summary = json.loads((bench.out / "summary.json").read_text())
    assert summary["verdict"]["invalid"] and "the keys differ?" in summary["verdict"]["line"]
    assert summary["bus_statistics"]["frames_rejected"]["mac"] >= 40
    assert summary["bus_statistics"]["frames_received"].get("DamperCmd_FL", 0) == 0

    c_code, c_text = ctrl.finish(timeout=30)  # the plant's "fault" ends the ECU's --once
    c_line = last_line(c_text)
    assert c_code == 3 and "run clean" not in c_line, c_text
    assert "no plant accepted our commands" in c_line and "the keys differ?" in c_line, c_line
    stats = json.loads((bench.out / "controller_stats.json").read_text())
    assert stats["plant_runs_not_started"] == 1 and stats["stopped_by"] == "plant fault"


def test_a_key_on_the_plant_only_stops_it_at_once_with_the_reason(bench, tmp_path):
    key = new_key_file(tmp_path / "one.key")
    ctrl = bench.controller("--once")
    plant = bench.plant("--lockstep", "--key", key, "--duration", 2, "--wait", 60)
    plant.wait_for("waiting for the controller")
    code, text = plant.finish(timeout=30)  # without the check: "no controller answered" after 60 s, exit 1
    assert code == 4 and "--key on one side only" in last_line(text), text
    assert json.loads((bench.out / "summary.json").read_text())["verdict"]["invalid"]
    ctrl.finish(timeout=30)


def test_a_key_on_the_controller_only_stops_both_at_once_with_the_reason(bench, tmp_path):
    """The ECU with a key waits for the plant's SecOcSync and sends no command; a plant without a key
    never sends one. Both say so within seconds (before: the plant waited its whole --wait)."""
    key = new_key_file(tmp_path / "one.key")
    ctrl = bench.controller("--once", "--key", key)
    plant = bench.plant("--lockstep", "--duration", 2, "--wait", 60)
    plant.wait_for("waiting for the controller")
    code, text = plant.finish(timeout=30)
    line = last_line(text)
    assert code == 4 and "sends no damper commands" in line and "--key on the controller only?" in line, text
    assert json.loads((bench.out / "summary.json").read_text())["verdict"]["invalid"]
    c_code, c_text = ctrl.finish(timeout=30)
    c_line = last_line(c_text)
    assert c_code == 3 and "no SecOcSync from the plant" in c_line and "--key on this side only?" in c_line, c_text


def test_controller_once_gives_up_when_no_plant_comes(bench):
    ctrl = bench.controller("--once", "--wait", 2)
    ctrl.wait_for("waiting for the plant")
    started = time.monotonic()
    code, text = ctrl.finish(timeout=30)  # without --wait it runs until killed
    assert code == 1, text
    assert "no plant came within 2 s" in last_line(text), text
    assert time.monotonic() - started < 20
    stats = json.loads((bench.out / "controller_stats.json").read_text())
    assert stats["stopped_by"] == "no plant within 2 s" and not stats["verdict"]["clean"]


def test_wait_without_once_is_a_usage_error(bench):
    code, text = bench.controller("--wait", 2).finish(timeout=30)
    assert code == 2 and "--wait applies with --once" in text, text


def test_the_help_names_the_default_wait_the_ecu_uses():
    assert controller_cli.ONCE_WAIT_S == runtime.ONCE_WAIT_S
