"""The per-frame path of the host-local bus against python-can itself: the same datagrams as its
udp_multicast interface writes, its bus reads ours and we read its, our own echoes dropped by
their bytes; and the opt-in unix datagram transport."""

import os
import subprocess
import sys
import time

import can
import pytest
from can.interfaces.udp_multicast.utils import pack_message, unpack_message

from mr_hil.canbus import wire
from mr_hil.canbus.bus import VIRTUAL_GROUP, BusOptions, free_port, open_bus, socket_hop_limit
from mr_hil.canbus.port import BusPort, MulticastLink, PythonCanLink
from mr_hil.canbus.unixbus import UnixBus, UnixLink
from mr_hil.dbc.contract import FD_DBC, Contract

CONTRACT = Contract()
BODY = {"BodyAccel": 0.5, "BodyVelocity": -0.1, "BodyDisplacement": 0.01, "DeflectionRate": 0.05}
COMMAND = {"Voltage": 1.25, "SensorCounterEcho": 3, "FailSafe": 0}
STATUS = {"RunState": 1, "Lockstep": 1, "RoadId": 1, "SimTime": 0.5, "FailSafeMask": 0}


@pytest.mark.parametrize("frame_id", [0, 0x10, 0x7F, 0x80, 0xFF, 0x100, 0x123, 0x7FF])
@pytest.mark.parametrize("length", [0, 1, 7, 8, 12, 64])
@pytest.mark.parametrize("fd", [False, True])
def test_datagrams_are_python_cans_own_bytes(frame_id, length, fd):
    data = bytes((7 * i + 1) & 0xFF for i in range(length))
    fd_frame = fd or length > 8  # what BusPort sends: CAN FD with the bit-rate switch
    theirs = pack_message(can.Message(arbitration_id=frame_id, data=data, is_extended_id=False, is_fd=fd_frame,
                                      bitrate_switch=fd_frame))
    assert wire.encode(frame_id, data, fd) == theirs
    assert wire.decode(theirs) == (frame_id, data)


def test_other_shapes_are_read_as_python_can_reads_them():
    stamped = can.Message(timestamp=1234.5678, arbitration_id=0x110, data=b"\x01\x02", is_extended_id=False,
                          channel="can0")
    assert wire.decode(pack_message(stamped)) == (0x110, b"\x01\x02")
    extended = can.Message(arbitration_id=0x110, data=b"\x05", is_extended_id=True)
    assert wire.decode(pack_message(extended)) == (0x110 | wire.EXTENDED, b"\x05")
    for odd in (can.Message(arbitration_id=0x110, is_remote_frame=True, is_extended_id=False),
                can.Message(arbitration_id=0x110, is_error_frame=True, is_extended_id=False)):
        assert wire.decode(pack_message(odd))[0] == wire.SKIP
    with pytest.raises(ValueError, match="not a python-can udp_multicast frame"):
        wire.decode(b"\x01\x02\x03")


def test_altered_datagrams_are_read_as_python_can_reads_them_or_refused():
    """Every one-byte change of a datagram (and every cut): decode's short path and its expression give
    python-can's own reading (unpack_message) of the id and data, SKIP, or ValueError; never another error."""
    datagram = wire.encode(0x110, bytes(range(1, 9)))
    altered = [datagram[:cut] for cut in range(len(datagram))]
    altered += [datagram[:i] + bytes([b]) + datagram[i + 1:] for i in range(len(datagram)) for b in (0x00, 0x7F, 0xC3, 0xFF)]
    for d in altered:
        try:
            msg = unpack_message(d, check=False)
            theirs = (msg.arbitration_id | (wire.EXTENDED if msg.is_extended_id else 0), bytes(msg.data))
            if msg.is_error_frame or msg.is_remote_frame:
                theirs = (wire.SKIP, b"")
        except Exception:  # python-can refuses it too (or raises what it raises)
            theirs = None
        try:
            ours = wire.decode(d)
        except ValueError:
            continue  # refused: a node counts nothing of it
        if theirs is not None and ours[0] != wire.SKIP:
            assert ours == theirs, d


