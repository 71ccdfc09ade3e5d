"""`--bus unix`: an opt-in transport between this project's own processes, Unix datagram sockets.

Not CAN and not python-can: for lockstep runs where both ends are plant-emulator and controller,
never the default, and an ECU written with python-can cannot join it (it takes the virtual bus,
or vcan: docs/guide/transport.md). Every process binds a socket of its own in one folder
(`--channel DIR`; default a folder per `--port` in the temporary directory) and sends each frame
to every other socket there, as a bus does; it never gets its own frames back (no echo). A
process that joins says so with an empty datagram to each socket it finds, so that the ones
there already send to it too; a socket nobody holds any more is dropped (and its file removed)
at the first frame it refuses.

A datagram carries the frames a node sent since it last waited for its peer: each the CAN id, 4
bytes little-endian (bit 31 set for an extended id, as SocketCAN's CAN_EFF_FLAG), the data length
(one byte) and the data (0..64 bytes), in the order sent. A BusPort holds what it sends until it
drains the bus or its loop's step ends (BusPort.flush): a lockstep tick is one datagram each way,
one wake-up of the peer instead of one a frame (bench/transport.py measures both).

A receiver's queue holds few datagrams (net.unix.max_dgram_qlen, 10 by default): a sender whose
peer's queue is full retries for up to SEND_WAIT_S and then drops the frame, counted in `dropped`,
so that two processes sending to each other's full queues cannot wait for each other for ever.
"""

from __future__ import annotations

import os
import secrets
import select
import socket
import struct
import tempfile
import time
from pathlib import Path

from .wire import EXTENDED, SKIP

SEND_WAIT_S = 0.5
RETRY_S = 20e-6
RECEIVE_BUFFER_BYTES = 4 * 1024 * 1024
MAX_PATH = 100  # sun_path holds 108 bytes
MAX_DATAGRAM = 65536
_HEADER = struct.Struct("<IB")


def default_folder(port: int) -> Path:
    """The folder of the unix bus numbered `port` (one bench per port, as the virtual bus)."""
    return Path(tempfile.gettempdir()) / f"mr-hil-{os.getuid()}" / f"unix-bus-{port}"


class UnixBus:
    """One process's socket on the unix bus in `folder`; python-can's send(msg)/recv(timeout)/
    shutdown() for tools, and link() for a BusPort's per-frame path."""

    channel_info = "unix datagram bus"

    def __init__(self, folder: str | Path):
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True, mode=0o700)
        self.path = self.folder / f"{os.getpid()}-{secrets.token_hex(3)}.sock"
        if len(str(self.path)) > MAX_PATH:
            raise OSError(f"the socket path {self.path} is longer than {MAX_PATH} characters; give a shorter --channel")
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(str(self.path))  # before looking for the others: one of two starting together sees the other
        try:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECEIVE_BUFFER_BYTES)
        except OSError:
            pass
        self.peers: list[str] = [str(p) for p in sorted(self.folder.glob("*.sock")) if p != self.path]
        self.dropped = 0  # datagrams given up on a full queue (see the module's doc)
        self._held: list[bytes] = []  # frames sent since the last flush
        self.at_once = False  # each frame a datagram as it is sent (BusPort.send_at_once), else one a flush
        self._inbox: list[tuple[int, bytes]] = []  # the rest of the last datagram received, last frame first
        self._send_all(b"")  # hello

    def _send_all(self, datagram: bytes) -> None:
        sendto = self.sock.sendto
        for peer in self.peers:
            try:
                sendto(datagram, socket.MSG_DONTWAIT, peer)
            except BlockingIOError:
                self._send_late(datagram, peer)
            except (ConnectionRefusedError, FileNotFoundError):
                self._gone(peer)

    def _send_late(self, datagram: bytes, peer: str) -> None:
        deadline = time.monotonic() + SEND_WAIT_S
        while time.monotonic() < deadline:
            time.sleep(RETRY_S)
            try:
                self.sock.sendto(datagram, socket.MSG_DONTWAIT, peer)
                return
            except BlockingIOError:
                continue
            except (ConnectionRefusedError, FileNotFoundError):
                self._gone(peer)
                return
        self.dropped += 1

    def _gone(self, peer: str) -> None:
        if peer in self.peers:
            self.peers = [p for p in self.peers if p != peer]
        try:
            os.unlink(peer)  # refused: no process holds it (a node that was killed)
        except OSError:
            pass

    def send_frame(self, frame_id: int, data: bytes, fd: bool = False) -> None:
        """Hold a frame for the next flush(), or with `at_once` send it now, a datagram of its own (the
        format carries no FD flag: a receiver's port knows a CAN FD frame by its message in the
        contract, or its length)."""
        if self.at_once:
            self._send_all(_HEADER.pack(frame_id, len(data)) + data)
        else:
            self._held.append(_HEADER.pack(frame_id, len(data)) + data)

    def flush(self) -> None:
        """Send the frames held, in one datagram."""
        if self._held:
            datagram = b"".join(self._held)
            self._held.clear()
            self._send_all(datagram)

    def recv_frame(self) -> tuple[int, bytes] | None:
        """The next frame, None when nothing is queued; never blocks. A hello adds its sender."""
        if self._inbox:
            return self._inbox.pop()
        try:
            datagram, sender = self.sock.recvfrom(MAX_DATAGRAM, socket.MSG_DONTWAIT)
        except BlockingIOError:
            return None
        if sender and sender not in self.peers:
            self.peers = [*self.peers, sender]
        frames, at, size = [], 0, _HEADER.size
        while at + size <= len(datagram):
            frame_id, n = _HEADER.unpack_from(datagram, at)
            frames.append((frame_id, datagram[at + size:at + size + n]))
            at += size + n
        if not frames:
            return SKIP, b""  # a hello
        frames.reverse()
        first = frames.pop()
        self._inbox = frames
        return first

    def wait(self, timeout: float) -> bool:
        return bool(select.select((self.sock,), (), (), timeout)[0])

    def link(self, own_ids) -> UnixLink:
        return UnixLink(self)

    # python-can's side, for tools that take any bus
    def send(self, msg, timeout: float | None = None) -> None:
        self.send_frame(msg.arbitration_id | (EXTENDED if msg.is_extended_id else 0), bytes(msg.data))
        self.flush()

    def recv(self, timeout: float | None = None):
        frame = self.recv_frame()
        if frame is None and (timeout is None or timeout > 0) and self.wait(timeout):
            frame = self.recv_frame()
        while frame is not None and frame[0] == SKIP:
            frame = self.recv_frame()
        return None if frame is None else UnixLink.message(*frame)

    def shutdown(self) -> None:
        self.flush()
        self.sock.close()
        try:
            self.path.unlink()
        except OSError:
            pass


class UnixLink:
    """A BusPort's link over a UnixBus (no echoes: a process never receives its own frames)."""

    def __init__(self, bus: UnixBus):
        self.bus = bus
        self.send, self.recv, self.wait, self.flush = bus.send_frame, bus.recv_frame, bus.wait, bus.flush

    @property
    def at_once(self) -> bool:
        return self.bus.at_once

    @at_once.setter
    def at_once(self, on: bool) -> None:
        self.bus.at_once = on

    @staticmethod
    def message(frame_id: int, data: bytes, fd: bool = False):
        import can  # lazy: python-can costs 0.09 s to import (only for a CAN log, by then imported)

        return can.Message(timestamp=time.time(), arbitration_id=frame_id & ~EXTENDED, data=data,
                           is_extended_id=bool(frame_id & EXTENDED), is_fd=fd or len(data) > 8,
                           bitrate_switch=fd or len(data) > 8, check=False)
