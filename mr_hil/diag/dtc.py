"""Diagnostic trouble codes with their ISO 14229-1 status byte, kept across operation cycles.

A DTC is a 3-byte number: two bytes of the SAE J2012 code (C1201: chassis, 1201) and a failure
type byte (87: missing message), shown as "C1201-87". Its status byte (ISO 14229-1 D.2):

  bit 0 testFailed                          the latest completed test failed
  bit 1 testFailedThisOperationCycle        a test failed in this operation cycle
  bit 2 pendingDTC                          failed in this or the last completed cycle
  bit 3 confirmedDTC                        failed in `confirm_after` operation cycles (kept until cleared)
  bit 4 testNotCompletedSinceLastClear      no test completed since the DTCs were cleared
  bit 5 testFailedSinceLastClear            a test failed since the DTCs were cleared
  bit 6 testNotCompletedThisOperationCycle  no test completed in this operation cycle
  bit 7 warningIndicatorRequested           not supported (no lamp): never set, not in the availability mask

After a clear (and at power-on) every DTC's status is 0x50 (bits 4 and 6). A monitor reports
each completed test with `report(number, failed)`; `new_operation_cycle()` starts the next cycle
(pendingDTC is cleared where the last cycle completed its test without a failure). Confirmed
DTCs do not age out: they stay until a ClearDiagnosticInformation.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

TEST_FAILED = 0x01
TEST_FAILED_THIS_CYCLE = 0x02
PENDING = 0x04
CONFIRMED = 0x08
NOT_COMPLETED_SINCE_CLEAR = 0x10
FAILED_SINCE_CLEAR = 0x20
NOT_COMPLETED_THIS_CYCLE = 0x40
WARNING_INDICATOR = 0x80
AVAILABILITY_MASK = 0x7F  # the status bits this store supports (no warning indicator)
CLEARED = NOT_COMPLETED_SINCE_CLEAR | NOT_COMPLETED_THIS_CYCLE
ALL_GROUPS = 0xFFFFFF  # ClearDiagnosticInformation's groupOfDTC for every DTC
STATUS_BITS = {
    "testFailed": TEST_FAILED, "testFailedThisOperationCycle": TEST_FAILED_THIS_CYCLE, "pendingDTC": PENDING,
    "confirmedDTC": CONFIRMED, "testNotCompletedSinceLastClear": NOT_COMPLETED_SINCE_CLEAR,
    "testFailedSinceLastClear": FAILED_SINCE_CLEAR, "testNotCompletedThisOperationCycle": NOT_COMPLETED_THIS_CYCLE,
    "warningIndicatorRequested": WARNING_INDICATOR,
}
_LETTERS = "PCBU"  # SAE J2012: powertrain, chassis, body, network
_CODE = re.compile(r"^([PCBU])([0-3])([0-9A-F]{3})-([0-9A-F]{2})$")


def dtc_code(number: int) -> str:
    """The SAE J2012 text of a 3-byte DTC number: 0x520187 -> "C1201-87"."""
    high = number >> 8
    return f"{_LETTERS[high >> 14]}{(high >> 12) & 0x3}{high & 0xFFF:03X}-{number & 0xFF:02X}"


def dtc_number(code: str) -> int:
    """The 3-byte number of a DTC text ("C1201-87"); ValueError naming the form otherwise."""
    m = _CODE.match(code.strip().upper())
    if m is None:
        raise ValueError(f"DTC {code!r} is not of the form C1201-87 (P/C/B/U, a digit 0-3, three hex digits, "
                         "a dash and the failure type byte in hex)")
    letter, digit, rest, ftb = m.groups()
    return (_LETTERS.index(letter) << 22) | (int(digit) << 20) | (int(rest, 16) << 8) | int(ftb, 16)


def status_words(status: int) -> list[str]:
    """The names of the bits set in a status byte."""
    return [name for name, bit in STATUS_BITS.items() if status & bit]


@dataclass(frozen=True)
class Dtc:
    """One trouble code the ECU can set."""

    number: int  # 3 bytes
    text: str  # what it means, for people

    @property
    def code(self) -> str:
        return dtc_code(self.number)


class DtcStore:
    """The status of every DTC an ECU supports, as its monitors report their tests."""

    def __init__(self, dtcs: list[Dtc] | tuple[Dtc, ...], confirm_after: int = 1, calibration_dtc: int | None = None):
        if len({d.number for d in dtcs}) != len(dtcs):
            raise ValueError("DTC numbers must be unique")
        self.dtcs = {d.number: d for d in dtcs}
        self.confirm_after = confirm_after  # failed operation cycles before confirmedDTC (1: at the first failure)
        self.calibration_dtc = calibration_dtc
        if calibration_dtc is not None and calibration_dtc not in self.dtcs:
            raise ValueError(f"calibration DTC {dtc_code(calibration_dtc)} is not one of the store's DTCs")
        self.clears = 0
        self.clear()

    def clear(self, group: int = ALL_GROUPS) -> None:
        """ClearDiagnosticInformation: `group` is ALL_GROUPS or one DTC number (KeyError when unknown)."""
        numbers = list(self.dtcs) if group == ALL_GROUPS else [self.dtcs[group].number]
        if group == ALL_GROUPS:
            self.status = dict.fromkeys(self.dtcs, CLEARED)
            self.failed_cycles = dict.fromkeys(self.dtcs, 0)
            self.occurrences = dict.fromkeys(self.dtcs, 0)  # pass -> fail transitions since the clear
            self.calibration_rejected: list[tuple[str, object]] = []
        for n in numbers:
            self.status[n], self.failed_cycles[n], self.occurrences[n] = CLEARED, 0, 0
        self.clears += 1

    def report(self, number: int, failed: bool) -> None:
        """A monitor's completed test of DTC `number`: failed or passed."""
        s = self.status[number] & ~(NOT_COMPLETED_THIS_CYCLE | NOT_COMPLETED_SINCE_CLEAR)
        if failed:
            if not s & TEST_FAILED:
                self.occurrences[number] += 1
            if not s & TEST_FAILED_THIS_CYCLE:
                self.failed_cycles[number] += 1
            s |= TEST_FAILED | TEST_FAILED_THIS_CYCLE | PENDING | FAILED_SINCE_CLEAR
            if self.failed_cycles[number] >= self.confirm_after:
                s |= CONFIRMED
        else:
            s &= ~TEST_FAILED
        self.status[number] = s

    def new_operation_cycle(self) -> None:
        """The next operation cycle starts (the ECU's power-on, a new run of the plant)."""
        for n, s in self.status.items():
            if not s & (TEST_FAILED_THIS_CYCLE | NOT_COMPLETED_THIS_CYCLE):
                s &= ~PENDING  # the last cycle completed its test and it never failed
            self.status[n] = (s & ~TEST_FAILED_THIS_CYCLE) | NOT_COMPLETED_THIS_CYCLE

    def matching(self, mask: int) -> list[tuple[int, int]]:
        """(number, status) of the DTCs whose status has a bit of `mask` set (ReadDTCInformation)."""
        mask &= AVAILABILITY_MASK
        return [(n, s) for n, s in self.status.items() if s & mask]

    # -- calibration: the entry point a calibration service (XCP) reports to ----------------------
    def report_calibration_rejected(self, key: str, value) -> None:
        """A calibration write refused as out of range: the calibration DTC fails (the value is kept for the record)."""
        if self.calibration_dtc is None:
            raise ValueError("this DTC store has no calibration DTC")
        self.calibration_rejected.append((key, value))
        self.report(self.calibration_dtc, failed=True)

    def report_calibration_accepted(self, key: str) -> None:
        """A calibration write within range took effect: the calibration test passes."""
        if self.calibration_dtc is not None:
            self.report(self.calibration_dtc, failed=False)

    def snapshot(self) -> dict:
        """Every DTC with its status (for controller_stats.json)."""
        return {d.code: {"status": self.status[n], "bits": status_words(self.status[n]), "text": d.text,
                         "occurrences": self.occurrences[n]} for n, d in self.dtcs.items()}
