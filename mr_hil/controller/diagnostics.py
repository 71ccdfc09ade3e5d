"""The ECU's diagnostics (`controller --uds`): this car's DTCs and their monitors, its data
identifiers and the damper self-test, served by mr_hil.diag over ISO-TP at the ECU's tick
boundaries (docs/guide/diagnostics.md).

Monitors, run every tick while the plant runs (RunState running; one plant run is one operation
cycle):
- sensor frames missing / invalid (per corner): a completed test every tick. It fails when the
  ECU's fail-safe finds the corner's inputs unusable (runtime.ECU: no new frame for its stale
  threshold, or in lockstep none this tick, or still recovering), as "invalid" when frames of the
  corner were rejected (CRC, counter, range) since its last valid one, else as "missing"; it
  passes on a tick whose inputs are usable.
- command not acknowledged (per corner): a test at each PlantStatus of the running plant after
  the ECU sent that corner's DamperCmd since the previous one. It fails when the status reports
  the damper at the plant's fail-safe voltage (its FailSafeMask bit: the plant did not apply our
  command, it found it stale, missing this tick or not authentic), else it passes.
- calibration out of range: reported by the calibration service (DtcStore.report_calibration_rejected).
- damper self-test failed (per corner): set by the self-test routine's verdict.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import time
from dataclasses import dataclass

import numpy as np

from mr_hil import __version__
from mr_hil.dbc import BODY, COMMANDS, CORNERS, RUN_STATES, STATUS
from mr_hil.diag.dtc import Dtc, DtcStore, dtc_number
from mr_hil.diag.server import CONDITIONS_NOT_CORRECT, REQUEST_SEQUENCE_ERROR, Refused, Routine, UdsServer
from mr_hil.diag.transport import DEFAULT_REQUEST_ID, DEFAULT_RESPONSE_ID, IsoTpLink

SENSORS_MISSING = tuple(dtc_number(f"C120{i}-87") for i in range(1, 5))
SENSORS_INVALID = tuple(dtc_number(f"C120{i}-81") for i in range(1, 5))
NOT_ACKNOWLEDGED = tuple(dtc_number(f"C121{i}-87") for i in range(1, 5))
SELF_TEST_FAILED = tuple(dtc_number(f"C122{i}-92") for i in range(1, 5))
CALIBRATION_REJECTED = dtc_number("C1300-56")
DTCS = (
    *(Dtc(n, f"BodySensor_{c} frames missing: corner {c} in fail-safe") for n, c in zip(SENSORS_MISSING, CORNERS)),
    *(Dtc(n, f"BodySensor_{c} frames invalid (rejected): corner {c} in fail-safe")
      for n, c in zip(SENSORS_INVALID, CORNERS)),
    *(Dtc(n, f"DamperCmd_{c} not acknowledged: the plant holds damper {c} at its fail-safe voltage")
      for n, c in zip(NOT_ACKNOWLEDGED, CORNERS)),
    *(Dtc(n, f"damper {c} self-test failed: no damping response to the voltage pattern")
      for n, c in zip(SELF_TEST_FAILED, CORNERS)),
    Dtc(CALIBRATION_REJECTED, "calibration write out of range (refused, value unchanged)"),
)

DID_SOFTWARE_VERSION = 0xF189  # ECU software version number: 16 ASCII bytes
DID_CALIBRATION_ID = 0xF182  # application data identification: 8 ASCII hex digits of the calibration's hash
DID_ACTIVE_SESSION = 0xF186  # active diagnostic session: 1 byte
DID_ACTIVE_LAW = 0xFD00  # the active law's name: 16 ASCII bytes, space-padded
DID_ECU_STATE = 0xFD01  # plant run state (index of RUN_STATES), fail-safe mask (bit 0 FL), ticks (uint32)
DID_SIM_TIME = 0xFD02  # the plant's simulated time in its last PlantStatus (uint32, 0.1 ms)
ROUTINE_SELF_TEST = 0x0201  # damper self-test


@dataclass(frozen=True)
class UdsOptions:
    """`controller --uds`: the ISO-TP ids (requests to the ECU, its responses)."""

    request_id: int = DEFAULT_REQUEST_ID
    response_id: int = DEFAULT_RESPONSE_ID


def ascii_field(text: str, length: int = 16) -> bytes:
    return text.encode("ascii", "replace")[:length].ljust(length, b" ")


def calibration_id(cal) -> str:
    """8 hex digits naming the calibration's values (not where they came from)."""
    values = {k: v for k, v in dataclasses.asdict(cal).items() if k != "source"}
    return hashlib.sha256(repr(sorted(values.items())).encode()).hexdigest()[:8].upper()


