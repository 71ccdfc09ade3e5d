"""The closed loop's blocks of lanes: every scenario of a mixed batch is, bit for bit, its own single run."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from mr_hil.controller.config import load_calibration
from mr_hil.controller.laws import make_law
from mr_hil.offline.closed_loop import run_compiled, run_law
from mr_hil.plant import kernel as pk
from mr_hil.plant.params import load_parameters
from mr_hil.plant.roads import make_road
from mr_hil.plant.simulate import Stepper, control_every

CAL = load_calibration()
LAWS = ("fuzzy", "pid", "skyhook", "groundhook", "sh-add", "skyhook-onoff", "passive-mr")
ROADS = ("bump1", "bump2", "step", "iso8608-C", "iso8608-D")


def mixed(n: int, duration_s: float):
    """n scenarios, each its own law, road, car (corners differ; some with the paper's linear tyre),
    speed and damper (every fifth passive): (params, roads, laws, speeds, dampers)."""
    base, rng = load_parameters(), np.random.default_rng(23)
    params, roads, laws, speeds, dampers = [], [], [], [], []
    for b in range(n):
        car = base.replace(spring_stiffness_n_per_m=base.spring_stiffness_n_per_m * rng.uniform(0.8, 1.2, 4),
                           wheel_mass_kg=base.wheel_mass_kg * rng.uniform(0.9, 1.1, 4),
                           tyre_model="unilateral" if b % 3 else "linear")
        speed = float(rng.choice([20.0, 30.0, 60.0]))
        params.append(car)
        speeds.append(speed)
        roads.append(make_road(ROADS[b % len(ROADS)], speed_kmh=speed, seed=b, duration_s=duration_s))
        laws.append(LAWS[b % len(LAWS)])
        dampers.append("passive" if b % 5 == 4 else "mr")
    return params, roads, laws, speeds, dampers


def run_mixed(params, roads, laws, speeds, dampers, duration_s, contract=None):
    """The batch in one call of the compiled loop (damper per scenario through the kernel's MR flag)."""
    run = Stepper(params, roads, damper="mr", duration_s=duration_s, dt_s=1e-3, speed_kmh=speeds)
    for b, damper in enumerate(dampers):
        run.S[b, pk.MR] = float(damper == "mr")
    return run_compiled(run, [make_law(name, CAL) for name in laws], control_every(500.0), contract)


def run_alone(p, road, law, speed, damper, duration_s, contract=None):
    run = Stepper(p, [road], damper=damper, duration_s=duration_s, dt_s=1e-3, speed_kmh=speed)
    return run_compiled(run, [make_law(law, CAL)], control_every(500.0), contract)


def assert_each_equals_its_single_run(batch, scenarios, duration_s, contract=None):
    for b, scenario in enumerate(zip(*scenarios)):
        one = run_alone(*scenario, duration_s, contract)
        for name in ("states", "volts", "road_z"):
            assert np.array_equal(getattr(batch, name)[b], getattr(one, name)[0]), f"scenario {b} ({scenario[2]}): {name}"


def test_every_scenario_of_a_mixed_batch_is_its_single_run():
    """19 scenarios: two full blocks of 8 and a block of 3, split over threads; laws, roads, cars,
    speeds, tyres, passive and MR dampers all mixed, so a lane's neighbours differ in everything."""
    scenarios = mixed(19, 2.0)
    batch = run_mixed(*scenarios, 2.0)
    assert batch.substeps > 19 * 2000  # some lanes took substeps: the per-lane path is exercised too
    assert_each_equals_its_single_run(batch, scenarios, 2.0)
    passive = [b for b, d in enumerate(scenarios[4]) if d == "passive"]
    assert np.all(batch.states[passive, :, 2 * pk.N_DOF:] == 0.0)  # no LuGre state in a viscous damper


def test_a_mixed_batch_through_the_dbc_quantization():
    from mr_hil.dbc.contract import Contract

    scenarios = mixed(10, 0.5)
    batch = run_mixed(*scenarios, 0.5, Contract())
    assert_each_equals_its_single_run(batch, scenarios, 0.5, Contract())


def test_run_law_batch_equals_its_single_runs_and_the_order_does_not_matter(params):
    roads = [make_road(name, seed=i) for i, name in enumerate(["bump1", "bump2", "iso8608-C", "step"] * 5)]
    batch, _ = run_law(params, roads, "fuzzy", CAL, duration_s=1.5)
    shuffled, _ = run_law(params, roads[::-1], "fuzzy", CAL, duration_s=1.5)
    for b, road in enumerate(roads):
        one, _ = run_law(params, road, "fuzzy", CAL, duration_s=1.5)
        assert np.array_equal(batch.states[b], one.states[0])
        assert np.array_equal(shuffled.states[len(roads) - 1 - b], one.states[0])


def test_the_scalar_step_and_the_block_agree():
    """The plant's one-scenario step (the HIL plant, the FMU, simulate) and the block share their
    per-lane functions: a law-free closed loop (passive-mr) equals a held-voltage run."""
    from mr_hil.plant.simulate import simulate

    p = load_parameters()
    road = make_road("bump1")
    loop, _ = run_law(p, road, "passive-mr", CAL, duration_s=2.0)
    held = simulate(p, road, damper="mr", voltage_v=CAL.passive_mr_voltage_v, duration_s=2.0)
    assert np.array_equal(loop.states[0], held.states[0])
    assert loop.substeps == held.substeps


AS_PYTHON = """
import json, sys
import numpy as np
sys.path.insert(0, {tests!r})
import test_batch as t
scenarios = t.mixed(9, 0.06)
batch = t.run_mixed(*scenarios, 0.06)
t.assert_each_equals_its_single_run(batch, scenarios, 0.06)
print(json.dumps(batch.states.tolist()))
"""


def test_the_same_in_plain_python():
    """NUMBA_DISABLE_JIT=1: the same source as Python, each scenario still its single run bit for bit,
    and the numbers those of the compiled kernels."""
    code = AS_PYTHON.format(tests=os.path.dirname(__file__))
    states = {}
    for jit in ("0", "1"):
        env = dict(os.environ, NUMBA_DISABLE_JIT=jit)
        done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=900)
        assert done.returncode == 0, done.stderr[-2000:]
        states[jit] = np.array(json.loads(done.stdout.strip().splitlines()[-1]))
    np.testing.assert_allclose(states["1"], states["0"], rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("bad", [2, 4])
def test_laws_must_be_one_for_the_batch_or_one_each(bad):
    run = Stepper(load_parameters(), [make_road("bump1")] * 3, damper="mr", duration_s=0.01, dt_s=1e-3,
                  speed_kmh=30.0)
    with pytest.raises(ValueError, match=f"{bad} laws for 3 scenarios"):
        run_compiled(run, [make_law("pid", CAL) for _ in range(bad)], 2)
