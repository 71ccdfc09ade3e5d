"""A UDS server (ISO 14229-1): one request in, one response out; time is an argument.

Services:
  0x10 DiagnosticSessionControl   default (0x01) and extended (0x03); the response carries
                                  P2 = 50 ms and P2* = 5000 ms
  0x3E TesterPresent              keeps a non-default session alive (S3 = 5 s without a request
                                  falls back to the default session and stops a running routine)
  0x19 ReadDTCInformation         0x01 reportNumberOfDTCByStatusMask, 0x02 reportDTCByStatusMask,
                                  0x0A reportSupportedDTC
  0x14 ClearDiagnosticInformation groupOfDTC 0xFFFFFF (all) or one DTC
  0x22 ReadDataByIdentifier       one or more DIDs, each from a callable the ECU gives
  0x31 RoutineControl             start (0x01), stop (0x02), requestRoutineResults (0x03); extended
                                  session only
A sub-function with bit 7 set (suppressPosRspMsgIndicationBit) gets no positive response.
Anything else gets a negative response (0x7F, the service, the NRC below). No SecurityAccess
(0x27): nothing here writes memory or calibration.
"""

from __future__ import annotations

import struct
from collections import Counter
from dataclasses import dataclass

from .dtc import ALL_GROUPS, AVAILABILITY_MASK, DtcStore

DEFAULT_SESSION, EXTENDED_SESSION = 0x01, 0x03
SESSIONS = {DEFAULT_SESSION: "default", EXTENDED_SESSION: "extended"}
P2_MS, P2_STAR_MS = 50, 5000
S3_S = 5.0  # ISO 14229-2 S3server: a non-default session without requests ends after this
NEGATIVE = 0x7F
SUPPRESS = 0x80
DTC_FORMAT_ISO14229 = 0x01  # DTCFormatIdentifier: ISO 14229-1 DTC format

# Negative response codes (ISO 14229-1 A.1)
SERVICE_NOT_SUPPORTED = 0x11
SUBFUNCTION_NOT_SUPPORTED = 0x12
INCORRECT_LENGTH = 0x13
CONDITIONS_NOT_CORRECT = 0x22
REQUEST_SEQUENCE_ERROR = 0x24
REQUEST_OUT_OF_RANGE = 0x31
NOT_IN_ACTIVE_SESSION = 0x7F  # serviceNotSupportedInActiveSession


class Refused(Exception):
    """A request answered with a negative response code."""

    def __init__(self, nrc: int):
        super().__init__(f"NRC 0x{nrc:02X}")
        self.nrc = nrc


class Routine:
    """What RoutineControl runs (subclass it): start, stop and results, each bytes or Refused."""

    def start(self, options: bytes, now: float) -> bytes:
        raise Refused(SUBFUNCTION_NOT_SUPPORTED)

    def stop(self, now: float) -> bytes:
        raise Refused(SUBFUNCTION_NOT_SUPPORTED)

    def results(self) -> bytes:
        raise Refused(SUBFUNCTION_NOT_SUPPORTED)

    def cancel(self) -> None:
        """The session ended: stop whatever runs (no response)."""


@dataclass
class Session:
    kind: int = DEFAULT_SESSION
    last_request: float = 0.0


