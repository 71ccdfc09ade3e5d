"""Bus load from the contract, with worst-case bit stuffing (Davis et al., 2007).

A classic CAN data frame with s payload bytes has at most
    g + 8 s + 13 + floor((g + 8 s - 1) / 4)
bits on the wire, with g = 34 (11-bit id) or 54 (29-bit id): the stuffable bits plus the
fixed-form tail (CRC delimiter, ACK, EOF) and the 3-bit interframe space.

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


@dataclass(frozen=True)
class BusLoadRow:
    name: str
    frame_id: int
    dlc: int
    cycle_time_s: float
    bits: int

    @property
    def bits_per_s(self) -> float:
        return self.bits / self.cycle_time_s


@dataclass(frozen=True)
class BusLoad:
    rows: tuple[BusLoadRow, ...]
    bitrate: int

    @property
    def bits_per_s(self) -> float:
        return sum(r.bits_per_s for r in self.rows)

    @property
    def fraction(self) -> float:
        return self.bits_per_s / self.bitrate

    def table(self) -> str:
        lines = [f"{'message':<22}{'id':>7}{'dlc':>5}{'cycle ms':>10}{'bits':>6}{'kbit/s':>9}"]
        lines += [f"{r.name:<22}{r.frame_id:>#7x}{r.dlc:>5}{r.cycle_time_s * 1e3:>10.3g}{r.bits:>6}"
                  f"{r.bits_per_s / 1e3:>9.1f}" for r in self.rows]
        lines.append(f"total {self.bits_per_s / 1e3:.1f} kbit/s of {self.bitrate / 1e3:g} kbit/s = "
                     f"{100 * self.fraction:.1f} % (worst-case stuffing; limit {100 * BUS_LOAD_LIMIT:g} %)")
        return "\n".join(lines)


def bus_load(contract: Contract, cycle_times_s: dict[str, float] | None = None) -> BusLoad:
    """Load at the DBC cycle times, except the messages whose cycle time `cycle_times_s` gives."""
    overrides = cycle_times_s or {}
    return BusLoad(tuple(BusLoadRow(c.name, c.frame_id, c.length, overrides.get(c.name, c.cycle_time_s),
                                    frame_bits_worst_case(c.length, c.is_extended_id))
                         for c in sorted(contract.codecs.values(), key=lambda c: c.frame_id)), contract.bitrate)


def check_bus_load(load: BusLoad, limit: float = BUS_LOAD_LIMIT) -> None:
    """Raise ContractError with the computed figure when the load is over the limit."""
    if load.fraction > limit:
        raise ContractError(
            f"bus load {100 * load.fraction:.1f} % of {load.bitrate / 1e3:g} kbit/s exceeds the "
            f"{100 * limit:g} % limit ({load.bits_per_s / 1e3:.1f} kbit/s, worst-case stuffing); lower the "
            f"controller's --rate, or raise --bus-load-limit on a bus without a wire (the virtual bus)"
        )

