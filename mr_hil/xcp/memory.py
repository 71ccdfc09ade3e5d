"""The slave's address space (address extension 0): a calibration area and a measurement area.

Each variable has an A2L data type, an address given by `MemoryMap` (in order, aligned to its
size, little-endian: the A2L's BYTE_ORDER MSB_LAST), a unit, limits and a description.

Calibration is transactional per characteristic: DOWNLOAD bytes go to a staging copy; when the
last byte of a characteristic has come (an 8-byte value takes two DOWNLOADs on CAN) its value is
decoded and checked against its limits. In range, it is accepted: UPLOAD reads it back at once
and `take_accepted()` hands it to the application, which applies it when it chooses (the ECU: at
its next tick boundary). Out of range (or NaN), the write is refused (ERR_OUT_OF_RANGE), the value
stays as it was, and the refusal is kept in `rejected` (and passed to `on_rejected`).
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

from .protocol import ERR_ACCESS_DENIED, ERR_OUT_OF_RANGE, ERR_WRITE_PROTECTED, XcpError

# A2L data type -> struct code (little-endian)
DATATYPES = {"UBYTE": "B", "SBYTE": "b", "UWORD": "H", "SWORD": "h", "ULONG": "I", "SLONG": "i",
             "FLOAT32_IEEE": "f", "FLOAT64_IEEE": "d"}
CALIBRATION_BASE = 0x0001_0000
MEASUREMENT_BASE = 0x0002_0000


@dataclass(frozen=True)
class Variable:
    """One characteristic or measurement. `choices`: an enumeration (value i means choices[i]);
    `group`: what it belongs to (a law's name: the A2L's FUNCTION)."""

    name: str
    datatype: str
    unit: str = ""
    lower: float = 0.0
    upper: float = 0.0
    description: str = ""
    group: str = ""
    choices: tuple[str, ...] = ()
    address: int = 0

    @property
    def size(self) -> int:
        return struct.calcsize("<" + DATATYPES[self.datatype])

    def pack(self, value) -> bytes:
        return struct.pack("<" + DATATYPES[self.datatype], value)

    def unpack(self, data: bytes):
        return struct.unpack("<" + DATATYPES[self.datatype], data)[0]

    def in_range(self, value) -> bool:
        return not (isinstance(value, float) and math.isnan(value)) and self.lower <= value <= self.upper


def _lay_out(variables, base: int) -> tuple[list[Variable], int]:
    out, address = [], base
    for v in variables:
        address += -address % v.size  # aligned to its own size
        out.append(Variable(**{**v.__dict__, "address": address}))
        address += v.size
    return out, address - base


class MemoryMap:
    """The calibration area (characteristics, in the given order) and the measurement area."""

    def __init__(self, characteristics, measurements, on_rejected=None):
        self.characteristics, cal_size = _lay_out(characteristics, CALIBRATION_BASE)
        self.measurements, meas_size = _lay_out(measurements, MEASUREMENT_BASE)
        self.by_name = {v.name: v for v in self.characteristics + self.measurements}
        self.calibration = bytearray(cal_size)  # what the master reads back: the accepted values
        self.measurement = bytearray(meas_size)
        self._staged: dict[str, bytearray] = {}  # characteristic -> its bytes being written
        self._written: dict[str, set[int]] = {}  # characteristic -> offsets written since staging began
        self.accepted: list[tuple[Variable, object]] = []  # accepted, not yet taken by the application
        self.rejected: list[dict] = []  # refused writes: name, value, limits
        self.on_rejected = on_rejected  # called with each refused write's dict

    def set(self, name: str, value) -> None:
        """The application's own write (initial calibration, or a measurement)."""
        v = self.by_name[name]
        area, base = self._area(v.address)
        area[v.address - base: v.address - base + v.size] = v.pack(value)

    def get(self, name: str):
        v = self.by_name[name]
        area, base = self._area(v.address)
        return v.unpack(bytes(area[v.address - base: v.address - base + v.size]))

    def _area(self, address: int) -> tuple[bytearray, int]:
        if address >= MEASUREMENT_BASE:
            return self.measurement, MEASUREMENT_BASE
        return self.calibration, CALIBRATION_BASE

    def area_of(self, ext: int, address: int, size: int) -> tuple[bytearray, int]:
        """The area holding [address, address + size) and its offset there; ERR_ACCESS_DENIED elsewhere."""
        for area, base in ((self.calibration, CALIBRATION_BASE), (self.measurement, MEASUREMENT_BASE)):
            if ext == 0 and base <= address and address + size <= base + len(area):
                return area, address - base
        raise XcpError(ERR_ACCESS_DENIED, f"no memory at 0x{address:08X}+{size} (extension {ext})")

    def read(self, ext: int, address: int, size: int) -> bytes:
        area, offset = self.area_of(ext, address, size)
        return bytes(area[offset: offset + size])

    def write(self, ext: int, address: int, data: bytes) -> None:
        """A DOWNLOAD into the calibration area (see the module doc)."""
        area, _ = self.area_of(ext, address, len(data))
        if area is not self.calibration:
            raise XcpError(ERR_WRITE_PROTECTED, "measurements are read-only")
        end = address + len(data)
        touched = [v for v in self.characteristics if v.address < end and address < v.address + v.size]
        covered = sum(min(end, v.address + v.size) - max(address, v.address) for v in touched)
        if covered != len(data):
            raise XcpError(ERR_ACCESS_DENIED, "a write between characteristics")
        complete = []
        for v in touched:
            staged = self._staged.setdefault(v.name, bytearray(self.read(0, v.address, v.size)))
            written = self._written.setdefault(v.name, set())
            lo, hi = max(address, v.address), min(end, v.address + v.size)
            staged[lo - v.address: hi - v.address] = data[lo - address: hi - address]
            written.update(range(lo - v.address, hi - v.address))
            if len(written) == v.size:
                complete.append(v)
        values = [(v, v.unpack(bytes(self._staged.pop(v.name)))) for v in complete]
        for v in complete:
            del self._written[v.name]
        refused = [(v, value) for v, value in values if not v.in_range(value)]
        if refused:
            for v, value in refused:
                why = {"name": v.name, "value": value, "lower": v.lower, "upper": v.upper}
                self.rejected.append(why)
                if self.on_rejected is not None:
                    self.on_rejected(why)
            v, value = refused[0]
            raise XcpError(ERR_OUT_OF_RANGE, f"{v.name} = {value!r} outside [{v.lower:g}, {v.upper:g}]")
        for v, value in values:
            self.calibration[v.address - CALIBRATION_BASE: v.address - CALIBRATION_BASE + v.size] = v.pack(value)
            self.accepted.append((v, value))

    def take_accepted(self) -> list[tuple[Variable, object]]:
        """The writes accepted since the last call, in order (the application applies them)."""
        out, self.accepted = self.accepted, []
        return out
