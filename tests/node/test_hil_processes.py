"""The real `controller` and `plant-emulator` processes on the host-local virtual bus.

Each test has its own bench (tests/harness.py): a free UDP port, processes in their own
process groups, readiness by an output line or a frame on the bus (never a fixed sleep), and
every process killed when the test ends. Wall-clock tests are marked `realtime`; what they
check is what the product promises under any load: a run that kept time agrees with offline,
and a run that did not says so.
"""

import json
import signal
import subprocess
import sys

import can
import numpy as np
import pytest
from harness import Listener

from mr_hil.controller.config import load_calibration
from mr_hil.dbc.contract import Contract
from mr_hil.offline.closed_loop import run_law
from mr_hil.plant.roads import make_road

CAL = load_calibration()
CONTRACT = Contract()


def offline_fuzzy(params, **kw):
    run, _ = run_law(params, make_road("bump1"), "fuzzy", CAL, **kw)
    return run


def test_lockstep_is_repeatable_and_equals_offline(bench, tmp_path, params):
    a, b = tmp_path / "a", tmp_path / "b"
    sa, ca = bench.run("--lockstep", out=a)
    sb, _ = bench.run("--lockstep", controller_args=("--can-log", b / "bus.blf"), out=b)
    assert (a / "timeseries.csv").read_bytes() == (b / "timeseries.csv").read_bytes()
    assert sa["states_sha256"] == sb["states_sha256"]
    offline = offline_fuzzy(params, contract=CONTRACT)
    assert sa["states_sha256"] == offline.fingerprint()  # bit for bit, full precision
    assert sa["loop"]["unanswered_ticks"] == {"FL": 0, "FR": 0, "RL": 0, "RR": 0}
    assert sa["verdict"]["clean"] and ca["verdict"]["clean"]
    assert "fixed_rate" in ca["loops"] and ca["loops"]["lockstep"]["ticks"] >= 2500
    # the same from the command line, offline: --quantize
    done = subprocess.run([sys.executable, "-m", "mr_hil.cli.plant_emulator", "--road", "bump1", "--law", "fuzzy",
                           "--quantize", "--out", tmp_path / "q", "--timeseries", "none", "--quiet"], timeout=300)
    assert done.returncode == 0
    assert json.loads((tmp_path / "q" / "summary.json").read_text())["states_sha256"] == sa["states_sha256"]
    # the CAN log is a standard file: python-can reads it back and cantools decodes it
    frames = list(can.LogReader(str(b / "bus.blf")))
    names = {CONTRACT.by_id[m.arbitration_id].name for m in frames if m.arbitration_id in CONTRACT.by_id}
    assert {"DamperCmd_FL", "BodySensor_RR", "PlantStatus"} <= names
    cmd_id = CONTRACT["DamperCmd_FL"].frame_id
    commands = [m for m in frames if m.arbitration_id == cmd_id]
    assert commands and not any(m.is_rx for m in commands)  # the controller's own frames are logged as sent
    assert all(m.is_rx for m in frames if m.arbitration_id == CONTRACT["BodySensor_FL"].frame_id)
    decoded = CONTRACT.db.decode_message(cmd_id, commands[0].data)
    assert 0.0 <= decoded["Voltage"] <= CAL.voltage_max_v
    replay = subprocess.run([sys.executable, "-m", "can.player", "-i", "virtual", "--ignore-timestamps",
                             str(b / "bus.blf")], capture_output=True, text=True, timeout=120)
    assert replay.returncode == 0, replay.stderr


