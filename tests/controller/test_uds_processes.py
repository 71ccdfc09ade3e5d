"""UDS diagnostics of the real controller process (`controller --uds`) with udsoncan's client over
can-isotp on the host-local bus: data identifiers, DTCs after a sensor loss injected by the real
plant, clearing them, and the damper self-test run on the real plant."""

import contextlib
import time

import can
import isotp
import pytest
import udsoncan
from udsoncan.client import Client
from udsoncan.connections import PythonIsoTpConnection

from mr_hil import __version__
from mr_hil.controller.config import load_calibration
from mr_hil.controller.diagnostics import (
    DID_ACTIVE_LAW,
    DID_ACTIVE_SESSION,
    DID_CALIBRATION_ID,
    DID_SIM_TIME,
    DID_SOFTWARE_VERSION,
    ROUTINE_SELF_TEST,
    calibration_id,
)
from mr_hil.diag.dtc import CONFIRMED, TEST_FAILED, dtc_code

RUNNING = 0x01


class U32(udsoncan.DidCodec):
    def decode(self, payload):
        return int.from_bytes(payload, "big")

    def __len__(self):
        return 4


CONFIG = dict(udsoncan.configs.default_client_config, use_server_timing=False, p2_timeout=1.0, data_identifiers={
    DID_SOFTWARE_VERSION: udsoncan.AsciiCodec(16), DID_CALIBRATION_ID: udsoncan.AsciiCodec(8),
    DID_ACTIVE_LAW: udsoncan.AsciiCodec(16), DID_ACTIVE_SESSION: "B", DID_SIM_TIME: U32})


@contextlib.contextmanager
def uds_tester(port):
    bus = can.Bus(interface="udp_multicast", channel="239.74.163.2", port=port, hop_limit=0, fd=False)
    stack = isotp.CanStack(bus, address=isotp.Address(isotp.AddressingMode.Normal_11bits, txid=0x7E0, rxid=0x7E8),
                           params={"tx_padding": 0xCC})
    try:
        with Client(PythonIsoTpConnection(stack), config=CONFIG) as client:
            yield client
    finally:
        bus.shutdown()


def hold_until_done(client, plant):
    """TesterPresent about every second (the extended session's S3 is 5 s) until the plant exits."""
    while plant.popen.poll() is None:
        client.tester_present()
        with contextlib.suppress(Exception):
            plant.popen.wait(1.0)
    return plant.finish()


def dtcs(client, mask):
    return {dtc_code(d.id): d.status.get_byte_as_int() for d in client.get_dtc_by_status_mask(mask).service_data.dtcs}


def test_dids_dtcs_after_a_sensor_loss_and_clear(bench):
    ctrl = bench.controller("--once", "--uds", law="pid")
    ctrl.wait_for("UDS diagnostics on ISO-TP, requests 0x7E0, responses 0x7E8")
    ctrl.wait_for("waiting for the plant")
    with uds_tester(bench.port) as client:
        client.change_session(3)
        values = client.read_data_by_identifier([DID_SOFTWARE_VERSION, DID_CALIBRATION_ID, DID_ACTIVE_LAW,
                                                 DID_ACTIVE_SESSION]).service_data.values
        assert values[DID_SOFTWARE_VERSION].strip() == f"mr-hil {__version__}"
        assert values[DID_CALIBRATION_ID] == calibration_id(load_calibration())
        assert values[DID_ACTIVE_LAW].strip() == "pid"
        assert values[DID_ACTIVE_SESSION] == (3,)
        assert dtcs(client, TEST_FAILED | CONFIRMED) == {}
        plant = bench.plant("--lockstep", "--duration", "1.5", "--fault", "stall=0.5:0.6", "--seed", "1")
        code, out = hold_until_done(client, plant)
        assert code == 0, out
        assert ctrl.popen.poll() is None  # the ECU stays up past the plant's end: a tester holds a session
        confirmed = dtcs(client, CONFIRMED)
        assert set(confirmed) == {"C1201-87", "C1202-87", "C1203-87", "C1204-87"}  # stall: frames missing
        assert all(s & TEST_FAILED == 0 for s in confirmed.values())  # recovered after the stall
        assert client.get_number_of_dtc_by_status_mask(CONFIRMED).service_data.dtc_count == 4
        client.clear_dtc(0xFFFFFF)
        assert client.get_number_of_dtc_by_status_mask(CONFIRMED | TEST_FAILED).service_data.dtc_count == 0
        assert set(dtcs(client, 0xFF).values()) == {0x50}  # cleared: only the not-completed bits
        client.change_session(1)  # back to the default session: the ECU (--once) may stop now
    code, out = ctrl.finish()
    assert code == 3, out  # the stall degraded the run
    assert "stopped (plant finished)" in out


