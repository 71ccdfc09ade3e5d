"""A DBC as a bus contract in code: loaded once, codecs compiled per message, E2E checks.

Generic CAN: nothing here knows this car (mr_hil/dbc holds this car's contract and signal map). The packer owns the
alive counter and writes the CRC last, so no caller can forget either; the parser checks
length, CRC, counter and ranges into a scratch dict and hands values over only when all pass
(no partial update). Nothing here reads a clock or knows any physics.

E2E protection is AUTOSAR E2E Profile 1, variant 1A (E2E_P01_DATAID_BOTH), bit for bit: the
CRC byte at CRCOffset 0 is CRC-8 with the SAE J1850 polynomial 0x1D, register start 0x00 and no
final XOR, over the DataId low byte, the DataId high byte and payload bytes 1..DLC-1 (what
E2E_P01Protect computes through Crc_CalculateCRC8); the 4-bit counter (CounterOffset 8, the
low nibble of byte 1) counts 0..14 and wraps to 0 (15 is never sent, and refused).
docs/contract.md states every rule; tests/canbus/test_contract_doc.py checks its worked example.

A message's E2E profile is its DBC attribute E2EProfile: absent or 1 is Profile 1 as above; 4 is
AUTOSAR E2E Profile 4 for longer (CAN FD) payloads, see E2EProfile4. A CAN FD message (cantools'
is_fd: VFrameFormat StandardCAN_FD) may carry up to 64 bytes.
"""

from __future__ import annotations

import math
from collections import Counter, defaultdict, deque
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import cantools

CRC_SIGNAL = "Crc"
COUNTER_SIGNAL = "AliveCounter"
FRESHNESS_SIGNAL, MAC_SIGNAL = "SecOcFreshness", "SecOcMac"  # see mr_hil/canbus/secoc.py
E2E_PROFILE_ATTRIBUTE = "E2EProfile"  # a message's E2E profile (1 when absent)
E2E_LENGTH_SIGNAL, E2E_DATA_ID_SIGNAL = "E2ELength", "E2EDataId"  # Profile 4's header fields besides counter and CRC
FD_DATA_BITRATE = 2_000_000  # a CAN FD contract's data-phase bit rate unless its DBC says (BaudrateCANFD)
FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)  # the payload lengths a CAN FD frame can have
SYNC_MESSAGE = "SecOcSync"
INTERLEAVE_WINDOW, INTERLEAVE_LIMIT = 32, 16  # a second sender of a message: see Parser.interleaved
NOT_FROM_THE_SENDER = ("counter", "mac", "replayed", "stale")  # rejects that used no fresh counter value


class ContractError(ValueError):
    """A DBC file that cannot serve as the bus contract (message names what is missing)."""


class FrameRejected(ValueError):
    """A received frame failed a check; `reason` is one of REJECT_REASONS."""

    def __init__(self, reason: str, message: str):
        super().__init__(message)
        self.reason = reason


def _crc_of_byte(crc: int) -> int:
    for _ in range(8):
        crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc


_CRC_TABLE = [_crc_of_byte(byte) for byte in range(256)]
COUNTER_MODULO = 15  # E2E Profile 1: the alive counter runs 0..14


def crc8_sae_j1850(data: bytes | bytearray, crc: int = 0xFF) -> int:
    """CRC-8/SAE-J1850 as AUTOSAR's Crc_CalculateCRC8 (first call): poly 0x1D, init 0xFF, xor-out 0xFF
    (check value 0x4B for b'123456789')."""
    for byte in data:
        crc = _CRC_TABLE[crc ^ byte]
    return crc ^ 0xFF


def crc8_e2e_p01(data_id: int, data: bytes | bytearray) -> int:
    """The E2E Profile 1 CRC (DATAID_BOTH) of a frame whose CRC byte has been removed from `data`:
    CRC-8 poly 0x1D, register start 0x00, no final XOR, over DataId low, DataId high, data."""
    crc = _CRC_TABLE[_CRC_TABLE[data_id & 0xFF] ^ ((data_id >> 8) & 0xFF)]
    for byte in data:
        crc = _CRC_TABLE[crc ^ byte]
    return crc


def _crc32p4_of_byte(byte: int) -> int:
    for _ in range(8):
        byte = (byte >> 1) ^ 0xC8DF352F if byte & 1 else byte >> 1  # 0xF4ACFB13, bits reflected
    return byte


_CRC32P4_TABLE = [_crc32p4_of_byte(byte) for byte in range(256)]


