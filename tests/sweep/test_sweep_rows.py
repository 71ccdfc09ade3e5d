"""A sweep row's metrics (mr_hil.sweep.chunks.scenario_metrics, through metrics_kernel.plant_signals)
are RunResult.metrics' to the last bit: every scenario of a batch, passive and MR dampers, a wheel
that flies, runs longer than a chunk of samples."""

import pytest

from mr_hil.controller.config import load_calibration
from mr_hil.offline.closed_loop import run_law
from mr_hil.plant import metrics as pm
from mr_hil.plant.params import load_parameters
from mr_hil.plant.roads import make_road
from mr_hil.plant.simulate import simulate
from mr_hil.settings import flatten
from mr_hil.sweep.chunks import scenario_metrics


@pytest.fixture(scope="module")
def runs():
    """A bump that throws a wheel off the road (passive), and a batch of cars on random roads under
    two laws, 6 s (three chunks of samples)."""
    p = load_parameters()
    cars = [p.replace(speed_kmh=v, body_mass_kg=m) for v, m in ((40.0, 1200.0), (60.0, 1000.0), (25.0, 1500.0))]
    roads = [make_road("iso8608-D", speed_kmh=c.speed_kmh, duration_s=6.0, seed=s, wheelbase_m=c.wheelbase_m)
             for s, c in enumerate(cars, start=3)]
    bump = simulate(p, make_road("bump1", speed_kmh=40.0, wheelbase_m=p.wheelbase_m), damper="passive", speed_kmh=40.0)
    out = {"bump": bump, "passive": simulate(cars, roads, damper="passive", duration_s=6.0,
                                             speed_kmh=[c.speed_kmh for c in cars])}
    for law in ("fuzzy", "skyhook"):
        out[law] = run_law(cars, roads, law, load_calibration(), duration_s=6.0)[0]
    return out


@pytest.mark.parametrize("name", ["bump", "passive", "fuzzy", "skyhook"])
def test_a_rows_metrics_are_the_runs_to_the_last_bit(runs, name):
    run = runs[name]
    for b in range(run.S.shape[0]):
        ours, ref = flatten(scenario_metrics(run, b)), flatten(run.metrics(b))
        assert list(ours) == list(ref)
        for key, value in ref.items():
            assert ours[key] == value or (value != value and ours[key] != ours[key]), (name, b, key, ours[key], value)


def test_the_runs_reach_the_paths_they_are_meant_to(runs):
    assert runs["bump"].metrics()["corners"]["FL"]["wheel_lift_off_s"] > 0  # the tyre's clamp ran
    assert runs["fuzzy"].samples > 2 * pm.CHUNK_ROWS  # chunk boundaries, and a short last chunk
    assert runs["fuzzy"].samples % pm.CHUNK_ROWS != 0
    assert runs["fuzzy"].metrics(0) != runs["fuzzy"].metrics(1)  # the scenarios differ: b is not ignored