class EcuDiagnostics:
    """The ECU's DTC store, monitors, UDS server and ISO-TP link; served at tick boundaries."""

    def __init__(self, ecu, options: UdsOptions = UdsOptions()):
        contract = ecu.contract
        for name, frame_id in (("request", options.request_id), ("response", options.response_id)):
            if frame_id in contract.by_id:
                raise ValueError(f"--uds {name} id 0x{frame_id:X} is a frame of the contract "
                                 f"({contract.by_id[frame_id].name}); choose an id outside it")
        self.ecu = ecu
        self.store = DtcStore(DTCS, calibration_dtc=CALIBRATION_REJECTED)
        self.self_test = DamperSelfTest(ecu, self.store)
        dids = {DID_SOFTWARE_VERSION: lambda: ascii_field(f"mr-hil {__version__}"),
                DID_CALIBRATION_ID: lambda: calibration_id(ecu.cal).encode(),
                DID_ACTIVE_SESSION: lambda: bytes((self.server.session.kind,)),
                DID_ACTIVE_LAW: lambda: ascii_field(ecu.law.name),
                DID_ECU_STATE: self._state,
                DID_SIM_TIME: lambda: round(1e4 * ecu.parser.values.get(STATUS, {}).get("SimTime", 0.0)).to_bytes(4, "big")}
        self.server = UdsServer(self.store, dids, {ROUTINE_SELF_TEST: self.self_test})
        self.link = IsoTpLink(options.request_id, options.response_id, ecu.port.send_frame)
        for frame_id in self.link.ids:
            ecu.port.taps[frame_id] = self.link.take
        self._last_state = None
        self._status_seq = 0
        self._sent = [0] * 4  # DamperCmd frames sent up to the last PlantStatus, per corner
        self.serve_s = 0.0  # time spent serving requests (ISO-TP and UDS), all ticks
        self.serves = 0  # serve() calls that had ISO-TP work
        self.serve_max_s = 0.0

    def _state(self) -> bytes:
        e = self.ecu
        mask = sum(1 << i for i in range(4) if e.failsafe_mask[i])
        return bytes((RUN_STATES.index(e.run_state), mask)) + min(e.ticks, 2**32 - 1).to_bytes(4, "big")

    @property
    def awake(self) -> bool:
        """A tester holds a non-default session: the ECU keeps running (with --once, past the plant's end)."""
        return self.server.non_default

    # -- every tick ------------------------------------------------------------------------------
    def on_update(self, now: float, data_ok: np.ndarray) -> None:
        """After the law: the monitors, then the self-test's voltages where it runs."""
        ecu, store = self.ecu, self.store
        running = ecu.run_state == "running"
        if running and self._last_state != "running":
            store.new_operation_cycle()
        self._last_state = ecu.run_state
        if running:
            for i in range(4):
                if data_ok[i]:
                    store.report(SENSORS_MISSING[i], False)
                    store.report(SENSORS_INVALID[i], False)
                else:
                    invalid = ecu.parser.rejected_since_valid(BODY[i]) > 0
                    store.report((SENSORS_INVALID if invalid else SENSORS_MISSING)[i], True)
            self._acknowledged()
        self.self_test.on_update(now, data_ok)

    def _acknowledged(self) -> None:
        parser = self.ecu.parser
        if parser.seq[STATUS] == self._status_seq:
            return
        self._status_seq = parser.seq[STATUS]
        mask = int(parser.values[STATUS]["FailSafeMask"])
        sent = [self.ecu.port.sent[name] for name in COMMANDS]
        for i in range(4):
            if sent[i] > self._sent[i]:
                self.store.report(NOT_ACKNOWLEDGED[i], bool((mask >> i) & 1))
        self._sent = sent

    def serve(self, now: float) -> None:
        """At the tick boundary: ISO-TP in, each complete request answered, ISO-TP out; never waits."""
        link = self.link
        if not link.has_work:  # nothing in or out: only the session's timer (can-isotp's pass costs 20 us)
            self.server.tick(now)
            return
        started = time.perf_counter()
        link.process()
        for request in link.requests():
            response = self.server.handle(request, now)
            if response is not None:
                link.send(response)
        link.process()
        self.server.tick(now)
        took = time.perf_counter() - started
        self.serve_s += took
        self.serve_max_s = max(self.serve_max_s, took)
        self.serves += 1

    def statistics(self) -> dict:
        return {"request_id": f"0x{self.link.request_id:X}", "response_id": f"0x{self.link.response_id:X}",
                "requests": dict(self.server.requests), "negative_responses": dict(self.server.negative),
                "isotp_frames_in": self.link.frames_in, "isotp_frames_out": self.link.frames_out,
                "isotp_errors": list(self.link.errors), "serve_s": self.serve_s, "serves": self.serves,
                "serve_max_s": self.serve_max_s,
                "dtcs": self.store.snapshot(), "self_test": self.self_test.summary()}


