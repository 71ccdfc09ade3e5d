"""The tester's side: udsoncan's client over can-isotp on a python-can bus, for tools that read an
ECU's diagnostics (hil-test reads the DTCs at the end of a case).

It holds the extended session while a run goes on (an ECU keeps awake in a non-default session:
`controller --once --uds` does not exit at the plant's end while a tester holds one), reads the
DTCs by status mask, and hands the session back (the default session) when done.
"""

from __future__ import annotations

import logging

from .dtc import dtc_code
from .transport import PADDING

EXTENDED = 0x03
DEFAULT = 0x01


class Tester:
    """A udsoncan client for the ECU at (request_id, response_id) on `bus` (a python-can bus it does not own)."""

    def __init__(self, bus, request_id: int, response_id: int, timeout_s: float = 1.0):
        import isotp  # lazy: udsoncan and can-isotp are an optional extra (diag), loaded only for a tester
        import udsoncan  # lazy: as above
        from udsoncan.client import Client  # lazy: as above
        from udsoncan.connections import PythonIsoTpConnection  # lazy: as above

        address = isotp.Address(isotp.AddressingMode.Normal_11bits, txid=request_id, rxid=response_id)
        stack = isotp.CanStack(bus, address=address, params={"tx_padding": PADDING, "tx_data_min_length": 8})
        config = dict(udsoncan.configs.default_client_config)
        config.update(request_timeout=2 * timeout_s, p2_timeout=timeout_s, p2_star_timeout=5 * timeout_s,
                      use_server_timing=False, logger_name=__name__)  # our own P2: a loaded host answers late
        self.client = Client(PythonIsoTpConnection(stack), config=config)
        self.client.logger.setLevel(logging.CRITICAL)  # an ECU not up yet is expected: the caller says what failed
        self.errors = (udsoncan.exceptions.TimeoutException, udsoncan.exceptions.NegativeResponseException,
                       udsoncan.exceptions.InvalidResponseException, udsoncan.exceptions.UnexpectedResponseException)
        self.ids = (request_id, response_id)
        self.in_session = False
        self.client.open()

    def keep_session(self) -> bool:
        """Enter the extended session, or keep it (TesterPresent); whether the ECU holds it now."""
        try:
            if self.in_session:
                self.client.tester_present()
            else:
                self.client.change_session(EXTENDED)
            self.in_session = True
        except self.errors:
            self.in_session = False
        return self.in_session

    def dtcs(self, mask: int = 0xFF) -> dict[str, int]:
        """DTC code ("C1201-87") -> status byte, of the DTCs with a bit of `mask` in their status."""
        response = self.client.get_dtc_by_status_mask(mask)
        return {dtc_code(d.id): d.status.get_byte_as_int() for d in response.service_data.dtcs}

    def release(self) -> None:
        """Back to the default session (an ECU that was kept awake may then stop)."""
        try:
            self.client.change_session(DEFAULT)
        except self.errors:
            pass
        self.in_session = False

    def close(self) -> None:
        self.client.close()
