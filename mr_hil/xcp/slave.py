"""The XCP slave's command processor (XCP 1.x protocol layer, on CAN: CTO and DTO of 8 bytes).

`command(cto)` takes one command packet and returns the packets to send back: one RES or ERR,
or several RES packets for an UPLOAD longer than a frame (slave block mode). Until CONNECT the
slave is silent (as the standard asks). `event(channel, t_us)` returns the DAQ packets of one
cycle of an event channel. Byte order Intel, address granularity BYTE, no seed & key (every
resource unlocked: what the ECU exposes this way is said in docs/guide/security.md).

GET_ID: type 0 answers the slave's name, 1 the A2L file's name without extension, 2 with it,
4 the A2L file itself; the master reads each with UPLOAD from the MTA GET_ID set (address
extension ID_EXTENSION, address 0). GET_DAQ_EVENT_INFO leaves the event channel's name there too.
"""

from __future__ import annotations

import struct

from . import protocol as p
from .daq import MAX_DAQ_LISTS, Daq
from .protocol import XcpError

ID_EXTENSION = 0xFF  # the MTA's address extension after GET_ID / GET_DAQ_EVENT_INFO: that identification
DRIVER_VERSION = 0x10


class Slave:
    """One XCP slave: memory (mr_hil.xcp.memory.MemoryMap), identifications {GET_ID type: bytes},
    event channels [(name, cycle in 100 us units)]."""

    def __init__(self, memory, identification: dict[int, bytes], events: list[tuple[str, int]],
                 max_cto: int = 8, max_dto: int = 8):
        self.memory, self.identification, self.event_channels = memory, identification, events
        self.max_cto, self.max_dto = max_cto, max_dto
        self.daq = Daq(memory, len(events), max_dto)
        self.connected = False
        self.mta = (0, 0)
        self._id_data = b""
        self.last_timestamp = 0
        self.commands = 0  # commands served (answered)
        self.errors = 0  # of them answered with ERR
        self._handlers = {
            p.DISCONNECT: self._disconnect, p.GET_STATUS: self._get_status, p.SYNCH: self._synch,
            p.GET_COMM_MODE_INFO: self._comm_mode_info, p.GET_ID: self._get_id, p.SET_MTA: self._set_mta,
            p.UPLOAD: self._upload, p.SHORT_UPLOAD: self._short_upload, p.DOWNLOAD: self._download,
            p.SET_CAL_PAGE: self._set_cal_page, p.GET_CAL_PAGE: self._get_cal_page,
            p.CLEAR_DAQ_LIST: self._clear_daq_list, p.SET_DAQ_PTR: self._set_daq_ptr, p.WRITE_DAQ: self._write_daq,
            p.SET_DAQ_LIST_MODE: self._set_daq_list_mode, p.START_STOP_DAQ_LIST: self._start_stop_daq_list,
            p.START_STOP_SYNCH: self._start_stop_synch, p.GET_DAQ_CLOCK: self._get_daq_clock,
            p.GET_DAQ_PROCESSOR_INFO: self._daq_processor_info, p.GET_DAQ_RESOLUTION_INFO: self._daq_resolution_info,
            p.GET_DAQ_EVENT_INFO: self._daq_event_info, p.FREE_DAQ: self._free_daq, p.ALLOC_DAQ: self._alloc_daq,
            p.ALLOC_ODT: self._alloc_odt, p.ALLOC_ODT_ENTRY: self._alloc_odt_entry,
        }

    # -- the two entry points ----------------------------------------------------------------
    def command(self, cto: bytes) -> list[bytes]:
        if not cto:
            return []
        code = cto[0]
        if code == p.CONNECT:
            return [self._connect(cto)]
        if not self.connected:
            return []
        self.commands += 1
        handler = self._handlers.get(code)
        try:
            if handler is None:
                raise XcpError(p.ERR_CMD_UNKNOWN, f"command 0x{code:02X}")
            out = handler(cto)
        except XcpError as exc:
            self.errors += 1
            return [bytes((p.ERR, exc.code))]
        except (IndexError, struct.error):  # a packet shorter than its command
            self.errors += 1
            return [bytes((p.ERR, p.ERR_CMD_SYNTAX))]
        return out if isinstance(out, list) else [bytes((p.RES,)) + out]

    def event(self, channel: int, timestamp_us: int) -> list[bytes]:
        self.last_timestamp = timestamp_us
        return self.daq.sample(channel, timestamp_us) if self.connected and self.daq.running else []

    # -- standard commands -------------------------------------------------------------------
    def _connect(self, cto: bytes) -> bytes:
        self.connected = True
        self.commands += 1
        return struct.pack("<BBBBHBB", p.RES, p.RESOURCE_CAL_PAG | p.RESOURCE_DAQ,
                           p.COMM_MODE_SLAVE_BLOCK | p.COMM_MODE_OPTIONAL, self.max_cto, self.max_dto, 1, 1)

    def _disconnect(self, cto) -> bytes:
        self.daq.synch(0)
        self.connected = False
        return b""

    def _get_status(self, cto) -> bytes:
        session = p.SESSION_DAQ_RUNNING if self.daq.running else 0
        return struct.pack("<BBBH", session, 0, 0, 0)

    def _synch(self, cto):
        raise XcpError(p.ERR_CMD_SYNCH)

    def _comm_mode_info(self, cto) -> bytes:
        return bytes((0, 0, 0, 0, 0, 0, DRIVER_VERSION))  # no master block mode, no interleaving

    def _get_id(self, cto) -> bytes:
        data = self.identification.get(cto[1], b"")
        self._id_data, self.mta = data, (ID_EXTENSION, 0)
        return struct.pack("<BHI", 0, 0, len(data))  # mode 0: read it with UPLOAD

    def _set_mta(self, cto) -> bytes:
        ext, address = struct.unpack_from("<BI", cto, 3)
        self.mta = (ext, address)
        return b""

    def _read(self, ext: int, address: int, n: int) -> bytes:
        if ext == ID_EXTENSION:
            if address + n > len(self._id_data):
                raise XcpError(p.ERR_OUT_OF_RANGE, "past the identification's end")
            return self._id_data[address: address + n]
        return self.memory.read(ext, address, n)

    def _upload(self, cto) -> list[bytes]:
        n = cto[1]
        ext, address = self.mta
        data = self._read(ext, address, n)
        self.mta = (ext, address + n)
        room = self.max_cto - 1  # slave block mode: one RES packet per frame's worth
        return [bytes((p.RES,)) + data[i: i + room] for i in range(0, max(n, 1), room)]

    def _short_upload(self, cto) -> bytes:
        n = cto[1]
        ext, address = struct.unpack_from("<BI", cto, 3)
        if n > self.max_cto - 1:
            raise XcpError(p.ERR_OUT_OF_RANGE, f"SHORT_UPLOAD of {n} bytes")
        data = self._read(ext, address, n)
        self.mta = (ext, address + n)
        return data

    def _download(self, cto) -> bytes:
        n = cto[1]
        if not 0 < n <= self.max_cto - 2 or len(cto) < 2 + n:
            raise XcpError(p.ERR_OUT_OF_RANGE, f"DOWNLOAD of {n} bytes")
        ext, address = self.mta
        self.mta = (ext, address + n)
        self.memory.write(ext, address, bytes(cto[2: 2 + n]))
        return b""

    def _set_cal_page(self, cto) -> bytes:  # one page (0) of one segment: RAM is the working page
        if cto[3] != 0:
            raise XcpError(p.ERR_PAGE_NOT_VALID, f"page {cto[3]}")
        return b""

    def _get_cal_page(self, cto) -> bytes:
        return bytes((0, 0, 0))

    # -- DAQ ----------------------------------------------------------------------------------
    def _daq_processor_info(self, cto) -> bytes:
        properties = p.DAQ_CONFIG_DYNAMIC | p.DAQ_PRESCALER | p.DAQ_TIMESTAMP
        return struct.pack("<BHHBB", properties, MAX_DAQ_LISTS, len(self.event_channels), 0, 0)

    def _daq_resolution_info(self, cto) -> bytes:
        mode = p.TIMESTAMP_UNIT_1US << 4 | p.TIMESTAMP_FIXED | p.TIMESTAMP_SIZE_4  # daq.TIMESTAMP_BYTES
        return struct.pack("<BBBBBH", 1, self.max_dto - 1, 1, 0, mode, 1)

    def _daq_event_info(self, cto) -> bytes:
        (channel,) = struct.unpack_from("<H", cto, 2)
        if not 0 <= channel < len(self.event_channels):
            raise XcpError(p.ERR_OUT_OF_RANGE, f"no event channel {channel}")
        name, cycle = self.event_channels[channel]
        self._id_data, self.mta = name.encode("ascii"), (ID_EXTENSION, 0)
        return struct.pack("<BBBBBB", p.EVENT_DAQ | p.EVENT_CONSISTENCY_EVENT, 0xFF, len(name), cycle,
                           p.EVENT_TIME_UNIT_100US, 0)

    def _get_daq_clock(self, cto) -> bytes:
        return struct.pack("<BBBI", 0, 0, 0, self.last_timestamp & 0xFFFFFFFF)

    def _free_daq(self, cto) -> bytes:
        self.daq.free()
        return b""

    def _alloc_daq(self, cto) -> bytes:
        self.daq.alloc_daq(struct.unpack_from("<H", cto, 2)[0])
        return b""

    def _alloc_odt(self, cto) -> bytes:
        number, count = struct.unpack_from("<HB", cto, 2)
        self.daq.alloc_odt(number, count)
        return b""

    def _alloc_odt_entry(self, cto) -> bytes:
        number, odt, count = struct.unpack_from("<HBB", cto, 2)
        self.daq.alloc_odt_entry(number, odt, count)
        return b""

    def _clear_daq_list(self, cto) -> bytes:
        d = self.daq._list(struct.unpack_from("<H", cto, 2)[0])
        d.running = d.selected = False
        d.odts = [[(0, 0, 0)] * len(entries) for entries in d.odts]
        return b""

    def _set_daq_ptr(self, cto) -> bytes:
        number, odt, entry = struct.unpack_from("<HBB", cto, 2)
        self.daq.set_ptr(number, odt, entry)
        return b""

    def _write_daq(self, cto) -> bytes:
        bit_offset, size, ext, address = struct.unpack_from("<BBBI", cto, 1)
        self.daq.write(bit_offset, size, ext, address)
        return b""

    def _set_daq_list_mode(self, cto) -> bytes:
        mode, number, event, prescaler = struct.unpack_from("<BHHB", cto, 1)
        self.daq.set_mode(number, mode, event, prescaler)
        return b""

    def _start_stop_daq_list(self, cto) -> bytes:
        mode, number = struct.unpack_from("<BH", cto, 1)
        return bytes((self.daq.start_stop(mode, number),))

    def _start_stop_synch(self, cto) -> bytes:
        self.daq.synch(cto[1])
        return b""
