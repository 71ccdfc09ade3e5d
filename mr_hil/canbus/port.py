"""One node's side of the bus: send, drain, log, count. The CAN layer, nothing of physics.

Both processes talk through a BusPort: `send` packs a frame (the packer owns counter and CRC),
sends it and logs it as transmitted; `drain` takes what has arrived, recognizes the node's own
frames echoed by a multicast bus, checks the rest through the parser (which keeps each
message's latest values and when they came) and logs them as received. It also sees what a
bench must not contain: frames with this node's ids that it did not send (a second sender of
its messages). Nothing here reads a clock: callers pass `now`.

Under the port, a link moves (frame id, data) pairs (docs/guide/transport.md):
- on python-can's `udp_multicast` bus (the virtual bus), `MulticastLink` uses its socket directly,
  in python-can's own datagram format (mr_hil.canbus.wire): it drains with non-blocking receives
  until the socket is empty and waits (one `select`) only when nothing has come, never sees its
  own echoes (a kernel filter on its sending port drops them) and makes a can.Message only for a
  CAN log;
- a bus with its own link (mr_hil.canbus.unixbus, the opt-in Unix datagram transport) gives it;
- any other python-can bus goes through python-can (`PythonCanLink`).
Frames with ids outside the contract go to the port's `taps` (a diagnostic protocol's transport:
XCP, ISO-TP), else they are only counted. A frame is CAN FD (is_fd, bit-rate switch) when its
message is one in the contract or it is longer than 8 bytes: so it is sent, and so a CAN log
has it, sent or received.
"""

from __future__ import annotations

import os
import select
import socket
import struct
import time
from collections import Counter, deque
from functools import cache
from pathlib import Path

from . import ASAMMDF_MISSING, mmsg, wire
from .bus import multicast_socket, socket_hop_limit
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


ECHO = -2  # a link's recv(): the echo of a frame this node sent
BURST_S = 100e-6  # see BusPort.drain


class _Echoes:
    """The node's own frames awaiting their echo, as the link sends them (a multicast bus returns
    them in order: older ones before a match were lost on the way back)."""

    def __init__(self, size: int):
        self.pending = deque(maxlen=size)

    def came_back(self, unit) -> bool:
        pending = self.pending
        if not pending:
            return False
        if pending[0] == unit:
            pending.popleft()
            return True
        for i, sent in enumerate(pending):
            if sent == unit:
                for _ in range(i + 1):
                    pending.popleft()
                return True
        return False


class MulticastLink:
    """python-can's udp_multicast bus, driven directly in python-can's datagram format.

    It receives on python-can's socket and sends from a socket of its own (same group, port and
    hop limit, read back), whose source port is this node's alone: on Linux a socket filter drops
    the node's own frames in the kernel (no echo ever reaches it: no wake-up, no receive, nothing
    to unpack); elsewhere they are recognized by that sender port. What a node sends in a step is
    held until BusPort.flush() and then handed to the kernel in one sendmmsg (mr_hil.canbus.mmsg),
    one python-can datagram a frame as ever.
    """

    def __init__(self, bus, own_ids):
        self.sock = multicast_socket(bus)
        self.destination = bus._multicast._send_destination  # (group, port), as python-can sends
        self.out = socket.socket(self.sock.family, socket.SOCK_DGRAM)
        hop_limit = socket_hop_limit(self.sock)
        if self.sock.family == socket.AF_INET6:
            self.out.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_MULTICAST_HOPS, hop_limit)
            self.out.bind(("::", 0))
        else:
            self.out.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, hop_limit)
            self.out.bind(("0.0.0.0", 0))
        if socket_hop_limit(self.out) != hop_limit:  # defence in depth, as bus.open_bus
            raise OSError(f"the sending socket's multicast hop limit is {socket_hop_limit(self.out)}, not {hop_limit}")
        self.out_port = self.out.getsockname()[1]
        self.filtered = drop_from_port(self.sock, self.out_port)
        self._recv, self._recvfrom, self._sendto = self.sock.recv, self.sock.recvfrom, self.out.sendto
        self._batch = mmsg.batch(self.out, self.destination)
        self._held: list[bytes] = []
        self.at_once = False  # see BusPort.send_at_once

    def send(self, frame_id: int, data: bytes, fd: bool = False) -> None:
        """Send the frame's datagram now (`at_once`) or hold it for flush() (a step's frames go to the
        kernel together)."""
        if self.at_once:
            self._sendto(wire.encode(frame_id, data, fd), self.destination)
        else:
            self._held.append(wire.encode(frame_id, data, fd))

    def flush(self) -> None:
        held = self._held
        if not held:
            return
        self._held = []
        if self._batch is not None and len(held) > 1:
            self._batch.send(held)
        else:
            for datagram in held:
                self._sendto(datagram, self.destination)

    def recv(self) -> tuple[int, bytes] | None:
        """The next frame (ECHO for one of ours), None when the socket is empty; never blocks."""
        try:
            if self.filtered:
                datagram = self._recv(wire.MAX_DATAGRAM, socket.MSG_DONTWAIT)
            else:
                datagram, sender = self._recvfrom(wire.MAX_DATAGRAM, socket.MSG_DONTWAIT)
                if sender[1] == self.out_port:
                    return ECHO, b""
        except BlockingIOError:
            return None
        try:
            return wire.decode(datagram)
        except ValueError:
            return wire.SKIP, b""  # not a python-can frame: python-can would raise; a node ignores it

    def wait(self, timeout: float) -> bool:
        return bool(select.select((self.sock,), (), (), timeout)[0])

    def message(self, frame_id: int, data: bytes, fd: bool = False):
        """A received frame as a can.Message (for the CAN log and the taps only), stamped now."""
        return _message(frame_id, data, time.time(), fd)