def crc32_p4(data: bytes | bytearray, previous: int = 0) -> int:
    """CRC-32P4 as AUTOSAR's Crc_CalculateCRC32P4: poly 0xF4ACFB13 reflected, init and xor-out
    0xFFFFFFFF (check value 0x1697D06A for b'123456789'); `previous` continues an earlier result
    (the call with IsFirstCall false). (Slicing-by-8 gains under 10 % in Python: not worth it.)"""
    crc, table = previous ^ 0xFFFFFFFF, _CRC32P4_TABLE
    for byte in data:
        crc = table[(crc ^ byte) & 0xFF] ^ (crc >> 8)
    return crc ^ 0xFFFFFFFF


class E2EProfile1:
    """Profile 1 (variant 1A): CRC-8 byte (Crc), 4-bit AliveCounter inside the little-endian layout."""

    number, counter_modulo, header_signals = 1, COUNTER_MODULO, ()

    def __init__(self, codec: MessageCodec, signals: dict):
        crc, counter = signals[CRC_SIGNAL], signals[COUNTER_SIGNAL]
        if crc.length != 8 or crc.start % 8:
            raise ContractError(f"message {codec.name}: {CRC_SIGNAL} must be one whole byte (E2E Profile 1)")
        if counter.length != 4 or counter.start % 4:
            raise ContractError(f"message {codec.name}: {COUNTER_SIGNAL} must be a 4-bit nibble (E2E Profile 1)")
        self.crc_byte, self.counter_shift = crc.start // 8, counter.start

    def protect(self, codec: MessageCodec, payload: bytearray, counter: int) -> None:
        payload[self.crc_byte] = codec.crc(payload)  # the counter is in the layout already

    def ok(self, codec: MessageCodec, data: bytes | bytearray) -> bool:
        return data[self.crc_byte] == codec.crc(data)


class E2EProfile4:
    """AUTOSAR E2E Profile 4: a 12-byte header at byte `offset` (the Crc signal's byte - 8), every
    field big-endian: E2ELength (16 bits: the protected length in bytes), AliveCounter (16 bits,
    0..0xFFFF then 0), E2EDataId (32 bits: the message's DataId), Crc (32 bits: CRC-32P4 over bytes
    0..offset+7 and offset+12..length-1, what E2E_P04Protect computes). The receiver checks length,
    DataId and CRC (a frame failing any is rejected as `crc`); the counter as every profile's."""

    number, counter_modulo, header_signals = 4, 1 << 16, (E2E_LENGTH_SIGNAL, COUNTER_SIGNAL, E2E_DATA_ID_SIGNAL,
                                                          CRC_SIGNAL)

    def __init__(self, codec: MessageCodec, signals: dict):
        self.offset = signals[CRC_SIGNAL].start // 8 - 8  # a big-endian signal's start is its first byte's MSB
        expected = {E2E_LENGTH_SIGNAL: (0, 16), COUNTER_SIGNAL: (2, 16), E2E_DATA_ID_SIGNAL: (4, 32),
                    CRC_SIGNAL: (8, 32)}
        for name, (at, bits) in expected.items():
            s = signals.get(name)
            if self.offset < 0 or s is None or s.length != bits or s.start != 8 * (self.offset + at) + 7 \
                    or s.byte_order != "big_endian":
                raise ContractError(f"message {codec.name}: E2E Profile 4 needs the big-endian header "
                                    "E2ELength 16 | AliveCounter 16 | E2EDataId 32 | Crc 32 bits, in this order")
        self.crc_byte = self.offset + 8
        if codec.authentic_length < self.offset + 12:
            raise ContractError(f"message {codec.name}: the E2E Profile 4 header does not fit the frame")

    def crc(self, codec: MessageCodec, payload: bytes | bytearray) -> int:
        at, end = self.crc_byte, codec.authentic_length
        return crc32_p4(payload[at + 4 : end], crc32_p4(payload[:at]))

    def header(self, codec: MessageCodec, counter: int) -> bytes:
        return codec.authentic_length.to_bytes(2, "big") + counter.to_bytes(2, "big") + codec.data_id.to_bytes(4, "big")

    def protect(self, codec: MessageCodec, payload: bytearray, counter: int) -> None:
        o = self.offset
        payload[o : o + 8] = self.header(codec, counter)
        payload[o + 8 : o + 12] = self.crc(codec, payload).to_bytes(4, "big")

    def ok(self, codec: MessageCodec, data: bytes | bytearray) -> bool:
        o = self.offset
        return (data[o : o + 8] == self.header(codec, int.from_bytes(data[o + 2 : o + 4], "big"))
                and int.from_bytes(data[o + 8 : o + 12], "big") == self.crc(codec, data))

    def values(self, data: bytes | bytearray) -> dict:
        o = self.offset
        return {E2E_LENGTH_SIGNAL: int.from_bytes(data[o : o + 2], "big"),
                COUNTER_SIGNAL: int.from_bytes(data[o + 2 : o + 4], "big"),
                E2E_DATA_ID_SIGNAL: int.from_bytes(data[o + 4 : o + 8], "big"),
                CRC_SIGNAL: int.from_bytes(data[o + 8 : o + 12], "big")}


