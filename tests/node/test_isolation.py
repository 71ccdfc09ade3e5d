"""Who may drive the dampers: a second sender on a bench stops the run as invalid; with a key,
forged and replayed commands are rejected whole; two benches on one host do not meet."""

import json
import os
import threading
import time

import can
import pytest

from mr_hil.canbus.codec import Packer
from mr_hil.canbus.secoc import new_key_file
from mr_hil.controller.config import load_calibration
from mr_hil.dbc.contract import SECURED_DBC, Contract
from mr_hil.offline.closed_loop import run_law
from mr_hil.plant.roads import make_road

CAL = load_calibration()
CORNERS = ("FL", "FR", "RL", "RR")


class Spoofer:
    """A third process on the bench (a thread here) sending damper commands with valid CRCs and
    alive counters, as any program on the host could: 2.5 V on every damper, every 2 ms."""

    def __init__(self, port: int, contract: Contract):
        self.bus = can.Bus(interface="udp_multicast", channel="239.74.163.2", port=port, hop_limit=0, fd=False)
        self.packer, self.contract = Packer(contract), contract
        self.counters = {f"DamperCmd_{c}": 0 for c in CORNERS}
        self.sent = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        while not self._stop.is_set():
            for c in CORNERS:
                name = f"DamperCmd_{c}"
                if self.contract[name].secured:
                    frame_id, data = self._forged(name)
                else:
                    frame_id, data = self.packer.pack(name, {"Voltage": 2.5, "SensorCounterEcho": 0, "FailSafe": 0})
                self.bus.send(can.Message(arbitration_id=frame_id, data=data, is_extended_id=False))
                self.sent += 1
            time.sleep(0.002)

    def _forged(self, name):
        """An authenticated-contract command without the key: valid CRC and counter, a guessed MAC."""
        codec = self.contract[name]
        self.counters[name] = (self.counters[name] + 1) % codec.counter_modulo
        pdu = codec.encode({"Voltage": 2.5, "SensorCounterEcho": 0, "FailSafe": 0}, self.counters[name])
        return codec.frame_id, pdu[: codec.authentic_length] + bytes([self.sent & 0xFF]) + os.urandom(3)

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join(5)
        self.bus.shutdown()


def test_a_spoofer_joining_a_lockstep_run_stops_it_as_invalid(bench):
    ctrl = bench.controller("--once")
    plant = bench.plant("--lockstep", "--duration", 5)
    plant.wait_for("controller found")
    with Spoofer(bench.port, Contract()):
        p_code, p_out = plant.finish()
        c_code, c_out = ctrl.finish()
    assert p_code == 4 and "a second controller is on this bench" in p_out.strip().splitlines()[-1], p_out
    assert c_code == 4 and "a second controller is on this bench" in c_out.strip().splitlines()[-1], c_out
    summary = json.loads((bench.out / "summary.json").read_text())
    assert summary["verdict"]["invalid"] and any("run invalid" in e["event"] for e in summary["bus_statistics"]["events"])


def test_two_controllers_on_one_plant_stop_as_invalid(bench, tmp_path):
    """The accident the isolation is for: a second `controller` started on the same port."""
    first = bench.controller("--once", out=tmp_path / "c1")
    # long enough to outlast the second process's start-up: lockstep runs several times faster than
    # real time (a 5 s run could end first on the wire path); the plant stops at the second's first frames
    plant = bench.plant("--lockstep", "--duration", 60)
    plant.wait_for("controller found")
    second = bench.controller("--once", law="passive-mr", out=tmp_path / "c2")
    codes = {name: proc.finish() for name, proc in (("plant", plant), ("first", first), ("second", second))}
    assert codes["plant"][0] == 4, codes["plant"][1]
    assert {codes["first"][0], codes["second"][0]} <= {0, 4} and 4 in {codes["first"][0], codes["second"][0]}


def test_a_second_controller_in_real_time_stops_both_processes(bench):
    ctrl = bench.controller("--once")
    plant = bench.plant("--duration", 5)
    plant.wait_for("controller found")
    with Spoofer(bench.port, Contract()):
        p_code, p_out = plant.finish()
        c_code, c_out = ctrl.finish()
    assert c_code == 4 and "a second controller is on this bench" in c_out.strip().splitlines()[-1], c_out
    assert p_code == 4 and "counters interleave" in p_out.strip().splitlines()[-1], p_out