def virtual(port):
    return open_bus(BusOptions("virtual", port=port))


def wait_for(port: BusPort, name: str, timeout: float = 10.0) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if port.drain(time.monotonic(), timeout=0.1, until=lambda n, v: n == name):
            return port.parser.values[name]
    raise AssertionError(f"no {name} within {timeout} s: {port.statistics()}")


def test_frames_go_at_flush_or_one_by_one_at_once():
    """A multicast link holds a step's frames for flush() (one sendmmsg); with send_at_once(True) each
    goes as it is sent (a python-can bus reads them the same)."""
    port_no = free_port()
    theirs = can.Bus(interface="udp_multicast", channel=VIRTUAL_GROUP, port=port_no, hop_limit=0, fd=False)
    plant_bus = virtual(port_no)
    try:
        plant = BusPort(plant_bus, CONTRACT, "PLANT")
        plant.send("BodySensor_FL", BODY)
        plant.send("BodySensor_FR", BODY)
        assert theirs.recv(timeout=0.2) is None  # held
        plant.flush()
        assert [theirs.recv(timeout=5.0).arbitration_id for _ in range(2)] == [CONTRACT["BodySensor_FL"].frame_id,
                                                                               CONTRACT["BodySensor_FR"].frame_id]
        plant.send("BodySensor_RL", BODY)
        plant.send_at_once(True)  # what was held goes first
        plant.send("BodySensor_RR", BODY)
        got = [theirs.recv(timeout=5.0) for _ in range(2)]  # no flush
        assert [m.arbitration_id for m in got] == [CONTRACT["BodySensor_RL"].frame_id, CONTRACT["BodySensor_RR"].frame_id]
        assert CONTRACT.codecs["BodySensor_RR"].read(bytes(got[1].data))[0]["BodyAccel"] == pytest.approx(0.5, abs=0.01)
    finally:
        theirs.shutdown()
        plant_bus.shutdown()


def test_python_cans_bus_and_ours_read_each_other():
    port_no = free_port()
    theirs = can.Bus(interface="udp_multicast", channel=VIRTUAL_GROUP, port=port_no, hop_limit=0, fd=False)
    plant_bus = virtual(port_no)
    try:
        plant = BusPort(plant_bus, CONTRACT, "PLANT")
        assert isinstance(plant.link, MulticastLink)
        assert socket_hop_limit(plant.link.out) == 0  # the sending socket of its own never leaves the host either
        plant.send("BodySensor_FL", BODY)
        plant.flush()  # (the loop's, after each step)
        msg = theirs.recv(timeout=5.0)
        assert msg is not None and msg.arbitration_id == CONTRACT["BodySensor_FL"].frame_id
        assert not msg.is_extended_id and not msg.is_fd and msg.dlc == 8
        values = CONTRACT.db.decode_message(msg.arbitration_id, msg.data)  # cantools on python-can's side
        assert values["BodyAccel"] == pytest.approx(0.5, abs=0.01)
        # python-can's frame to us: a command the ECU would send
        ecu_packer = BusPort(can.Bus(interface="virtual"), CONTRACT, "ECU").packer
        frame_id, data = ecu_packer.pack("DamperCmd_FL", COMMAND)
        theirs.send(can.Message(arbitration_id=frame_id, data=data, is_extended_id=False))
        assert wait_for(plant, "DamperCmd_FL")["Voltage"] == pytest.approx(1.25, abs=0.01)
        stats = plant.statistics()
        assert stats["own_echoes"] == 0 and stats["frames_with_our_ids_not_sent_by_us"] == {}  # filtered out
        assert stats["frames_rejected"] == {}
    finally:
        theirs.shutdown()
        plant_bus.shutdown()