E2E_PROFILES = {1: E2EProfile1, 4: E2EProfile4}


def e2e_p01_crc(data_id: int, crc_byte: int, end: int):
    """The E2E Profile 1 CRC of one message as a function of its payload (the CRC byte at `crc_byte`
    skipped, bytes from `end` on not covered): crc8_e2e_p01 with the DataId's two steps done once."""
    table, start = _CRC_TABLE, _CRC_TABLE[_CRC_TABLE[data_id & 0xFF] ^ ((data_id >> 8) & 0xFF)]

    def crc(payload: bytes | bytearray) -> int:
        value = start
        for byte in (payload[1:end] if crc_byte == 0 else bytes(payload[:crc_byte]) + bytes(payload[crc_byte + 1:end])):
            value = table[value ^ byte]
        return value

    return crc


def _compiled(name: str, source: str, env: dict):
    """The function `name` defined by `source` (a codec's generated code) with `env` as its globals."""
    namespace = dict(env)
    exec(compile(source, f"<codec {name}>", "exec"), namespace)
    return namespace[name]


@dataclass(frozen=True)
class SignalCodec:
    name: str
    start: int
    length: int
    signed: bool
    scale: float
    offset: float
    minimum: float | None
    maximum: float | None
    unit: str
    byte_order: str = "little_endian"

    @property
    def mask(self) -> int:
        return (1 << self.length) - 1

    @property
    def raw_range(self) -> tuple[int, int]:
        return (-(1 << (self.length - 1)), (1 << (self.length - 1)) - 1) if self.signed else (0, self.mask)

    @property
    def bounds(self) -> tuple[float, float]:
        """The DBC range, an open side infinite."""
        return (-math.inf if self.minimum is None else self.minimum, math.inf if self.maximum is None else self.maximum)


