"""The real `controller` and `plant-emulator` processes on the CAN FD contract (--dbc
suspension_fd.dbc): lockstep equal to offline bit for bit, FD frames on the host-local bus and in
the BLF and MF4 logs (read back with python-can and asammdf, decoded with cantools and python-can's
tools), faults, authenticated commands with --key, and a hil-test campaign."""

import json
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import can
import cantools
import numpy as np
from asammdf import MDF
from cryptography.hazmat.primitives import cmac
from cryptography.hazmat.primitives.ciphers import algorithms

from mr_hil.canbus.secoc import load_key, new_key_file
from mr_hil.controller.config import load_calibration
from mr_hil.dbc.contract import FD_DBC, FD_SECURED_DBC, Contract
from mr_hil.offline.closed_loop import run_law
from mr_hil.plant.roads import make_road

ROOT = Path(__file__).resolve().parents[2]
FD = str(FD_DBC)


def test_fd_lockstep_equals_offline_bit_for_bit_and_the_logs_keep_the_fd_flags(bench, tmp_path, params):
    summary, stats = bench.run("--lockstep", "--dbc", FD, "--can-log", tmp_path / "plant.mf4",
                               controller_args=("--dbc", FD, "--can-log", tmp_path / "ecu.blf"))
    assert summary["verdict"]["clean"] and stats["verdict"]["clean"], summary["verdict"]
    offline, _ = run_law(params, make_road("bump1"), "fuzzy", load_calibration(), contract=Contract(FD_DBC))
    assert summary["states_sha256"] == offline.fingerprint()  # bit for bit, with the FD contract's quantization
    assert summary["bus_statistics"]["frames_received"]["DamperCmd"] >= 2500  # one frame for the four corners
    assert "SuspensionDeflection" not in summary["bus_statistics"]["frames_sent"]  # in the corner frames
    done = subprocess.run([sys.executable, "-m", "mr_hil.cli.plant_emulator", "--road", "bump1", "--law", "fuzzy",
                           "--quantize", "--dbc", FD, "--out", tmp_path / "q", "--timeseries", "none", "--quiet"],
                          timeout=300)
    assert done.returncode == 0
    assert json.loads((tmp_path / "q" / "summary.json").read_text())["states_sha256"] == summary["states_sha256"]
    db = cantools.database.load_file(FD)
    # BLF, read back by python-can: every frame CAN FD with bit-rate switch, decoded by cantools
    frames = list(can.LogReader(str(tmp_path / "ecu.blf")))
    assert frames and all(m.is_fd and m.bitrate_switch for m in frames)
    commands = [m for m in frames if m.arbitration_id == db.get_message_by_name("DamperCmd").frame_id]
    assert commands and {len(m.data) for m in commands} == {32} and not any(m.is_rx for m in commands)
    assert 0.0 <= db.decode_message(commands[-1].arbitration_id, commands[-1].data)["Voltage_RR"] <= 2.5
    # MF4, read with asammdf: EDL and BRS set on every data frame; its bus-logging extraction decodes
    # what cantools decodes from python-can's reading of the same file
    mdf = MDF(tmp_path / "plant.mf4")
    for flag in ("EDL", "BRS"):
        assert np.all(mdf.get(f"CAN_DataFrame.{flag}").samples == 1), flag
    plant_frames = list(can.LogReader(str(tmp_path / "plant.mf4")))
    assert all(m.is_fd and m.bitrate_switch for m in plant_frames)
    sensor = db.get_message_by_name("BodySensor_RL")
    expected = [db.decode_message(m.arbitration_id, m.data)["Deflection"] for m in plant_frames
                if m.arbitration_id == sensor.frame_id]
    ext = mdf.extract_bus_logging({"CAN": [(FD, 0)]})
    np.testing.assert_array_equal(ext.get("BodySensor_RL.Deflection").samples, np.array(expected))
    # python-can's tools: logconvert writes candump lines with the FD flags (##1: BRS), cantools decodes them
    subprocess.run([sys.executable, "-m", "can.logconvert", tmp_path / "ecu.blf", tmp_path / "ecu.log"], check=True,
                   timeout=120)
    lines = (tmp_path / "ecu.log").read_text().splitlines()
    assert lines and all("##1" in line for line in lines)
    decoded = subprocess.run([sys.executable, "-m", "cantools", "decode", "--single-line", FD],
                             input="\n".join(lines) + "\n", capture_output=True, text=True, timeout=120)
    assert decoded.stdout.count(":: BodySensor_FL(E2ELength: 20, ") > 2500
    assert decoded.stdout.count(":: DamperCmd(E2ELength: 32, ") == len(commands)


