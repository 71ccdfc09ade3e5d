"""The generic XCP slave (mr_hil.xcp), packet by packet, its responses read by pyxcp's own parsers
(pyxcp.types: what a standard master makes of them), no bus."""

import struct

import pytest
from pyxcp import types

from mr_hil.xcp import protocol as p
from mr_hil.xcp.memory import CALIBRATION_BASE, MEASUREMENT_BASE, MemoryMap, Variable
from mr_hil.xcp.slave import Slave


def slave(rejected=None):
    mem = MemoryMap([Variable("gain", "FLOAT64_IEEE", "V/m", 0.0, 10.0), Variable("mode", "UBYTE", "", 0, 1)],
                    [Variable("a", "FLOAT32_IEEE"), Variable("n", "ULONG"), Variable("flag", "UBYTE")],
                    on_rejected=rejected)
    mem.set("gain", 2.5)
    s = Slave(mem, {p.ID_ASCII: b"test slave", p.ID_A2L_FILE: b"ASAP2_VERSION 1 71\n" * 3}, [("tick", 20)])
    assert s.command(bytes((p.CONNECT, 0)))[0][0] == p.RES
    return s


def ok(s, *cto) -> bytes:
    out = s.command(bytes(cto))
    assert len(out) == 1 and out[0][0] == p.RES, out
    return out[0][1:]


def err(s, *cto) -> int:
    out = s.command(bytes(cto))
    assert len(out) == 1 and out[0][0] == p.ERR, out
    return out[0][1]


def test_silent_until_connected_then_the_standard_responses():
    mem = MemoryMap([], [Variable("a", "FLOAT32_IEEE")])
    s = Slave(mem, {}, [("tick", 20)])
    assert s.command(bytes((p.GET_STATUS,))) == []  # not connected: no answer at all
    res = s.command(bytes((p.CONNECT, 0)))[0]
    connect = types.ConnectResponse.parse(res[1:], byteOrder="INTEL")
    assert (connect.maxCto, connect.maxDto, connect.resource.daq, connect.resource.calpag) == (8, 8, True, True)
    assert connect.commModeBasic.byteOrder == "INTEL" and connect.commModeBasic.slaveBlockMode
    assert types.GetStatusResponse.parse(ok(s, p.GET_STATUS), byteOrder="INTEL").sessionStatus.daqRunning is False
    assert types.GetCommModeInfoResponse.parse(ok(s, p.GET_COMM_MODE_INFO), byteOrder="INTEL").maxBs == 0
    assert err(s, 0xC0) == p.ERR_CMD_UNKNOWN
    assert err(s, p.SYNCH) == p.ERR_CMD_SYNCH
    assert err(s, p.SET_MTA, 0) == p.ERR_CMD_SYNTAX  # too short
    ok(s, p.DISCONNECT)
    assert s.command(bytes((p.GET_STATUS,))) == []


def test_get_id_then_upload_reads_the_identification_in_slave_block_mode():
    s = slave()
    gid = types.GetIDResponse.parse(ok(s, p.GET_ID, p.ID_A2L_FILE), byteOrder="INTEL")
    assert gid.mode == 0 and gid.length == 57
    frames = s.command(bytes((p.UPLOAD, 57)))
    assert len(frames) == 9 and all(f[0] == p.RES and len(f) <= 8 for f in frames)
    assert b"".join(f[1:] for f in frames) == b"ASAP2_VERSION 1 71\n" * 3
    assert err(s, p.UPLOAD, 1) == p.ERR_OUT_OF_RANGE  # past its end


def test_upload_short_upload_and_mta_post_increment():
    s = slave()
    ok(s, p.SET_MTA, 0, 0, 0, *struct.pack("<I", CALIBRATION_BASE))
    frames = s.command(bytes((p.UPLOAD, 8)))
    assert struct.unpack("<d", frames[0][1:] + frames[1][1:])[0] == 2.5
    assert ok(s, p.UPLOAD, 1) == b"\x00"  # the MTA moved on to "mode"
    s.memory.set("n", 77)
    assert struct.unpack("<I", ok(s, p.SHORT_UPLOAD, 4, 0, 0, *struct.pack("<I", s.memory.by_name["n"].address))) == (77,)
    assert err(s, p.SHORT_UPLOAD, 4, 0, 0, *struct.pack("<I", 0x500)) == p.ERR_ACCESS_DENIED


def test_a_download_in_two_parts_is_checked_when_complete_and_refused_out_of_range():
    refused = []
    s = slave(refused.append)
    gain = s.memory.by_name["gain"]
    ok(s, p.SET_MTA, 0, 0, 0, *struct.pack("<I", gain.address))
    data = struct.pack("<d", 11.0)  # above the upper limit 10
    ok(s, p.DOWNLOAD, 6, *data[:6])  # incomplete: accepted, nothing checked or applied yet
    assert s.memory.get("gain") == 2.5 and not s.memory.accepted
    assert err(s, p.DOWNLOAD, 2, *data[6:]) == p.ERR_OUT_OF_RANGE
    assert s.memory.get("gain") == 2.5 and s.memory.take_accepted() == []
    assert refused == s.memory.rejected == [{"name": "gain", "value": 11.0, "lower": 0.0, "upper": 10.0}]
    nan = struct.pack("<d", float("nan"))
    ok(s, p.SET_MTA, 0, 0, 0, *struct.pack("<I", gain.address))
    ok(s, p.DOWNLOAD, 6, *nan[:6])
    assert err(s, p.DOWNLOAD, 2, *nan[6:]) == p.ERR_OUT_OF_RANGE
    data = struct.pack("<d", 7.25)
    ok(s, p.SET_MTA, 0, 0, 0, *struct.pack("<I", gain.address))
    ok(s, p.DOWNLOAD, 6, *data[:6])
    ok(s, p.DOWNLOAD, 3, *data[6:], 1)  # the rest of gain and all of "mode"
    assert s.memory.get("gain") == 7.25 and s.memory.get("mode") == 1
    assert [(v.name, value) for v, value in s.memory.take_accepted()] == [("gain", 7.25), ("mode", 1)]
    ok(s, p.SET_MTA, 0, 0, 0, *struct.pack("<I", MEASUREMENT_BASE))
    assert err(s, p.DOWNLOAD, 1, 0) == p.ERR_WRITE_PROTECTED