class MessageCodec:
    """One message's layout, compiled from cantools' description (Intel byte order)."""

    def __init__(self, message: cantools.database.can.Message):
        self.name = message.name
        self.frame_id = message.frame_id
        self.is_extended_id = message.is_extended_frame
        self.length = message.length
        self.senders = tuple(message.senders)
        self.cycle_time_s = (message.cycle_time or 0) / 1000.0
        self.is_fd = bool(message.is_fd)  # a CAN FD frame (VFrameFormat StandardCAN_FD): up to 64 bytes
        if self.length not in (FD_LENGTHS if self.is_fd else range(9)):
            kind, lengths = ("CAN FD", ", ".join(map(str, FD_LENGTHS))) if self.is_fd else ("classic CAN", "0..8")
            raise ContractError(f"message {self.name}: {self.length} bytes is not a {kind} payload length ({lengths})")
        attrs = message.dbc.attributes if message.dbc else {}
        if "DataId" not in attrs:
            raise ContractError(f"message {self.name}: no DataId attribute (needed for its CRC)")
        self.data_id = int(attrs["DataId"].value)
        profile = int(attrs[E2E_PROFILE_ATTRIBUTE].value) if E2E_PROFILE_ATTRIBUTE in attrs else 1
        if profile not in E2E_PROFILES:
            raise ContractError(f"message {self.name}: {E2E_PROFILE_ATTRIBUTE} {profile} is not a supported E2E profile "
                                f"({', '.join(map(str, E2E_PROFILES))})")
        header = E2E_PROFILES[profile].header_signals  # big-endian fields the profile writes itself
        signals = {}
        for s in message.signals:
            if s.byte_order != "little_endian" and s.name not in header:
                raise ContractError(f"message {self.name} signal {s.name}: only Intel (little-endian) byte order is supported")
            signals[s.name] = SignalCodec(s.name, s.start, s.length, s.is_signed, float(s.scale), float(s.offset),
                                          None if s.minimum is None else float(s.minimum),
                                          None if s.maximum is None else float(s.maximum), s.unit or "", s.byte_order)
        for required in (CRC_SIGNAL, COUNTER_SIGNAL):
            if required not in signals:
                raise ContractError(f"message {self.name}: missing signal {required}")
        self.counter = signals[COUNTER_SIGNAL]
        self.signals = signals
        # Authenticated (SecOC) message: authentic PDU | truncated freshness | truncated MAC, their
        # lengths those of the signals (whole bytes; classic: 1 and 3, "24Bit-CMAC-8Bit-FV").
        self.secured = FRESHNESS_SIGNAL in signals or MAC_SIGNAL in signals
        self.authentic_length = self.length
        self.freshness_bytes, self.mac_bytes = 1, 3  # SecOC's classic profile unless the signals say otherwise
        if self.secured:
            fv, mac = signals.get(FRESHNESS_SIGNAL), signals.get(MAC_SIGNAL)
            if fv is None or mac is None or fv.length % 8 or not 8 <= fv.length <= 64 or fv.start % 8 \
                    or mac.length % 8 or not 24 <= mac.length <= 128 or mac.start != fv.start + fv.length \
                    or mac.start + mac.length != 8 * self.length:
                raise ContractError(f"message {self.name}: an authenticated message ends in {FRESHNESS_SIGNAL} "
                                    f"(1 to 8 whole bytes) and {MAC_SIGNAL} (3 to 16 bytes, the last of the frame)")
            self.authentic_length = fv.start // 8
            self.freshness_bytes, self.mac_bytes = fv.length // 8, mac.length // 8
        self.e2e = E2E_PROFILES[profile](self, signals)
        self._plan(signals, header)
        self.compile()

    def _plan(self, signals: dict, header: tuple[str, ...]) -> None:
        """The per-frame constants of the layout, and the message's CRC function."""
        self.counter_modulo = self.e2e.counter_modulo
        self.crc_byte = self.e2e.crc_byte
        overhead = (CRC_SIGNAL, COUNTER_SIGNAL, FRESHNESS_SIGNAL, MAC_SIGNAL, *header)
        self.data_signals = tuple(s for n, s in signals.items() if n not in overhead)
        # The same layout as flat tuples for the per-frame paths (a loop over attributes of
        # dataclasses costs as much as the bit work): encode, decode and the range check.
        self._encode_plan = tuple((s.name, s.start, s.mask, s.scale, s.offset, *s.bounds, *s.raw_range)
                                  for s in self.data_signals)
        self._decode_plan = tuple((n, s.start, s.mask, (1 << (s.length - 1)) if s.signed else 0, 1 << s.length,
                                   s.scale, s.offset) for n, s in signals.items() if n not in header)
        self._range_plan = tuple((s.name, s.bounds[0] - 1e-9 * abs(s.scale), s.bounds[1] + 1e-9 * abs(s.scale))
                                 for s in self.data_signals)
        p1 = self.e2e.number == 1
        self._counter_shift = self.counter.start if p1 else None  # Profile 1: the counter is in the layout
        # The E2E CRC of a payload (of a secured frame, of its authentic PDU), a per-message function:
        # Profile 1's CRC-8 with its CRC byte skipped (the DataId's steps done once), or Profile 4's
        # CRC-32P4 (E2EProfile4.crc).
        self.crc = e2e_p01_crc(self.data_id, self.crc_byte, self.authentic_length) if p1 \
            else partial(self.e2e.crc, self)
        # Parser.parse's short path: a Profile 1 frame checked by its CRC byte alone, no MAC, no freshness
        self.fast = p1 and not self.secured and self.name != SYNC_MESSAGE

    def e2e_ok(self, data: bytes | bytearray) -> bool:
        """The frame's E2E protection holds (CRC; Profile 4 also its length and DataId fields)."""
        return self.e2e.ok(self, data)

    def reprotect(self, data: bytes | bytearray) -> bytes:
        """`data` (a payload altered on purpose: fault injection) with its E2E protection made valid
        again for the counter it carries."""
        buf = bytearray(data)
        counter = int(self.e2e.values(buf)[COUNTER_SIGNAL]) if self.e2e.number != 1 else 0
        self.e2e.protect(self, buf, counter)
        return bytes(buf)

    def compile(self) -> None:
        """The per-frame paths as code generated for this layout (the plans' loops unrolled, the
        constants in place): `encode` and `read`, bit for bit what encode_planned and
        decode_unchecked with out_of_range give (tests/dbc/test_codec_compiled.py)."""
        env = {"isfinite": math.isfinite, "crc": self.crc, "out_of_range": self._range_error,
               "protect": partial(self.e2e.protect, self)}
        self.encode = _compiled("encode", self._encoder_source(), env)
        self.read = _compiled("read", self._reader_source(), env)

    def _encoder_source(self) -> str:
        lines = ["def encode(values, counter):", f"    counter %= {self.counter_modulo}", "    try:"]
        terms = [f"(counter << {self._counter_shift})"] if self._counter_shift is not None else ["0"]
        for k, (name, start, mask, scale, offset, lo_v, hi_v, lo, hi) in enumerate(self._encode_plan):
            lines += [f"        v = values[{name!r}]",
                      f"        if not isfinite(v): raise ValueError({self.name + '.' + name!r} + ': refusing to send ' + repr(v))"]
            lines += [f"        if v < {lo_v!r}: v = {lo_v!r}"] * (lo_v > -math.inf)
            lines += [f"        if v > {hi_v!r}: v = {hi_v!r}"] * (hi_v < math.inf)
            scaled = "v" if offset == 0.0 else f"(v - {offset!r})"  # exact: x - 0.0 and x / 1.0 are x
            scaled = scaled if scale == 1.0 else f"{scaled} / {scale!r}"
            lines += [f"        r = round({scaled})", f"        r{k} = {lo} if r < {lo} else {hi} if r > {hi} else r"]
            terms.append(f"((r{k} & {mask}) << {start})")
        lines += ["    except KeyError as exc:",
                  f"        raise KeyError({self.name + ': no value given for signal '!r} + str(exc.args[0])) from None",
                  f"    data = ({' | '.join(terms)}).to_bytes({self.authentic_length}, 'little')"]
        at = self.crc_byte
        if self.e2e.number != 1:  # the profile writes its header (counter, CRC) itself
            lines += ["    data = bytearray(data)", "    protect(data, counter)", "    return bytes(data)"]
        elif at == 0:
            lines += ["    return bytes((crc(data),)) + data[1:]"]
        else:
            lines += ["    data = bytearray(data)", f"    data[{at}] = crc(data)", "    return bytes(data)"]
        return "\n".join(lines) + "\n"

    def _reader_source(self) -> str:
        by_name = dict((plan[0], plan) for plan in self._decode_plan)
        bounds = {name: (lo, hi) for name, lo, hi in self._range_plan}
        lines = ["def read(data):", "    word = int.from_bytes(data, 'little')"]
        for k, s in enumerate(self.data_signals):
            _, start, mask, sign, full, scale, offset = by_name[s.name]
            lines.append(f"    r = (word >> {start}) & {mask}")
            lines += [f"    if r & {sign}: r -= {full}"] * bool(sign)
            lines.append(f"    v{k} = r * {scale!r} + {offset!r}")
        for k, s in enumerate(self.data_signals):  # checked after all are decoded, in the DBC's order
            lo, hi = bounds[s.name]
            test = " or ".join([f"v{k} < {lo!r}"] * (lo > -math.inf) + [f"v{k} > {hi!r}"] * (hi < math.inf))
            lines += [f"    if {test}: raise out_of_range({k}, v{k})"] * bool(test)
        values = ", ".join(f"{s.name!r}: v{k}" for k, s in enumerate(self.data_signals))
        if self._counter_shift is None:  # Profile 4: the 16-bit big-endian counter at header byte 2
            at = self.e2e.offset + 2
            counter = f"int.from_bytes(data[{at}:{at + 2}], 'big')"
        else:
            counter = f"(word >> {self._counter_shift}) & {self.counter.mask}"
        lines.append(f"    return {{{values}}}, {counter}")
        return "\n".join(lines) + "\n"

    def _range_error(self, k: int, value: float) -> FrameRejected:
        s = self.data_signals[k]
        return FrameRejected("range", f"{self.name}.{s.name} = {value:g} outside [{s.minimum}, {s.maximum}]")

    def encode_planned(self, values: dict, counter: int) -> bytes:
        """encode() by the plan, interpreted (the reference the generated code is tested against)."""
        counter %= self.counter_modulo
        word = 0 if self._counter_shift is None else counter << self._counter_shift
        isfinite = math.isfinite
        for name, start, mask, scale, offset, lo_v, hi_v, lo, hi in self._encode_plan:
            try:
                value = values[name]
            except KeyError:
                raise KeyError(f"{self.name}: no value given for signal {name}") from None
            if not isfinite(value):
                raise ValueError(f"{self.name}.{name}: refusing to send {value!r}")
            if value < lo_v:
                value = lo_v
            elif value > hi_v:
                value = hi_v
            raw = round((value - offset) / scale)
            raw = lo if raw < lo else min(raw, hi)  # rounding at the range edge
            word |= (raw & mask) << start
        payload = bytearray(word.to_bytes(max(8, self.length), "little")[: self.authentic_length])
        self.e2e.protect(self, payload, counter)
        return bytes(payload)

    def decode_unchecked(self, data: bytes | bytearray) -> dict:
        """Payload -> physical values of every signal, no checks (for tools and tests)."""
        word = int.from_bytes(data, "little")
        out = {}
        for name, start, mask, sign, full, scale, offset in self._decode_plan:
            raw = (word >> start) & mask
            if raw & sign:
                raw -= full
            out[name] = raw * scale + offset
        if self._counter_shift is None:  # the profile's own header (big-endian fields)
            out.update(self.e2e.values(data))
        return out

    def out_of_range(self, values: dict) -> str | None:
        """The first data signal outside its DBC range (the message for FrameRejected), or None."""
        for name, lo, hi in self._range_plan:
            v = values[name]
            if v < lo or v > hi:
                s = self.signals[name]
                return f"{self.name}.{name} = {v:g} outside [{s.minimum}, {s.maximum}]"
        return None


