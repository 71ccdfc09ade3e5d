"""Progress of long work on stderr: a bar on a terminal, plain lines when piped.

    progress = Progress(total=1024, what="scenarios")
    progress.advance(32, "bump1 pid")      # as work completes
    progress.finish("done")

On a terminal the bar redraws in place (at most 10 times a second); into a pipe or a file it
writes one plain line every `every_s` seconds and at the end, so logs stay readable. `quiet`
prints nothing.
"""

from __future__ import annotations

import sys
import time


class Progress:
    def __init__(self, total: float, what: str = "steps", *, stream=None, quiet: bool = False, every_s: float = 5.0,
                 clock=time.monotonic):
        self.total, self.what = total, what
        self.stream = stream or sys.stderr
        self.quiet, self.every_s, self.clock = quiet, every_s, clock
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.done = 0.0
        self.started = clock()
        self._shown = -1e9
        self.note = ""

    def advance(self, n: float = 1, note: str = "") -> None:
        self.done += n
        self.note = note or self.note
        now = self.clock()
        if now - self._shown >= (0.1 if self.tty else self.every_s):
            self._show(now)

    def message(self, note: str) -> None:
        """A new phase of the work (shown at once)."""
        self.note = note
        self._show(self.clock(), force_line=True)

    def finish(self, note: str = "") -> None:
        self.note = note or self.note
        self._show(self.clock(), final=True)

    def line(self, now: float) -> str:
        elapsed = now - self.started
        rate = self.done / elapsed if elapsed > 0 else 0.0
        left = (self.total - self.done) / rate if rate > 0 and self.total else None
        share = min(1.0, self.done / self.total) if self.total else 1.0
        eta = f", {left:.0f} s left" if left is not None and self.done < self.total else ""
        count = f"{self.done:g}/{self.total:g} {self.what}"
        text = f"{count} ({100 * share:.0f} %), {rate:.3g}/s, {elapsed:.1f} s{eta}"
        return text + (f"  {self.note}" if self.note else "")

    def _show(self, now: float, final: bool = False, force_line: bool = False) -> None:
        if self.quiet:
            return
        self._shown = now
        text = self.line(now)
        if self.tty:
            share = min(1.0, self.done / self.total) if self.total else 1.0
            bar = "#" * int(30 * share) + "." * (30 - int(30 * share))
            self.stream.write(f"\r[{bar}] {text}"[:160].ljust(100) + ("\n" if final or force_line else ""))
        else:
            self.stream.write(text + "\n")
        self.stream.flush()
