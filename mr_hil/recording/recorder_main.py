"""The recorder child's entry (see mr_hil.recording.recorder): idle CPU priority first, then the imports.

Linux's SCHED_IDLE: the child runs only on CPU time the loops leave and never preempts them,
not even when woken; elsewhere the lowest nice value. Set before numpy and rerun are imported,
so that even the child's start-up takes nothing from a running loop.
"""

import mmap
import os
import struct
import sys

FOREGROUND_AT = 8 * 6  # mr_hil.recording.recorder: the ring header's FOREGROUND field (int64)


def foreground_asked(ring_fd: int) -> bool:
    """Has the parent already asked for normal priority (its run is over, or it is offline)?"""
    with mmap.mmap(ring_fd, FOREGROUND_AT + 8, access=mmap.ACCESS_READ) as header:
        return struct.unpack_from("q", header, FOREGROUND_AT)[0] != 0


try:
    os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))  # (the Recorder may have spawned it so)
    if foreground_asked(int(sys.argv[1])):  # asked before we got here: the parent found no thread to raise
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    os.sched_setaffinity(0, range(os.cpu_count() or 1))  # not pinned to a loop's CPU (--cpu)
except (AttributeError, OSError):
    try:
        os.nice(19)
    except OSError:
        pass

from mr_hil.recording.recorder import child_main  # noqa: E402 - after the priority

child_main(int(sys.argv[1]), int(sys.argv[2]))
