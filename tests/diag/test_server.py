"""The UDS server's services and negative responses, each response read back by udsoncan's own
service classes (the tester's library), not by ours."""

import pytest
import udsoncan
from udsoncan import Response, services

from mr_hil.diag.dtc import CONFIRMED, Dtc, DtcStore
from mr_hil.diag.server import S3_S, Refused, Routine, UdsServer

A, B = 0x520187, 0x520281


class Counting(Routine):
    def __init__(self):
        self.started = self.cancelled = 0

    def start(self, options, now):
        if self.started:
            raise Refused(0x24)
        self.started += 1
        return bytes((0x01,)) + options

    def results(self):
        return b"\x02\x00"

    def cancel(self):
        self.cancelled += 1


@pytest.fixture
def server():
    store = DtcStore([Dtc(A, "a"), Dtc(B, "b")])
    return UdsServer(store, {0xF189: lambda: b"mr-hil 0.1.0    ", 0xFD00: lambda: b"pid".ljust(16)},
                     {0x0201: Counting()})


def positive(raw: bytes) -> Response:
    response = Response.from_payload(raw)
    assert response.valid and response.positive, raw.hex()
    return response


def negative(raw: bytes, sid: int) -> int:
    response = Response.from_payload(raw)
    assert response.valid and not response.positive and raw[1] == sid, raw.hex()
    return response.code


def test_session_control_default_and_extended_with_timing(server):
    r = positive(server.handle(b"\x10\x03", 0.0))
    services.DiagnosticSessionControl.interpret_response(r)
    assert r.service_data.session_echo == 3
    assert r.service_data.p2_server_max == 0.05 and r.service_data.p2_star_server_max == 5.0
    assert server.non_default
    assert server.handle(b"\x10\x81", 0.1) is None  # suppressed positive response
    assert not server.non_default
    assert negative(server.handle(b"\x10\x02", 0.2), 0x10) == Response.Code.SubFunctionNotSupported
    assert negative(server.handle(b"\x10", 0.2), 0x10) == Response.Code.IncorrectMessageLengthOrInvalidFormat


def test_tester_present_keeps_the_session_and_s3_ends_it(server):
    server.handle(b"\x10\x03", 0.0)
    routine = server.routines[0x0201]
    positive(server.handle(b"\x3E\x00", S3_S - 0.1))
    assert server.handle(b"\x3E\x80", 2 * S3_S - 0.2) is None
    server.tick(2 * S3_S)
    assert server.non_default  # requests came within S3
    server.tick(3 * S3_S)
    assert not server.non_default and routine.cancelled  # S3 passed: default session, routine stopped


def test_read_dtc_number_and_list_by_status_mask(server):
    server.store.report(A, failed=True)
    r = positive(server.handle(b"\x19\x01\x08", 0.0))
    services.ReadDTCInformation.interpret_response(r, subfunction=0x01)
    assert r.service_data.dtc_count == 1 and r.service_data.status_availability.get_byte_as_int() == 0x7F
    r = positive(server.handle(b"\x19\x02\xFF", 0.0))
    services.ReadDTCInformation.interpret_response(r, subfunction=0x02)
    got = {d.id: d.status.get_byte_as_int() for d in r.service_data.dtcs}
    assert got == {A: 0x2F, B: 0x50}
    assert got[A] & CONFIRMED and r.service_data.dtcs[0].status.confirmed
    r = positive(server.handle(b"\x19\x0A", 0.0))
    services.ReadDTCInformation.interpret_response(r, subfunction=0x0A)
    assert len(r.service_data.dtcs) == 2
    assert negative(server.handle(b"\x19\x04\xFF", 0.0), 0x19) == Response.Code.SubFunctionNotSupported


def test_clear_all_and_unknown_group(server):
    server.store.report(A, failed=True)
    positive(server.handle(b"\x14\xFF\xFF\xFF", 0.0))
    assert server.store.matching(CONFIRMED) == []
    assert negative(server.handle(b"\x14\x12\x34\x56", 0.0), 0x14) == Response.Code.RequestOutOfRange
    assert negative(server.handle(b"\x14\xFF", 0.0), 0x14) == Response.Code.IncorrectMessageLengthOrInvalidFormat


def test_read_data_by_identifier_one_and_several(server):
    r = positive(server.handle(b"\x22\xF1\x89\xFD\x00", 0.0))
    config = {0xF189: udsoncan.AsciiCodec(16), 0xFD00: udsoncan.AsciiCodec(16)}
    services.ReadDataByIdentifier.interpret_response(r, didlist=[0xF189, 0xFD00], didconfig=config)
    assert r.service_data.values[0xF189].strip() == "mr-hil 0.1.0"
    assert r.service_data.values[0xFD00].strip() == "pid"
    assert negative(server.handle(b"\x22\x12\x34", 0.0), 0x22) == Response.Code.RequestOutOfRange
    assert negative(server.handle(b"\x22\xF1", 0.0), 0x22) == Response.Code.IncorrectMessageLengthOrInvalidFormat


def test_routine_control_needs_the_extended_session(server):
    assert negative(server.handle(b"\x31\x01\x02\x01", 0.0), 0x31) == Response.Code.ServiceNotSupportedInActiveSession
    server.handle(b"\x10\x03", 0.0)
    r = positive(server.handle(b"\x31\x01\x02\x01\xAB", 0.0))
    services.RoutineControl.interpret_response(r)
    assert r.service_data.control_type_echo == 1 and r.service_data.routine_id_echo == 0x0201
    assert r.service_data.routine_status_record == b"\x01\xAB"
    assert negative(server.handle(b"\x31\x01\x02\x01", 0.0), 0x31) == Response.Code.RequestSequenceError
    r = positive(server.handle(b"\x31\x03\x02\x01", 0.0))
    services.RoutineControl.interpret_response(r)
    assert r.service_data.routine_status_record == b"\x02\x00"
    assert negative(server.handle(b"\x31\x02\x02\x01", 0.0), 0x31) == Response.Code.SubFunctionNotSupported
    assert negative(server.handle(b"\x31\x01\x99\x99", 0.0), 0x31) == Response.Code.RequestOutOfRange
    server.handle(b"\x10\x01", 0.0)
    assert server.routines[0x0201].cancelled  # back to the default session: the routine stops


def test_unknown_service_and_no_security_access(server):
    assert negative(server.handle(b"\x27\x01", 0.0), 0x27) == Response.Code.ServiceNotSupported
    assert negative(server.handle(b"\x2E\xF1\x89\x00", 0.0), 0x2E) == Response.Code.ServiceNotSupported
    assert server.negative == {"0x11": 2}
