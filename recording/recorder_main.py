"""The recorder child's entry (see recording.recorder): idle CPU priority first, then the imports.

Linux's SCHED_IDLE: the child runs only on CPU time the loops leave and never preempts them,
not even when woken; elsewhere the lowest nice value. Set before numpy and rerun are imported,
so that even the child's start-up takes nothing from a running loop.
"""

import os
import sys

try:
    os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))  # already so when spawned by the Recorder
    os.sched_setaffinity(0, range(os.cpu_count() or 1))  # not pinned to a loop's CPU (--cpu)
except (AttributeError, OSError):
    try:
        os.nice(19)
    except OSError:
        pass

from recording.recorder import child_main  # noqa: E402 - after the priority

child_main(int(sys.argv[1]), int(sys.argv[2]))
