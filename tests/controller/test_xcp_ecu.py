"""The ECU's XCP wiring (controller.xcp_ecu) in process, ticks driven by hand: a write reaches the law's
kernel calibration at the next tick boundary, is logged with that tick; a refusal calls on_rejected;
the measurements are the ECU's state of the tick."""

import struct

import can
import numpy as np
from harness import FakeBus

from mr_hil.canbus.codec import Packer
from mr_hil.canbus.port import BusPort
from mr_hil.controller import law_kernel as lk
from mr_hil.controller.config import load_calibration
from mr_hil.controller.laws import make_law
from mr_hil.controller.runtime import ECU
from mr_hil.controller.xcp_ecu import DEFAULT_IDS, MAX_COMMANDS_PER_TICK, EcuXcp
from mr_hil.dbc import BODY
from mr_hil.dbc.contract import Contract
from mr_hil.xcp import protocol as p

CONTRACT = Contract()


def ecu_with_xcp(tmp_path):
    cal = load_calibration()
    bus = FakeBus()
    ecu = ECU(CONTRACT, make_law("pid", cal), cal, 500.0, port=BusPort(bus, CONTRACT, "ECU"))
    clock = iter(np.arange(1.0, 100.0, 1e-4)).__next__
    ecu.xcp = EcuXcp(ecu, DEFAULT_IDS, tmp_path / "ecu.a2l", clock, 500.0)
    return ecu, bus


def command(bus, *cto):
    bus.inbox.append(can.Message(arbitration_id=DEFAULT_IDS.master, data=bytes(cto), is_extended_id=False))


def answers(bus):
    out = [bytes(m.data) for m in bus.sent if m.arbitration_id == DEFAULT_IDS.slave]
    bus.sent.clear()
    return out


PACKER = Packer(CONTRACT)  # one packer: its alive counters go on from frame to frame


def tick(ecu, bus, t, sensors=None):
    packer = PACKER
    for name in BODY if sensors else ():
        frame_id, data = packer.pack(name, sensors)
        bus.inbox.append(can.Message(arbitration_id=frame_id, data=data, is_extended_id=False))
    ecu.read(t)
    ecu.update(t)
    ecu.write(t)


def test_a_write_acts_at_the_next_tick_boundary_and_a_refusal_is_reported(tmp_path):
    ecu, bus = ecu_with_xcp(tmp_path)
    refused = []
    ecu.xcp.on_rejected = refused.append
    p_address = ecu.xcp.memory.by_name["pid.p_v_per_m"].address
    command(bus, p.CONNECT, 0)
    tick(ecu, bus, 0.0)
    assert answers(bus)[0][0] == p.RES
    data = struct.pack("<d", 150.0)
    for cto in ((p.SET_MTA, 0, 0, 0, *struct.pack("<I", p_address)), (p.DOWNLOAD, 6, *data[:6]), (p.DOWNLOAD, 2, *data[6:])):
        command(bus, *cto)
    ecu.read(0.002)  # the commands came in this tick's read ...
    assert ecu.law.cal_vector[0, lk.PID_P] == 75.0  # ... and nothing changed between ticks
    ecu.update(0.002)
    ecu.write(0.002)
    assert [a[0] for a in answers(bus)] == [p.RES] * 3
    assert ecu.law.cal_vector[0, lk.PID_P] == 150.0 and ecu.law.cal.pid_p == 150.0
    (change,) = ecu.xcp.changes
    assert (change["key"], change["value"], change["previous"], change["tick"]) == ("pid.p_v_per_m", 150.0, 75.0, 1)
    data = struct.pack("<d", -1.0)
    for cto in ((p.SET_MTA, 0, 0, 0, *struct.pack("<I", p_address)), (p.DOWNLOAD, 6, *data[:6]), (p.DOWNLOAD, 2, *data[6:])):
        command(bus, *cto)
    tick(ecu, bus, 0.004)
    assert answers(bus)[-1] == bytes((p.ERR, p.ERR_OUT_OF_RANGE))
    assert ecu.law.cal_vector[0, lk.PID_P] == 150.0
    assert refused == ecu.xcp.rejected == [{"key": "pid.p_v_per_m", "value": -1.0, "lower": 0.0, "upper": 1000.0,
                                            "tick": 2}]
    assert ecu.statistics()["xcp"]["rejected_writes"] == refused


def test_the_measurements_are_the_ticks_state_and_commands_beyond_the_bound_wait(tmp_path):
    ecu, bus = ecu_with_xcp(tmp_path)
    command(bus, p.CONNECT, 0)
    sensors = {"BodyDisplacement": 0.012, "BodyVelocity": -0.1, "BodyAccel": 0.5, "DeflectionRate": 0.05}
    for k in range(5):  # fresh frames every tick: the corners leave fail-safe after RECOVER_AFTER_FRAMES
        tick(ecu, bus, 0.002 * k, sensors)
    mem = ecu.xcp.memory
    assert not ecu.failsafe_mask.any() and mem.get("failsafe_FL") == 0 and mem.get("ticks") == ecu.ticks == 5
    assert mem.get("body_disp_m_FL") == np.float32(ecu.inputs[0, 0]) and mem.get("error_m_RR") == -mem.get("body_disp_m_RR")
    assert mem.get("voltage_v_RL") == np.float32(ecu.voltages[2]) and 0 < ecu.voltages[2] < 2.5
    assert mem.get("compute_time_us") > 0
    answers(bus)
    for _ in range(MAX_COMMANDS_PER_TICK + 3):
        command(bus, p.GET_STATUS)
    tick(ecu, bus, 0.010)
    assert len(answers(bus)) == MAX_COMMANDS_PER_TICK
    tick(ecu, bus, 0.012)
    assert len(answers(bus)) == 3


def test_with_uds_too_a_refused_calibration_write_fails_the_calibration_dtc(tmp_path):
    """controller --xcp --uds: the XCP refusal reaches the DTC store (C1300-56 failed and confirmed),
    and a write that takes effect afterwards passes the test again (testFailed cleared, confirmed kept)."""
    from mr_hil.controller.diagnostics import CALIBRATION_REJECTED, EcuDiagnostics, UdsOptions
    from mr_hil.controller.on_bus import calibration_dtc
    from mr_hil.diag.dtc import CONFIRMED, TEST_FAILED

    ecu, bus = ecu_with_xcp(tmp_path)
    ecu.diag = EcuDiagnostics(ecu, UdsOptions())
    calibration_dtc(ecu)
    status = lambda: ecu.diag.store.status[CALIBRATION_REJECTED]  # noqa: E731
    assert not status() & TEST_FAILED
    p_address = ecu.xcp.memory.by_name["pid.p_v_per_m"].address
    command(bus, p.CONNECT, 0)
    tick(ecu, bus, 0.0)
    for value, t in ((-1.0, 0.002), (150.0, 0.004)):
        data = struct.pack("<d", value)
        for cto in ((p.SET_MTA, 0, 0, 0, *struct.pack("<I", p_address)), (p.DOWNLOAD, 6, *data[:6]),
                    (p.DOWNLOAD, 2, *data[6:])):
            command(bus, *cto)
        tick(ecu, bus, t)
        if value < 0:
            assert status() & TEST_FAILED and status() & CONFIRMED
            assert ecu.diag.store.calibration_rejected == [("pid.p_v_per_m", -1.0)]
    assert ecu.law.cal.pid_p == 150.0
    assert not status() & TEST_FAILED and status() & CONFIRMED
