"""One scenario's closed loop in spans, its states hash and metrics taken on other threads meanwhile.

A long run's summary needs the hash of every state and the metrics, both passes over the whole
run after the loop (docs/guide/long-runs.md). Here the compiled loop runs SPAN_STEPS steps a call
(loop_kernel.closed_loop_span: closed_loop's numbers, the block kept between calls) and says after
each call how far it is (simulate.RowFeed); the metrics and the hash read the rows that are final,
on other threads (the kernels and hashlib release the GIL), so on two cores most of their work is
done when the loop ends. Only the hash of qd, z and the voltages is left then: the hash is of the
columns one after the other (t, q, qd, z, voltages), so it cannot take qd's rows before q's last.
Their values do not depend on the threads' timing: each reads the same rows in the same order.
"""

from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace

from mr_hil.plant.simulate import RowFeed, RunResult, Stepper

from . import loop_kernel as lk

SPAN_STEPS = 16_000  # steps a call of the loop: about 4 ms of it, the readers' granularity
PAGE_FLOATS = 512  # float64s in a page of 4 KiB
PIECES = 4  # the pager pages a span in quarters, the loop waits for one at most


def run_in_spans(run: Stepper, law_arguments: tuple) -> RunResult:
    """closed_loop over the Stepper's one scenario in spans, its fingerprint and metrics computed
    meanwhile on other threads; the RunResult knows them (RunResult.known). law_arguments: closed_loop's
    (ids, C, law_state, table, every, v0, quant, use_quant)."""
    ids, C, state, table, every, v0, quant, use_quant = law_arguments
    if run.batch != 1:
        raise ValueError(f"run_in_spans runs one scenario, not {run.batch}")
    n = run.n_steps
    reader = run.window(0, n + 1)  # views of the arrays the loop writes
    feed = RowFeed(n + 1)
    edges = [*range(0, n, SPAN_STEPS), n] if n else [0, 0]  # no steps: one span loads and stores the block
    pages = Pager(run, edges)
    w, iw, lw = lk.work_space()
    with ThreadPoolExecutor(3, thread_name_prefix="long-run") as pool:
        pager = pool.submit(pages.work)
        metrics = pool.submit(reader.metrics, 0, feed)
        sha = pool.submit(reader.fingerprint, 0, feed)
        try:
            for span, (k0, k1) in enumerate(zip(edges[:-1], edges[1:])):
                pages.take(span)
                lk.closed_loop_span(run.S, run.table, ids, C, state, table, every, k0, k1, n, run.dt_s, v0, quant,
                                    use_quant, 0, 1, run.states, run.volts, run.road_z, run.substeps, w, iw, lw)
                feed.publish(k1 if k1 < n else n + 1)  # the last voltage row comes with the last span
        except BaseException:
            feed.fail()  # the readers stop waiting
            raise
        finally:
            pages.take(len(edges))  # the pager stops
        pager.result()
        known = {"metrics": metrics.result(), "fingerprint": sha.result()}
    run.completed = n
    return replace(run.window(0, n + 1, substeps=int(run.substeps.sum())), known=known)


class Pager:
    """Pages the spans' rows in ahead of the loop, on another thread: a write of zero to every page of a
    span's rows (the loop writes every row after it, whether the memory is new or a recycled buffer).
    A fresh page costs a fault the first time it is written (the kernel zeroes it, 2 MB with huge
    pages; on this project's virtual machine a page the host has not backed yet costs several times
    that): here, not in the loop. The loop takes each span before it runs it; a span the pager has not
    reached, the pager skips; one it is paging in, it stops at the next quarter (the loop writes the
    rest, paying their faults) and goes on after it. So the two never write the same rows at once, and
    the loop waits for at most a quarter of a span's pages."""

    def __init__(self, run: Stepper, edges: list[int]):
        self.run, self.edges = run, edges
        self.next, self.busy, self.taken = 0, -1, -1  # the first span left; the one being paged; the loop's
        self._cond = threading.Condition()

    def take(self, span: int) -> None:
        """The loop's: span is the loop's from now on (and every span before it)."""
        with self._cond:
            self.taken, self.next = span, max(self.next, span + 1)
            self._cond.wait_for(lambda: self.busy != span)

    def work(self) -> None:
        """The pager thread: the spans in order, but those the loop has taken."""
        try:
            while (span := self._claim()) >= 0:
                k0, k1 = self.edges[span : span + 2]
                for q in range(PIECES):
                    if self.taken >= span:  # the loop wants it: it writes the rest
                        break
                    self._page(k0 + (k1 - k0) * q // PIECES, k0 + (k1 - k0) * (q + 1) // PIECES, k1)
        finally:  # also on an error (raised by pager.result() after the loop): the loop never waits for it
            with self._cond:
                self.busy, self.next = -1, len(self.edges)
                self._cond.notify_all()

    def _claim(self) -> int:
        """The next span to page in (the one before is done), -1 when there is none."""
        with self._cond:
            self.busy = -1
            self._cond.notify_all()
            if self.next >= len(self.edges) - 1:
                return -1
            self.busy = self.next
            self.next += 1
            return self.busy

    def _page(self, r0: int, r1: int, k1: int) -> None:
        """Rows r0..r1 of the span ending at k1 (states and road heights r0+1..r1, voltages r0..r1-1, and
        at the end of the run the last voltage row too)."""
        run = self.run
        last = r1 + 1 if r1 == k1 == run.n_steps else r1
        for rows, lo, hi in ((run.states, r0 + 1, r1 + 1), (run.road_z, r0 + 1, r1 + 1), (run.volts, r0, last)):
            cols = rows.shape[2]
            rows.reshape(-1)[lo * cols : hi * cols : PAGE_FLOATS] = 0.0
