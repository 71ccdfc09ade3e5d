"""Fault injection on the plant's sensor stream, seeded so a faulty run is reproducible.

One option, comma-separated kind=value items:  --fault loss=0.05,corrupt=0.01 --seed 7

Faults act on the four BodySensor frames (the stream the ECU controls from); the tick marker
and status frames stay clean so a lockstep run keeps its clock. Every injection is counted.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

KINDS = {
    "loss": "probability that a sensor frame is dropped (0..1)",
    "corrupt": "probability that a sensor frame has one random bit flipped (0..1); the CRC must catch it",
    "delay": "extra latency of every sensor frame in ms (real time only)",
    "jitter": "uniform random extra latency of 0..JITTER ms on top of delay (real time only)",
    "stall": "T0:T1 simulated seconds with no sensor frames at all",
    "freeze": "T0:T1 simulated seconds in which the alive counter stays frozen (frames repeat)",
    "range": "probability that a sensor frame carries a value beyond its DBC range (valid CRC) (0..1)",
    "flood": "frames per second of unrelated ids (0x700-0x77F) flooding the bus",
}
HELP = "faults (kind=value, comma-separated):\n" + "\n".join(f"  {k:<8} {v}" for k, v in KINDS.items())
FLOOD_IDS = range(0x700, 0x780)


class FaultSpecError(ValueError):
    """A --fault value that cannot be parsed (message names the item and what is allowed)."""


def _window(kind: str, text: str) -> tuple[float, float]:
    try:
        t0, t1 = (float(x) for x in text.split(":"))
    except ValueError:
        raise FaultSpecError(f"--fault {kind}={text!r}: expected T0:T1 in simulated seconds, e.g. {kind}=1.0:1.5") from None
    if not (math.isfinite(t0) and math.isfinite(t1) and 0 <= t0 < t1):
        raise FaultSpecError(f"--fault {kind}={text}: need 0 <= T0 < T1")
    return t0, t1


def parse_faults(spec: str | None) -> dict:
    """'loss=0.05,corrupt=0.01' -> {'loss': 0.05, 'corrupt': 0.01}; raises FaultSpecError."""
    faults: dict = {}
    if not spec:
        return faults
    for item in spec.split(","):
        kind, sep, value = item.strip().partition("=")
        if not sep or kind not in KINDS:
            raise FaultSpecError(f"--fault item {item.strip()!r}: unknown kind; allowed: {', '.join(KINDS)} (as kind=value)")
        if kind in faults:
            raise FaultSpecError(f"--fault {kind} given twice")
        if kind in ("stall", "freeze"):
            faults[kind] = _window(kind, value)
            continue
        try:
            number = float(value)
        except ValueError:
            raise FaultSpecError(f"--fault {kind}={value!r} is not a number") from None
        if not math.isfinite(number) or number < 0:
            raise FaultSpecError(f"--fault {kind}={value}: must be a finite number >= 0")
        if kind in ("loss", "corrupt", "range") and number > 1:
            raise FaultSpecError(f"--fault {kind}={value}: a probability, 0..1")
        faults[kind] = number
    return faults


@dataclass
class FaultInjector:
    """Decides, frame by frame, what happens to the plant's sensor frames. Time is an input."""

    faults: dict
    seed: int | None = None
    injected: dict = field(default_factory=dict)

    def __post_init__(self):
        import numpy as np  # lazy: numpy costs 0.09 s to import, and plant-emulator --help reads this module's HELP

        self.rng = np.random.default_rng(self.seed)
        self.injected = {k: 0 for k in ("loss", "corrupt", "range", "stall", "freeze", "delayed", "flood")}
        self.by_message: dict[str, dict[str, int]] = {}
        self._frozen: dict[int, bytes] = {}
        self._flood_credit = 0.0

    def _in(self, kind: str, t: float) -> bool:
        window = self.faults.get(kind)
        return window is not None and window[0] <= t < window[1]

    def _count(self, kind: str, name: str) -> None:
        self.injected[kind] += 1
        per = self.by_message.setdefault(name, {})
        per[kind] = per.get(kind, 0) + 1

    def sensor_frame(self, codec, data: bytes, sim_time_s: float) -> tuple[bytes | None, float]:
        """(payload to send or None to drop, extra delay in s) for one outgoing sensor frame."""
        f = self.faults
        if self._in("stall", sim_time_s):
            self._count("stall", codec.name)
            return None, 0.0
        if self._in("freeze", sim_time_s):  # the frame repeats as it was, nothing else applies
            frozen = self._frozen.setdefault(codec.frame_id, data)
            if frozen is not data:
                self._count("freeze", codec.name)
            return frozen, 0.0
        self._frozen.pop(codec.frame_id, None)
        # one draw per kind per frame, in a fixed order, so a seed reproduces the run exactly
        draw = self.rng.random(3)
        if draw[0] < f.get("loss", 0.0):
            self._count("loss", codec.name)
            return None, 0.0
        if draw[1] < f.get("corrupt", 0.0):
            bit = int(self.rng.integers(8 * len(data)))
            buf = bytearray(data)
            buf[bit // 8] ^= 1 << (bit % 8)
            data = bytes(buf)
            self._count("corrupt", codec.name)
        elif draw[2] < f.get("range", 0.0):
            data = self._out_of_range(codec, data)
            self._count("range", codec.name)
        delay = f.get("delay", 0.0) / 1e3
        if f.get("jitter"):
            delay += float(self.rng.uniform(0, f["jitter"])) / 1e3
        if delay > 0:
            self._count("delayed", codec.name)
        return data, delay

    def _out_of_range(self, codec, data: bytes) -> bytes:
        """Set one data signal to its extreme raw value (beyond the DBC range), E2E CRC recomputed."""
        signal = codec.data_signals[int(self.rng.integers(len(codec.data_signals)))]
        word = int.from_bytes(data, "little")
        raw = (1 << (signal.length - 1)) - 1 if signal.signed else signal.mask  # the largest raw value
        word = (word & ~(signal.mask << signal.start)) | (raw << signal.start)
        return codec.reprotect(word.to_bytes(len(data), "little"))

    def flood_frames(self, dt_s: float) -> list[tuple[int, bytes]]:
        """Unrelated frames to send in this step (at the requested average rate)."""
        rate = self.faults.get("flood", 0.0)
        if not rate:
            return []
        self._flood_credit += rate * dt_s
        n = int(self._flood_credit)
        self._flood_credit -= n
        self.injected["flood"] += n
        ids = self.rng.integers(FLOOD_IDS.start, FLOOD_IDS.stop, size=n)
        return [(int(i), bytes(8)) for i in ids]

    def summary(self) -> dict:
        return {"spec": {k: list(v) if isinstance(v, tuple) else v for k, v in self.faults.items()},
                "seed": self.seed, "injected": dict(self.injected), "injected_by_message": self.by_message}
