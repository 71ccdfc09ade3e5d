"""A batch's result memory kept for the next batch (mr_hil.offline.recycle): reused only once its
result is let go, and every element written again (nothing of the old run shows through)."""

import numpy as np

from mr_hil.controller.config import load_calibration
from mr_hil.offline import recycle
from mr_hil.offline.closed_loop import run_law
from mr_hil.plant.params import load_parameters
from mr_hil.plant.roads import make_road

CAR, CAL = load_parameters(), load_calibration()
ROADS = [make_road(name, seed=b) for b, name in enumerate(["bump1", "iso8608-C", "step", "bump2"] * 3)]


def batch(roads, law="fuzzy"):
    return run_law(CAR, roads, law, CAL, duration_s=0.5)[0]


def records(run) -> list[np.ndarray]:
    return [run.states.copy(), run.volts.copy(), run.road_z.copy()]


def test_a_result_still_held_is_never_written_by_the_next_batch():
    recycle.release()
    first = batch(ROADS)
    kept = records(first)
    second = batch(ROADS[::-1], "skyhook")
    assert not np.shares_memory(first.states, second.states)
    assert all(np.array_equal(a, b) for a, b in zip(records(first), kept))


def test_a_result_let_go_lends_its_memory_and_every_element_is_written_again():
    fresh = records(batch(ROADS, "pid"))  # the reference, in fresh memory
    recycle.release()
    old = batch(ROADS[::-1])
    view = old.states[3]  # a view still alive keeps the memory in use
    del old
    assert not np.shares_memory(batch(ROADS, "pid").states, view)
    del view
    assert len(recycle._KEPT) == 3  # two records (one was in use, held by the view), one road table
    for buf in recycle._KEPT:
        buf.fill(np.nan)  # garbage where nothing is written would show
    again = batch(ROADS, "pid")
    assert any(again.states.base is buf for buf in recycle._KEPT)
    assert all(np.array_equal(a, b) for a, b in zip(records(again), fresh))


def test_a_small_run_does_not_take_a_large_buffer():
    recycle.release()
    big = batch(ROADS)
    big_buffer = id(big.states.base)
    del big
    one = batch(ROADS[:1])
    assert big_buffer in map(id, recycle._KEPT) and id(one.states.base) != big_buffer