SO_ATTACH_FILTER = 26  # Linux
_BPF = ((0x28, 0, 0, 0),  # ldh [0]: the UDP source port (a UDP socket's filter starts at the UDP header)
        (0x15, 0, 1, None),  # jeq #port: next, else skip one
        (0x06, 0, 0, 0),  # ret 0: drop
        (0x06, 0, 0, 0xFFFFFFFF))  # ret all: keep


def drop_from_port(sock: socket.socket, port: int) -> bool:
    """Attach a classic BPF filter to `sock` that drops UDP datagrams from source port `port`;
    False where the OS has no such filter."""
    import ctypes  # lazy: only for a multicast link

    code = b"".join(struct.pack("HBBI", op, jt, jf, port if k is None else k) for op, jt, jf, k in _BPF)
    program = ctypes.create_string_buffer(code)
    try:
        sock.setsockopt(socket.SOL_SOCKET, SO_ATTACH_FILTER, struct.pack("HL", len(_BPF), ctypes.addressof(program)))
    except (OSError, AttributeError):
        return False
    return True


class PythonCanLink:
    """Any python-can bus (or a bus-like object with send(msg) and recv(timeout)), through python-can."""

    def __init__(self, bus, own_ids):
        self.bus, self.own_ids = bus, frozenset(own_ids)
        self.echoes = _Echoes(ECHO_WINDOW * max(1, len(self.own_ids)))
        self._ahead = self._last = None  # a frame wait() took off the bus; the last one recv() gave

    def send(self, frame_id: int, data: bytes, fd: bool = False) -> None:
        self.bus.send(_message(frame_id, data, fd=fd))
        if frame_id in self.own_ids:
            self.echoes.pending.append((frame_id, bytes(data)))

    def recv(self) -> tuple[int, bytes] | None:
        msg, self._ahead = (self._ahead, None) if self._ahead is not None else (self.bus.recv(timeout=0.0), None)
        if msg is None:
            return None
        self._last = msg
        if msg.is_error_frame or msg.is_remote_frame:
            return wire.SKIP, b""
        frame_id, data = msg.arbitration_id | (wire.EXTENDED if msg.is_extended_id else 0), bytes(msg.data)
        if frame_id in self.own_ids and self.echoes.came_back((frame_id, data)):
            return ECHO, b""
        return frame_id, data

    def wait(self, timeout: float) -> bool:
        if self._ahead is None:
            self._ahead = self.bus.recv(timeout=timeout)
        return self._ahead is not None

    def message(self, frame_id: int, data: bytes, fd: bool = False):
        return self._last  # as python-can received it, its FD flags included

    def flush(self) -> None:
        pass  # every frame went out as it was sent


@cache
def _can_message():
    import can  # lazy: python-can costs 0.09 s to import; --help must not wait

    return can.Message


def _message(frame_id: int, data: bytes, timestamp: float = 0.0, fd: bool = False):
    fd = fd or len(data) > 8
    return _can_message()(timestamp=timestamp, arbitration_id=frame_id & ~wire.EXTENDED, data=data,
                          is_extended_id=bool(frame_id & wire.EXTENDED), is_fd=fd, bitrate_switch=fd, check=False)


def link_for(bus, own_ids):
    """The fastest link that speaks the bus's own format (see the module's doc)."""
    if hasattr(bus, "link"):
        return bus.link(own_ids)
    if multicast_socket(bus) is not None and hasattr(getattr(bus, "_multicast", None), "_send_destination"):
        return MulticastLink(bus, own_ids)
    return PythonCanLink(bus, own_ids)


class BenchInvalid(RuntimeError):
    """The bench holds more than one plant and one ECU: the run cannot be trusted."""