class Contract:
    """The DBC as the bus contract: messages, bitrate, compiled codecs."""

    def receives(self, node: str) -> tuple[str, ...]:
        """Messages that list `node` among the receivers of any of their signals."""
        return tuple(m.name for m in self.db.messages if any(node in s.receivers for s in m.signals))

    def sends(self, node: str) -> tuple[str, ...]:
        return tuple(m.name for m in self.db.messages if node in m.senders)

    def __init__(self, path: str | Path, required=None):
        """Load `path`; `required` names the messages and signals a user of the contract needs
        (a dict, or a function of the DBC's {message: set of its signal names} that returns one)."""
        source = Path(str(path))
        self.path = str(source)
        try:
            self.db = cantools.database.load_file(str(source), strict=True)
        except FileNotFoundError:
            raise ContractError(f"{source}: no such DBC file") from None
        except Exception as exc:  # cantools raises several parse error types
            raise ContractError(f"{source}: not a valid DBC file: {exc}") from None
        if callable(required):
            required = required({m.name: {s.name for s in m.signals} for m in self.db.messages})
        missing = []
        for msg_name, sig_names in (required or {}).items():
            try:
                msg = self.db.get_message_by_name(msg_name)
            except KeyError:
                missing.append(f"message {msg_name}")
                continue
            have = {s.name for s in msg.signals}
            missing += [f"signal {msg_name}.{s}" for s in sig_names + (CRC_SIGNAL, COUNTER_SIGNAL) if s not in have]
        if missing:
            raise ContractError(f"{source}: missing {', '.join(missing)}")
        try:
            self.codecs = {m.name: MessageCodec(m) for m in self.db.messages}
        except ContractError as exc:
            raise ContractError(f"{source}: {exc}") from None
        self.by_id = {c.frame_id: c for c in self.codecs.values()}
        attrs = self.db.dbc.attributes if self.db.dbc else {}
        if "Baudrate" not in attrs:
            raise ContractError(f"{source}: no Baudrate attribute (the bus bitrate)")
        self.bitrate = int(attrs["Baudrate"].value)  # of a CAN FD bus: the arbitration phase's
        self.is_fd = any(c.is_fd for c in self.codecs.values())
        # CAN FD's data phase (bit-rate switch): the DBC's BaudrateCANFD, else 2 Mbit/s
        self.data_bitrate = int(attrs["BaudrateCANFD"].value) if "BaudrateCANFD" in attrs else FD_DATA_BITRATE
        for c in self.codecs.values():
            if c.cycle_time_s <= 0:
                raise ContractError(f"{source}: message {c.name} has no GenMsgCycleTime")

    def __getitem__(self, name: str) -> MessageCodec:
        return self.codecs[name]

    def choices(self, message: str, signal: str) -> dict[int, str]:
        sig = self.db.get_message_by_name(message).get_signal_by_name(signal)
        return {int(k): str(v) for k, v in (sig.choices or {}).items()}

    def choice_value(self, message: str, signal: str, label: str) -> int:
        for value, name in self.choices(message, signal).items():
            if name == label:
                return value
        raise ContractError(f"{self.path}: {message}.{signal} has no value named {label!r}")


