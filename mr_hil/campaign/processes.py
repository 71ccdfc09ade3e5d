"""The bench's processes started by a tool (hil-test): each in a process group of its own, its
output in a log file, and every one of them stopped when the tool is done, however it ends.

Stopping is SIGTERM to the whole group (the plant and the controller then write their files and
exit 0), SIGKILL for whatever is left after a grace period; the group, not the pid, so a child's
own children (a rerun recorder) go too.
"""

from __future__ import annotations

import os
import signal
import subprocess
from pathlib import Path

STOP_GRACE_S = 5.0


class Child:
    """One process: started at once, its stdout and stderr in `log`."""

    def __init__(self, argv: list[str], log: Path, env: dict | None = None):
        self.log = Path(log)
        with open(self.log, "w", encoding="utf-8") as fh:  # the child keeps its own copy of the descriptor
            self.popen = subprocess.Popen(argv, stdout=fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                          env=env, start_new_session=True)

    def wait(self, timeout_s: float | None = None) -> int | None:
        """The exit status, or None if it is still running after timeout_s."""
        try:
            return self.popen.wait(timeout_s)
        except subprocess.TimeoutExpired:
            return None

    def stop(self) -> None:
        """SIGTERM to its group, SIGKILL after STOP_GRACE_S; also ends what it left behind in its group."""
        if self.popen.poll() is None:
            self._signal_group(signal.SIGTERM)
            if self.wait(STOP_GRACE_S) is None:
                self._signal_group(signal.SIGKILL)
                self.popen.wait()
        self._signal_group(signal.SIGKILL)  # the leader is gone; anything left in its group goes too

    def _signal_group(self, sig: int) -> None:
        try:
            os.killpg(self.popen.pid, sig)
        except (ProcessLookupError, PermissionError):
            pass


class Children:
    """The processes of a tool; stop_all() stops every one."""

    def __init__(self, env: dict | None = None):
        self.env = env
        self.running: list[Child] = []

    def start(self, argv: list[str], log: Path) -> Child:
        self.running.append(Child(argv, log, self.env))
        return self.running[-1]

    def stop_all(self) -> None:
        for child in self.running:  # SIGTERM to all first: they wind down in parallel
            if child.popen.poll() is None:
                child._signal_group(signal.SIGTERM)
        while self.running:
            self.running.pop().stop()


def log_tail(log: Path) -> str:
    """The last line of a log (the reason a process ended, usually), and where the rest is."""
    try:
        text = Path(log).read_text(encoding="utf-8", errors="replace")
    except OSError:
        return f"(no log at {log})"
    last = [line.strip() for line in text.splitlines() if line.strip()][-1:]
    return f"{last[0] if last else 'no output'} (log: {log})"