class BusPort:
    def __init__(self, bus, contract: Contract, node: str, *, packer: Packer | None = None,
                 parser: Parser | None = None, can_log=None):
        self.bus, self.contract, self.node, self.can_log = bus, contract, node, can_log
        self.packer = packer or Packer(contract)
        self.parser = parser or Parser(contract, accept=contract.receives(node))
        self.own_ids = {contract[n].frame_id: n for n in contract.sends(node)}
        self.known_ids = set(contract.by_id)
        self._fd = frozenset(c.frame_id for c in contract.codecs.values() if c.is_fd)  # CAN FD, bit-rate switch
        self.link = link_for(bus, self.own_ids)
        # Frames handed to the bus (and logged), by message: counted after both, so that a stop
        # (SIGTERM raises anywhere) between the packing and the log cannot count a frame the log lacks.
        self.sent: Counter = Counter()
        self.echoes = 0  # own frames that came back
        self.taken = 0  # contract frames received (a node that sees it unchanged has nothing new to look at)
        self.foreign = 0  # ids outside the contract (other nodes' traffic, a flood)
        self.impostors: Counter = Counter()  # frames with this node's ids that it did not send, by message
        self.taps: dict = {}  # ids outside the contract -> tap(msg), True when taken and logged (XCP, ISO-TP)

    # -- out --------------------------------------------------------------------------------
    def send(self, name: str, values: dict) -> int:
        """Pack and send the next frame of `name`; returns its alive counter."""
        frame_id, data, counter = self.packer.pack_counted(name, values)
        self.send_frame(frame_id, data)
        return counter

    def send_at_once(self, at_once: bool) -> None:
        """Frames to a multicast link go out one by one as they are sent (True), or a step's together at
        flush() (False, the default). One by one, a peer awake on another CPU (polling: node.loop.Follow)
        takes each frame while this node packs the next: over the virtual bus lockstep went 9.3-9.9x ->
        12.6-13.4x real time. A peer blocked in `select` on a busy machine would be woken at the first
        and might preempt this node for each frame: then together (in one sendmmsg) is better."""
        self.link.flush()
        if hasattr(self.link, "at_once"):
            self.link.at_once = at_once

    def flush(self) -> None:
        """Hand the link what it holds (a unix bus sends a node's frames of one step in one datagram;
        drain() and the loop after each step call this; the other links send every frame at once)."""
        self.link.flush()

    def send_frame(self, frame_id: int, data: bytes) -> None:
        """Send a frame already packed (or altered: fault injection)."""
        fd = frame_id in self._fd or len(data) > 8
        self.link.send(frame_id, data, fd)
        if self.can_log is not None:
            msg = _message(frame_id, data, time.time(), fd)
            msg.is_rx = False
            self.can_log(msg)
        name = self.own_ids.get(frame_id)
        if name is not None:
            self.sent[name] += 1

    # -- in ---------------------------------------------------------------------------------
    def drain(self, now: float, timeout: float = 0.0, until=None) -> bool:
        """Take the frames that have arrived (waiting up to `timeout` for the first one).

        Accepted frames update the parser. With `until(name, values)`, draining stops at the
        first accepted frame for which it is true (later frames stay queued) and returns True.
        A drain that waited looks on without blocking for BURST_S after each frame: the rest of
        the peer's burst (a lockstep tick's frames) comes within microseconds, and blocking again
        would cost a wake-up a frame, which a busy machine makes long. It yields the CPU while it
        looks: our wake-up may have preempted the peer in the middle of its burst, on this CPU
        (measured over the virtual bus on 2 busy cores: 2.0 -> 1.0 wake-ups a tick, half the
        CPU time, 2.4x -> 4.2x real time).
        """
        link = self.link
        link.flush()  # what this node sent goes out before it looks for the answer
        recv = link.recv
        frame = recv()
        waited = frame is None and timeout > 0.0 and link.wait(timeout)
        if waited:
            frame = recv()
        while True:
            while frame is not None:
                frame_id = frame[0]
                if frame_id == ECHO:
                    self.echoes += 1
                elif frame_id in self.known_ids:
                    if self._take(frame_id, frame[1], now, until):
                        return True
                elif frame_id != wire.SKIP:
                    self._foreign(frame_id, frame[1])
                frame = recv()
            if not waited:
                return False
            deadline = time.perf_counter() + BURST_S
            while frame is None and time.perf_counter() < deadline:
                os.sched_yield()  # a peer that our wake-up preempted in the middle of its burst goes on
                frame = recv()
            if frame is None:
                return False

    def _foreign(self, frame_id: int, data: bytes) -> None:
        """A frame with an id outside the contract: to its tap (True: taken, and logged), else counted.
        Our own taps' frames (XCP responses, ISO-TP) do not come back on a multicast link (its kernel
        filter); through python-can their echoes reach the tap, which says False for them."""
        tap = self.taps.get(frame_id)
        if tap is None:
            self.foreign += 1
            return
        msg = self.link.message(frame_id, data, len(data) > 8)
        if tap(msg) and self.can_log is not None:
            self.can_log(msg)

    def _take(self, frame_id: int, data: bytes, now: float, until) -> bool:
        self.taken += 1
        if self.can_log is not None:
            self.can_log(self.link.message(frame_id, data, frame_id in self._fd))
        if frame_id in self.own_ids:
            self.impostors[self.own_ids[frame_id]] += 1
            return False
        parsed = self.parser.parse(frame_id, data, now)
        return parsed is not None and until is not None and until(*parsed)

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
