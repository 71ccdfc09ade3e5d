"""A long ISO 8608 road is built on two threads: the same heights, to the last bit, as on one."""

import numpy as np

from mr_hil.plant import roads


def test_a_long_road_on_two_threads_is_the_road_on_one(monkeypatch):
    count = 5 * roads.BLOCK + 123  # five blocks: three on this thread, two on the other, the last one short
    monkeypatch.setattr(roads, "THREADS_FROM_BLOCKS", 10**9)
    one = roads.iso8608_profile(-0.01, 0.01, count, "C", seed=1)
    monkeypatch.setattr(roads, "THREADS_FROM_BLOCKS", 2)
    two = roads.iso8608_profile(-0.01, 0.01, count, "C", seed=1)
    for a, b in zip(one, two):
        assert a.tobytes() == b.tobytes() and np.all(np.isfinite(a)) and np.ptp(a) > 0
