"""The ECU's XCP slave (controller --xcp) with pyxcp as the master on the host-local bus, its A2L read
by pya2ldb: a gain read and refused out of range, a gain changed during a lockstep run (the
commands follow from the next tick, as an offline run changed at that tick), DAQ equal to the
commands the ECU logged."""

import json
import logging
import signal
import socket
import struct
import subprocess
import sys

import can
import numpy as np
import pya2l
import pytest
from harness import xcp_master
from pya2l import model
from pyxcp.daq_stim import DaqList, DaqOnlinePolicy
from pyxcp.types import XcpGetIdType, XcpResponseError

from mr_hil.controller.config import SCHEMA, load_calibration
from mr_hil.controller.laws import make_law
from mr_hil.dbc import CORNERS
from mr_hil.dbc.contract import Contract
from mr_hil.offline.closed_loop import CalibrationChanges, run_law
from mr_hil.plant.roads import make_road

CAL = load_calibration()
CONTRACT = Contract()
DURATION_S = "6"  # long enough for the master's write to land well inside the run


def a2l(path):
    """pya2ldb's database of an A2L file."""
    return pya2l.import_a2l(str(path), in_memory=True, progress_bar=False, remove_existing=True, loglevel="ERROR")


def characteristic(db, name):
    return db.query(model.Characteristic).filter(model.Characteristic.name == name).one()


def address(db, name):
    return db.query(model.Measurement).filter(model.Measurement.name == name).one().ecu_address.address


def upload_f64(x, addr):
    x.setMta(addr)
    return struct.unpack("<d", x.upload(8))[0]


def download_f64(x, addr, value):
    """Two DOWNLOADs (6 + 2 bytes, a CAN frame each), each answered. (pyxcp 0.29's push() sends the first
    without waiting for its answer, so an ERR on the second would be read as the next command's.)"""
    data = struct.pack("<d", value)
    x.setMta(addr)
    x.download(data[:6])
    x.download(data[6:])


def test_pyxcp_reads_the_a2l_and_a_gain_and_a_write_out_of_range_changes_nothing(bench, tmp_path):
    ctrl = bench.controller("--xcp", "--a2l", tmp_path / "pid.a2l", law="pid")
    ctrl.wait_for("waiting for the plant")
    with xcp_master(bench.port) as x:
        x.connect()
        x.getCommModeInfo()
        assert x.identifier(XcpGetIdType.FILENAME) == "pid"
        assert x.identifier(XcpGetIdType.FILE_TO_UPLOAD) == (tmp_path / "pid.a2l").read_text(encoding="latin-1")
        db = a2l(tmp_path / "pid.a2l")
        chars = {c.name: c for c in db.query(model.Characteristic)}
        assert set(chars) == {f"pid.{k}" for k in SCHEMA["pid"]}  # every key of the law's section
        p = chars["pid.p_v_per_m"]
        assert (p.lowerLimit, p.upperLimit, p.phys_unit.unit, p.type) == (0.0, 1000.0, "V/m", "VALUE")
        assert "law pid" in p.longIdentifier
        xcp = db.parse_ifdata(db.query(model.Module).one().if_data)[0]["XCP"][0]  # by the A2L's own A2ML
        assert xcp["XCP_ON_CAN"][1] == {"CAN_ID_MASTER": 0x7F0, "CAN_ID_SLAVE": 0x7F1, "BAUDRATE": CONTRACT.bitrate}
        assert xcp["DAQ"][0] == "DYNAMIC" and xcp["DAQ"][-1]["EVENT"] == [["tick", "tick", 0, "DAQ", 255, 20, 5, 0]]
        fn = db.query(model.Function).one()
        assert fn.name == "pid" and set(fn.def_characteristic.identifier) == set(chars)
        for key, want in (("pid.p_v_per_m", CAL.pid_p), ("pid.i_v_per_m_s", CAL.pid_i), ("pid.d_v_s_per_m", CAL.pid_d)):
            assert upload_f64(x, chars[key].address) == want  # pyxcp at the A2L's address
        x.setMta(chars["pid.voltage_map"].address)
        assert x.upload(1) == b"\x00"  # "abs"
        with pytest.raises(XcpResponseError, match="OUT_OF_RANGE"):
            download_f64(x, p.address, 1000.5)
        assert upload_f64(x, p.address) == CAL.pid_p
        download_f64(x, p.address, 90.0)
        assert upload_f64(x, p.address) == 90.0
        volt = x.shortUpload(4, address(db, "voltage_v_FL"))
        assert struct.unpack("<f", volt)[0] == pytest.approx(CAL.failsafe_voltage_v)  # no plant: fail-safe
        assert x.shortUpload(1, address(db, "failsafe_FL")) == b"\x01"
        x.disconnect()
    ctrl.signal(signal.SIGTERM)
    assert ctrl.finish()[0] == 0
    stats = json.loads((tmp_path / "controller_stats.json").read_text())["xcp"]
    assert [(r["key"], r["value"], r["upper"]) for r in stats["rejected_writes"]] == [("pid.p_v_per_m", 1000.5, 1000.0)]
    assert [(c["key"], c["value"], c["previous"]) for c in stats["calibration_changes"]] == [("pid.p_v_per_m", 90.0, 75.0)]
    assert json.loads((tmp_path / "controller_stats.json").read_text())["law"]["gains"]["p_v_per_m"] == 90.0


