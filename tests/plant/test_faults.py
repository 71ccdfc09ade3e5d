"""Faults: injection, detection, accounting, survival; bad input; fuzzing the parsers."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mr_hil.canbus.codec import FrameRejected, Packer, Parser
from mr_hil.controller.config import load_calibration
from mr_hil.dbc.contract import Contract
from mr_hil.plant.faults import FaultSpecError, parse_faults
from mr_hil.plant.roads import RoadError, load_road_csv

ENV = dict(os.environ, CI="true", PYTHONUNBUFFERED="1")
CAL = load_calibration()
CONTRACT = Contract()
DEGRADED = (0, 3)  # a faulty run may end degraded (exit 3): that is the point


def test_loss_and_corruption_in_lockstep_are_survived_and_counted_exactly(bench, tmp_path):
    clean, _ = bench.run("--lockstep", "--quiet", out=tmp_path / "clean")
    faulty, ctrl = bench.run("--lockstep", "--quiet", "--fault", "loss=0.05,corrupt=0.01", "--seed", 7,
                             out=tmp_path / "faulty", controller_codes=(3,))
    assert "corners in fail-safe" in ctrl["verdict"]["line"] and "frames rejected (crc" in ctrl["verdict"]["line"]
    injected = faulty["faults"]["injected"]
    peak, peak_clean = faulty["metrics"]["peak_heave_m"], clean["metrics"]["peak_heave_m"]
    print(f"injected {injected}; controller rejected {ctrl['frames_rejected']}, lost "
          f"{sum(ctrl['frames_lost'].values())}; peak heave {peak * 1e3:.2f} mm vs {peak_clean * 1e3:.2f} mm fault-free")
    assert injected["loss"] > 50 and injected["corrupt"] > 5
    assert ctrl["frames_rejected"] == {"crc": injected["corrupt"]}
    per = faulty["faults"]["injected_by_message"]
    assert {k: v for k, v in ctrl["frames_lost"].items() if k.startswith("BodySensor_")} == \
        {k: v["loss"] for k, v in per.items()}
    assert abs(peak - peak_clean) / peak_clean < 0.10
    assert faulty["loop"]["ticks"] == 2500 and not faulty["interrupted"]
    # and a faulty run is reproducible: same seed, same states
    again, _ = bench.run("--lockstep", "--quiet", "--fault", "loss=0.05,corrupt=0.01", "--seed", 7,
                         out=tmp_path / "again", controller_codes=(3,))
    assert again["states_sha256"] == faulty["states_sha256"]


def test_freeze_range_and_stall_are_detected_by_reason(bench):
    faulty, ctrl = bench.run("--lockstep", "--quiet", "--duration", 3,
                             "--fault", "freeze=1.0:1.1,range=0.02,stall=2.0:2.05", "--seed", 3, controller_codes=(3,))
    injected = faulty["faults"]["injected"]
    assert ctrl["frames_rejected"]["counter"] == injected["freeze"] > 0
    assert ctrl["frames_rejected"]["range"] == injected["range"] > 0
    assert injected["stall"] == 4 * 25  # 4 corners, 25 ticks of 2 ms
    assert all(n > 0 for n in ctrl["stale_episodes"].values())
    assert any("missing this tick" in e["event"] for e in ctrl["events"])


def test_a_frame_with_any_single_bit_flipped_is_never_applied():
    parser = Parser(CONTRACT, accept=CONTRACT.receives("ECU"))
    packer = Packer(CONTRACT)
    good = {"BodyAccel": 1.0, "BodyVelocity": 0.2, "BodyDisplacement": 0.03, "DeflectionRate": 0.1}
    frame_id, data = packer.pack("BodySensor_FL", good)
    parser.parse(frame_id, data, 0.0)
    reference = dict(parser.values["BodySensor_FL"])
    for bit in range(64):
        bad = bytearray(packer.pack("BodySensor_FL", {**good, "BodyDisplacement": -0.5})[1])
        bad[bit // 8] ^= 1 << (bit % 8)
        parser.parse(frame_id, bytes(bad), 1.0)
        assert parser.values["BodySensor_FL"] == reference  # nothing of the bad frame got through
        assert parser.received_at["BodySensor_FL"] == 0.0 and parser.seq["BodySensor_FL"] == 1
    assert parser.rejected["crc"] == 64


def test_a_flood_of_foreign_frames_is_skipped_and_costs_the_lockstep_run_nothing(bench, tmp_path):
    # The bus takes about 1e6 / 135 = 7400 8-byte frames/s; the contract uses 48.6 %, so the
    # flood gets the other half: 3700 frames/s of unrelated ids. In lockstep the run must be the
    # same bit for bit; the timing cost of a flood on the real-time loop is measured in the bench.
    clean, _ = bench.run("--lockstep", "--quiet", "--duration", 2, out=tmp_path / "clean")
    flood, c_flood = bench.run("--lockstep", "--quiet", "--duration", 2, "--fault", "flood=3700", "--seed", 1,
                               out=tmp_path / "flood")
    assert c_flood["frames_foreign"] == flood["faults"]["injected"]["flood"] > 0
    assert c_flood["frames_rejected"] == {} and c_flood["verdict"]["clean"]
    assert flood["states_sha256"] == clean["states_sha256"]


@pytest.mark.realtime
def test_controller_killed_and_restarted_mid_run(bench, tmp_path):
    from harness import Listener

    listener = Listener(bench.port)
    plant = bench.plant("--duration", 8, "--quiet")
    ctrl = bench.controller("--quiet", out=tmp_path / "c1")
    try:
        listener.poll_until_sim_time(2.0)
        ctrl.kill()
        listener.poll_until_sim_time(3.0)  # a second without a controller
    finally:
        listener.close()
    ctrl2 = bench.controller("--once", "--quiet", out=tmp_path / "c2")
    code, out = plant.finish()
    ctrl2.finish()
    assert code == 3, out  # degraded, and it says so
    summary = json.loads((tmp_path / "summary.json").read_text())
    events = [e["event"] for e in summary["bus_statistics"]["events"]]
    assert any("stale command: fail-safe" in e for e in events) and any("commanded again" in e for e in events)
    data = np.genfromtxt(tmp_path / "timeseries.csv", delimiter=",", names=True)
    assert data["failsafe1"][-1] == 0 and data["failsafe1"].max() == 1  # held fail-safe, then resumed
    assert not summary["interrupted"] and summary["duration_s"] == pytest.approx(8.0)


@pytest.mark.parametrize("spec,message", [
    ("loss=2", "a probability, 0..1"), ("drop=0.1", "unknown kind; allowed: loss, corrupt"),
    ("stall=2:1", "need 0 <= T0 < T1"), ("loss=x", "is not a number"), ("loss=nan", "finite number"),
])
def test_fault_spec_errors(spec, message):
    with pytest.raises(FaultSpecError, match=message):
        parse_faults(spec)


def test_bad_input_exits_2_with_a_message(tmp_path):
    dbc = tmp_path / "bad.dbc"
    dbc.write_text(open(CONTRACT.path).read().replace("BO_ 289 RunInfo", "BO_ 289 RunData"))
    cases = [
        (["mr_hil.cli.plant_emulator", "--road", "bump1", "--bus", "virtual", "--dbc", dbc], "missing message RunInfo"),
        (["mr_hil.cli.plant_emulator", "--road", "bump1", "--bus", "virtual", "--fault", "loss=5"], "a probability"),
        (["mr_hil.cli.plant_emulator", "--road", "bump1", "--bus", "virtual", "--lockstep", "--fault", "delay=2"],
         "apply in real time"),
        (["mr_hil.cli.plant_emulator", "--road", "bump1", "--speed", "inf"], "positive finite number"),
        (["mr_hil.cli.controller", "--dbc", dbc], "missing message RunInfo"),
        (["mr_hil.cli.controller", "--rate", "nan"], "positive finite number"),
    ]
    for argv, message in cases:
        done = subprocess.run([sys.executable, "-m", *map(str, argv)], capture_output=True, text=True, env=ENV,
                              timeout=60)
        assert done.returncode == 2 and message in done.stderr, (argv, done.stderr)


@settings(max_examples=300, deadline=None)
@given(st.integers(0, 0x7FF), st.binary(max_size=12))
def test_fuzz_the_frame_parser(frame_id, data):
    parser = Parser(CONTRACT, accept=CONTRACT.receives("ECU"))
    try:
        name, values = parser.check(frame_id, data)
    except FrameRejected as exc:
        assert exc.reason in ("unknown_id", "length", "crc", "counter", "range")  # no key: no mac, replayed, stale
        return
    # accepted: only a frame of the right id, length and CRC, every value in its DBC range
    codec = CONTRACT.by_id[frame_id]
    assert len(data) == codec.length and data[codec.crc_byte] == codec.crc(data)
    for s in codec.data_signals:
        assert s.minimum - 1e-9 <= values[s.name] <= s.maximum + 1e-9


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=300))
def test_fuzz_the_road_file_reader(tmp_path_factory, blob):
    path = tmp_path_factory.mktemp("fuzz") / "road.csv"
    path.write_bytes(b"distance_m,left_m,right_m\n" + blob)
    try:
        road = load_road_csv(path)
    except RoadError:
        return
    assert np.all(np.diff(road.distance_m) > 0) and np.all(np.isfinite(road.left_m)) and np.all(np.isfinite(road.right_m))