@pytest.mark.realtime
def test_realtime_bump1_fuzzy_matches_offline_or_says_it_was_degraded(bench, params):
    summary, ctrl = bench.run(plant_codes=(0, 3), controller_codes=(0, 3))
    offline = offline_fuzzy(params)
    ours, ref = summary["metrics"]["peak_heave_m"], offline.metrics()["peak_heave_m"]
    loop, fixed = summary["loop"], ctrl["loops"]["fixed_rate"]
    print(f"real time: peak heave {ours * 1e3:.3f} mm vs offline {ref * 1e3:.3f} mm ({100 * (ours - ref) / ref:+.2f} %); "
          f"plant late steps {loop['late_steps']} (p99 lateness {loop['step_lateness_us']['p99']:.0f} us), "
          f"command age p99 {loop['command_age_ms']['p99']:.2f} ms; controller {fixed['overruns']} overruns; "
          f"verdict: {summary['verdict']['line']}")
    assert summary["mode"] == "realtime" and loop["steps"] == 5000
    if summary["verdict"]["clean"]:  # the plant kept time and every damper was commanded
        assert abs(ours - ref) / ref < 0.02
    else:  # it did not, and says so with the figures
        assert summary["verdict"]["reasons"] and "DEGRADED" in summary["verdict"]["line"]
    assert ctrl["frames_rejected"] == {} and summary["bus_statistics"]["frames_rejected"] == {}
    # absolute deadlines: every period of the fixed-rate loop is a tick done or a tick skipped, no drift
    assert (fixed["ticks"] + fixed["skipped_ticks"]) / 500.0 == pytest.approx(ctrl["wall_time_s"], abs=0.05)


@pytest.mark.realtime
def test_controller_goes_failsafe_within_3_cycles_when_the_plant_stops(bench):
    listener = Listener(bench.port)
    ctrl = bench.controller()
    plant = bench.plant("--duration", 30)
    try:
        listener.poll_until_sim_time(1.0)  # both started, one second into the run
        plant.kill()  # the plant vanishes without a word
        listener.poll(0.3)
    finally:
        ctrl.signal(signal.SIGTERM)
        code, out = ctrl.finish()
        listener.close()
    assert code == 0, out  # SIGTERM is a clean stop
    for c in ("FL", "FR", "RL", "RR"):
        body, cmd = CONTRACT[f"BodySensor_{c}"], CONTRACT[f"DamperCmd_{c}"]
        last_sensor = max(t for t, i, _ in listener.frames if i == body.frame_id)
        commands = [(t, cmd.decode_unchecked(d)) for t, i, d in listener.frames if i == cmd.frame_id]
        before = [v for t, v in commands if last_sensor - 0.5 < t < last_sensor]
        assert before and not all(v["FailSafe"] for v in before)  # it was controlling
        after = [(t, v) for t, v in commands if t > last_sensor]
        first_failsafe = next(t for t, v in after if v["FailSafe"] == 1)
        ticks = 1 + next(i for i, (t, v) in enumerate(after) if v["FailSafe"] == 1)  # controller cycles
        print(f"{c}: fail-safe commanded in controller cycle {ticks} after its last sensor frame "
              f"({1e3 * (first_failsafe - last_sensor):.2f} ms)")
        # The tick that reads the last frame still controls; the 3rd tick after it without a new
        # frame commands fail-safe. Seen from the bus that is the 4th command after the frame,
        # or the 5th when the frame landed just after a tick had read the bus.
        assert 4 <= ticks <= 5
        assert all(v["FailSafe"] == 1 and v["Voltage"] == pytest.approx(CAL.failsafe_voltage_v)
                   for t, v in after if t > first_failsafe)
    stats = json.loads((bench.out / "controller_stats.json").read_text())
    assert stats["stopped_by"] == "interrupted" and any("stale" in e["event"] for e in stats["events"])
    assert "corners in fail-safe" in stats["verdict"]["line"]