class Collect(DaqOnlinePolicy):
    """pyxcp's on-line DAQ decoder; each sample as {measurement: value} with the slave's timestamp (ns)."""

    def initialize(self):
        self.rows = []

    def on_daq_list(self, daq_list, timestamp0, timestamp1, payload):
        names = [h[0] for h in self.daq_lists[daq_list].headers]
        self.rows.append({"t_ns": timestamp1, **dict(zip(names, payload))})

    def finalize(self):
        pass


def daq_lists(db):
    names = ["ticks"] + [f"voltage_v_{c}" for c in CORNERS] + [f"failsafe_{c}" for c in CORNERS]
    kinds = {"ULONG": "U32", "FLOAT32_IEEE": "F32", "UBYTE": "U8"}
    ms = {m.name: m for m in db.query(model.Measurement)}
    return [DaqList(name="tick", event_num=0, stim=False, enable_timestamps=True, priority=0, prescaler=1,
                    measurements=[(n, ms[n].ecu_address.address, 0, kinds[ms[n].datatype]) for n in names])]


@pytest.fixture
def master_receive_buffer(monkeypatch):
    """The master's python-can socket with the receive buffer this project's nodes take (4 MiB): it
    reads every frame of the bus, and at lockstep over 10x real time python-can's default buffer
    overflowed (DAQ samples lost in bursts, counted in the kernel's UDP RcvbufErrors)."""
    from can.interfaces.udp_multicast.bus import GeneralPurposeUdpMulticastBus

    from mr_hil.canbus.bus import RECEIVE_BUFFER_BYTES

    create = GeneralPurposeUdpMulticastBus._create_socket

    def with_buffer(self, address_family):
        sock = create(self, address_family)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECEIVE_BUFFER_BYTES)
        return sock

    monkeypatch.setattr(GeneralPurposeUdpMulticastBus, "_create_socket", with_buffer)


def test_a_gain_changed_in_a_lockstep_run_acts_from_the_next_tick_and_daq_equals_the_commands(bench, tmp_path, params,
                                                                                              master_receive_buffer):
    ctrl = bench.controller("--xcp", "--can-log", tmp_path / "bus.blf", law="pid")
    ctrl.wait_for("waiting for the plant")
    db = a2l(tmp_path / "ecu.a2l")
    p_address = characteristic(db, "pid.p_v_per_m").address
    daq = Collect(daq_lists(db), logger=logging.getLogger("test.daq"))
    daq.pid_off = False  # pyxcp 0.29 leaves it unset when given a logger
    with xcp_master(bench.port, policy=daq) as x:
        x.connect()
        x.getCommModeInfo()
        daq.setup()
        daq.start()
        plant = bench.plant("--lockstep", "--duration", DURATION_S)
        ctrl.wait_for("plant running")
        wait_for_active_control(x, address(db, "voltage_v_FL"), plant)
        download_f64(x, p_address, 150.0)  # while the law is at work (not at rest, not saturated)
        assert plant.finish()[0] == 0
        ctrl.wait_for("plant finished")
        daq.stop()
        x.disconnect()
    ctrl.signal(signal.SIGTERM)
    assert ctrl.finish()[0] == 0
    stats = json.loads((tmp_path / "controller_stats.json").read_text())
    (change,) = stats["xcp"]["calibration_changes"]
    assert (change["key"], change["value"], change["previous"]) == ("pid.p_v_per_m", 150.0, 75.0)
    n = round(change["sim_time_s"] * 500)  # the run's law update that first used the new P
    assert 0 < n < float(DURATION_S) * 500
    summary = json.loads((tmp_path / "summary.json").read_text())

    def offline(changes):
        law = CalibrationChanges(make_law("pid", CAL), changes)
        run, _ = run_law(params, make_road("bump1"), law, CAL, contract=CONTRACT, duration_s=float(DURATION_S))
        return run.fingerprint()

    assert summary["states_sha256"] == offline({n: {"pid.p_v_per_m": 150.0}})  # bit for bit
    assert summary["states_sha256"] not in (offline({n - 1: {"pid.p_v_per_m": 150.0}}),
                                            offline({n + 1: {"pid.p_v_per_m": 150.0}}), offline({}))
    check_daq_equals_the_logged_commands(daq.rows, tmp_path / "bus.blf", stats)


