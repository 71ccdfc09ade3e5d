"""One node's side of the bus: send, drain, log, count. The CAN layer, nothing of physics.

Both processes talk through a BusPort: `send` packs a frame (the packer owns counter and CRC),
sends it and logs it as transmitted; `drain` takes what has arrived, recognizes the node's own
frames echoed by a multicast bus, checks the rest through the parser (which keeps each
message's latest values and when they came) and logs them as received. It also sees what a
bench must not contain: frames with this node's ids that it did not send (a second sender of
its messages). Nothing here reads a clock: callers pass `now`.
"""

from __future__ import annotations

import time
from collections import Counter, deque
from pathlib import Path

from . import ASAMMDF_MISSING
from .codec import INTERLEAVE_WINDOW, Contract, Packer, Parser

ECHO_WINDOW = 64  # own frames per id awaiting their echo (a multicast bus returns them in order)

# A BLF log compresses its frames a container at a time, on the thread that logs: python-can's
# default (128 KiB at zlib level 6) took 3 ms at a time in the ECU's loop, longer than a tick
# (overruns every 650 ms). 16 KiB at level 1: about 0.2 ms every 80 ms, files about 20 % larger.
BLF_OPTIONS = {"max_container_size": 16 * 1024, "compression_level": 1}


def open_can_log(path, database=None):
    """python-can's logger for FILE (format by extension), set up so that logging keeps a loop's time;
    an MF4 log (mr_hil.canbus.mf4) carries `database` (the DBC) as an attachment.

    ValueError with one line naming the file when python-can cannot log there: an extension it has
    no writer for (its list named), MF4 without asammdf, a folder that cannot be made."""
    import can  # lazy: python-can costs 0.09 s to import; --help must not wait
    from can.io.logger import MESSAGE_WRITERS  # lazy: as above

    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        if path.suffix.lower() == ".mf4":
            from .mf4 import BlockMF4Writer  # lazy: python-can's MF4 writer imports asammdf (0.5 s)

            return BlockMF4Writer(path, database=database)
        return can.Logger(path, **(BLF_OPTIONS if path.suffix.lower() == ".blf" else {}))
    except (NotImplementedError, ImportError) as exc:  # a writer's optional package: MF4's is asammdf
        mf4 = ".mf4" in (s.lower() for s in path.suffixes)
        raise ValueError(f"{path}: " + ("MF4 " + ASAMMDF_MISSING if mf4 else str(exc))) from None
    except ValueError as exc:  # no writer for this extension, or one that cannot be compressed
        raise ValueError(f"{path}: {exc}; python-can writes {', '.join(sorted(MESSAGE_WRITERS))} "
                         "(text formats also .gz-compressed, e.g. bus.asc.gz)") from None
    except OSError as exc:
        raise ValueError(f"{path}: cannot write it ({exc.strerror or exc})") from None


class BenchInvalid(RuntimeError):
    """The bench holds more than one plant and one ECU: the run cannot be trusted."""


