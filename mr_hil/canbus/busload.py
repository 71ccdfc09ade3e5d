"""Bus load from the contract, with worst-case bit stuffing.

Classic CAN (Davis et al., 2007): a data frame with s payload bytes has at most
    g + 8 s + 13 + floor((g + 8 s - 1) / 4)
bits on the wire, with g = 34 (11-bit id) or 54 (29-bit id): the stuffable bits plus the
fixed-form tail (CRC delimiter, ACK, EOF) and the 3-bit interframe space.

CAN FD with bit-rate switch (ISO 11898-1:2015), s payload bytes, two phases:
- arbitration phase, at the nominal (arbitration) bit rate: SOF, identifier, RRS, IDE, FDF, res,
  BRS: a = 17 bits (11-bit id; 29-bit: a = 36, with SRR and the 18 more id bits), and after the
  data phase CRC delimiter, ACK slot, ACK delimiter, EOF and interframe space: 13 bits;
- data phase, at the data bit rate: ESI and DLC (5 bits), the 8 s data bits, the stuff count
  (4 bits), the CRC (17 bits up to 16 bytes, else 21) and its fixed stuff bits (6 for CRC-17,
  7 for CRC-21: one before the stuff count, then one after every 4 bits).
Dynamic stuffing (a stuff bit after 5 equal bits) runs from SOF to the last data bit, L = a + 5 + 8 s
bits: at most floor((L - 1) / 4) stuff bits, of which floor((a - 1) / 4) can fall in the
arbitration phase (those count at the nominal rate, the rest at the data rate). So
    nominal bits = a + floor((a - 1) / 4) + 13
    data bits    = 5 + 8 s + floor((L - 1) / 4) - floor((a - 1) / 4) + 4 + crc + fixed
    frame time   = nominal bits / arbitration rate + data bits / data rate.
(24 bytes, 11-bit id: nominal 17 + 4 + 13 = 34, data 5 + 192 + (53 - 4) + 4 + 21 + 7 = 278;
at 500 kbit/s and 2 Mbit/s 68 us + 139 us = 207 us.)

Generic: the messages' cycle times come from the DBC or from the caller (this car's table command
is `python -m mr_hil.cli.busload`).
"""

from __future__ import annotations

from dataclasses import dataclass

from . import BUS_LOAD_LIMIT
from .codec import Contract, ContractError


def frame_bits_worst_case(dlc: int, extended: bool = False) -> int:
    g = 54 if extended else 34
    return g + 8 * dlc + 13 + (g + 8 * dlc - 1) // 4


def fd_frame_bits_worst_case(length: int, extended: bool = False) -> tuple[int, int]:
    """(bits at the arbitration rate, bits at the data rate) of a CAN FD frame with bit-rate switch
    and `length` payload bytes, worst-case stuffing (the formula above)."""
    a = 36 if extended else 17
    crc, fixed = (17, 6) if length <= 16 else (21, 7)
    stuffed = a + 5 + 8 * length
    arbitration_stuff = (a - 1) // 4
    return a + arbitration_stuff + 13, 5 + 8 * length + (stuffed - 1) // 4 - arbitration_stuff + 4 + crc + fixed


@dataclass(frozen=True)
class BusLoadRow:
    name: str
    frame_id: int
    dlc: int
    cycle_time_s: float
    bits: int  # at the (arbitration) bit rate
    data_bits: int = 0  # CAN FD: in the data phase, at the data bit rate

    def frame_time_s(self, bitrate: float, data_bitrate: float | None = None) -> float:
        return self.bits / bitrate + (self.data_bits / data_bitrate if self.data_bits else 0.0)

    @property
    def bits_per_s(self) -> float:
        return (self.bits + self.data_bits) / self.cycle_time_s


@dataclass(frozen=True)
class BusLoad:
    rows: tuple[BusLoadRow, ...]
    bitrate: int  # classic: the bit rate; CAN FD: the arbitration phase's
    data_bitrate: int | None = None  # CAN FD: the data phase's

    @property
    def bits_per_s(self) -> float:
        return sum(r.bits_per_s for r in self.rows)

    @property
    def fraction(self) -> float:
        """The share of time the bus is busy (each frame's time on the wire over its cycle)."""
        return sum(r.frame_time_s(self.bitrate, self.data_bitrate) / r.cycle_time_s for r in self.rows)

    @property
    def rates(self) -> str:
        fd = f" arbitration, {self.data_bitrate / 1e3:g} kbit/s data" if self.data_bitrate else ""
        return f"{self.bitrate / 1e3:g} kbit/s{fd}"

    def table(self) -> str:
        fd = self.data_bitrate is not None
        head = f"{'message':<22}{'id':>7}{'dlc':>5}{'cycle ms':>10}" + (f"{'arb':>5}{'data':>6}{'us':>7}{'load %':>8}"
                                                                         if fd else f"{'bits':>6}{'kbit/s':>9}")
        lines = [head]
        for r in self.rows:
            start = f"{r.name:<22}{r.frame_id:>#7x}{r.dlc:>5}{r.cycle_time_s * 1e3:>10.3g}"
            t = r.frame_time_s(self.bitrate, self.data_bitrate)
            lines.append(start + (f"{r.bits:>5}{r.data_bits:>6}{t * 1e6:>7.1f}{100 * t / r.cycle_time_s:>8.2f}" if fd
                                  else f"{r.bits:>6}{r.bits_per_s / 1e3:>9.1f}"))
        total = (f"total {100 * self.fraction:.1f} % of the time at {self.rates}" if fd else f"total "
                 f"{self.bits_per_s / 1e3:.1f} kbit/s of {self.bitrate / 1e3:g} kbit/s = {100 * self.fraction:.1f} %")
        lines.append(f"{total} (worst-case stuffing; limit {100 * BUS_LOAD_LIMIT:g} %)")
        return "\n".join(lines)


def bus_load(contract: Contract, cycle_times_s: dict[str, float] | None = None, *, bitrate: int | None = None,
             data_bitrate: int | None = None) -> BusLoad:
    """Load at the DBC cycle times, except the messages whose cycle time `cycle_times_s` gives; at the
    DBC's bit rates unless given (`data_bitrate`: CAN FD frames' data phase)."""
    overrides = cycle_times_s or {}
    rows = []
    for c in sorted(contract.codecs.values(), key=lambda c: c.frame_id):
        bits = fd_frame_bits_worst_case(c.length, c.is_extended_id) if c.is_fd else \
            (frame_bits_worst_case(c.length, c.is_extended_id), 0)
        rows.append(BusLoadRow(c.name, c.frame_id, c.length, overrides.get(c.name, c.cycle_time_s), *bits))
    fd = contract.is_fd
    return BusLoad(tuple(rows), bitrate or contract.bitrate, (data_bitrate or contract.data_bitrate) if fd else None)


def check_bus_load(load: BusLoad, limit: float = BUS_LOAD_LIMIT) -> None:
    """Raise ContractError with the computed figure when the load is over the limit."""
    if load.fraction > limit:
        raise ContractError(
            f"bus load {100 * load.fraction:.1f} % of {load.rates} exceeds the "
            f"{100 * limit:g} % limit ({load.bits_per_s / 1e3:.1f} kbit/s, worst-case stuffing); lower the "
            f"controller's --rate, or raise --bus-load-limit on a bus without a wire (the virtual bus)"
        )