def test_dynamic_daq_gives_one_packet_per_odt_with_the_timestamp_in_the_first():
    s = slave()
    mem = s.memory
    info = types.GetDaqProcessorInfoResponse.parse(ok(s, p.GET_DAQ_PROCESSOR_INFO), byteOrder="INTEL")
    assert info.daqProperties.daqConfigType == "DYNAMIC" and info.daqProperties.timestampSupported
    assert info.maxEventChannel == 1 and info.daqKeyByte.Identification_Field == "IDF_ABS_ODT_NUMBER"
    res = types.GetDaqResolutionInfoResponse.parse(ok(s, p.GET_DAQ_RESOLUTION_INFO), byteOrder="INTEL")
    assert (res.timestampMode.size, res.timestampMode.unit, res.timestampMode.fixed) == ("S4", "DAQ_TIMESTAMP_UNIT_1US",
                                                                                         True)
    assert res.maxOdtEntrySizeDaq == 7
    ev = types.GetEventChannelInfoResponse.parse(ok(s, p.GET_DAQ_EVENT_INFO, 0, 0, 0), byteOrder="INTEL")
    assert (ev.eventChannelTimeCycle, ev.eventChannelTimeUnit) == (20, "EVENT_CHANNEL_TIME_UNIT_100US")  # 2 ms
    assert s.command(bytes((p.UPLOAD, 4)))[0][1:] == b"tick"
    ok(s, p.FREE_DAQ)
    assert err(s, p.ALLOC_ODT, 0, 0, 0, 2) == p.ERR_SEQUENCE  # before ALLOC_DAQ
    ok(s, p.ALLOC_DAQ, 0, 1, 0)
    ok(s, p.ALLOC_ODT, 0, 0, 0, 2)
    ok(s, p.ALLOC_ODT_ENTRY, 0, 0, 0, 0, 1)
    ok(s, p.ALLOC_ODT_ENTRY, 0, 0, 0, 1, 2)
    a, n, flag = (mem.by_name[k].address for k in ("a", "n", "flag"))
    ok(s, p.SET_DAQ_PTR, 0, 0, 0, 0, 0)
    ok(s, p.WRITE_DAQ, 0xFF, 1, 0, *struct.pack("<I", flag))
    ok(s, p.SET_DAQ_PTR, 0, 0, 0, 1, 0)
    ok(s, p.WRITE_DAQ, 0xFF, 4, 0, *struct.pack("<I", a))
    ok(s, p.WRITE_DAQ, 0xFF, 2, 0, *struct.pack("<I", n))
    ok(s, p.SET_DAQ_LIST_MODE, p.MODE_TIMESTAMP, 0, 0, 0, 0, 2, 0)  # every 2nd cycle
    assert ok(s, p.START_STOP_DAQ_LIST, 2, 0, 0) == b"\x00"  # selected; first PID 0
    assert s.event(0, 5) == []  # not started yet
    ok(s, p.START_STOP_SYNCH, 1)
    mem.set("a", 1.5), mem.set("n", 0x0102), mem.set("flag", 1)
    first = s.event(0, 1_000)
    assert first == [bytes((0,)) + struct.pack("<I", 1_000) + b"\x01", bytes((1,)) + struct.pack("<f", 1.5) + b"\x02\x01"]
    assert s.event(0, 3_000) == []  # the prescaler
    assert len(s.event(0, 5_000)) == 2
    assert types.GetStatusResponse.parse(ok(s, p.GET_STATUS), byteOrder="INTEL").sessionStatus.daqRunning
    ok(s, p.START_STOP_SYNCH, 0)
    assert s.event(0, 7_000) == []


@pytest.mark.parametrize("entries, codes", [
    ([(4, "a"), (1, "flag")], [p.ERR_DAQ_CONFIG]),  # 5 bytes after the 4-byte stamp: 8 with the PID is too many
    ([(8, "a")], [p.ERR_OUT_OF_RANGE, p.ERR_DAQ_CONFIG])])  # larger than a DTO holds; then an entry never written
def test_an_odt_that_does_not_fit_its_frame_is_refused(entries, codes):
    s = slave()
    ok(s, p.FREE_DAQ)
    ok(s, p.ALLOC_DAQ, 0, 1, 0)
    ok(s, p.ALLOC_ODT, 0, 0, 0, 1)
    ok(s, p.ALLOC_ODT_ENTRY, 0, 0, 0, 0, len(entries))
    ok(s, p.SET_DAQ_PTR, 0, 0, 0, 0, 0)
    out = [s.command(bytes((p.WRITE_DAQ, 0xFF, size, 0, *struct.pack("<I", s.memory.by_name[k].address))))[0]
           for size, k in entries]
    out.append(s.command(bytes((p.START_STOP_DAQ_LIST, 1, 0, 0)))[0])
    assert [c[1] for c in out if c[0] == p.ERR] == codes