def test_fd_faults_are_caught_by_the_crc_32p4_and_the_counters(bench, tmp_path):
    summary, stats = bench.run("--lockstep", "--dbc", FD, "--duration", 1, "--fault", "loss=0.05,corrupt=0.02",
                               "--seed", 3, controller_args=("--dbc", FD), plant_codes=(0, 3), controller_codes=(0, 3))
    injected = summary["faults"]["injected"]
    assert injected["corrupt"] > 0 and injected["loss"] > 0
    assert stats["frames_rejected"]["crc"] == injected["corrupt"]  # every bit flip caught, none passed
    assert sum(stats["frames_lost"].values()) == injected["loss"]  # the 16-bit counters saw every loss
    assert summary["loop"]["unanswered_ticks"] == {"FL": 0, "FR": 0, "RL": 0, "RR": 0}


def test_fd_authenticated_commands_with_a_64_bit_mac(bench, tmp_path):
    key_file = new_key_file(tmp_path / "bench.key")
    secured = ("--dbc", str(FD_SECURED_DBC), "--key", key_file)
    summary, stats = bench.run("--lockstep", "--duration", 1, *secured,
                               controller_args=(*secured, "--can-log", tmp_path / "ecu.blf"))
    assert summary["verdict"]["clean"] and stats["secoc_synced"]
    assert summary["bus_statistics"]["frames_received"]["DamperCmd"] >= 500
    assert not summary["bus_statistics"]["frames_rejected"]
    db = cantools.database.load_file(FD_SECURED_DBC)
    cmd = db.get_message_by_name("DamperCmd")
    commands = [m for m in can.LogReader(str(tmp_path / "ecu.blf")) if m.arbitration_id == cmd.frame_id]
    data = bytes(commands[-1].data)
    assert len(data) == 48 and commands[-1].is_fd
    # the MAC, recomputed with cryptography from the frame and the run id: DataId | PDU | freshness
    freshness = summary["run_id"] << 32 | int.from_bytes(data[36:40], "big")
    ref = cmac.CMAC(algorithms.AES(load_key(key_file)))
    ref.update(cmd.dbc.attributes["DataId"].value.to_bytes(2, "big") + data[:36] + freshness.to_bytes(8, "big"))
    assert data[40:] == ref.finalize()[:8]
    # a key on one side and the plain FD contract: refused before the run, naming the FD variant
    done = subprocess.run([sys.executable, "-m", "mr_hil.cli.controller", "--dbc", FD, "--key", key_file, "--once",
                           "--bus", "virtual", "--port", str(bench.port)], capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and "suspension_fd_secoc.dbc" in done.stderr


def test_a_campaign_case_on_the_fd_contract(tmp_path):
    out = tmp_path / "campaign"
    done = subprocess.run([sys.executable, "-m", "mr_hil.cli.hil_test", str(ROOT / "campaigns" / "canfd.toml"),
                           "--case", "5 % loss and 1 % bit flips over CAN FD", "--out", out, "--quiet"],
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stdout + done.stderr
    case = json.loads(next(out.glob("*/case.json")).read_text())
    assert f"--dbc {FD}" in case["commands"]["controller"] and f"--dbc {FD}" in case["commands"]["plant-emulator"]
    suite = ET.parse(out / "junit.xml").getroot()
    assert suite.find(".//testcase") is not None and suite.find(".//failure") is None
