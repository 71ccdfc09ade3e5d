"""A calibration session with the ECU's XCP slave (controller --xcp), pyxcp as the master.

Connects over the bench's host-local bus, fetches the A2L from the ECU (GET_ID), reads it with
pya2ldb, prints the active law's characteristics (value, unit, limits), writes the ones given with
--set KEY=VALUE, and with --daq-seconds S records a DAQ list (voltages, fail-safe flags, the tick
counter) at the ECU's control tick for S seconds. docs/guide/xcp.md runs it.

    python examples/xcp_master.py --set pid.p_v_per_m=90 --daq-seconds 1
"""

from __future__ import annotations

import argparse
import logging
import os
import struct
import tempfile
import time
from pathlib import Path

import pya2l
from pya2l import model
from pyxcp.config import General, Transport
from pyxcp.daq_stim import DaqList, DaqOnlinePolicy
from pyxcp.master import Master
from pyxcp.types import XcpGetIdType, XcpResponseError, XcpTimeoutError
from traitlets.config import Config

FORMATS = {"FLOAT64_IEEE": ("<d", "F64"), "FLOAT32_IEEE": ("<f", "F32"), "ULONG": ("<I", "U32"), "UBYTE": ("<B", "U8")}
DAQ = ["ticks", "voltage_v_FL", "voltage_v_RR", "failsafe_FL", "compute_time_us"]


def master(port: int, ids: tuple[int, int], policy=None) -> Master:
    c = Config()
    c.General.disable_error_handling = True  # an ERR packet raises XcpResponseError
    c.Transport.layer, c.Transport.timeout = "CAN", 2.0
    c.Transport.Can.interface, c.Transport.Can.channel = "udp_multicast", "239.74.163.2"
    c.Transport.Can.Udp_Multicast.port, c.Transport.Can.Udp_Multicast.hop_limit = port, 0
    c.Transport.Can.can_id_master, c.Transport.Can.can_id_slave = ids

    class Settings:
        general, transport = General(config=c), Transport(config=c)

    return Master("can", config=Settings, policy=policy)


def connect(x: Master, wait_s: float = 60.0) -> None:
    """CONNECT until the ECU answers (it may still be starting)."""
    end = time.monotonic() + wait_s
    while True:
        try:
            x.connect()
            x.getCommModeInfo()
            return
        except XcpTimeoutError:
            if time.monotonic() > end:
                raise SystemExit(f"no XCP slave answered within {wait_s:g} s: is `controller --xcp` running?") from None


def datatype(db, c) -> str:
    """A characteristic's data type, from its RECORD_LAYOUT."""
    return db.query(model.RecordLayout).filter(model.RecordLayout.name == c.deposit).one().fnc_values.datatype


def read(x: Master, db, c) -> float:
    fmt = FORMATS[datatype(db, c)][0]
    x.setMta(c.address)
    return struct.unpack(fmt, x.upload(struct.calcsize(fmt)))[0]


def write(x: Master, db, c, value: float) -> None:
    """SET_MTA, then one DOWNLOAD per 6 bytes (a CAN frame), each answered."""
    data = struct.pack(FORMATS[datatype(db, c)][0], value)
    x.setMta(c.address)
    for i in range(0, len(data), 6):
        x.download(data[i: i + 6])


class Samples(DaqOnlinePolicy):
    def initialize(self):
        self.rows = []

    def on_daq_list(self, daq_list, timestamp0, timestamp1, payload):
        self.rows.append(dict(zip([h[0] for h in self.daq_lists[daq_list].headers], payload)))

    def finalize(self):
        pass


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--port", type=int, default=int(os.environ.get("MR_HIL_PORT", 43113)))
    ap.add_argument("--ids", default="0x7F0,0x7F1", help="CAN ids master->slave,slave->master (controller --xcp-ids)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--daq-seconds", type=float, default=0.0)
    args = ap.parse_args()
    ids = tuple(int(i, 0) for i in args.ids.split(","))
    daq = None
    with master(args.port, ids) as x:
        connect(x)
        print(f"connected: {x.identifier(XcpGetIdType.ASCII_TEXT)}")
        path = Path(tempfile.mkdtemp()) / f"{x.identifier(XcpGetIdType.FILENAME)}.a2l"
        path.write_text(x.identifier(XcpGetIdType.FILE_TO_UPLOAD), encoding="latin-1")
        db = pya2l.import_a2l(str(path), in_memory=True, progress_bar=False, remove_existing=True, loglevel="ERROR")
        chars = {c.name: c for c in db.query(model.Characteristic)}
        print(f"A2L {path.name}: {len(chars)} characteristics, {db.query(model.Measurement).count()} measurements")
        refused = 0
        for key, value in (s.split("=", 1) for s in args.set):
            try:
                write(x, db, chars[key], float(value))
            except XcpResponseError as exc:
                refused += 1
                print(f"{key} = {value}: refused by the ECU ({exc.get_error_code()})")
        for name, c in chars.items():
            unit = c.phys_unit.unit if c.phys_unit else ""
            print(f"{name} = {read(x, db, c):g} {unit} (limits {c.lowerLimit:g} .. {c.upperLimit:g})")
        x.disconnect()
    if args.daq_seconds:
        daq = record(args.port, ids, db, args.daq_seconds)
        last = daq.rows[-1]
        print(f"DAQ: {len(daq.rows)} samples at the control tick; last: " +
              ", ".join(f"{k} {last[k]:.4g}" for k in DAQ))
    return 1 if refused else 0


def record(port: int, ids, db, seconds: float) -> Samples:
    ms = {m.name: m for m in db.query(model.Measurement)}
    lists = [DaqList(name="tick", event_num=0, stim=False, enable_timestamps=True, priority=0, prescaler=1,
                     measurements=[(n, ms[n].ecu_address.address, 0, FORMATS[ms[n].datatype][1]) for n in DAQ])]
    daq = Samples(lists, logger=logging.getLogger("xcp_master"))
    daq.pid_off = False  # pyxcp 0.29 leaves it unset when given a logger
    with master(port, ids, policy=daq) as x:
        connect(x)
        daq.setup()
        daq.start()
        time.sleep(seconds)  # the ECU sends a sample per tick meanwhile
        daq.stop()
        x.disconnect()
    return daq


if __name__ == "__main__":
    raise SystemExit(main())
