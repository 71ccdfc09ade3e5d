"""Dynamic DAQ lists (XCP 1.x, Part 2 §1.2.4 "dynamic DAQ configuration"), synchronous data acquisition.

The master builds the lists: FREE_DAQ, ALLOC_DAQ, ALLOC_ODT, ALLOC_ODT_ENTRY (in that order),
then SET_DAQ_PTR and WRITE_DAQ per entry (an address, a size), SET_DAQ_LIST_MODE (event channel,
prescaler, timestamp), START_STOP_DAQ_LIST (select, start, stop; answers the list's first PID) and
START_STOP_SYNCH. At each cycle of an event channel the application calls `sample(channel, t)`;
each running list on that channel (every `prescaler`-th cycle) gives one DTO per ODT: its absolute
ODT number as PID (identification field IDF_ABS_ODT_NUMBER), in the first ODT the timestamp
(4 bytes, 1 us units, fixed: every list has one), then the entries' bytes in order, all read at
once from the same memory: the event's values are consistent (consistency EVENT_CHANNEL).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field

from .protocol import (
    ERR_DAQ_CONFIG,
    ERR_MEMORY_OVERFLOW,
    ERR_MODE_NOT_VALID,
    ERR_OUT_OF_RANGE,
    ERR_SEQUENCE,
    MAX_DAQ_PID,
    MODE_DIRECTION_STIM,
    MODE_PID_OFF,
    XcpError,
)

MAX_DAQ_LISTS = 16
MAX_ODT_ENTRIES = 512  # over all lists
TIMESTAMP_BYTES = 4


@dataclass
class DaqList:
    odts: list[list[tuple[int, int, int]]] = field(default_factory=list)  # per ODT: (ext, address, size)
    event: int = 0
    prescaler: int = 1
    mode: int = 0
    selected: bool = False
    running: bool = False
    first_pid: int = 0
    _count: int = 0  # event cycles since the list started (for the prescaler)
    _reads: list = field(default_factory=list)  # per ODT: (area, offset, size) slices, fixed at start


class Daq:
    """The DAQ processor over `memory` (mr_hil.xcp.memory.MemoryMap), DTOs of at most `max_dto` bytes."""

    def __init__(self, memory, events: int = 1, max_dto: int = 8):
        self.memory, self.events, self.max_dto = memory, events, max_dto
        self.max_entry = max_dto - 1
        self.free()

    def free(self) -> None:
        self.lists: list[DaqList] = []
        self.ptr: tuple[int, int, int] | None = None
        self.entries = 0
        self._stage = "free"  # free -> daq -> odt -> entry (ALLOC_* in order)

    @property
    def running(self) -> bool:
        return any(d.running for d in self.lists)

    def _list(self, number: int) -> DaqList:
        if not 0 <= number < len(self.lists):
            raise XcpError(ERR_OUT_OF_RANGE, f"no DAQ list {number}")
        return self.lists[number]

    def alloc_daq(self, count: int) -> None:
        if self._stage != "free":
            raise XcpError(ERR_SEQUENCE, "ALLOC_DAQ after FREE_DAQ only")
        if count > MAX_DAQ_LISTS:
            raise XcpError(ERR_MEMORY_OVERFLOW, f"at most {MAX_DAQ_LISTS} DAQ lists")
        self.lists = [DaqList() for _ in range(count)]
        self._stage = "daq"

    def alloc_odt(self, number: int, count: int) -> None:
        if self._stage not in ("daq", "odt"):
            raise XcpError(ERR_SEQUENCE, "ALLOC_ODT after ALLOC_DAQ, before ALLOC_ODT_ENTRY")
        if sum(len(d.odts) for d in self.lists) + count > MAX_DAQ_PID + 1:
            raise XcpError(ERR_MEMORY_OVERFLOW, "too many ODTs")
        self._list(number).odts = [[] for _ in range(count)]
        self._stage = "odt"

    def alloc_odt_entry(self, number: int, odt: int, count: int) -> None:
        if self._stage not in ("odt", "entry"):
            raise XcpError(ERR_SEQUENCE, "ALLOC_ODT_ENTRY after ALLOC_ODT")
        odts = self._list(number).odts
        if not 0 <= odt < len(odts):
            raise XcpError(ERR_OUT_OF_RANGE, f"DAQ list {number} has no ODT {odt}")
        if self.entries + count > MAX_ODT_ENTRIES:
            raise XcpError(ERR_MEMORY_OVERFLOW, f"at most {MAX_ODT_ENTRIES} ODT entries")
        odts[odt] = [(0, 0, 0)] * count
        self.entries += count
        self._stage = "entry"

    def set_ptr(self, number: int, odt: int, entry: int) -> None:
        odts = self._list(number).odts
        if self._list(number).running:
            raise XcpError(ERR_DAQ_CONFIG, f"DAQ list {number} is running")
        if not (0 <= odt < len(odts) and 0 <= entry < len(odts[odt])):
            raise XcpError(ERR_OUT_OF_RANGE, f"DAQ list {number} has no ODT {odt} entry {entry}")
        self.ptr = (number, odt, entry)

    def write(self, bit_offset: int, size: int, ext: int, address: int) -> None:
        if self.ptr is None:
            raise XcpError(ERR_SEQUENCE, "WRITE_DAQ before SET_DAQ_PTR")
        number, odt, entry = self.ptr
        if bit_offset != 0xFF:
            raise XcpError(ERR_OUT_OF_RANGE, "bit-wise entries are not supported")
        if not 0 < size <= self.max_entry:
            raise XcpError(ERR_OUT_OF_RANGE, f"ODT entry size {size}: 1..{self.max_entry}")
        self.memory.area_of(ext, address, size)  # readable memory, or ERR_ACCESS_DENIED
        entries = self.lists[number].odts[odt]
        if entry >= len(entries):
            raise XcpError(ERR_OUT_OF_RANGE, "past the last ODT entry")
        entries[entry] = (ext, address, size)
        self.ptr = (number, odt, entry + 1) if entry + 1 < len(entries) else None

    def set_mode(self, number: int, mode: int, event: int, prescaler: int) -> None:
        if mode & (MODE_DIRECTION_STIM | MODE_PID_OFF):
            raise XcpError(ERR_MODE_NOT_VALID, "STIM and PID_OFF are not supported")
        if not 0 <= event < self.events:
            raise XcpError(ERR_OUT_OF_RANGE, f"no event channel {event}")
        d = self._list(number)
        d.mode, d.event, d.prescaler = mode, event, max(1, prescaler)

    def start_stop(self, mode: int, number: int) -> int:
        """START_STOP_DAQ_LIST: 0 stop, 1 start, 2 select; the list's first PID."""
        d = self._list(number)
        if mode not in (0, 1, 2):
            raise XcpError(ERR_MODE_NOT_VALID, f"START_STOP_DAQ_LIST mode {mode}")
        self._number()
        if mode == 0:
            d.running = d.selected = False
        else:
            self._prepare(d)
            d.selected, d.running = mode == 2, mode == 1 or d.running
        return d.first_pid

    def synch(self, mode: int) -> None:
        """START_STOP_SYNCH: 0 stop all, 1 start selected, 2 stop selected."""
        if mode not in (0, 1, 2):
            raise XcpError(ERR_MODE_NOT_VALID, f"START_STOP_SYNCH mode {mode}")
        for d in self.lists:
            if mode == 0:
                d.running = d.selected = False
            elif d.selected:
                d.running, d.selected = mode == 1, False
                d._count = 0

    def _number(self) -> None:
        pid = 0
        for d in self.lists:
            d.first_pid = pid
            pid += len(d.odts)

    def _prepare(self, d: DaqList) -> None:
        """Check the list fits its DTOs and fix where each entry is read from."""
        d._reads = []
        for i, entries in enumerate(d.odts):
            room = self.max_dto - 1 - (TIMESTAMP_BYTES if i == 0 else 0)
            if sum(size for _, _, size in entries) > room:
                raise XcpError(ERR_DAQ_CONFIG, f"ODT {i} holds more than its {room} bytes")
            if any(size == 0 for _, _, size in entries):
                raise XcpError(ERR_DAQ_CONFIG, f"ODT {i} has an entry never written")
            d._reads.append([(*self.memory.area_of(ext, address, size), size) for ext, address, size in entries])

    def sample(self, event: int, timestamp_us: int) -> list[bytes]:
        """The DTOs of this event cycle (see the module doc)."""
        out = []
        stamp = struct.pack("<I", timestamp_us & 0xFFFFFFFF)
        for d in self.lists:
            if not d.running or d.event != event:
                continue
            d._count += 1
            if (d._count - 1) % d.prescaler:
                continue
            for i, reads in enumerate(d._reads):
                parts = [bytes((d.first_pid + i,))]
                if i == 0:
                    parts.append(stamp)
                parts.extend(area[offset: offset + size] for area, offset, size in reads)
                out.append(b"".join(parts))
        return out
