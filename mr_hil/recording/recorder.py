"""The recording runs in a child process, so the loop being watched pays only a row copy.

The loop's thread writes rows of numbers into a ring in shared memory and, every few rows,
wakes the child with a one-byte write on a non-blocking pipe (a full pipe is skipped: the
next wake-up covers it). The child (`python -m recording.recorder_main`, at idle CPU priority)
imports rerun, turns the rows into columns and sends them (mr_hil.recording.scene). So neither
rerun's conversions nor its network (a viewer that is absent, slow or gone; rerun's own
5 s connection attempts) can take time from the loop or hold up the end of a run: closing
gives the child a bounded time to deliver, then ends it with one warning.

A full ring (the child more than RING_ROWS rows behind) drops the new rows and counts them,
unless the writer asked to wait (offline runs, where nobody keeps time). The loop writes a row,
then the count of rows written; the child reads the count, then the rows (and the wake-up, a
system call, orders the two on any CPU).
"""

from __future__ import annotations

import atexit
import faulthandler
import mmap
import os
import pickle
import select
import signal
import struct
import sys
import tempfile
import time

import numpy as np

RING_ROWS = 1 << 15  # 32 s at 1 kHz
WAKE_ROWS = 10  # wake the child every this many rows (a chunk is FLUSH_S of data anyway)
POLL_S = 0.1  # the child looks at the ring at least this often
FLUSH_S = 0.25  # simulated seconds of rows per chunk the child sends
HEADER = 8  # int64 fields: rows written, rows consumed, setup bytes, width, capacity, rows dropped,
WRITTEN, CONSUMED, SETUP, WIDTH, CAPACITY, DROPPED, FOREGROUND = range(7)  # normal priority asked, spare
_Q = struct.Struct("q")
DELIVER_S = 0.5  # at the end, a viewer gets this long to take the rest of a recording
CLOSE_S = 3.0  # the child gets this long to finish before it is ended (it bounds its viewers itself) ...
CLOSE_FILE_S = 10.0  # ... or this long with a file to finish (a file is local work: it always ends)
HURRY_S = 0.6  # ... or, after Ctrl-C / SIGTERM, this long before it is left to finish in the background
TERM_S = 0.25  # when late: SIGTERM gives it this long to send what it has and close its file, then SIGKILL
LAST_S = 15.0  # once its data have ended, the child ends itself after this long, whatever it is doing


def _shared_file(size: int) -> int:
    if hasattr(os, "memfd_create"):
        fd = os.memfd_create("rerun-recorder")  # anonymous memory, freed when both ends close it
    else:  # pragma: no cover - not Linux
        f = tempfile.TemporaryFile()
        fd = os.dup(f.fileno())
        f.close()
    os.ftruncate(fd, size)
    return fd


class _Child:
    """The recorder process, started at idle CPU priority before it runs an instruction of its own
    (posix_spawn with Linux's SCHED_IDLE: not even its start-up competes with a loop, and it does
    not inherit a loop's SCHED_FIFO), given the ring and the wake-up pipe; Popen's poll/wait/kill."""

    def __init__(self, ring_fd: int, wake_fd: int, env: dict, stdout: bool):
        ring_to, wake_to = max(ring_fd, wake_fd) + 1, max(ring_fd, wake_fd) + 2  # inherited: not close-on-exec
        argv = [sys.executable, "-m", "mr_hil.recording.recorder_main", str(ring_to), str(wake_to)]
        actions = [(os.POSIX_SPAWN_OPEN, 0, os.devnull, os.O_RDONLY, 0),
                   (os.POSIX_SPAWN_DUP2, ring_fd, ring_to), (os.POSIX_SPAWN_DUP2, wake_fd, wake_to)]
        if not stdout:  # stdout is the recording with --stdout; else nothing of the child's goes there
            actions.append((os.POSIX_SPAWN_OPEN, 1, os.devnull, os.O_WRONLY, 0))
        try:
            self.pid = os.posix_spawn(sys.executable, argv, env, file_actions=actions,
                                      scheduler=(os.SCHED_IDLE, os.sched_param(0)))
        except (AttributeError, OSError):  # no SCHED_IDLE here: the child lowers its priority itself
            self.pid = os.posix_spawn(sys.executable, argv, env, file_actions=actions)
        self.returncode: int | None = None

    def poll(self, options: int = os.WNOHANG) -> int | None:
        if self.returncode is None:
            pid, status = os.waitpid(self.pid, options)
            if pid:
                self.returncode = os.waitstatus_to_exitcode(status)
        return self.returncode

    def wait(self) -> int:
        return self.poll(0)

    def kill(self, sig: int = signal.SIGKILL) -> None:
        if self.poll() is None:
            os.kill(self.pid, sig)


