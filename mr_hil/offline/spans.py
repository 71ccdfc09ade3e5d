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

from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace

from mr_hil.plant.simulate import RowFeed, RunResult, Stepper

from . import loop_kernel as lk

SPAN_STEPS = 16_000  # steps a call of the loop: about 4 ms of it, the readers' granularity
PAGE_FLOATS = 512  # float64s in a page of 4 KiB


def run_in_spans(run: Stepper, law_arguments: tuple) -> RunResult:
    """closed_loop over the Stepper's one scenario in spans, its fingerprint and metrics computed
    meanwhile on other threads; the RunResult knows them (RunResult.known). law_arguments: closed_loop's
    (ids, C, law_state, table, every, v0, quant, use_quant)."""
    ids, C, state, table, every, v0, quant, use_quant = law_arguments
    if run.batch != 1:
        raise ValueError(f"run_in_spans runs one scenario, not {run.batch}")
    n = run.n_steps
    reader = run.window(0, n + 1)  # views of the arrays the loop writes
    feed, paged = RowFeed(n + 1), RowFeed(n + 1)
    edges = [*range(0, n, SPAN_STEPS), n] if n else [0, 0]  # no steps: one span loads and stores the block
    w, iw, lw = lk.work_space()
    with ThreadPoolExecutor(3, thread_name_prefix="long-run") as pool:
        pager = pool.submit(_page_in, run, edges, paged)
        metrics = pool.submit(reader.metrics, 0, feed)
        sha = pool.submit(reader.fingerprint, 0, feed)
        try:
            for k0, k1 in zip(edges[:-1], edges[1:]):
                paged.wait(k1)
                lk.closed_loop_span(run.S, run.table, ids, C, state, table, every, k0, k1, n, run.dt_s, v0, quant,
                                    use_quant, 0, 1, run.states, run.volts, run.road_z, run.substeps, w, iw, lw)
                feed.publish(k1 if k1 < n else n + 1)  # the last voltage row comes with the last span
        except BaseException:
            feed.fail()  # the readers stop waiting
            raise
        finally:
            paged.fail()  # (a no-op once it is done)
        pager.result()
        known = {"metrics": metrics.result(), "fingerprint": sha.result()}
    run.completed = n
    return replace(run.window(0, n + 1, substeps=int(run.substeps.sum())), known=known)


def _page_in(run: Stepper, edges: list[int], paged: RowFeed) -> None:
    """Span by span ahead of the loop, a write of zero (what the rows hold: np.zeros) to every page of
    the rows the span will write: a fresh page costs its fault (the kernel zeroes it, 2 MB with huge
    pages, more when it must compact memory for one) here, on the other core, not in the loop."""
    for k0, k1 in zip(edges[:-1], edges[1:]):
        last = k1 + 1 if k1 == run.n_steps else k1  # the voltage row k1 is the next span's but at the end
        for rows, lo, hi in ((run.states, k0 + 1, k1 + 1), (run.road_z, k0 + 1, k1 + 1), (run.volts, k0, last)):
            cols = rows.shape[2]
            rows.reshape(-1)[lo * cols : hi * cols : PAGE_FLOATS] = 0.0
        paged.publish(k1)
