"""The HIL runtime in one process on python-can's in-process `virtual` bus: fast and exact."""

import threading
import time

import can
import numpy as np
import pytest
from harness import FakeBus

from mr_hil.canbus.codec import Packer
from mr_hil.canbus.port import BenchInvalid, BusPort
from mr_hil.controller.config import load_calibration
from mr_hil.controller.laws import make_law
from mr_hil.controller.runtime import ECU, run_ecu
from mr_hil.dbc.contract import Contract
from mr_hil.node.loop import Follow, Loop, SkipMissed
from mr_hil.offline.closed_loop import run_law
from mr_hil.plant.on_bus import loop_statistics
from mr_hil.plant.roads import make_road
from mr_hil.plant.runtime import Announce, LockstepPlant, PlantFrames, PlantRun, announce_end
from mr_hil.plant.simulate import Stepper

CAL = load_calibration()


@pytest.fixture(scope="module")
def contract():
    return Contract()


def plant_frames(contract, bus, lockstep=True):
    return PlantFrames(BusPort(bus, contract, "PLANT"), PlantRun(road_id=1, lockstep=lockstep, run_id=7, duration_s=2.0),
                       failsafe_voltage_v=CAL.failsafe_voltage_v)


def lockstep_run(params, contract, channel, law="fuzzy", duration=2.0, road="bump1"):
    ctrl_bus = can.Bus(interface="virtual", channel=channel)
    plant_bus = can.Bus(interface="virtual", channel=channel)
    ecu = ECU(contract, make_law(law, CAL), CAL, 500.0, port=BusPort(ctrl_bus, contract, "ECU"))
    stats = {}
    th = threading.Thread(target=lambda: stats.update(run_ecu(ecu, rate_hz=500.0, once=True)), daemon=True)
    th.start()
    stepper = Stepper(params, [make_road(road)], damper="mr", duration_s=duration, dt_s=1e-3, speed_kmh=10.0)
    frames = plant_frames(contract, plant_bus)
    stepper.set_voltage(CAL.failsafe_voltage_v)
    Loop(Announce(frames, stepper, timeout_s=5.0), SkipMissed(500.0)).run()
    plant = LockstepPlant(frames, stepper, control_every=2)
    runner = Loop(plant, Follow(plant.answered, plant.timeout))
    started = time.perf_counter()
    plant.begin(started)
    runner.run()
    loop = loop_statistics(plant, runner, time.perf_counter() - started)
    announce_end(frames, "finished", stepper.time(stepper.completed))
    th.join(timeout=10.0)
    ctrl_bus.shutdown()
    plant_bus.shutdown()
    plant.finish()
    return stepper.result(stepper.completed), loop, stats


@pytest.mark.parametrize("law", ["fuzzy", "pid", "skyhook"])
def test_lockstep_equals_the_offline_run_with_dbc_quantization(params, contract, law):
    hil, loop, ctrl = lockstep_run(params, contract, f"ls-{law}", law=law)
    offline, _ = run_law(params, make_road("bump1"), law, CAL, duration_s=2.0, contract=contract)
    assert loop["unanswered_ticks"] == {"FL": 0, "FR": 0, "RL": 0, "RR": 0}
    np.testing.assert_array_equal(hil.voltage_v, offline.voltage_v)
    np.testing.assert_array_equal(hil.q, offline.q)
    assert hil.fingerprint() == offline.fingerprint()
    assert ctrl["stopped_by"] == "plant finished"
    # without the quantization the runs differ (so the equality above is not vacuous)
    plain, _ = run_law(params, make_road("bump1"), law, CAL, duration_s=2.0)
    assert not np.array_equal(plain.q, offline.q)


def test_ecu_goes_failsafe_when_sensors_stop_and_recovers(contract):
    bus = FakeBus()
    ecu = ECU(contract, make_law("fuzzy", CAL), CAL, 500.0, port=BusPort(bus, contract, "ECU"))
    packer = Packer(contract)
    body = {"BodyAccel": 0.0, "BodyVelocity": 0.1, "BodyDisplacement": 0.01, "DeflectionRate": 0.0}

    def deliver(name, values):
        frame_id, data = packer.pack(name, values)
        bus.inbox.append(can.Message(arbitration_id=frame_id, data=data, is_extended_id=False))

    deliver("PlantStatus", {"RunState": 1, "Lockstep": 0, "RoadId": 1, "SimTime": 0.0, "FailSafeMask": 0})
    t = 0.0
    for k in range(10):  # sensors every 2 ms
        for c in ("FL", "FR", "RL", "RR"):
            deliver(f"BodySensor_{c}", body)
        ecu.read(t)
        ecu.update(t + 0.0001)
        assert not ecu.failsafe_mask.any()
        t += 0.002
    cycles = 0
    while not ecu.failsafe_mask.all():  # the plant stopped: ticks continue every 2 ms
        t += 0.002
        cycles += 1
        ecu.read(t)
        ecu.update(t)
    assert cycles == 3  # the 3rd tick without a new frame commands fail-safe
    np.testing.assert_array_equal(ecu.voltages, CAL.failsafe_voltage_v)
    ecu.write(t)
    commands = [m for m in bus.sent if contract.by_id[m.arbitration_id].name.startswith("DamperCmd")]
    assert all(contract.by_id[m.arbitration_id].decode_unchecked(m.data)["FailSafe"] == 1 for m in commands[-4:])
    assert ecu.stale_episodes.tolist() == [1, 1, 1, 1]
    for k in range(3):  # recovery needs 3 valid frames in a row
        for c in ("FL", "FR", "RL", "RR"):
            deliver(f"BodySensor_{c}", body)
        ecu.read(t)
        ecu.update(t)
        assert ecu.failsafe_mask.all() == (k < 2)
        t += 0.002


