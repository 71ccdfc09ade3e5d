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
"""

from __future__ import annotations

import math
from collections import Counter, defaultdict, deque
from dataclasses import dataclass
from pathlib import Path

import cantools

from mr_hil.canbus import REJECT_REASONS  # noqa: F401 (the reasons a FrameRejected names)

CRC_SIGNAL = "Crc"
COUNTER_SIGNAL = "AliveCounter"
FRESHNESS_SIGNAL, MAC_SIGNAL = "SecOcFreshness", "SecOcMac"  # see mr_hil/canbus/secoc.py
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
        attrs = message.dbc.attributes if message.dbc else {}
        if "DataId" not in attrs:
            raise ContractError(f"message {self.name}: no DataId attribute (needed for its CRC)")
        self.data_id = int(attrs["DataId"].value)
        signals = {}
        for s in message.signals:
            if s.byte_order != "little_endian":
                raise ContractError(f"message {self.name} signal {s.name}: only Intel (little-endian) byte order is supported")
            signals[s.name] = SignalCodec(s.name, s.start, s.length, s.is_signed, float(s.scale), float(s.offset),
                                          None if s.minimum is None else float(s.minimum),
                                          None if s.maximum is None else float(s.maximum), s.unit or "")
        for required in (CRC_SIGNAL, COUNTER_SIGNAL):
            if required not in signals:
                raise ContractError(f"message {self.name}: missing signal {required}")
        crc = signals[CRC_SIGNAL]
        if crc.length != 8 or crc.start % 8:
            raise ContractError(f"message {self.name}: {CRC_SIGNAL} must be one whole byte (E2E Profile 1)")
        self.crc_byte = crc.start // 8
        self.counter = signals[COUNTER_SIGNAL]
        if self.counter.length != 4 or self.counter.start % 4:
            raise ContractError(f"message {self.name}: {COUNTER_SIGNAL} must be a 4-bit nibble (E2E Profile 1)")
        self.counter_modulo = COUNTER_MODULO
        self.signals = signals
        # Authenticated (SecOC) message: authentic PDU | 1 byte truncated freshness | 3 bytes MAC.
        self.secured = FRESHNESS_SIGNAL in signals or MAC_SIGNAL in signals
        self.authentic_length = self.length
        if self.secured:
            fv, mac = signals.get(FRESHNESS_SIGNAL), signals.get(MAC_SIGNAL)
            if fv is None or mac is None or fv.length != 8 or fv.start % 8 or mac.length != 24 \
                    or mac.start != fv.start + 8 or mac.start + 24 != 8 * self.length:
                raise ContractError(f"message {self.name}: an authenticated message ends in {FRESHNESS_SIGNAL} "
                                    f"(one byte) and {MAC_SIGNAL} (the last three bytes)")
            self.authentic_length = fv.start // 8
        overhead = (CRC_SIGNAL, COUNTER_SIGNAL, FRESHNESS_SIGNAL, MAC_SIGNAL)
        self.data_signals = tuple(s for n, s in signals.items() if n not in overhead)
        # The same layout as flat tuples for the per-frame paths (a loop over attributes of
        # dataclasses costs as much as the bit work): encode, decode and the range check.
        self._encode_plan = tuple((s.name, s.start, s.mask, s.scale, s.offset, *s.bounds, *s.raw_range)
                                  for s in self.data_signals)
        self._decode_plan = tuple((n, s.start, s.mask, (1 << (s.length - 1)) if s.signed else 0, 1 << s.length,
                                   s.scale, s.offset) for n, s in signals.items())
        self._range_plan = tuple((s.name, s.bounds[0] - 1e-9 * abs(s.scale), s.bounds[1] + 1e-9 * abs(s.scale))
                                 for s in self.data_signals)
        self._counter_shift = self.counter.start
        # E2E Profile 1 CRC of a payload (its CRC byte skipped; of a secured frame, the authentic PDU):
        # a per-message function, so another profile's CRC can take its place.
        self.crc = e2e_p01_crc(self.data_id, self.crc_byte, self.authentic_length)
        self.compile()

    def compile(self) -> None:
        """The per-frame paths as code generated for this layout (the plans' loops unrolled, the
        constants in place): `encode` and `read`, bit for bit what encode_planned and
        decode_unchecked with out_of_range give (tests/dbc/test_codec_compiled.py)."""
        env = {"isfinite": math.isfinite, "crc": self.crc, "out_of_range": self._range_error}
        self.encode = _compiled("encode", self._encoder_source(), env)
        self.read = _compiled("read", self._reader_source(), env)

    def _encoder_source(self) -> str:
        lines = ["def encode(values, counter):", "    try:"]
        terms = [f"((counter % {self.counter_modulo}) << {self._counter_shift})"]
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
        lines += ["    return bytes((crc(data),)) + data[1:]"] if at == 0 else \
            ["    data = bytearray(data)", f"    data[{at}] = crc(data)", "    return bytes(data)"]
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
        lines.append(f"    return {{{values}}}, (word >> {self._counter_shift}) & {self.counter.mask}")
        return "\n".join(lines) + "\n"

    def _range_error(self, k: int, value: float) -> FrameRejected:
        s = self.data_signals[k]
        return FrameRejected("range", f"{self.name}.{s.name} = {value:g} outside [{s.minimum}, {s.maximum}]")

    def encode_planned(self, values: dict, counter: int) -> bytes:
        """encode() by the plan, interpreted (the reference the generated code is tested against)."""
        word = (counter % self.counter_modulo) << self._counter_shift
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
        payload = bytearray(word.to_bytes(self.authentic_length, "little"))
        payload[self.crc_byte] = self.crc(payload)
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

    def __init__(self, path: str | Path, required: dict[str, tuple[str, ...]] | None = None):
        """Load `path`; `required` names the messages and signals a user of the contract needs."""
        source = Path(str(path))
        self.path = str(source)
        try:
            self.db = cantools.database.load_file(str(source), strict=True)
        except FileNotFoundError:
            raise ContractError(f"{source}: no such DBC file") from None
        except Exception as exc:  # cantools raises several parse error types
            raise ContractError(f"{source}: not a valid DBC file: {exc}") from None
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
        self.bitrate = int(attrs["Baudrate"].value)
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
        codec = self._codecs[name]
        counter = (self._counters.get(name, -1) + 1) % codec.counter_modulo
        data = codec.encode(values, counter)
        if codec.secured:
            if self.authenticator is None:
                raise ContractError(f"{self.contract.path}: {name} is authenticated; this sender needs the key")
            data = self.authenticator.secure(codec, data)  # FreshnessUnavailable before the first SecOcSync
        self._counters[name] = counter
        self.sent[name] += 1
        return codec.frame_id, data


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
        if data[codec.crc_byte] != codec.crc(data):
            raise FrameRejected("crc", f"{codec.name}: CRC mismatch")
        freshness = self.authenticator.verify(codec, data) if codec.secured else None
        values, counter = codec.read(data)  # FrameRejected("range") for the first value outside its range
        if counter >= codec.counter_modulo:
            raise FrameRejected("counter", f"{codec.name}: alive counter {counter} is outside 0..14 (E2E Profile 1)")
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

    def parse(self, frame_id: int, data: bytes | bytearray, now: float = 0.0) -> tuple[str, dict] | None:
        """Like check(), but a rejected frame is counted by reason and returns None; an accepted
        one becomes the message's latest values, received at `now`.

        Frames of the contract that this receiver does not take are ignored, not rejected.
        """
        if frame_id in self._others:
            self.ignored += 1
            return None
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
