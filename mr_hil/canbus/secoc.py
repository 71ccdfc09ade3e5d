"""Authenticated frames, following AUTOSAR SecOC: who may drive the dampers.

The CRC and alive counter (E2E) catch corruption, not a sender that computes them too. With a
key, the damper commands also carry a message authentication code that only a holder of the
key can compute, over a freshness value that never repeats, so a forged, replayed or stale
command is rejected whole. docs/contract.md ("Authenticated commands") is the normative text;
in short:

- Secured frame = authentic PDU (the plain frame, bytes 0..3, E2E-protected as always) |
  truncated freshness (1 byte: the 8 low bits of the message counter) | truncated MAC
  (3 bytes: the first 24 bits of AES-128-CMAC). Profile 1's algorithm and truncations
  ("24Bit-CMAC-8Bit-FV"); the frame grows from 4 to 8 bytes (mr_hil/dbc/suspension_secoc.dbc).
- MAC input (DataToAuthenticator) = DataId (2 bytes, big-endian) | authentic PDU | complete
  freshness value (8 bytes, big-endian).
- Complete freshness value (64 bits) = trip counter (32: the plant's RunId of this run) |
  reset counter (16: advanced by the plant with every SecOcSync frame it sends) | message
  counter (16: per message, from 0 after every new reset counter). The plant is the
  freshness master; the ECU learns trip and reset counter from SecOcSync and may send
  authenticated frames only once it has one.
- The receiver (plant) accepts a frame whose MAC verifies for the first fresh freshness value
  that matches the 8 transmitted bits: the next ones after the last accepted, or the start of
  its current or previous reset period. A copy of a frame accepted before (the last 16384 of
  that message) is `replayed`; a MAC that verifies only for an older freshness value never
  accepted (a delayed frame, or a sender two resets behind) is `stale`; else `mac` (forged,
  another key, another run, or a replay older than that memory).

The lengths of the truncated freshness and MAC are those of the message's SecOcFreshness and
SecOcMac signals in the DBC (mr_hil.canbus.codec.MessageCodec.freshness_bytes, mac_bytes). The CAN
FD contract (mr_hil/dbc/suspension_fd_secoc.dbc) sends 4 bytes of freshness, the 32 low bits of the
complete value (reset counter | message counter), and a 64-bit MAC: with 32 bits transmitted, the
receiver needs no guess; the one candidate is fresh when it is newer than the last accepted and of
the current or previous reset period, else `stale` if its MAC verifies.

Nothing here reads a clock; the plant decides when to send SecOcSync.
"""

from __future__ import annotations

import os
import secrets
import stat
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path

from cryptography.hazmat.primitives import cmac
from cryptography.hazmat.primitives.ciphers import algorithms

from .codec import FrameRejected

KEY_BYTES = 16  # AES-128
MAC_BYTES = 3  # the classic contract's truncated MAC: 24 bits (a message's own: codec.mac_bytes)
FULL_FRESHNESS_BYTES = 4  # transmitted freshness that carries reset and message counter whole
RESET_COUNTER_MAX = 0xFFFF
MESSAGE_COUNTER_MAX = 0xFFFF
REMEMBERED = 16384  # accepted frames kept per message (33 s at 500 Hz), to name a replay as such


class KeyFileError(ValueError):
    """A key file that cannot be used (message names the file and what is needed)."""


class FreshnessUnavailable(RuntimeError):
    """No SecOcSync frame seen yet: an authenticated frame cannot be sent."""


def load_key(path: str | Path) -> bytes:
    """The AES-128 key in `path`: 32 hexadecimal digits; the file must be private to its owner."""
    path = Path(path)
    try:
        info = path.stat()
    except FileNotFoundError:
        raise KeyFileError(f"{path}: no such key file (make one with: python -m mr_hil.cli.key --new-key {path})") from None
    if not stat.S_ISREG(info.st_mode):
        raise KeyFileError(f"{path}: not a regular file")
    if os.name == "posix" and info.st_mode & 0o077:
        raise KeyFileError(f"{path}: key file can be read or written by others (mode {stat.S_IMODE(info.st_mode):04o}); "
                           f"make it private with: chmod 600 {path}")
    text = path.read_text(encoding="ascii", errors="replace").strip()
    try:
        key = bytes.fromhex(text)
    except ValueError:
        key = b""
    if len(key) != KEY_BYTES:
        raise KeyFileError(f"{path}: a key file holds {2 * KEY_BYTES} hexadecimal digits (an AES-128 key), nothing else")
    return key