def test_plant_holds_failsafe_for_a_stale_damper(contract, params):
    from mr_hil.plant.runtime import RealTimePlant

    bus = FakeBus()
    frames = plant_frames(contract, bus, lockstep=False)
    stepper = Stepper(params, [make_road("bump1")], damper="mr", duration_s=0.05, dt_s=1e-3, speed_kmh=10.0)
    plant = RealTimePlant(frames, stepper)
    packer = Packer(contract)
    for c in ("FL", "FR", "RL", "RR"):
        fid, data = packer.pack(f"DamperCmd_{c}", {"Voltage": 2.0, "SensorCounterEcho": 0, "FailSafe": 0})
        bus.inbox.append(can.Message(arbitration_id=fid, data=data, is_extended_id=False))
    for now, expected in ((1.000, 2.0), (1.001, 2.0), (1.0059, 2.0), (1.0061, CAL.failsafe_voltage_v)):
        plant.read(now)  # held within 3 command periods (6 ms), fail-safe past them
        plant.update(now)
        np.testing.assert_allclose(stepper.v[0], expected)
    assert frames.failsafe.all() and "stale command" in frames.events[-1][1]


def test_skip_missed_keeps_absolute_deadlines_and_skips_overruns():
    now = [0.0]
    keeper = SkipMissed(100.0, clock=lambda: now[0], sleep=lambda s: now.__setitem__(0, now[0] + s), spin_s=0.0)
    keeper.start(0.01)
    for _ in range(5):
        keeper.wait()
        now[0] += 0.003  # work
    assert now[0] == pytest.approx(0.05 + 0.003)  # no drift: 5 periods + last work
    now[0] += 0.025  # a long stall: the tick due at 0.06 runs late at 0.078, the one at 0.07 is lost
    keeper.wait()
    assert keeper.lateness() == pytest.approx(0.018)
    assert keeper.skipped == 1  # skipped, not replayed in a burst
    assert keeper.next == pytest.approx(0.08)  # back on the original grid


def test_catch_up_runs_late_steps_back_to_back():
    from mr_hil.node.loop import CatchUp

    now = [0.0]
    keeper = CatchUp(1000.0, clock=lambda: now[0], sleep=lambda s: now.__setitem__(0, now[0] + s), spin_s=0.0)
    keeper.start(0.0)
    keeper.wait()
    now[0] += 0.0035  # a stall of 3.5 steps
    starts = [keeper.wait() for _ in range(3)]
    assert starts == [pytest.approx(0.0035)] * 3  # the steps due at 1, 2, 3 ms run at once, none dropped
    assert keeper.wait() == pytest.approx(0.004)  # and then the schedule holds again


def test_an_interrupted_real_time_run_writes_columns_as_long_as_its_states(contract, params, tmp_path):
    """Ctrl-C between a step (update) and its frames (write): the run so far is written whole."""
    from mr_hil.plant.runtime import RealTimePlant

    frames = plant_frames(contract, FakeBus(), lockstep=False)
    stepper = Stepper(params, [make_road("bump1")], damper="mr", duration_s=0.05, dt_s=1e-3, speed_kmh=10.0)
    plant = RealTimePlant(frames, stepper)
    for k in range(3):
        plant.read(1.0 + k * 1e-3)
        plant.update(1.0 + k * 1e-3)
        if k < 2:  # the third step's write never comes
            plant.write(1.0 + k * 1e-3)
    plant.finish()
    run = stepper.result(stepper.completed)
    lengths = {name: len(col) for name, col in run.columns(0).items()}
    assert stepper.completed == 3 and set(lengths.values()) == {4}, lengths  # t = 0 and three steps
    run.write_timeseries(tmp_path / "timeseries.parquet", "parquet")


def test_late_answers_to_earlier_markers_are_not_a_second_controller(contract, params):
    """An ECU still answering the start-up's markers when tick 0 goes out (a loaded machine): its late
    commands echo older sensor counters; the answer is the one echoing this tick's, and only two of
    those make a second controller."""
    bus = FakeBus()
    frames = plant_frames(contract, bus)
    stepper = Stepper(params, [make_road("bump1")], damper="mr", duration_s=0.05, dt_s=1e-3, speed_kmh=10.0)
    plant = LockstepPlant(frames, stepper, control_every=2)
    plant.begin(1.0)
    packer = Packer(contract)

    def answer(echoes, volts):
        for i, c in enumerate(("FL", "FR", "RL", "RR")):
            fid, data = packer.pack(f"DamperCmd_{c}", {"Voltage": volts, "SensorCounterEcho": int(echoes[i]), "FailSafe": 0})
            bus.inbox.append(can.Message(arbitration_id=fid, data=data, is_extended_id=False))

    now = frames.sensor_counters.copy()
    answer((now - 1) % 15, 1.0)  # late answers to the last start-up marker
    assert not plant.answered(1.001, 0.0)  # not this tick's: keep waiting
    answer(now, 2.0)
    assert plant.answered(1.002, 0.0)
    np.testing.assert_allclose(frames.command_voltage(), 2.0)
    answer(now, 2.0)  # a second command echoing this very tick: two controllers
    with pytest.raises(BenchInvalid, match="answered one tick marker more than once"):
        plant.answered(1.003, 0.0)
