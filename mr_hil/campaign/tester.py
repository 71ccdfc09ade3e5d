"""hil-test as the ECU's diagnostic tester in a case with DTC expectations: udsoncan over ISO-TP
(mr_hil.diag.tester) on the case's bus.

The tester opens the ECU's extended session before the plant starts (an ECU that hil-test
started, `controller --once --uds`, may still be loading: it is waited for), and a user's ECU
(law = "external"), which has DTCs from before, gets them cleared then. While the run goes on the
tester holds the session (TesterPresent), which keeps the ECU up past the plant's end (opened any
later, a short run could be over, and a `--once` ECU gone, before the first answer); then it reads every DTC by status mask 0xFF and hands the
session back (the default session: `--once` lets the ECU stop).
"""

from __future__ import annotations

import time

from mr_hil.canbus.bus import BusOptions, open_bus

PREPARE_S = 60.0  # the ECU must answer UDS within this (one hil-test started may be loading on a busy machine)


class CaseTester:
    def __init__(self, bus: BusOptions, ids: tuple[int, int]):
        from mr_hil.diag.tester import Tester  # lazy: udsoncan and can-isotp load only for DTC expectations

        self.ids = ids
        self.bus = open_bus(bus)
        try:
            self.tester = Tester(self.bus, *ids)
        except BaseException:
            self.bus.shutdown()
            raise
        self.dtcs: dict | None = None
        self.error: str | None = None

    def _no_answer(self, when: str) -> str:
        return f"the ECU did not answer UDS on 0x{self.ids[0]:X} (responses on 0x{self.ids[1]:X}) {when}"

    def prepare(self, clear: bool, alive=lambda: True) -> bool:
        """Before the run: the ECU's extended session (waiting for the ECU while `alive()`), and with
        `clear` its DTCs cleared (a user's ECU keeps them from earlier runs)."""
        end = time.monotonic() + PREPARE_S
        while not self.tester.keep_session():
            if time.monotonic() > end or not alive():
                self.error = self._no_answer(f"within {PREPARE_S:g} s" if alive() else "before it exited")
                return False
        if clear:
            self.tester.client.clear_dtc(0xFFFFFF)
        return True

    def hold(self, plant, timeout_s: float) -> int | None:
        """Hold the session until the plant exits (its status; None after timeout_s), then read the DTCs."""
        end, code = time.monotonic() + timeout_s, None
        while code is None and time.monotonic() < end:
            self.tester.keep_session()  # each request waits at most for the ECU's answer (P2)
            code = plant.wait(1.0)
        if code is None:
            return None
        if self.tester.in_session or self.tester.keep_session():
            self.dtcs = self.tester.dtcs()
        else:
            self.error = self._no_answer("by the plant's end")
        self.tester.release()
        return code

    def close(self) -> None:
        try:
            self.tester.close()
        finally:
            self.bus.shutdown()