class Recorder:
    """The loop's end: a ring of rows shared with a recorder child that owns the rerun stream."""

    def __init__(self, setup: dict, width: int, *, wait_when_full: bool = False, prefault: bool = True):
        _reap()
        capacity = RING_ROWS
        payload = pickle.dumps(setup, protocol=pickle.HIGHEST_PROTOCOL)
        setup_bytes = -(-len(payload) // 8) * 8
        self.fd = _shared_file(8 * (HEADER + capacity * width) + setup_bytes)
        self.mem = mmap.mmap(self.fd, 0)
        self.header = np.ndarray((HEADER,), dtype=np.int64, buffer=self.mem)
        self.header[:] = (0, 0, len(payload), width, capacity, 0, 0, 0)
        self.mem[8 * HEADER : 8 * HEADER + len(payload)] = payload
        self.data_offset, self.row_bytes = 8 * HEADER + setup_bytes, 8 * width
        self.rows = np.ndarray((capacity, width), dtype=np.float64, buffer=self.mem, offset=self.data_offset)
        self._pack_row = struct.Struct(f"{width}d").pack_into
        if prefault:  # touch every page now (2 ms for 3 MB), so that no write from the loop waits for the kernel;
            self.rows.fill(0.0)  # a recorder opened inside a loop pays the faults as it goes, 2 us a page instead
        self.capacity, self.width, self.wait_when_full = capacity, width, wait_when_full
        self.written = self.woken = 0
        self.sinks = setup["sinks"]
        wake_r, self.wake_w = os.pipe()
        os.set_blocking(self.wake_w, False)
        env = dict(os.environ)
        env.setdefault("CI", "true")  # rerun honours CI: the bench's own rerun processes send no usage data
        self.proc = _Child(self.fd, wake_r, env, stdout=bool(self.sinks.get("stdout")))
        if wait_when_full:  # no loop keeps time here (offline): the writer waits for the child, so it must run
            self.foreground()
        os.close(wake_r)
        self.closed = False

    def foreground(self) -> None:
        """The child at normal priority from now on: asked in the ring (a child that has not yet made
        itself idle reads it after doing so) and set on each of its threads."""
        self.header[FOREGROUND] = 1
        to_normal_scheduling(self.proc.pid)

    # -- the loop's side: cheap, never blocks (unless asked to wait when full) -------------------
    def put_row(self, *values: float) -> None:
        """One row from width floats: the per-tick path, one struct pack into the shared memory."""
        if self.written - _Q.unpack_from(self.mem, 8 * CONSUMED)[0] >= self.capacity:
            self._drop(1)
            return
        self._pack_row(self.mem, self.data_offset + (self.written % self.capacity) * self.row_bytes, *values)
        self.commit(1)

    def commit(self, n: int = 1) -> None:
        self.written += n
        _Q.pack_into(self.mem, 8 * WRITTEN, self.written)
        if self.written - self.woken >= WAKE_ROWS:
            self._wake()

    def _drop(self, n: int) -> None:
        _Q.pack_into(self.mem, 8 * DROPPED, _Q.unpack_from(self.mem, 8 * DROPPED)[0] + n)

    def put(self, rows: np.ndarray) -> None:
        """Copy rows (n, width) into the ring."""
        start = 0
        while start < len(rows):
            free = self.capacity - (self.written - int(self.header[CONSUMED]))
            if free <= 0:
                if not self.wait_when_full:
                    self._drop(len(rows) - start)
                    return
                if self.proc.poll() is not None:
                    return  # the child is gone; its exit said why
                self._wake()
                time.sleep(0.005)
                continue
            n = min(free, len(rows) - start)
            at = self.written % self.capacity  # two slice copies: no index arrays on the loop's thread
            first = min(n, self.capacity - at)
            self.rows[at : at + first] = rows[start : start + first]
            self.rows[: n - first] = rows[start + first : start + n]
            start += n
            self.commit(n)

    def _wake(self) -> None:
        self.woken = self.written
        try:
            os.write(self.wake_w, b"\0")
        except OSError:  # BlockingIOError: the child has wake-ups pending already; else it is gone
            pass

    @property
    def dropped(self) -> int:
        return int(self.header[DROPPED]) if self.header is not None else self._dropped

    # -- the end: bounded ------------------------------------------------------------------------
    def close(self, hurry: bool = False, wait: bool = True) -> None:
        """Let the child send the rest and deliver; end it if it takes longer than it may
        (hurry: the run was interrupted and the process is to end now). wait=False returns at
        once (a long-running ECU between two runs): the child finishes on its own, and the
        process waits for it, bounded as here, when it exits."""
        if self.closed:
            return
        self.closed = True
        os.close(self.wake_w)  # end of data
        if not wait:
            if not _finishing:
                atexit.register(_reap, everyone=True)
            _finishing.append(self)
            return
        self._finish(hurry)

    def _finish(self, hurry: bool) -> None:
        limit = HURRY_S if hurry else CLOSE_FILE_S if self.sinks.get("save") else CLOSE_S
        self.foreground()  # the loop is over: on a busy machine an idle-priority child would get no CPU
        try:
            self._wait(limit)
            if self.proc.poll() is None and not hurry:  # late: it sends what it has, closes its file, briefly
                self.proc.kill(signal.SIGTERM)
                self._wait(TERM_S)
        except KeyboardInterrupt:  # Ctrl-C or SIGTERM while closing: stop waiting now
            hurry = True
        if self.proc.poll() is None and hurry:
            # the process is to end now: the child finishes on its own (its data are all in the ring;
            # it ends itself within LAST_S, and a SIGTERM to the process group ends it at once)
            print(f"rerun: {self.sinks.get('save') or 'the recording'} is finished in the background",
                  file=sys.stderr, flush=True)
            self._release()
            return
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        if self.proc.returncode != 0:  # one line, which covers rows dropped too
            where = " and ".join(x for x in (self.sinks.get("save"), self.sinks.get("url")) if x) or "the recording"
            print(f"rerun: the recorder did not finish within {limit + TERM_S:g} s and was stopped; {where} may be "
                  "incomplete", file=sys.stderr, flush=True)
        elif self.dropped:
            print(f"rerun: {self.dropped} samples were not recorded (the recorder fell behind)",
                  file=sys.stderr, flush=True)
        self._release()

    def _release(self) -> None:
        self._dropped = self.dropped
        self.header = self.rows = None
        self.mem.close()
        os.close(self.fd)

    def _wait(self, limit_s: float) -> None:
        end = time.monotonic() + limit_s
        while self.proc.poll() is None and time.monotonic() < end:
            time.sleep(0.01)


_finishing: list[Recorder] = []  # closed without waiting, not yet known to have ended


def _reap(everyone: bool = False) -> None:
    """Release the recorders closed without waiting whose children have ended (at the process's exit:
    every one, each bounded as in close)."""
    for rec in [r for r in _finishing if everyone or r.proc.poll() is not None]:
        rec._finish(hurry=False)  # returns at once where the child has ended
        _finishing.remove(rec)


# ---- the child ------------------------------------------------------------------------------------
class _Hurry(Exception):
    """SIGTERM to the recorder: send what there is, deliver briefly, end."""


_hurried = False


def _on_sigterm(signum, frame):
    global _hurried
    _last_call()
    to_normal_scheduling(0)  # the loops are done: normal scheduling for the end
    if not _hurried:  # once: a second SIGTERM must not interrupt the short delivery
        _hurried = True
        raise _Hurry


def _last_call() -> None:
    """End this process LAST_S from now, even from inside a native call that holds the GIL
    (faulthandler's watchdog is a C thread; its traceback goes nowhere)."""
    faulthandler.dump_traceback_later(LAST_S, exit=True, file=open(os.devnull, "w"))  # noqa: SIM115


def _chunks(rows: np.ndarray, span_s: float):
    """Rows in pieces of span_s simulated seconds (a whole offline run arrives at once)."""
    t = rows[:, 0]
    edges = np.flatnonzero(np.diff(np.floor((t - t[0]) / span_s)) != 0) + 1
    return np.split(rows, edges)


class _Reader:
    """The child's end of the ring."""

    def __init__(self, fd: int):
        self.mem = mmap.mmap(fd, 0)
        self.header = np.ndarray((HEADER,), dtype=np.int64, buffer=self.mem)
        n_setup, width, self.capacity = (int(self.header[i]) for i in (SETUP, WIDTH, CAPACITY))
        self.setup = pickle.loads(self.mem[8 * HEADER : 8 * HEADER + n_setup])
        self.ring = np.ndarray((self.capacity, width), dtype=np.float64, buffer=self.mem,
                               offset=8 * HEADER + -(-n_setup // 8) * 8)
        self.consumed = 0

    def take(self) -> list[np.ndarray]:
        """[the rows written since the last take (a copy)], or [] if none."""
        written = int(self.header[WRITTEN])
        if written <= self.consumed:
            return []
        rows = self.ring.take(np.arange(self.consumed, written), axis=0, mode="wrap")
        self.consumed = written
        self.header[CONSUMED] = written
        return [rows]


def to_normal_scheduling(pid: int) -> None:
    """Normal scheduling for every thread of process `pid` (0: this one), where the OS allows. A
    policy belongs to a thread, and rerun's threads inherited SCHED_IDLE when they were made: on a
    busy machine they would get next to no CPU and the file would not be finished in time."""
    try:
        tasks = [int(t) for t in os.listdir(f"/proc/{pid or os.getpid()}/task")]
    except OSError:
        tasks = [pid]
    for tid in tasks:
        try:
            os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
        except (AttributeError, OSError):
            pass


def child_main(fd: int, wake_r: int) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the whole group; the parent decides
    signal.signal(signal.SIGTERM, _on_sigterm)
    reader = _Reader(fd)
    out, pending, delivered = None, [], False

    def send(rows_list) -> None:
        if not rows_list:
            return
        for chunk in _chunks(np.concatenate(rows_list), FLUSH_S):
            out.send(chunk, dropped=int(reader.header[DROPPED]))

    try:
        try:
            from mr_hil.recording import sink  # lazy: rerun (0.4 s) loads in the recorder child only

            out = sink.Out(reader.setup)
            eof = False
            while not eof:
                ready, _, _ = select.select([wake_r], [], [], POLL_S)
                if ready and not os.read(wake_r, 4096):
                    eof = True  # the parent closed its end (or is gone): the rest is in the ring
                    _last_call()
                    to_normal_scheduling(0)
                pending += reader.take()
                if pending and (eof or pending[-1][-1, 0] - pending[0][0, 0] >= FLUSH_S):
                    send(pending)
                    pending = []
            delivered = out.finish(DELIVER_S)
        except _Hurry:
            if out is not None:
                send(pending + reader.take())
                delivered = out.finish(0.1, warn=False)  # late: the parent says so, once
    except Exception as exc:  # noqa: BLE001 - one clear line; the run itself goes on without its recording
        print(f"rerun: recording failed: {type(exc).__name__}: {exc}", file=sys.stderr, flush=True)
    sys.stderr.flush()
    os._exit(0 if delivered or not _hurried else 1)  # os._exit: skip rerun's exit-time waits (5 s more for
    # a viewer that never answered)