# -- the damper self-test ------------------------------------------------------------------------
HOLD_TICKS = 5  # each voltage held this many ticks (10 ms at 500 Hz)
TOGGLES = 10  # voltage steps per corner: high, low, high, ... (0.1 s per corner at 500 Hz)
AFTER_TICKS = 2  # the response is read this many ticks after a step (the command's way there and back)
SENSITIVITY_MIN = 0.25  # (m/s^2) per (V m/s): the least damping response a working damper shows
T_MIN = 3.0  # and its estimate at least this many standard errors above zero
EXCITATION_MIN = 0.005  # m/s RMS deflection rate at the steps: below it the road gives nothing to measure
RUNNING, COMPLETED, STOPPED, ABORTED = 0x01, 0x02, 0x03, 0x04
PASS, FAIL, NOT_EXCITED, NOT_TESTED = 0x00, 0x01, 0x02, 0xFF
STATE_WORDS = {0: "never run", RUNNING: "running", COMPLETED: "completed", STOPPED: "stopped", ABORTED: "aborted"}
VERDICT_WORDS = {PASS: "pass", FAIL: "fail", NOT_EXCITED: "not enough excitation", NOT_TESTED: "not tested"}


class DamperSelfTest(Routine):
    """RoutineControl 0x0201: each corner in turn, FL to RR, its damper stepped between the
    voltage maximum and 0 V every HOLD_TICKS; the other corners stay under the law.

    An MR damper's force steps with its voltage (sigma_b * dV * deflection rate, paper eq. 12),
    and the body above it answers at once: dA = -k dV xdot, with k > 0 the body's response to the
    damper (its inverse effective mass times sigma_b). At each step the ECU takes the corner's body
    acceleration A and deflection rate xdot from the last frame before the step and AFTER_TICKS
    later, and estimates k by least squares over the corner's TOGGLES steps. Pass: k at least
    SENSITIVITY_MIN and T_MIN standard errors above zero; fail otherwise (a damper that does not
    answer its voltage, or one whose command is not applied); not enough excitation when the
    deflection rate at the steps is below EXCITATION_MIN RMS (a car at rest: a semi-active damper
    cannot move it). Starts only while the plant runs with all four corners' inputs usable;
    aborts when that ends or the session does.
    """

    def __init__(self, ecu, store: DtcStore):
        self.ecu, self.store = ecu, store
        self.state = 0
        self.why = ""
        self.verdicts = [NOT_TESTED] * 4
        self.k = [math.nan] * 4
        self.t = [math.nan] * 4
        self.excitation = [math.nan] * 4

    @property
    def ticks_per_corner(self) -> int:
        return TOGGLES * HOLD_TICKS

    def start(self, options: bytes, now: float) -> bytes:
        if self.state == RUNNING:
            raise Refused(REQUEST_SEQUENCE_ERROR)
        if self.ecu.run_state != "running" or self.ecu.failsafe_mask.any():
            raise Refused(CONDITIONS_NOT_CORRECT)
        self.state, self.why, self.tick = RUNNING, "", 0
        self.verdicts, self.k, self.t, self.excitation = [NOT_TESTED] * 4, [math.nan] * 4, [math.nan] * 4, [math.nan] * 4
        self.samples = [[] for _ in range(4)]  # per corner: (dA, dV * xdot, xdot)
        self._before = None
        self._applied = self.ecu.voltages.copy()
        return bytes((RUNNING,))

    def stop(self, now: float) -> bytes:
        if self.state != RUNNING:
            raise Refused(REQUEST_SEQUENCE_ERROR)
        self.state, self.why = STOPPED, "stopped by the tester"
        return bytes((STOPPED,))

    def cancel(self) -> None:
        if self.state == RUNNING:
            self.state, self.why = ABORTED, "the diagnostic session ended"

    def results(self) -> bytes:
        """State, then per corner: verdict, k (int16, 0.001 (m/s^2)/(V m/s)), k / its standard error (int16, 0.01)."""
        if self.state == 0:
            raise Refused(REQUEST_SEQUENCE_ERROR)
        out = bytearray((self.state,))
        for i in range(4):
            out += bytes((self.verdicts[i],)) + _int16(self.k[i], 1000) + _int16(self.t[i], 100)
        return bytes(out)

    def on_update(self, now: float, data_ok) -> None:
        """Each tick after the law: the pattern's voltage on the corner under test, its samples."""
        if self.state != RUNNING:
            return
        ecu = self.ecu
        if ecu.run_state != "running" or not all(data_ok):
            self.state = ABORTED
            self.why = "the plant stopped running" if ecu.run_state != "running" else "a corner's inputs failed"
            return
        corner, within = divmod(self.tick, self.ticks_per_corner)
        if corner == 4:
            self._finish()
            return
        step, phase = divmod(within, HOLD_TICKS)
        target = ecu.cal.voltage_max_v if step % 2 == 0 else 0.0
        frame = ecu.parser.values[BODY[corner]]
        accel, rate = float(frame["BodyAccel"]), float(frame["DeflectionRate"])
        if phase == 0:  # the last frame before this tick's command: the state before the step
            self._before = (accel, rate, target - self._applied[corner])
        elif phase == AFTER_TICKS and self._before is not None:
            a0, r0, dv = self._before
            self.samples[corner].append((accel - a0, dv * 0.5 * (rate + r0), 0.5 * (rate + r0)))
        ecu.voltages[corner] = target
        ecu.failsafe_mask[corner] = False
        self._applied[:] = ecu.voltages
        self.tick += 1

    def _finish(self) -> None:
        for i in range(4):
            da, u, rate = (np.array(col) for col in zip(*self.samples[i]))
            self.excitation[i] = float(np.sqrt(np.mean(rate**2)))
            uu = float(np.sum(u * u))
            if self.excitation[i] < EXCITATION_MIN or uu == 0.0:
                self.verdicts[i] = NOT_EXCITED
                continue
            k = -float(np.sum(da * u)) / uu
            se = math.sqrt(float(np.sum((da + k * u) ** 2)) / max(len(u) - 1, 1) / uu)
            self.k[i], self.t[i] = k, (k / se if se > 0 else math.inf)
            self.verdicts[i] = PASS if k >= SENSITIVITY_MIN and self.t[i] >= T_MIN else FAIL
            self.store.report(SELF_TEST_FAILED[i], self.verdicts[i] == FAIL)
        self.state = COMPLETED

    def summary(self) -> dict:
        return {"state": STATE_WORDS[self.state], "why": self.why,
                "corners": {c: {"verdict": VERDICT_WORDS[self.verdicts[i]], "sensitivity": _finite(self.k[i]),
                                "t": _finite(self.t[i]), "excitation_m_s": _finite(self.excitation[i])}
                            for i, c in enumerate(CORNERS)}}


def _int16(x: float, scale: float) -> bytes:
    raw = 0 if not math.isfinite(x) else max(-32767, min(32767, round(x * scale)))
    return int(raw).to_bytes(2, "big", signed=True)


def _finite(x: float):
    return round(x, 4) if math.isfinite(x) else None
