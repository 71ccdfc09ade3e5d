"""The box plots of a sweep, drawn by a helper process started with the sweep (this module, run as
a script by FigureHelper; one per hil-sweep run that draws figures).

Importing matplotlib costs about 0.3 s of CPU and drawing the six figures about as much again: in
hil-sweep's own process that is a quarter of a 1,000-row sweep of 5 s scenarios. The helper imports
matplotlib on the CPU that hil-sweep's start leaves idle, waits (no CPU) while the chunks run, and
draws once results.parquet is written, while hil-sweep writes summary.md. The figures are
report.box_plots' whatever the process (the same function, the same bytes: a test compares them).

The exchange: one JSON line on the helper's stdin ({"results", "out", "name", "laws", "roads"}),
one JSON line back ({"written": [paths]} or {"missing": "matplotlib"} when it is not installed).
An end of stdin without a request ends the helper (hil-sweep also kills a helper it never asked).
It ignores SIGINT (started with SIGINT ignored): a Ctrl-C in a terminal reaches the whole process
group, and it is hil-sweep that decides what is still drawn.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import signal
import subprocess
import sys
import threading
from pathlib import Path
from types import SimpleNamespace

PACKAGE_ROOT = Path(__file__).resolve().parents[2]  # the folder holding this mr_hil (a checkout or site-packages)
# `python -m` would put the working directory first on sys.path: run from another checkout, the
# helper would draw with that checkout's code. This runs the module without it.
HELPER = "import runpy, sys; sys.path.pop(0); runpy.run_module('mr_hil.sweep.figures', run_name='__main__')"


class FigureHelper:
    """The helper process as hil-sweep sees it: started at once, asked once, then closed."""

    def __init__(self):
        env = dict(os.environ, PYTHONPATH=os.pathsep.join(
            [str(PACKAGE_ROOT), *filter(None, [os.environ.get("PYTHONPATH")])]))  # this code, not another install's
        previous = _ignore_sigint()
        try:
            self.proc = subprocess.Popen([sys.executable, "-c", HELPER], stdin=subprocess.PIPE,
                                         stdout=subprocess.PIPE, env=env, text=True)
        finally:
            if previous is not None:
                signal.signal(signal.SIGINT, previous)
        self.asked = False

    def ask(self, sweep, results: Path, out_dir: Path) -> None:
        """Draw the figures of `results` (results.parquet, written) into out_dir; answered by figures()."""
        request = {"results": str(results), "out": str(out_dir), "name": sweep.name, "laws": list(sweep.laws),
                   "roads": list(sweep.roads)}
        self.asked = True
        try:
            self.proc.stdin.write(json.dumps(request) + "\n")
            self.proc.stdin.close()
        except OSError:  # a broken pipe: the helper is gone (figures() says so)
            pass

    def figures(self) -> list[Path] | None:
        """The figures drawn: their paths; None when matplotlib is not installed. RuntimeError when
        the helper gave no answer (it died)."""
        reply = self.proc.stdout.readline()
        if not reply:
            raise RuntimeError(f"the figures' helper process ended without drawing them (status {self.proc.wait()})")
        answer = json.loads(reply)
        return None if "missing" in answer else [Path(p) for p in answer["written"]]

    def close(self) -> None:
        """End the helper: asked, it has answered and ends by itself; never asked (a refused sweep
        file, a stop before any row), it has nothing to do: killed, not waited for."""
        if not self.asked:
            self.proc.kill()
        with contextlib.suppress(OSError):
            self.proc.stdin.close()
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:  # pragma: no cover - a helper stuck in a draw
            self.proc.kill()
            self.proc.wait()
        self.proc.stdout.close()


def _ignore_sigint():
    """SIGINT ignored while the helper starts (it inherits that), in the main thread only; the
    previous handler, to put back (None: not the main thread, nothing changed)."""
    if threading.current_thread() is not threading.main_thread():
        return None
    return signal.signal(signal.SIGINT, signal.SIG_IGN)


def _warm_up() -> None:
    """One small figure drawn to memory: the fonts, the Agg renderer and the PNG writer loaded
    before the request comes (0.05-0.1 s of the first figure otherwise)."""
    from matplotlib.figure import Figure  # lazy: as main's import

    fig = Figure(figsize=(2.0, 2.0))
    ax = fig.subplots()
    ax.boxplot([[0.9, 1.0, 1.1, 2.0]], tick_labels=["law"])
    ax.set_title("road", y=1.0)
    fig.suptitle("warm-up", fontsize=10)
    fig.savefig(io.BytesIO(), format="png", dpi=100)


def _draw_in_two(grid, table, out_dir: Path) -> list[Path]:
    """The figures drawn by this process and a fork of it side by side, half each (hil-sweep waits
    with nothing else to do: two CPUs draw them in half the time); all here if the fork fails."""
    from .report import MAIN_METRICS, box_plots  # lazy: as main's imports

    keys = list(MAIN_METRICS)
    first, second = keys[: len(keys) // 2], keys[len(keys) // 2 :]
    read, write = os.pipe()
    try:
        pid = os.fork()
    except OSError:  # no fork here (a process limit): one process draws them all
        os.close(read)
        os.close(write)
        return box_plots(grid, table, out_dir)
    if pid == 0:  # the fork: the second half, its paths back through the pipe
        os.close(read)
        code = 1
        try:
            paths = box_plots(grid, table, out_dir, second)
            os.write(write, json.dumps([str(p) for p in paths]).encode())
            code = 0
        finally:
            os._exit(code)
    os.close(write)
    written = box_plots(grid, table, out_dir, first)
    with os.fdopen(read, "rb") as pipe:
        theirs = pipe.read()
    _, status = os.waitpid(pid, 0)
    if status != 0 or not theirs:  # the fork failed: its half drawn here
        return written + box_plots(grid, table, out_dir, second)
    return written + [Path(p) for p in json.loads(theirs)]


def main() -> int:
    """The helper: import what drawing needs, then answer one request (see the module's docstring)."""
    try:
        import matplotlib.figure  # noqa: F401  # lazy: an optional extra; importing it early is the point of this process
    except ImportError:
        matplotlib_missing = True
    else:
        matplotlib_missing = False
        _warm_up()
    # lazy: numpy and pyarrow, loaded here before the request comes (hil-sweep imports this module for FigureHelper)
    from .store import read_table

    line = sys.stdin.readline()
    if not line:
        return 0
    request = json.loads(line)
    if matplotlib_missing:
        answer = {"missing": "matplotlib"}
    else:
        grid = SimpleNamespace(name=request["name"], laws=request["laws"], roads=request["roads"])
        written = _draw_in_two(grid, read_table(Path(request["results"])), Path(request["out"]))
        answer = {"written": [str(p) for p in written]}
    sys.stdout.write(json.dumps(answer) + "\n")
    sys.stdout.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())