def new_key_file(path: str | Path) -> Path:
    """Write a fresh random key to a new file readable by its owner only (never overwrites)."""
    path = Path(path)
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except FileExistsError:
        raise KeyFileError(f"{path}: exists already; not overwriting a key") from None
    with os.fdopen(fd, "w", encoding="ascii") as f:
        f.write(secrets.token_hex(KEY_BYTES) + "\n")
    return path


@dataclass
class _ReceiverState:
    latest: int | None = None  # complete freshness value of the last accepted frame
    accepted: OrderedDict = field(default_factory=OrderedDict)  # frame bytes -> freshness, oldest first


class Authenticator:
    """SecOC for one node: the sender side (ECU) and the receiver side (plant) share this class.

    Sender:   on_sync(values) with each received SecOcSync; then secure(codec, pdu) per frame.
    Receiver: start_trip(run_id); sync_values() for each SecOcSync to send; verify(codec, frame)
              per received frame, then accept(codec, frame, fv) once every other check passed.
    """

    def __init__(self, key: bytes):
        if len(key) != KEY_BYTES:
            raise ValueError(f"an AES-128 key has {KEY_BYTES} bytes, not {len(key)}")
        self._cmac = cmac.CMAC(algorithms.AES(key))  # copied per frame: the key schedule is done once
        self.trip: int | None = None  # the run id
        self.reset = 0
        self._message_counter: dict[str, int] = {}
        self._rx: dict[str, _ReceiverState] = {}

    # -- the MAC ------------------------------------------------------------------------------
    def mac(self, data_id: int, pdu: bytes, freshness: int, length: int = MAC_BYTES) -> bytes:
        """The truncated MAC: the first `length` bytes of AES-CMAC(DataId | PDU | freshness)."""
        c = self._cmac.copy()
        c.update(data_id.to_bytes(2, "big") + bytes(pdu) + freshness.to_bytes(8, "big"))
        return c.finalize()[:length]

    def _freshness(self, reset: int, message: int) -> int:
        return (self.trip << 32) | (reset << 16) | message

    # -- freshness master (plant) -------------------------------------------------------------
    def start_trip(self, run_id: int) -> None:
        """A new run: trip counter = run id, reset counter 0, nothing accepted yet."""
        self.trip, self.reset = int(run_id) & 0xFFFFFFFF, 0
        self._rx.clear()
        self._message_counter.clear()

    def sync_values(self) -> dict:
        """The signals of the next SecOcSync frame; the reset counter advances with each."""
        if self.trip is None:
            raise FreshnessUnavailable("start_trip(run_id) first: the trip counter is the run id")
        if self.reset >= RESET_COUNTER_MAX:
            raise FreshnessUnavailable("reset counter exhausted: this run is too long for one trip")
        self.reset += 1
        return {"RunId": self.trip, "ResetCounter": self.reset}

    # -- sender (ECU) ---------------------------------------------------------------------------
    @property
    def ready(self) -> bool:
        return self.trip is not None and self.reset > 0

    def on_sync(self, values: dict) -> None:
        """Adopt the trip and reset counter of a received SecOcSync frame."""
        trip, reset = int(values["RunId"]), int(values["ResetCounter"])
        if (trip, reset) != (self.trip, self.reset):
            self.trip, self.reset = trip, reset
            self._message_counter.clear()  # message counters start again with each reset

    def secure(self, codec, pdu: bytes) -> bytes:
        """The secured frame: PDU | low bits of the freshness value (codec.freshness_bytes of them; one
        byte: the message counter's 8 low bits) | truncated MAC (codec.mac_bytes)."""
        if not self.ready:
            raise FreshnessUnavailable(f"{codec.name}: no SecOcSync received yet, cannot authenticate")
        n = self._message_counter.get(codec.name, 0)
        if n > MESSAGE_COUNTER_MAX:
            raise FreshnessUnavailable(f"{codec.name}: message counter exhausted until the next SecOcSync")
        self._message_counter[codec.name] = n + 1
        fv = self._freshness(self.reset, n)
        sent = codec.freshness_bytes
        return (bytes(pdu) + (fv & ((1 << 8 * sent) - 1)).to_bytes(sent, "big")
                + self.mac(codec.data_id, pdu, fv, codec.mac_bytes))

    # -- receiver (plant) -----------------------------------------------------------------------
    def _fresh_candidates(self, state: _ReceiverState, low: int, mask: int = 0xFF):
        """Fresh complete freshness values whose low bits (`mask`) are `low`, in the order to try."""
        if state.latest is not None:
            reset, message = state.latest >> 16 & 0xFFFF, state.latest & 0xFFFF
            if reset >= self.reset - 1:
                nxt = message + 1 + ((low - message - 1) & mask)  # the next message counter ending in `low`
                if nxt <= MESSAGE_COUNTER_MAX:
                    yield self._freshness(reset, nxt)
        for reset in (self.reset, self.reset - 1):  # a sender that adopted a newer reset period
            fv = self._freshness(reset, low) if reset > 0 else None
            if fv is not None and (state.latest is None or fv > state.latest):
                yield fv

    def _old_candidates(self, state: _ReceiverState, low: int, mask: int = 0xFF):
        if state.latest is not None:
            reset, message = state.latest >> 16 & 0xFFFF, state.latest & 0xFFFF
            prev = message - ((message - low) & mask)  # the last message counter ending in `low`, <= latest
            if prev >= 0:
                yield self._freshness(reset, prev)
        for reset in range(self.reset - 2, max(0, self.reset - 4), -1):  # a sender that missed resets
            yield self._freshness(reset, low)

    def _full_candidates(self, state: _ReceiverState, low: int) -> tuple[list[int], list[int]]:
        """(fresh, old) candidates when reset and message counter came whole: the one value they
        make, fresh if newer than the last accepted and of the current or previous reset period."""
        fv = (self.trip << 32) | low
        reset = low >> 16
        if reset >= max(1, self.reset - 1) and reset <= self.reset and (state.latest is None or fv > state.latest):
            return [fv], []
        return [], [fv]

    def verify(self, codec, frame: bytes) -> int:
        """The complete freshness value of an authentic, fresh frame, else FrameRejected by reason.

        Nothing is remembered here: call accept() when the frame passed every check.
        """
        if self.trip is None:
            raise FrameRejected("mac", f"{codec.name}: no trip started (start_trip), nothing can be verified")
        n, sent, length = codec.authentic_length, codec.freshness_bytes, codec.mac_bytes
        pdu, low = frame[:n], int.from_bytes(frame[n : n + sent], "big")
        tag = bytes(frame[n + sent : n + sent + length])
        state = self._rx.setdefault(codec.name, _ReceiverState())
        if sent >= FULL_FRESHNESS_BYTES:
            fresh, old = self._full_candidates(state, low & 0xFFFFFFFF)
        else:  # the message counter's low 8 * sent bits
            mask = (1 << 8 * sent) - 1
            fresh, old = self._fresh_candidates(state, low, mask), self._old_candidates(state, low, mask)
        for fv in fresh:
            if self.mac(codec.data_id, pdu, fv, length) == tag:
                return fv
        if bytes(frame) in state.accepted:  # a copy of an accepted frame (its MAC was verified then)
            fv = state.accepted[bytes(frame)]
            raise FrameRejected("replayed", f"{codec.name}: freshness {fv:#x} was accepted before (a replay)")
        for fv in old:
            if self.mac(codec.data_id, pdu, fv, length) == tag:
                raise FrameRejected("stale", f"{codec.name}: freshness {fv:#x} is older than the last accepted")
        raise FrameRejected("mac", f"{codec.name}: MAC does not verify (forged, another key or another run)")

    def accept(self, codec, frame: bytes, freshness: int) -> None:
        """Make a verified frame the last accepted one (after every other check passed)."""
        state = self._rx.setdefault(codec.name, _ReceiverState())
        state.latest = freshness
        state.accepted[bytes(frame)] = freshness
        if len(state.accepted) > REMEMBERED:
            state.accepted.popitem(last=False)