class Packer:
    """Encodes frames for one sender: owns each message's alive counter and its CRC, and, for
    the contract's authenticated messages, has `authenticator` (mr_hil.canbus.secoc) add freshness and MAC."""

    def __init__(self, contract: Contract, authenticator=None):
        self.contract = contract
        self.authenticator = authenticator
        self._codecs = contract.codecs
        self._counters: dict[str, int] = {}
        self.sent: Counter = Counter()

    def last_counter(self, name: str) -> int | None:
        return self._counters.get(name)

    def pack(self, name: str, values: dict) -> tuple[int, bytes]:
        """(frame id, payload) of the next frame of `name`; the counter advances."""
        return self.pack_counted(name, values)[:2]

    def pack_counted(self, name: str, values: dict) -> tuple[int, bytes, int]:
        """(frame id, payload, alive counter) of the next frame of `name`; the counter advances."""
        codec = self._codecs[name]
        counter = (self._counters.get(name, -1) + 1) % codec.counter_modulo
        data = codec.encode(values, counter)
        if codec.secured:
            if self.authenticator is None:
                raise ContractError(f"{self.contract.path}: {name} is authenticated; this sender needs the key")
            data = self.authenticator.secure(codec, data)  # FreshnessUnavailable before the first SecOcSync
        self._counters[name] = counter
        self.sent[name] += 1
        return codec.frame_id, data, counter


