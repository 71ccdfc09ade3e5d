"""The long run's loop in spans, its hash and metrics taken on other threads while it runs
(mr_hil/offline/spans.py): the same numbers as the whole loop and the passes after it, whatever
the threads' timing."""

import threading

import numpy as np
import pytest

from mr_hil.controller.config import load_calibration
from mr_hil.dbc.contract import Contract
from mr_hil.offline import loop_kernel, spans
from mr_hil.offline.closed_loop import run_law, run_law_analysed
from mr_hil.plant import simulate
from mr_hil.plant.params import load_parameters
from mr_hil.plant.roads import make_road
from mr_hil.plant.simulate import RowFeed

CAL = load_calibration()


@pytest.fixture(scope="module")
def params():
    return load_parameters()


def same_run(a, b, law_a, law_b):
    for x, y in ((a.states, b.states), (a.volts, b.volts), (a.road_z, b.road_z), (law_a.state, law_b.state)):
        assert np.array_equal(x, y)
    assert a.substeps == b.substeps and a.samples == b.samples and not b.interrupted


@pytest.mark.parametrize("law, rate_hz, duration_s, span, quantize", [
    ("fuzzy", 500.0, 7.3215, 1000, False),  # spans that end between law updates and a short last span
    ("skyhook", 200.0, 3.0, 777, True),  # odd spans, every 5 steps, through the DBC's quantization
    ("pid", 500.0, 0.0003, 1000, False),  # no step at all: one empty span
    ("fuzzy", 500.0, 2.0, 16_000, False),  # one span, the default size
])
def test_spans_give_the_whole_loops_numbers_hash_and_metrics(params, monkeypatch, law, rate_hz, duration_s, span,
                                                            quantize):
    monkeypatch.setattr(spans, "SPAN_STEPS", span)
    monkeypatch.setattr(simulate, "COPIER_FROM", 1)  # the hash's copier thread, also for short runs
    road = make_road("iso8608-D", speed_kmh=params.speed_kmh, duration_s=duration_s, seed=4)
    contract = Contract() if quantize else None
    whole, law_w = run_law(params, road, law, CAL, rate_hz=rate_hz, duration_s=duration_s, contract=contract)
    split, law_s = run_law_analysed(params, road, law, CAL, rate_hz=rate_hz, duration_s=duration_s, contract=contract)
    same_run(whole, split, law_w, law_s)
    assert set(split.known) == {"fingerprint", "metrics"}  # taken while the loop ran
    assert split.fingerprint() == whole.fingerprint() and split.metrics() == whole.metrics()
    split.known.clear()  # and computed again after it: the same
    assert split.fingerprint() == whole.fingerprint() and split.metrics() == whole.metrics()


def test_readers_that_follow_a_slow_loop_get_the_same_values(params, monkeypatch):
    """The rows published a few at a time, in steps that are not the readers' chunks."""
    monkeypatch.setattr(simulate, "COPIER_FROM", 1)
    road = make_road("iso8608-C", speed_kmh=params.speed_kmh, duration_s=40.0, seed=2)
    run, _ = run_law(params, road, "fuzzy", CAL, duration_s=40.0)
    expected = run.fingerprint(), run.metrics()
    feed, out = RowFeed(run.samples), {}
    readers = [threading.Thread(target=lambda: out.__setitem__("sha", run.fingerprint(0, feed))),
               threading.Thread(target=lambda: out.__setitem__("metrics", run.metrics(0, feed)))]
    for t in readers:
        t.start()
    for ready in [*range(0, run.samples, 3331), run.samples]:
        feed.publish(ready)
    for t in readers:
        t.join(60)
    assert (out["sha"], out["metrics"]) == expected


def test_readers_give_up_when_the_loop_stops(params, monkeypatch):
    """An exception (Ctrl-C) between spans reaches the caller; the readers do not wait for ever."""
    calls = []
    real = loop_kernel.closed_loop_span

    def stopped(*args):
        if calls:
            raise KeyboardInterrupt
        calls.append(1)
        real(*args)

    monkeypatch.setattr(spans, "SPAN_STEPS", 500)
    monkeypatch.setattr(loop_kernel, "closed_loop_span", stopped)
    road = make_road("iso8608-C", speed_kmh=params.speed_kmh, duration_s=5.0, seed=2)
    before = threading.active_count()
    with pytest.raises(KeyboardInterrupt):
        run_law_analysed(params, road, "fuzzy", CAL, duration_s=5.0)
    assert threading.active_count() == before  # the readers ended
    feed = RowFeed(10)
    feed.publish(4)
    feed.fail()
    feed.wait(4)
    with pytest.raises(RuntimeError, match="stopped at row 4 of 10"):
        feed.wait(5)


def test_the_pager_leaves_the_loops_spans_alone_and_never_blocks_it(params, monkeypatch):
    road = make_road("iso8608-C", speed_kmh=params.speed_kmh, duration_s=2.0, seed=2)
    run = simulate.Stepper(params, [road], damper="mr", duration_s=2.0, dt_s=1e-3, speed_kmh=params.speed_kmh)
    edges = [0, 500, 1000, 1500, 2000]
    paged = []
    monkeypatch.setattr(spans.Pager, "_page", lambda self, r0, r1, k1: paged.append((r0, r1, k1)))
    pager = spans.Pager(run, edges)
    pager.take(1)  # the loop is at span 1: spans 0 and 1 are its
    pager.work()
    assert paged == [(1000 + 125 * q, 1125 + 125 * q, 1500) for q in range(4)] + \
                    [(1500 + 125 * q, 1625 + 125 * q, 2000) for q in range(4)]
    pager.take(3)  # returns at once: nothing is being paged

    def broken(self, r0, r1, k1):
        raise OSError("no page")

    monkeypatch.setattr(spans.Pager, "_page", broken)  # a pager that fails: the loop goes on, the error comes after
    with pytest.raises(OSError, match="no page"):
        run_law_analysed(params, road, "fuzzy", CAL, duration_s=2.0)