@pytest.mark.parametrize("kernel_filter", [True, False])
def test_own_echoes_never_come_back_and_a_second_sender_is_seen(kernel_filter, monkeypatch):
    if not kernel_filter:  # an OS without socket filters: the echoes come and are known by their sender port
        monkeypatch.setattr("mr_hil.canbus.port.drop_from_port", lambda sock, port: False)
    port_no = free_port()
    a_bus, b_bus = virtual(port_no), virtual(port_no)
    try:
        a, b = BusPort(a_bus, CONTRACT, "PLANT"), BusPort(b_bus, CONTRACT, "PLANT")  # two plants: a bad bench
        assert a.link.filtered is kernel_filter
        for _ in range(5):
            a.send("BodySensor_FL", BODY)
        a.flush()  # five datagrams, one sendmmsg
        deadline = time.monotonic() + 5
        while b.impostors["BodySensor_FL"] < 5 and time.monotonic() < deadline:
            b.drain(0.0, timeout=0.05)
        assert b.impostors["BodySensor_FL"] == 5  # frames with its ids that it did not send
        while a.echoes < 5 * (not kernel_filter) and time.monotonic() < deadline:
            a.drain(0.0, timeout=0.05)
        a.drain(0.0, timeout=0.05)
        assert a.echoes == (0 if kernel_filter else 5) and not a.impostors and a.parser.accepted == {}
    finally:
        a_bus.shutdown()
        b_bus.shutdown()


def test_ids_outside_the_contract_go_to_their_tap_and_the_log():
    port_no = free_port()
    theirs = can.Bus(interface="udp_multicast", channel=VIRTUAL_GROUP, port=port_no, hop_limit=0, fd=False)
    ours = virtual(port_no)
    try:
        logged, seen = [], []
        port = BusPort(ours, CONTRACT, "ECU", can_log=logged.append)
        port.taps[0x7E0] = lambda msg: seen.append((msg.arbitration_id, bytes(msg.data))) or True
        port.taps[0x7E8] = lambda msg: False  # taken, not logged
        port.send_frame(0x7E8, b"\x02\x50\x03")  # our own: the kernel filter keeps it from our tap
        theirs.send(can.Message(arbitration_id=0x7E8, data=b"\x01", is_extended_id=False))
        theirs.send(can.Message(arbitration_id=0x7E0, data=b"\x02\x10\x03", is_extended_id=False))
        theirs.send(can.Message(arbitration_id=0x7E5, data=b"\x00", is_extended_id=False))
        deadline = time.monotonic() + 5
        while port.foreign < 1 and time.monotonic() < deadline:
            port.drain(0.0, timeout=0.05)
        assert seen == [(0x7E0, b"\x02\x10\x03")] and port.foreign == 1  # 0x7E5 has no tap
        assert [(m.arbitration_id, m.is_rx) for m in logged] == [(0x7E8, False), (0x7E0, True)]
        assert theirs.recv(timeout=5).arbitration_id == 0x7E8  # it went out
    finally:
        theirs.shutdown()
        ours.shutdown()


def test_fd_frames_reach_python_can_fd_buses_as_fd_with_bit_rate_switch():
    fd_contract = Contract(FD_DBC)
    port_no = free_port()
    theirs = can.Bus(interface="udp_multicast", channel=VIRTUAL_GROUP, port=port_no, hop_limit=0, fd=True)
    classic = can.Bus(interface="udp_multicast", channel=VIRTUAL_GROUP, port=port_no, hop_limit=0, fd=False)
    ours = open_bus(BusOptions("virtual", port=port_no), fd=True)
    try:
        logged = []
        port = BusPort(ours, fd_contract, "PLANT", can_log=logged.append)
        assert isinstance(port.link, MulticastLink)
        values = {s.name: 0.0 for s in fd_contract["BodySensor_FL"].data_signals}
        port.send("BodySensor_FL", values)
        port.flush()
        msg = theirs.recv(timeout=5)
        assert msg is not None and msg.is_fd and msg.bitrate_switch and len(msg.data) == 20
        assert fd_contract.db.decode_message(msg.arbitration_id, msg.data)["AliveCounter"] == 0  # cantools reads it
        assert classic.recv(timeout=0.2) is None  # python-can without fd drops a CAN FD frame
        assert logged[0].is_fd and logged[0].bitrate_switch
    finally:
        theirs.shutdown()
        classic.shutdown()
        ours.shutdown()