class BusPort:
    def __init__(self, bus, contract: Contract, node: str, *, packer: Packer | None = None,
                 parser: Parser | None = None, can_log=None):
        import can  # lazy: python-can costs 0.09 s to import; --help must not wait

        self._Message = can.Message
        self.bus, self.contract, self.node, self.can_log = bus, contract, node, can_log
        self.packer = packer or Packer(contract)
        self.parser = parser or Parser(contract, accept=contract.receives(node))
        self.own_ids = {contract[n].frame_id: n for n in contract.sends(node)}
        self.known_ids = set(contract.by_id)
        self._fd = {c.frame_id for c in contract.codecs.values() if c.is_fd}  # sent as CAN FD with bit-rate switch
        self._sent = {frame_id: deque(maxlen=ECHO_WINDOW) for frame_id in self.own_ids}
        # Frames handed to the bus (and logged), by message: counted after both, so that a stop
        # (SIGTERM raises anywhere) between the packing and the log cannot count a frame the log lacks.
        self.sent: Counter = Counter()
        self.echoes = 0  # own frames that came back
        self.foreign = 0  # ids outside the contract (other nodes' traffic, a flood)
        self.impostors: Counter = Counter()  # frames with this node's ids that it did not send, by message
        self.taps: dict = {}  # ids outside the contract -> tap(msg), True when taken and logged (XCP, ISO-TP)

    # -- out --------------------------------------------------------------------------------
    def send(self, name: str, values: dict) -> int:
        """Pack and send the next frame of `name`; returns its alive counter."""
        frame_id, data = self.packer.pack(name, values)
        self.send_frame(frame_id, data)
        return self.packer.last_counter(name)

    def send_frame(self, frame_id: int, data: bytes) -> None:
        """Send a frame already packed (or altered: fault injection)."""
        fd = frame_id in self._fd
        msg = self._Message(arbitration_id=frame_id, data=data, is_extended_id=False, is_fd=fd, bitrate_switch=fd)
        self.bus.send(msg)
        sent = self._sent.get(frame_id)
        if sent is not None:
            sent.append(bytes(data))
        if self.can_log is not None:
            msg.timestamp, msg.is_rx = time.time(), False
            self.can_log(msg)
        name = self.own_ids.get(frame_id)
        if name is not None:
            self.sent[name] += 1

    # -- in ---------------------------------------------------------------------------------
    def drain(self, now: float, timeout: float = 0.0, until=None) -> bool:
        """Take the frames that have arrived (waiting up to `timeout` for the first one).

        Accepted frames update the parser. With `until(name, values)`, draining stops at the
        first accepted frame for which it is true (later frames stay queued) and returns True.
        """
        msg = self.bus.recv(timeout=timeout)
        while msg is not None:
            if self._take(msg, now, until):
                return True
            msg = self.bus.recv(timeout=0.0)
        return False

    def _take(self, msg, now: float, until) -> bool:
        frame_id = msg.arbitration_id
        if msg.is_error_frame or msg.is_remote_frame:
            return False
        if frame_id not in self.known_ids:
            tap = self.taps.get(frame_id)
            if tap is None:
                self.foreign += 1
                return False
            if tap(msg) and self.can_log is not None:  # False: the echo of a frame the tap's owner sent
                self.can_log(msg)
            return False
        own = frame_id in self.own_ids
        if own and self._is_echo(frame_id, bytes(msg.data)):
            return False
        if self.can_log is not None:
            self.can_log(msg)
        if own:
            self.impostors[self.own_ids[frame_id]] += 1
            return False
        parsed = self.parser.parse(frame_id, bytes(msg.data), now)
        return parsed is not None and until is not None and until(*parsed)

    def _is_echo(self, frame_id: int, data: bytes) -> bool:
        """A frame with one of this node's ids: the echo of one it sent, or someone else's."""
        sent = self._sent[frame_id]
        for i, payload in enumerate(sent):
            if payload == data:
                for _ in range(i + 1):  # older ones without an echo were lost on the way back
                    sent.popleft()
                self.echoes += 1
                return True
        return False

    def intruder(self, exclusive: tuple[str, ...], impostors_fatal: bool = True) -> str | None:
        """Why this bench has a second sender, or None: frames with this node's ids that it did
        not send, or counters of a message only one peer should send (`exclusive`) interleaving."""
        if impostors_fatal and self.impostors:
            return ("frames with this node's ids that it did not send: "
                    + ", ".join(f"{n} {k}" for n, k in self.impostors.items()))
        for name in exclusive:
            jumps = self.parser.interleaved(name)
            if jumps:
                return f"{name} counters interleave ({jumps} of the last {INTERLEAVE_WINDOW} frames out of sequence)"
        return None

    def statistics(self) -> dict:
        p = self.parser
        return {"frames_sent": dict(self.sent), "frames_received": dict(p.accepted),
                "frames_rejected": dict(p.rejected), "frames_lost": dict(p.lost), "frames_ignored": p.ignored,
                "frames_foreign": self.foreign, "own_echoes": self.echoes,
                "frames_with_our_ids_not_sent_by_us": dict(self.impostors)}