class UdsServer:
    """The services above over a DtcStore, DIDs (id -> callable returning bytes) and routines (id -> Routine)."""

    def __init__(self, store: DtcStore, dids: dict, routines: dict | None = None):
        self.store, self.dids, self.routines = store, dict(dids), dict(routines or {})
        self.session = Session()
        self.requests: Counter = Counter()  # by service name
        self.negative: Counter = Counter()  # by NRC
        self._services = {0x10: self._session_control, 0x3E: self._tester_present, 0x19: self._read_dtc,
                          0x14: self._clear, 0x22: self._read_data, 0x31: self._routine}

    @property
    def non_default(self) -> bool:
        return self.session.kind != DEFAULT_SESSION

    def tick(self, now: float) -> None:
        """S3: a non-default session with no request for S3_S falls back to the default session."""
        if self.non_default and now - self.session.last_request > S3_S:
            self._enter(DEFAULT_SESSION)

    def handle(self, request: bytes, now: float) -> bytes | None:
        """The response to one request (None: a suppressed positive response)."""
        if not request:
            return None
        sid = request[0]
        service = self._services.get(sid)
        self.requests[f"0x{sid:02X}"] += 1
        self.session.last_request = now
        try:
            if service is None:
                raise Refused(SERVICE_NOT_SUPPORTED)
            return service(bytes(request), now)
        except Refused as exc:
            self.negative[f"0x{exc.nrc:02X}"] += 1
            return bytes((NEGATIVE, sid, exc.nrc))

    # -- the services ----------------------------------------------------------------------------
    @staticmethod
    def _sub(request: bytes, length: int | None = None) -> tuple[int, bool]:
        """(sub-function, suppress positive response); Refused for a wrong length."""
        if len(request) < 2 or (length is not None and len(request) != length):
            raise Refused(INCORRECT_LENGTH)
        return request[1] & ~SUPPRESS & 0xFF, bool(request[1] & SUPPRESS)

    def _enter(self, kind: int) -> None:
        if kind != self.session.kind or kind == DEFAULT_SESSION:
            for routine in self.routines.values():  # a session change ends what the last one started
                routine.cancel()
        self.session.kind = kind

    def _session_control(self, request: bytes, now: float) -> bytes | None:
        sub, quiet = self._sub(request, 2)
        if sub not in SESSIONS:
            raise Refused(SUBFUNCTION_NOT_SUPPORTED)
        self._enter(sub)
        return None if quiet else bytes((0x50, sub)) + struct.pack(">HH", P2_MS, P2_STAR_MS // 10)

    def _tester_present(self, request: bytes, now: float) -> bytes | None:
        sub, quiet = self._sub(request, 2)
        if sub != 0x00:
            raise Refused(SUBFUNCTION_NOT_SUPPORTED)
        return None if quiet else b"\x7E\x00"

    def _read_dtc(self, request: bytes, now: float) -> bytes:
        sub, _ = self._sub(request)
        if sub in (0x01, 0x02):
            if len(request) != 3:
                raise Refused(INCORRECT_LENGTH)
            found = self.store.matching(request[2])
            if sub == 0x01:
                return bytes((0x59, 0x01, AVAILABILITY_MASK, DTC_FORMAT_ISO14229)) + struct.pack(">H", len(found))
            return bytes((0x59, 0x02, AVAILABILITY_MASK)) + _records(found)
        if sub == 0x0A:
            if len(request) != 2:
                raise Refused(INCORRECT_LENGTH)
            return bytes((0x59, 0x0A, AVAILABILITY_MASK)) + _records(self.store.status.items())
        raise Refused(SUBFUNCTION_NOT_SUPPORTED)

    def _clear(self, request: bytes, now: float) -> bytes:
        if len(request) != 4:
            raise Refused(INCORRECT_LENGTH)
        group = int.from_bytes(request[1:4], "big")
        if group != ALL_GROUPS and group not in self.store.dtcs:
            raise Refused(REQUEST_OUT_OF_RANGE)
        self.store.clear(group)
        return b"\x54"

    def _read_data(self, request: bytes, now: float) -> bytes:
        if len(request) < 3 or len(request) % 2 != 1:
            raise Refused(INCORRECT_LENGTH)
        out = bytearray(b"\x62")
        for (did,) in struct.iter_unpack(">H", request[1:]):
            if did not in self.dids:
                raise Refused(REQUEST_OUT_OF_RANGE)
            out += struct.pack(">H", did) + bytes(self.dids[did]())
        return bytes(out)

    def _routine(self, request: bytes, now: float) -> bytes:
        sub, quiet = self._sub(request)
        if len(request) < 4:
            raise Refused(INCORRECT_LENGTH)
        rid = int.from_bytes(request[2:4], "big")
        if sub not in (0x01, 0x02, 0x03):
            raise Refused(SUBFUNCTION_NOT_SUPPORTED)
        routine = self.routines.get(rid)
        if routine is None:
            raise Refused(REQUEST_OUT_OF_RANGE)
        if not self.non_default:
            raise Refused(NOT_IN_ACTIVE_SESSION)
        if sub == 0x01:
            record = routine.start(request[4:], now)
        elif len(request) != 4:
            raise Refused(INCORRECT_LENGTH)
        else:
            record = routine.stop(now) if sub == 0x02 else routine.results()
        return None if quiet else bytes((0x71, sub)) + request[2:4] + bytes(record)


def _records(found) -> bytes:
    """DTC and status records: 3 bytes of DTC, 1 of status, each."""
    return b"".join(n.to_bytes(3, "big") + bytes((s & AVAILABILITY_MASK,)) for n, s in found)