def wait_for_active_control(x, voltage_address, plant):
    """Watch the ECU's FL voltage (SHORT_UPLOAD) until the law commands neither nothing nor its limit."""
    while plant.popen.poll() is None:
        v = struct.unpack("<f", x.shortUpload(4, voltage_address))[0]
        if 0.05 < v < 2.0:
            return
    raise AssertionError("the run ended before the law was at work")


def check_daq_equals_the_logged_commands(rows, log, stats):
    """Tick k's DAQ sample holds the voltages and fail-safe flags of the k-th command frames the ECU sent
    (one per corner per tick, all logged): the voltage within the DBC's resolution (the DAQ carries the
    law's output as FLOAT32, the frame its quantized value)."""
    frames = [m for m in can.LogReader(str(log)) if not m.is_rx]
    assert len(rows) > 3000 and stats["xcp"]["daq_frames"] >= 4 * len(rows)
    ticks = np.array([r["ticks"] for r in rows])
    assert np.all(np.diff(ticks) == 1)  # one sample per tick, none lost
    t_ns = np.array([r["t_ns"] for r in rows])  # the ticks' times on the ECU's loop clock
    assert np.all(np.diff(t_ns) > 0) and 0 < (t_ns[-1] - t_ns[0]) / 1e9 < stats["wall_time_s"]
    for corner in CORNERS:
        msg = CONTRACT[f"DamperCmd_{corner}"]
        sent = [CONTRACT.db.decode_message(msg.frame_id, m.data) for m in frames if m.arbitration_id == msg.frame_id]
        logged = np.array([sent[k - 1]["Voltage"] for k in ticks])
        daq = np.array([r[f"voltage_v_{corner}"] for r in rows])
        assert np.all(np.abs(daq - logged) <= 0.005 + 1e-6), corner
        assert [int(sent[k - 1]["FailSafe"]) for k in ticks] == [r[f"failsafe_{corner}"] for r in rows]
    running = [r for r in rows if not r["failsafe_FL"]]
    assert len(running) >= 2500 and len({round(r["voltage_v_FL"], 3) for r in running}) > 100  # the law at work


@pytest.mark.parametrize("args, message", [
    (["--xcp-ids", "0x7F0"], "--xcp-ids: '0x7F0': expected MASTER,SLAVE"),
    (["--xcp-ids", "0x7F0,0x7F0"], "two different 11-bit ids"),
    (["--a2l", "x.a2l"], "--a2l applies with --xcp"),
    (["--xcp", "--xcp-ids", "0x100,0x7F1"], "--xcp: --xcp-ids: 0x100 is the contract's DamperCmd_FL"),
    (["--xcp", "--law", "pid", "--set", "pid.p_v_per_m=2000"],
     "calibration pid.p_v_per_m = 2000 is outside the XCP range [0, 1000]"),
])
def test_xcp_usage_errors_exit_2_with_one_line(args, message, tmp_path):
    from mr_hil.canbus.bus import free_port

    done = subprocess.run([sys.executable, "-m", "mr_hil.cli.controller", "--bus", "virtual", "--port", str(free_port()),
                           "--out", str(tmp_path), *args], capture_output=True, text=True, timeout=300)
    assert done.returncode == 2, done.stderr
    assert message in done.stderr and len(done.stderr.strip().splitlines()) == 1, done.stderr