def test_two_plants_on_one_bench_stop_as_invalid(bench, tmp_path):
    bench.controller()
    first = bench.plant("--lockstep", "--duration", 30, out=tmp_path / "p1")
    first.wait_for("controller found")
    second = bench.plant("--lockstep", "--duration", 30, out=tmp_path / "p2")
    for plant, out in ((first, tmp_path / "p1"), (second, tmp_path / "p2")):
        code, text = plant.finish()
        assert code == 4 and "a second plant is on this bench" in text.strip().splitlines()[-1], text
        assert json.loads((out / "summary.json").read_text())["verdict"]["invalid"]


@pytest.fixture
def key(tmp_path):
    return new_key_file(tmp_path / "bench.key")


def test_with_a_key_forged_commands_are_all_rejected_and_the_run_is_unchanged(bench, tmp_path, key):
    clean, _ = bench.run("--lockstep", "--key", key, "--duration", 2, controller_args=("--key", key),
                         out=tmp_path / "clean")
    with Spoofer(bench.port, Contract(SECURED_DBC)) as spoofer:
        attacked, _ = bench.run("--lockstep", "--key", key, "--duration", 2, controller_args=("--key", key),
                                out=tmp_path / "attacked", plant_codes=(3,))
        sent = spoofer.sent
    rejected = attacked["bus_statistics"]["frames_rejected"]
    print(f"{sent} forged commands sent during the run; the plant rejected {rejected}")
    assert rejected.get("mac", 0) > 100 and set(rejected) <= {"mac"}  # every forgery, by reason
    assert attacked["states_sha256"] == clean["states_sha256"]  # none of them reached a damper
    assert "not authentic" in attacked["verdict"]["line"]


def test_with_a_key_a_recorded_run_played_back_is_rejected(bench, tmp_path, key):
    recorded = tmp_path / "recorded"
    bench.run("--lockstep", "--key", key, "--duration", 1, controller_args=("--key", key, "--can-log", recorded / "bus.blf"),
              out=recorded)
    command_ids = {Contract(SECURED_DBC)[f"DamperCmd_{c}"].frame_id for c in CORNERS}
    commands = [m for m in can.LogReader(str(recorded / "bus.blf")) if not m.is_rx and m.arbitration_id in command_ids]
    assert len(commands) > 500
    player = can.Bus(interface="udp_multicast", channel="239.74.163.2", port=bench.port, hop_limit=0, fd=False)
    stop = threading.Event()

    def play():
        while not stop.is_set():
            for m in commands:
                if stop.is_set():
                    break
                player.send(m)
                time.sleep(0.0005)

    th = threading.Thread(target=play, daemon=True)
    th.start()
    try:
        summary, _ = bench.run("--lockstep", "--key", key, "--duration", 2, controller_args=("--key", key),
                               out=tmp_path / "replayed", plant_codes=(3,))
    finally:
        stop.set()
        th.join(5)
        player.shutdown()
    rejected = summary["bus_statistics"]["frames_rejected"]
    assert sum(rejected.values()) > 100 and set(rejected) <= {"mac", "replayed", "stale"}, rejected
    assert summary["loop"]["unanswered_ticks"] == {c: 0 for c in CORNERS}


def test_a_key_file_others_can_read_is_refused(bench, tmp_path, key):
    os.chmod(key, 0o644)
    for proc in (bench.controller("--key", key), bench.plant("--key", key)):
        code, out = proc.finish()
        assert code == 2 and "can be read or written by others (mode 0644)" in out


def test_two_benches_on_one_host_at_once_both_run_correctly(tmp_path, params):
    from harness import Bench

    benches = [Bench(tmp_path / f"bench{i}") for i in range(2)]
    assert benches[0].port != benches[1].port
    try:
        procs = [(b.controller("--once", law=law), b.plant("--lockstep", "--duration", 2))
                 for b, law in zip(benches, ("pid", "skyhook-onoff"))]
        for ctrl, plant in procs:
            assert plant.finish()[0] == 0 and ctrl.finish()[0] == 0
    finally:
        for b in benches:
            b.kill_all()
    for b, law in zip(benches, ("pid", "skyhook-onoff")):
        offline, _ = run_law(params, make_road("bump1"), law, CAL, duration_s=2.0, contract=Contract())
        summary = json.loads((b.out / "summary.json").read_text())
        assert summary["states_sha256"] == offline.fingerprint() and summary["verdict"]["clean"]
