"""The life both bus processes share, from typed settings to an exit code (openpilot card.py style:
each process's body is its loop; opening, tuning and closing are written once).

Here: the settings of a node on the bench, SIGTERM as Ctrl-C, start-up objects out of the
collector, one verdict shape and one exit-code mapping. Light to import (the offline runs and the
tools use it too); opening the bench itself, which needs cantools and python-can, is
node.process.NodeProcess.
"""

from __future__ import annotations

import gc
import os
import signal
from dataclasses import dataclass

from mr_hil.canbus import BUS_LOAD_LIMIT
from mr_hil.canbus.bus import BusOptions

EXIT_CLEAN, EXIT_NO_PEER, EXIT_USAGE, EXIT_DEGRADED, EXIT_INVALID = 0, 1, 2, 3, 4


class SetupError(ValueError):
    """What stops a process before its run (a usage error, exit 2), in one line."""


def interrupt_on_sigterm():
    """SIGTERM from now on raises KeyboardInterrupt, as Ctrl-C does: one way to stop, one clean-up.
    Returns the previous handler (for signal.signal, to put it back)."""
    return signal.signal(signal.SIGTERM, _raise_interrupt)


def _raise_interrupt(signum, frame):
    raise KeyboardInterrupt


def say_unless(quiet: bool):
    """print, flushed (a script reads the lines as they come), or nothing with --quiet."""
    return (lambda *a: None) if quiet else (lambda *a: print(*a, flush=True))


def freeze_gc() -> None:
    """Start-up objects out of the collections: the loop allocates little, and scans nothing old."""
    gc.collect()
    gc.freeze()


@dataclass(frozen=True)
class NodeSettings:
    """One bus process's connection to the bench: contract, key, bus, log and how it runs."""

    node: str  # the contract's node name: "ECU" or "PLANT"
    bus: BusOptions
    dbc: str | None = None  # None: the shipped contract (its authenticated variant with a key)
    key_file: str | None = None
    can_log: str | None = None
    bus_load_limit_pct: float = 100 * BUS_LOAD_LIMIT
    rt_priority: int | None = None
    cpu: int | None = None


def steal_ms(stat: str = "/proc/stat") -> float | None:
    """The CPU time the hypervisor has taken from this machine's CPUs since boot, all CPUs, in ms
    (/proc/stat's steal column); None where the OS does not say. On a virtual machine a vCPU the
    host does not run runs nothing, whatever the loop's priority: a real-time run's verdict gives
    the steal during the run beside its late steps, so a user can tell the machine from the bench."""
    try:
        with open(stat, encoding="ascii") as f:
            return int(f.readline().split()[8]) * 1000.0 / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return None


def realtime_hint(steal: float | None) -> str:
    """What to try when a real-time run is degraded; names the hypervisor's share when it took any."""
    if steal:
        return (f"; the hypervisor took {steal:.0f} ms of this machine's CPU time during the run (steal), which no "
                "priority prevents: on a loaded or shared machine try --lockstep")
    return "; on a loaded machine try --lockstep"


SECOND_NODE_HINT = "; give each bench its own port (python -m mr_hil.cli.bus --free-port)"  # for BenchInvalid


def verdict(reasons: list[str], invalid: str | None = None, hint: str = "", interrupted: bool = False) -> dict:
    """The run judged: clean, degraded with the reasons, or invalid (stopped), the hint appended;
    the line says first when the run was interrupted before its end."""
    if invalid is not None:
        return {"clean": False, "invalid": True, "reasons": [invalid], "line": f"run INVALID, stopped: {invalid}{hint}"}
    line = "run clean" if not reasons else "run DEGRADED: " + "; ".join(reasons) + hint
    if interrupted:
        line = "run interrupted before the end of the road; " + line
    return {"clean": not reasons, "invalid": False, "reasons": reasons, "line": line}


def law_failed(ticks: int) -> str:
    """The reason a run whose law failed (raised, or gave NaN) is degraded: the same words offline,
    on the ECU and in the plant's verdict."""
    return f"the law failed on {ticks} ticks (fail-safe)"


def exit_code(judged: dict, interrupted: bool) -> int:
    """0 clean (or stopped by Ctrl-C / SIGTERM: a clean stop), 3 degraded, 4 invalid."""
    if judged["invalid"]:
        return EXIT_INVALID
    return EXIT_CLEAN if judged["clean"] or interrupted else EXIT_DEGRADED
