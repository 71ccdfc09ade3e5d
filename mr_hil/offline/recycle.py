"""The memory of a batch's road table and results, kept for the next batch once nobody holds them.

A batch of 256 scenarios of 5 s records 266 MB of states, voltages and road heights, and builds a
45 MB table of its roads. Fresh from the system, that memory costs its page faults and the
kernel's zeroing at the first touch: a fifth of the batch's time here (docs/guide/batch.md). A
caller that runs batch after batch (a sweep's chunks, a tuning loop, the bench's repeats) and
lets each result go gets the same memory back instead. Its old contents do not matter: the
Stepper fills the table and sets the initial state, and the compiled loop writes all the
other samples before the result is returned.

A buffer is free when only this module holds it: the arrays a RunResult gives out are views
whose base is the buffer, so a result (or any view of it) still alive keeps it in use. At most
KEEP buffers are kept; `release()` lets them go.
"""

from __future__ import annotations

import sys
import threading

import numpy as np

KEEP = 4  # a road table and the records, for each of two threads of a sweep running its chunks
_LOCK = threading.Lock()
_KEPT: list[np.ndarray] = []  # flat float64 buffers, most recently kept last


def _free(k: int) -> bool:
    """Nobody but _KEPT holds its buffer k (the list's reference and the call's own)."""
    return sys.getrefcount(_KEPT[k]) <= 2


def _take(size: int) -> np.ndarray:
    """A free kept buffer of at least `size` elements (taken out of _KEPT), or a new one."""
    with _LOCK:
        for k in range(len(_KEPT)):
            if size <= _KEPT[k].size <= 2 * size and _free(k):  # a small run does not pin a large buffer
                return _KEPT.pop(k)
    return np.empty(size)


def _keep(buf: np.ndarray) -> None:
    """Keep buf (in use now) for a later batch; beyond KEEP buffers the oldest free one goes."""
    with _LOCK:
        _KEPT.append(buf)
        if len(_KEPT) > KEEP:
            free = [k for k in range(len(_KEPT)) if _free(k)]
            _KEPT.pop(free[0] if free else 0)  # a buffer in use is then its result's alone, freed with it


def memory(n: int) -> np.ndarray:
    """n float64 elements whatever they hold (a Stepper's `memory`): a kept buffer nobody holds, or
    a new one; kept in turn for a later batch."""
    buf = _take(n)
    _keep(buf)
    return buf[:n]


def release() -> None:
    """Let the kept buffers go (a result still alive keeps its own)."""
    with _LOCK:
        _KEPT.clear()