def test_other_python_can_buses_go_through_python_can():
    bus = can.Bus(interface="virtual", channel="wire-test")
    assert isinstance(BusPort(bus, CONTRACT, "ECU").link, PythonCanLink)
    bus.shutdown()


def test_unix_bus_between_two_nodes(tmp_path):
    folder = tmp_path / "bus"
    ecu_bus = open_bus(BusOptions("unix", channel=str(folder)))
    plant_bus = open_bus(BusOptions("unix", channel=str(folder)))  # joins later: says hello
    try:
        ecu, plant = BusPort(ecu_bus, CONTRACT, "ECU"), BusPort(plant_bus, CONTRACT, "PLANT")
        assert isinstance(plant.link, UnixLink)
        for name in ("BodySensor_FL", "BodySensor_FR", "PlantStatus"):
            plant.send(name, BODY if name != "PlantStatus" else STATUS)
        assert not ecu.drain(0.0, timeout=0.05)  # held until the plant's step ends
        plant.flush()  # the loop's, after a step: the three frames in one datagram, in order
        got = []
        deadline = time.monotonic() + 10
        while len(got) < 3 and time.monotonic() < deadline:
            ecu.drain(0.0, timeout=0.1, until=lambda n, v: got.append(n) or False)
        assert got == ["BodySensor_FL", "BodySensor_FR", "PlantStatus"]
        assert ecu.parser.values["BodySensor_FL"]["BodyAccel"] == pytest.approx(0.5, abs=0.01)
        ecu.send("DamperCmd_FL", COMMAND)  # the ECU learnt the plant from its hello
        ecu.flush()
        assert wait_for(plant, "DamperCmd_FL")["Voltage"] == pytest.approx(1.25, abs=0.01)
        assert ecu.echoes == plant.echoes == 0 and not ecu.impostors and not plant.impostors
        plant.send_at_once(True)  # a datagram a frame, as it is sent (while lockstep polls)
        plant.send("BodySensor_RL", BODY)
        assert wait_for(ecu, "BodySensor_RL")["BodyAccel"] == pytest.approx(0.5, abs=0.01)  # no flush
    finally:
        ecu_bus.shutdown()
        plant_bus.shutdown()
    assert list(folder.glob("*.sock")) == []  # each removes its socket


def test_unix_bus_drops_a_peer_that_was_killed(tmp_path):
    folder = tmp_path / "bus"
    code = f"from mr_hil.canbus.unixbus import UnixBus; UnixBus({str(folder)!r}); print('bound', flush=True); " \
           "import time; time.sleep(60)"
    child = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True,
                             env=dict(os.environ, PYTHONPATH=os.getcwd()))
    try:
        assert child.stdout.readline().strip() == "bound"
    finally:
        child.kill()
        child.wait()
    bus = UnixBus(folder)  # finds the dead one's socket file
    try:
        assert len(bus.peers) == 0 and list(folder.glob("*.sock")) == [bus.path]  # refused at the hello: removed
    finally:
        bus.shutdown()


def test_unix_bus_is_described_and_its_folder_follows_the_port():
    from mr_hil.canbus.bus import bus_config, describe

    cfg = bus_config(BusOptions("unix", port=47123))
    assert cfg["interface"] == "unix" and cfg["channel"].endswith("unix-bus-47123")
    assert "this project's processes only" in describe(BusOptions("unix", port=47123))
