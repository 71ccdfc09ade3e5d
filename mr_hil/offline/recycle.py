"""The memory of a batch's results, kept for the next batch once nobody holds the last one's.

A batch of 256 scenarios of 5 s records 266 MB of states, voltages and road heights. Fresh from
the system, that memory costs its page faults and the kernel's zeroing on the compiled loop's
first touch: a quarter of the batch's time here (docs/guide/batch.md). A caller that runs batch
after batch (a sweep's chunks, a tuning loop, the bench's repeats) and lets each result go gets
the same memory back instead: every element is written again by the loop, so nothing of the old
run can show through.

A buffer is free when only this module holds it: the arrays a RunResult gives out are views
whose base is the buffer, so a result (or any view of it) still alive keeps it in use. At most
KEEP buffers are kept; `release()` lets them go.
"""

from __future__ import annotations

import sys
import threading

import numpy as np

from mr_hil.plant.simulate import Stepper

KEEP = 2  # two threads of a sweep each running its chunks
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


def record_into_kept(run: Stepper) -> None:
    """Give a new Stepper's records (states, voltages, road heights: untouched zeros so far) memory
    kept from an earlier batch, their first samples copied over (the initial state, the road at t_0).

    For the compiled loop only: it writes every sample of the three arrays but the initial state."""
    parts = (run.states, run.volts, run.road_z)
    buf = _take(sum(a.size for a in parts))
    start, carved = 0, []
    for a in parts:
        view = buf[start : start + a.size].reshape(a.shape)
        view[:, 0] = a[:, 0]
        carved.append(view)
        start += a.size
    run.states, run.volts, run.road_z = carved
    _keep(buf)


def release() -> None:
    """Let the kept buffers go (a result still alive keeps its own)."""
    with _LOCK:
        _KEPT.clear()
