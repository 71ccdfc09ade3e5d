"""The ECU's DTC monitors and its UDS service on the port, node by node on a bus without a wire."""

import can
import numpy as np
import pytest
from harness import FakeBus

from mr_hil.canbus.codec import Packer
from mr_hil.canbus.port import BusPort
from mr_hil.controller.config import load_calibration
from mr_hil.controller.diagnostics import NOT_ACKNOWLEDGED, SENSORS_INVALID, SENSORS_MISSING, EcuDiagnostics, UdsOptions
from mr_hil.controller.laws import make_law
from mr_hil.controller.runtime import ECU
from mr_hil.dbc import CORNERS
from mr_hil.dbc.contract import Contract
from mr_hil.diag.dtc import CLEARED, CONFIRMED, TEST_FAILED

CAL = load_calibration()
BODY_VALUES = {"BodyAccel": 0.0, "BodyVelocity": 0.1, "BodyDisplacement": 0.01, "DeflectionRate": 0.0}


@pytest.fixture(scope="module")
def contract():
    return Contract()


class Bench:
    """An ECU with --uds on a FakeBus, and a plant's packer to feed it."""

    def __init__(self, contract, uds=True):
        self.bus, self.contract = FakeBus(), contract
        self.ecu = ECU(contract, make_law("pid", CAL), CAL, 500.0, port=BusPort(self.bus, contract, "ECU"))
        if uds:
            self.ecu.diag = EcuDiagnostics(self.ecu, UdsOptions())
        self.packer, self.t = Packer(contract), 0.0

    def deliver(self, name, values, corrupt=False):
        frame_id, data = self.packer.pack(name, values)
        if corrupt:
            data = bytes([data[0] ^ 0xFF]) + data[1:]
        self.bus.inbox.append(can.Message(arbitration_id=frame_id, data=data, is_extended_id=False))

    def status(self, mask=0, state=1):
        self.deliver("PlantStatus", {"RunState": state, "Lockstep": 0, "RoadId": 1, "SimTime": self.t,
                                     "FailSafeMask": mask})

    def tick(self, corners=CORNERS, corrupt=()):
        for c in corners:
            self.deliver(f"BodySensor_{c}", BODY_VALUES, corrupt=c in corrupt)
        ecu = self.ecu
        ecu.read(self.t)
        ecu.update(self.t)
        ecu.write(self.t)
        self.t += 0.002

    @property
    def status_of(self):
        return self.ecu.diag.store.status


def test_sensor_loss_confirms_the_missing_dtcs_at_the_fail_safe_threshold(contract):
    b = Bench(contract)
    b.status()
    for _ in range(10):
        b.tick()
    assert all(b.status_of[n] == 0 for n in SENSORS_MISSING + SENSORS_INVALID)  # tested, passed
    b.tick(corners=())
    b.tick(corners=())
    assert not any(b.status_of[n] & TEST_FAILED for n in SENSORS_MISSING)  # within the stale threshold
    b.tick(corners=())  # the 3rd tick without a frame: fail-safe, and the test fails
    assert b.ecu.failsafe_mask.all()
    assert all(b.status_of[n] & (TEST_FAILED | CONFIRMED) == TEST_FAILED | CONFIRMED for n in SENSORS_MISSING)
    assert all(b.status_of[n] == 0 for n in SENSORS_INVALID)
    for _ in range(3):  # recovery after 3 valid frames: the test passes again, the DTC stays confirmed
        b.tick()
    assert all(b.status_of[n] & (TEST_FAILED | CONFIRMED) == CONFIRMED for n in SENSORS_MISSING)


def test_invalid_frames_set_the_invalid_dtc_of_their_corner_only(contract):
    b = Bench(contract)
    b.status()
    for _ in range(5):
        b.tick()
    for _ in range(3):
        b.tick(corrupt=("FR",))  # CRC wrong: rejected
    assert b.ecu.failsafe_mask.tolist() == [False, True, False, False]
    assert b.status_of[SENSORS_INVALID[1]] & CONFIRMED and not b.status_of[SENSORS_MISSING[1]] & TEST_FAILED
    assert not any(b.status_of[SENSORS_INVALID[i]] & TEST_FAILED for i in (0, 2, 3))


def test_no_monitor_before_the_plant_runs(contract):
    b = Bench(contract)
    b.status(state=0)  # init: fail-safe is the rule, not a fault
    for _ in range(5):
        b.tick(corners=())
    assert set(b.status_of.values()) == {CLEARED}


def test_a_command_the_plant_holds_at_fail_safe_is_not_acknowledged(contract):
    b = Bench(contract)
    b.status(mask=0)
    b.tick()  # the ECU sent its four commands; this status reports all applied
    b.status(mask=0b0010)  # the plant holds FR at its fail-safe voltage
    b.tick()
    b.tick()
    assert b.status_of[NOT_ACKNOWLEDGED[1]] & (TEST_FAILED | CONFIRMED) == TEST_FAILED | CONFIRMED
    assert [b.status_of[NOT_ACKNOWLEDGED[i]] for i in (0, 2, 3)] == [0, 0, 0]
    b.status(mask=0)
    b.tick()
    assert b.status_of[NOT_ACKNOWLEDGED[1]] & (TEST_FAILED | CONFIRMED) == CONFIRMED


def isotp_single_frame(payload: bytes) -> can.Message:
    data = bytes((len(payload),)) + payload
    return can.Message(arbitration_id=0x7E0, data=data.ljust(8, b"\xCC"), is_extended_id=False)


def test_uds_is_served_at_the_tick_boundary_and_off_without_uds(contract):
    for uds in (False, True):
        b = Bench(contract, uds=uds)
        b.bus.inbox.append(isotp_single_frame(b"\x3E\x00"))  # TesterPresent
        b.tick()
        answers = [m for m in b.bus.sent if m.arbitration_id == 0x7E8]
        if not uds:
            assert answers == [] and b.ecu.port.foreign == 1  # an id outside the contract, nobody serves it
            continue
        assert [bytes(m.data) for m in answers] == [b"\x02\x7E\x00" + b"\xCC" * 5]
        assert b.ecu.port.foreign == 0
        b.bus.inbox.append(can.Message(arbitration_id=0x7E8, data=answers[0].data, is_extended_id=False))
        b.tick()  # our own response echoed by the bus: not a request, not foreign
        assert b.ecu.diag.link.frames_in == 1 and b.ecu.port.foreign == 0


def test_uds_ids_inside_the_contract_are_refused(contract):
    ecu = ECU(contract, make_law("pid", CAL), CAL, 500.0, port=BusPort(FakeBus(), contract, "ECU"))
    with pytest.raises(ValueError, match="0x110 is a frame of the contract .BodySensor_FL."):
        EcuDiagnostics(ecu, UdsOptions(request_id=0x110))


def test_the_self_test_overrides_one_corner_at_a_time(contract):
    b = Bench(contract)
    b.status()
    b.tick()
    routine = b.ecu.diag.self_test
    routine.start(b"", b.t)
    seen = []
    for _ in range(4 * routine.ticks_per_corner + 1):
        b.tick()
        seen.append(b.ecu.voltages.copy())
    seen = np.array(seen)
    per = routine.ticks_per_corner
    for i in range(4):  # corner i alternates between the maximum and 0 V during its slot
        assert set(np.round(seen[i * per:(i + 1) * per, i], 6)) == {0.0, CAL.voltage_max_v}
    assert routine.summary()["state"] == "completed"
    # a road-less bench (all rates 0) gives the routine nothing to measure
    assert {c["verdict"] for c in routine.summary()["corners"].values()} == {"not enough excitation"}
