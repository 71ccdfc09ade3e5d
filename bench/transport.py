"""The floors of lockstep over a host-local bus: a two-process ping-pong of one tick's frames (5 out,
4 back) and nothing else, per transport, as real-time factors of a 2 ms tick (docs/guide/transport.md).

- python-can: its udp_multicast bus on both ends (can.Message, its recv with a select per frame);
- wire: the same sockets driven directly in python-can's datagram format (mr_hil.canbus.wire), as
  BusPort's MulticastLink does;
- datagram: one datagram a tick each way (the same sockets; what batching the frames would give);
- unix: Unix datagram sockets, a tick's frames in one datagram (mr_hil.canbus.unixbus, the opt-in
  `--bus unix`).

`python -m bench.transport` prints them; bench/__main__.py's lockstep case uses `floors()`.
The peer is this module run with `--peer KIND PORT` (it answers until it gets a stop frame).
"""

from __future__ import annotations

import argparse
import os
import select
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from mr_hil.canbus import wire
from mr_hil.canbus.bus import VIRTUAL_GROUP, free_port
from mr_hil.canbus.unixbus import UnixBus

TICK_S = 0.002  # the lockstep tick at 500 Hz
OUT, BACK, STOP = 5, 4, 0x7FF
SENSOR_ID, COMMAND_ID = 0x100, 0x200
KINDS = ("python-can", "wire", "datagram", "unix")
LABELS = {"python-can": "python-can's udp_multicast bus", "wire": "a raw socket in python-can's wire format",
          "datagram": "one datagram a tick (raw socket)", "unix": "a Unix datagram socket (a tick a datagram)"}
ROOT = Path(__file__).resolve().parent.parent


class Ends:
    """One end of a transport: send(frame_id), and take(frame_id, count) waiting until `count` frames
    with that id came (own echoes and others skipped)."""

    def __init__(self, kind: str, port: int):
        self.kind = kind
        if kind == "unix":
            self.unix = UnixBus(Path(tempfile.gettempdir()) / f"mr-hil-bench-{port}")
            return
        import can  # lazy: only the multicast transports

        self.bus = can.Bus(interface="udp_multicast", channel=VIRTUAL_GROUP, port=port, hop_limit=0, fd=False)
        self.sock = self.bus._multicast._socket
        self.destination = (VIRTUAL_GROUP, port)
        self.Message = can.Message

    def send(self, frame_id: int, n: int) -> None:
        data = bytes(8)
        if self.kind == "python-can":
            for _ in range(n):
                self.bus.send(self.Message(arbitration_id=frame_id, data=data, is_extended_id=False))
        elif self.kind == "wire":
            for _ in range(n):
                self.sock.sendto(wire.encode(frame_id, data), self.destination)
        elif self.kind == "datagram":
            self.sock.sendto(wire.encode(frame_id, data * n), self.destination)
        else:  # held, then one datagram (as BusPort over --bus unix)
            for _ in range(n):
                self.unix.send_frame(frame_id, data)
            self.unix.flush()

    def take(self, frame_id: int, n: int, timeout: float = 5.0) -> int:
        """Wait for `n` frames of `frame_id` (one datagram for `datagram`); the id of a STOP, else frame_id."""
        got, need = 0, 1 if self.kind == "datagram" else n
        while got < need:
            for fid in self._frames(timeout):
                if fid == STOP:
                    return STOP
                got += fid == frame_id
        return frame_id

    def _frames(self, timeout: float):
        if self.kind == "python-can":
            msg = self.bus.recv(timeout)
            if msg is None:
                raise TimeoutError(f"{self.kind}: no frame in {timeout} s")
            return (msg.arbitration_id,)
        recv = self.unix.recv_frame if self.kind == "unix" else self._recv_wire
        wait = self.unix.wait if self.kind == "unix" else (lambda t: bool(select.select((self.sock,), (), (), t)[0]))
        ids, frame = [], recv()
        if frame is None:
            if not wait(timeout):
                raise TimeoutError(f"{self.kind}: no frame in {timeout} s")
            frame = recv()
        while frame is not None:
            ids.append(frame[0])
            frame = recv()
        return ids

    def _recv_wire(self):
        try:
            return wire.decode(self.sock.recv(wire.MAX_DATAGRAM, socket.MSG_DONTWAIT))
        except BlockingIOError:
            return None

    def close(self) -> None:
        if self.kind == "unix":
            self.unix.shutdown()
        else:
            self.bus.shutdown()


def peer(kind: str, port: int) -> None:
    """The ECU's end: answer each tick's OUT frames with BACK frames until STOP."""
    ends = Ends(kind, port)
    print("ready", flush=True)
    try:
        while ends.take(SENSOR_ID, OUT, timeout=60.0) != STOP:
            ends.send(COMMAND_ID, BACK)
    finally:
        ends.close()


def ping_pong(kind: str, ticks: int) -> float:
    """Seconds per tick of the ping-pong over `kind` (two processes)."""
    port = free_port()
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    child = subprocess.Popen([sys.executable, "-m", "bench.transport", "--peer", kind, str(port)], stdout=subprocess.PIPE,
                             text=True, env=env, cwd=ROOT)
    if child.stdout.readline().strip() != "ready":
        child.kill()
        raise RuntimeError(f"the {kind} peer did not start")
    ends = Ends(kind, port)
    try:
        for _ in range(20):  # warm-up
            ends.send(SENSOR_ID, OUT)
            ends.take(COMMAND_ID, BACK)
        t0 = time.perf_counter()
        for _ in range(ticks):
            ends.send(SENSOR_ID, OUT)
            ends.take(COMMAND_ID, BACK)
        per_tick = (time.perf_counter() - t0) / ticks
    finally:
        ends.send(STOP, 1)
        child.wait(10)
        ends.close()
    return per_tick


def floors(ticks: int) -> dict[str, float]:
    """Real-time factor of a 2 ms tick per transport, measured now."""
    return {kind: TICK_S / ping_pong(kind, ticks) for kind in KINDS}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.transport", description=__doc__.split("\n\n")[0])
    ap.add_argument("--ticks", type=int, default=2000)
    ap.add_argument("--peer", nargs=2, metavar=("KIND", "PORT"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.peer:
        peer(args.peer[0], int(args.peer[1]))
        return 0
    for kind, rtf in floors(args.ticks).items():
        print(f"{kind:12s} {rtf:6.1f}x real time ({1e6 * TICK_S / rtf:.0f} us a tick)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