@pytest.mark.realtime
def test_plant_goes_failsafe_within_3_command_periods_when_the_controller_stops(bench):
    listener = Listener(bench.port)
    ctrl = bench.controller(law="skyhook-onoff")
    plant = bench.plant()
    try:
        listener.poll_until_sim_time(1.5)  # into the run
    finally:
        listener.close()
    ctrl.kill()
    code, out = plant.finish()
    assert code == 3, out  # degraded: it says so
    assert "dampers in fail-safe" in out.strip().splitlines()[-1]
    data = np.genfromtxt(bench.out / "timeseries.csv", delimiter=",", names=True)
    summary = json.loads((bench.out / "summary.json").read_text())
    for i in range(1, 5):
        fs = data[f"failsafe{i}"].astype(bool)
        first = np.nonzero(~fs)[0][-1] + 1  # the last switch to fail-safe (a loaded machine may add earlier ones)
        age = data[f"cmd_age_ms{i}"]
        assert data["t_s"][first] > 1.5 and fs[first:].all()  # after the kill, held to the end of the run
        assert age[first - 1] <= 6.0 < age[first]  # exactly when the command got older than 3 periods
        assert data[f"v{i}"][first + 1] == pytest.approx(summary["failsafe_voltage_v"])
        print(f"corner {i}: fail-safe at t = {data['t_s'][first]:.3f} s, command age {age[first]:.2f} ms")
    assert any("stale command" in e["event"] for e in summary["bus_statistics"]["events"])
    assert not summary["verdict"]["clean"]


@pytest.mark.realtime
def test_sigterm_stops_the_plant_cleanly_and_keeps_what_ran(bench):
    listener = Listener(bench.port)
    ctrl = bench.controller("--once", law="pid")
    plant = bench.plant("--duration", 60, road="iso8608-C")
    try:
        listener.poll_until_sim_time(1.0)
    finally:
        listener.close()
    plant.signal(signal.SIGTERM)
    code, out = plant.finish(timeout=30)
    c_code, c_out = ctrl.finish(timeout=30)
    assert code == 0 and c_code in (0, 3), out + c_out
    summary = json.loads((bench.out / "summary.json").read_text())
    assert summary["interrupted"] and 0.5 < summary["duration_s"] < 60
    assert summary["loop"]["interrupted"] and "interrupted" in summary["verdict"]["line"]


@pytest.mark.parametrize("module,args,message", [
    ("mr_hil.cli.controller", ["--rate", "2000"], "above the supported 1000 Hz"),
    ("mr_hil.cli.controller", ["--rate", "1000"], "bus load 67.6 % of 1000 kbit/s exceeds the 50 % limit"),
    ("mr_hil.cli.controller", ["--law", "lqr"], "unknown law 'lqr'"),
    ("mr_hil.cli.controller", ["--bus", "nosuchbus"], "'nosuchbus' is not a python-can interface"),
    ("mr_hil.cli.controller", ["--bus", "virtual", "--channel", "10.1.2.3"], "is not an IPv4 multicast group"),
    ("mr_hil.cli.plant_emulator", ["--road", "bump1", "--bus", "virtual", "--rate", "300", "--lockstep"], "must divide"),
    ("mr_hil.cli.plant_emulator", ["--road", "bump1", "--bus", "virtual", "--law", "pid"], "the controller process runs it"),
    ("mr_hil.cli.plant_emulator", ["--road", "bump1", "--bus", "virtual", "--damper", "passive"], "--damper does not apply"),
    ("mr_hil.cli.plant_emulator", ["--road", "bump1", "--bus", "virtual", "--rate", "250"], "--rate does not apply"),
    ("mr_hil.cli.plant_emulator", ["--road", "bump1", "--fault", "loss=0.1"], "--fault does not apply"),
    ("mr_hil.cli.plant_emulator", ["--road", "bump1", "--quantize"], "--quantize does not apply"),
    ("mr_hil.cli.plant_emulator", ["--road", "bump1", "--law", "pid", "--voltage", "1"], "--voltage does not apply"),
])
def test_usage_errors_exit_2(module, args, message):
    done = subprocess.run([sys.executable, "-m", module, *args], capture_output=True, text=True, timeout=120)
    assert done.returncode == 2, done.stdout + done.stderr
    assert message in done.stderr