class _Steps:
    """The last INTERLEAVE_WINDOW counter-step weights of one message and their sum, kept as they come."""

    __slots__ = ("total", "weights")

    def __init__(self):
        self.weights, self.total = deque(maxlen=INTERLEAVE_WINDOW), 0

    def add(self, weight: int) -> None:
        weights = self.weights
        if len(weights) == INTERLEAVE_WINDOW:
            self.total -= weights[0]
        weights.append(weight)
        self.total += weight


class Parser:
    """Checks and decodes received frames for one receiver, counting every rejection, and owns
    their freshness (as opendbc's CANParser): per message, the latest accepted values, when they
    came (the caller's clock, passed in) and how many have come.

    Counter rule per message: the same counter as the last accepted frame is a repeat
    (rejected: a frozen sender); any other step is accepted, and the counter values skipped,
    less the frames of that message rejected meanwhile for length, CRC or range (they used
    a counter value), are counted as lost: no fresh frame came for them. The
    first frame of a message, or the first after reset(), syncs the counter.
    """

    def __init__(self, contract: Contract, accept: tuple[str, ...] | None = None, authenticator=None):
        self.contract = contract
        names = accept if accept is not None else tuple(contract.codecs)
        secured = [n for n in names if contract[n].secured]
        if secured and authenticator is None:
            raise ContractError(f"{contract.path}: {', '.join(secured)} are authenticated; this receiver needs the key")
        if authenticator is not None and not secured and SYNC_MESSAGE not in names:
            raise ContractError(f"a key was given, but {contract.path} authenticates nothing this receiver takes "
                                "(an authenticated contract has messages ending in SecOcFreshness and SecOcMac)")
        self.authenticator = authenticator  # verifies secured frames; takes SecOcSync (the sender's freshness)
        self._by_id = {contract[n].frame_id: contract[n] for n in names}
        # Contract frames meant for other nodes (and our own, echoed by a multicast bus).
        self._others = {c.frame_id for c in contract.codecs.values()} - set(self._by_id)
        self._last_counter: dict[str, int] = {}
        self.accepted: Counter = Counter()
        self.rejected: Counter = Counter()  # by reason
        self.lost: Counter = Counter()  # by message: counter gaps not explained by rejected frames
        self._rejected_since: Counter = Counter()  # rejected frames of a message since its last good one
        self.ignored = 0  # contract frames not addressed to this receiver
        # per message: recent counter steps, weighted (see interleaved)
        self._steps: dict[str, _Steps] = defaultdict(_Steps)
        self._last_data: dict[str, bytes] = {}  # the latest accepted frame per message
        self.values: dict[str, dict] = {}  # latest accepted values per message
        self.received_at: dict[str, float] = {}  # when the latest accepted frame came (caller's clock)
        self.seq: Counter = Counter()  # accepted frames per message (a change means a fresh frame)

    def interleaved(self, name: str) -> int:
        """Out-of-sequence counter steps among the last INTERLEAVE_WINDOW frames of `name` when
        they reach INTERLEAVE_LIMIT (two senders of one message interleave their counters), else 0.

        One sender steps +1 frame after frame; a lost or rejected frame makes one bigger step
        (weight 1), a frozen sender repeats its frame as it was (weight 0). Two senders on one id
        jump back and forth, or, in step, repeat each other's counters with other contents
        (weight 2): half of a window is far beyond what frame loss does.
        """
        steps = self._steps.get(name)
        if steps is None or len(steps.weights) < INTERLEAVE_WINDOW:
            return 0
        n = steps.total
        return n if n >= INTERLEAVE_LIMIT else 0

    def rejected_since_valid(self, name: str) -> int:
        """Frames of `name` rejected since its last accepted one (a repeat or a forgery not counted)."""
        return self._rejected_since[name]

    def age(self, name: str, now: float) -> float:
        """Seconds since the latest accepted frame of `name` (infinite if none came)."""
        return now - self.received_at.get(name, -math.inf)

    def valid(self, name: str, now: float, cycles: float) -> bool:
        """A frame of `name` came within `cycles` of its cycle times (the DBC's GenMsgCycleTime)."""
        return self.age(name, now) <= cycles * self.contract[name].cycle_time_s + 1e-9

    def reset(self, name: str) -> None:
        """The next frame of `name` syncs its counter."""
        self._last_counter.pop(name, None)

    def check(self, frame_id: int, data: bytes | bytearray) -> tuple[str, dict]:
        """(message name, physical values) or FrameRejected; updates the counters."""
        codec = self._by_id.get(frame_id)
        if codec is None:
            raise FrameRejected("unknown_id", f"frame id 0x{frame_id:X} is not in the contract")
        if len(data) != codec.length:
            raise FrameRejected("length", f"{codec.name}: {len(data)} bytes, expected {codec.length}")
        if not codec.e2e_ok(data):
            raise FrameRejected("crc", f"{codec.name}: CRC mismatch (E2E Profile {codec.e2e.number})")
        freshness = self.authenticator.verify(codec, data) if codec.secured else None
        values, counter = codec.read(data)  # FrameRejected("range") for the first value outside its range
        if counter >= codec.counter_modulo:
            raise FrameRejected("counter", f"{codec.name}: alive counter {counter} is outside "
                                           f"0..{codec.counter_modulo - 1} (E2E Profile {codec.e2e.number})")
        name = codec.name
        last = self._last_counter.get(name)
        if last is not None:
            step = (counter - last) % codec.counter_modulo
            if step:
                self._steps[name].add(step != 1)
            else:
                if bytes(data) != self._last_data.get(name):  # the same counter, other contents
                    self._steps[name].add(2)
                raise FrameRejected("counter", f"{name}: alive counter {counter} repeated")
            # frames rejected in between used counter values too: they were received, not lost
            missing = step - 1 - self._rejected_since[name]
            self.lost[name] += max(0, missing)
        self._rejected_since[name] = 0
        self._last_counter[name] = counter
        self._last_data[name] = data if type(data) is bytes else bytes(data)
        if freshness is not None:
            self.authenticator.accept(codec, data, freshness)
        elif codec.name == SYNC_MESSAGE and self.authenticator is not None:
            self.authenticator.on_sync(values)
        values[COUNTER_SIGNAL] = counter
        return codec.name, values

    def _next_in_sequence(self, name: str, data, values: dict, counter: int, now: float) -> tuple[str, dict]:
        """parse() of a frame that passed every check of check() and steps its counter by one: what
        check() and parse() do for it, without the branches that cannot apply (the path of nearly
        every frame; 2-3 us less a frame)."""
        self._steps[name].add(False)
        if name not in self.lost:
            self.lost[name] = 0  # as check(): a message that came twice has its entry
        self._rejected_since[name] = 0
        self._last_counter[name] = counter
        self._last_data[name] = data if type(data) is bytes else bytes(data)
        values[COUNTER_SIGNAL] = counter
        self.accepted[name] += 1
        self.values[name], self.received_at[name] = values, now
        self.seq[name] += 1
        return name, values

    def parse(self, frame_id: int, data: bytes | bytearray, now: float = 0.0) -> tuple[str, dict] | None:
        """Like check(), but a rejected frame is counted by reason and returns None; an accepted
        one becomes the message's latest values, received at `now`.

        Frames of the contract that this receiver does not take are ignored, not rejected.
        """
        if frame_id in self._others:
            self.ignored += 1
            return None
        codec = self._by_id.get(frame_id)
        if codec is not None and codec.fast and len(data) == codec.length and data[codec.crc_byte] == codec.crc(data):
            try:
                values, counter = codec.read(data)
            except FrameRejected:
                values = None  # check() below rejects it, counted
            name = codec.name
            last = self._last_counter.get(name)
            if values is not None and last is not None and counter < codec.counter_modulo \
                    and (counter - last) % codec.counter_modulo == 1:
                return self._next_in_sequence(name, data, values, counter, now)
        try:
            result = self.check(frame_id, data)
        except FrameRejected as exc:
            self.rejected[exc.reason] += 1
            codec = self._by_id.get(frame_id)
            if codec is not None and exc.reason not in NOT_FROM_THE_SENDER:  # a repeat or a forgery used no slot
                self._rejected_since[codec.name] += 1
            return None
        name = result[0]
        self.accepted[name] += 1
        self.values[name], self.received_at[name] = result[1], now
        self.seq[name] += 1
        return result