def self_test(client):
    """Start the self-test once the plant has run 1 s (past the road's fade-in); its result record."""
    client.change_session(3)
    sim, end = 0, time.monotonic() + 180
    while sim < 10000:  # 0.1 ms units
        assert time.monotonic() < end, "the plant never ran 1 s"
        try:
            sim = client.read_data_by_identifier([DID_SIM_TIME]).service_data.values[DID_SIM_TIME]
        except udsoncan.exceptions.TimeoutException:  # the ECU is still starting
            continue
    assert client.start_routine(ROUTINE_SELF_TEST).service_data.routine_status_record == bytes((RUNNING,))
    with pytest.raises(udsoncan.exceptions.NegativeResponseException, match="RequestSequenceError"):
        client.start_routine(ROUTINE_SELF_TEST)
    record = bytes((RUNNING,))
    while record[0] == RUNNING:
        assert time.monotonic() < end + 60, "the self-test never ended"
        record = client.get_routine_result(ROUTINE_SELF_TEST).service_data.routine_status_record
    return record


@pytest.mark.parametrize("damper", ["working", "dead"])
def test_the_damper_self_test_on_the_real_plant(bench, damper):
    ctrl = bench.controller("--once", "--uds", law="skyhook")
    ctrl.wait_for("waiting for the plant")
    dead = ("--set", "lugre.sigma_b_n_s_per_m_v=1e-9", "--set", "lugre.sigma_0_n_per_m_v=0",
            "--failsafe-voltage", "0.76") if damper == "dead" else ()  # the voltage does nothing
    # long enough for the tester: a lockstep run at 10x real time is over before its requests are
    plant = bench.plant("--lockstep", "--duration", "10", "--seed", "3", *dead, road="iso8608-C")
    with uds_tester(bench.port) as client:
        with pytest.raises(udsoncan.exceptions.NegativeResponseException, match="ServiceNotSupportedInActiveSession"):
            client.start_routine(ROUTINE_SELF_TEST)  # the default session refuses it
        record = self_test(client)
        assert record[0] == 0x02, record.hex()  # completed
        verdicts = [record[1 + 5 * i] for i in range(4)]
        sensitivity = [int.from_bytes(record[2 + 5 * i:4 + 5 * i], "big", signed=True) / 1000 for i in range(4)]
        failed = dtcs(client, TEST_FAILED)
        code, out = hold_until_done(client, plant)
        client.change_session(1)
    ctrl.finish()
    assert code == 0, out
    if damper == "working":
        assert verdicts == [0, 0, 0, 0], (record.hex(), sensitivity)  # pass
        assert all(k > 0.5 for k in sensitivity)
        assert not any(code.startswith("C122") for code in failed)
    else:
        assert verdicts == [1, 1, 1, 1], (record.hex(), sensitivity)  # fail: the damper does not answer its voltage
        assert all(abs(k) < 0.25 for k in sensitivity)
        assert {"C1221-92", "C1222-92", "C1223-92", "C1224-92"} <= set(failed)
