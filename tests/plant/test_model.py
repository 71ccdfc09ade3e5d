"""The full-car equations: structure, modes, signs, steady states, energy, LuGre; the compiled
kernel against the matrix form, batch against single runs, and the kernel run as Python."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from mr_hil.plant import kernel as pk
from mr_hil.plant.damper import lugre_force, lugre_steady_force, lugre_zdot
from mr_hil.plant.model import HEAVE, N_CORNERS, N_DOF, PITCH, ROLL
from mr_hil.plant.reference import MatrixCar, rk3_reference
from mr_hil.plant.roads import make_road
from mr_hil.plant.simulate import Stepper, road_table, scenario_vector, simulate


def test_matrices_symmetric_positive(model):
    for name in ("M", "K", "C_passive"):
        mat = getattr(model, name)
        assert np.allclose(mat, mat.T, rtol=0, atol=1e-9 * np.abs(mat).max()), name
    assert np.all(np.linalg.eigvalsh(model.K) > 0)  # tyres anchor every mode
    assert np.all(np.linalg.eigvalsh(model.C_passive) > -1e-9)  # semidefinite: 4 dampers, 7 dofs
    assert np.linalg.matrix_rank(model.C_passive) == N_CORNERS


def test_undamped_frequencies(model):
    f = model.undamped_frequencies_hz()
    body, wheels = f[:3], f[3:]
    # Table 1 car: body modes near 1.0, 1.2 and 1.4 Hz, wheel hop near 50 Hz.
    assert body == pytest.approx([1.0, 1.2, 1.4], abs=0.05)
    assert wheels == pytest.approx([50.5] * 4, abs=0.5)


def test_single_corner_spring_matches_hand_derivation(params, model):
    # Potential of corner 4 alone: 1/2 ks (x5 - x4 - b x6 + d x7)^2 -> its Hessian row for x7.
    ks = params.spring_stiffness_n_per_m
    b, d = params.b_m, params.d_m
    assert model.K[ROLL, 3] == pytest.approx(-ks[3] * d)
    assert model.K[PITCH, 3] == pytest.approx(ks[3] * b)
    assert model.K[PITCH, PITCH] == pytest.approx(2 * ks[0] * params.a_m**2 + 2 * ks[2] * b**2)
    assert model.K[ROLL, ROLL] == pytest.approx(ks[0] * params.c_m**2 + ks[1] * d**2 + ks[2] * params.c_m**2 + ks[3] * d**2)
    assert model.K[PITCH, ROLL] == pytest.approx(
        ks[0] * params.a_m * -params.c_m + ks[1] * params.a_m * d + ks[2] * -b * -params.c_m + ks[3] * -b * d
    )


def _asymmetric(params):
    """A car with every corner different, so an index error cannot hide behind symmetry."""
    return params.replace(wheel_mass_kg=np.array([24.0, 26.0, 27.0, 23.0]),
                          tyre_stiffness_n_per_m=np.array([2.4e6, 2.6e6, 2.5e6, 2.7e6]),
                          spring_stiffness_n_per_m=np.array([14000.0, 16000.0, 15500.0, 13500.0]),
                          passive_damping_n_s_per_m=np.array([1200.0, 1300.0, 1250.0, 1350.0]))


@pytest.mark.parametrize("damper", ["passive", "mr"])
def test_kernel_rate_equals_the_matrix_form(params, damper):
    """The hand-written sparse kernel against M^-1 (-K q + B zr - T' f) from the energies."""
    car_params = _asymmetric(params)
    road = make_road("bump1")
    table, spans = road_table([road])
    S = scenario_vector(car_params, damper, 10.0, road, spans[0])
    car = MatrixCar(car_params, damper)
    rng = np.random.default_rng(1)
    for _ in range(20):
        y = rng.normal(size=2 * N_DOF + N_CORNERS) * 0.05
        zr = rng.normal(size=N_CORNERS) * 0.02
        v = rng.uniform(0, 2.5, N_CORNERS)
        dy, force = np.zeros(2 * N_DOF + N_CORNERS), np.zeros(N_CORNERS)
        pk.rate(S, y, zr, v, dy, force)
        dq, dqd, dz, f = car.derivatives(y[None, :N_DOF], y[None, N_DOF:2 * N_DOF], y[None, 2 * N_DOF:], zr[None], v[None])
        slow = np.concatenate([dq[0], dqd[0], dz[0] if damper == "mr" else np.zeros(N_CORNERS)])
        np.testing.assert_allclose(dy, slow, rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(force, f[0], rtol=1e-12, atol=1e-9)


@pytest.mark.parametrize("damper,voltage", [("passive", 0.0), ("mr", 0.76), ("mr", 2.5)])
def test_kernel_run_equals_the_numpy_rk3_on_the_matrix_form(params, damper, voltage):
    """Same scheme, same substep rule, independent equations: agreement to round-off."""
    car_params = _asymmetric(params)
    road = make_road("bump2")
    run = simulate(car_params, road, damper=damper, voltage_v=voltage, duration_s=2.5)
    ref = rk3_reference(car_params, road, damper=damper, voltage_v=voltage, duration_s=2.5)
    peak = np.max(np.abs(ref), axis=0)
    err = np.max(np.abs(run.states[0] - ref), axis=0) / np.where(peak > 0, peak, 1.0)
    print(f"{damper} {voltage} V: largest state error / its peak {err.max():.2e}")
    assert err.max() < 1e-12


def test_a_scenario_in_a_batch_gives_exactly_its_single_run(params):
    """Each scenario chooses its own substeps: its neighbours cannot change its numbers."""
    rng = np.random.default_rng(7)
    speeds = rng.choice([10.0, 30.0, 60.0], 32).tolist()
    roads = [make_road(name, speed_kmh=speed, seed=seed, duration_s=1.5)
             for name, speed, seed in zip(rng.choice(["bump1", "bump2", "step", "iso8608-D"], 32), speeds, range(32))]
    volts = rng.uniform(0, 2.5, (32, N_CORNERS))
    batch = Stepper(params, roads, damper="mr", duration_s=1.5, dt_s=1e-3, speed_kmh=speeds)
    batch.set_voltage(volts)
    batch.step(0, batch.n_steps)
    assert len(set(batch.substeps.tolist())) > 1  # the scenarios did need different substeps
    for b in range(32):
        one = Stepper(params, [roads[b]], damper="mr", duration_s=1.5, dt_s=1e-3, speed_kmh=speeds[b])
        one.set_voltage(volts[b])
        one.step(0, one.n_steps)
        np.testing.assert_array_equal(batch.states[b], one.states[0])  # exactly, every state
        assert batch.substeps[b] == one.substeps[0]


def test_symmetric_geometry_heave_input_gives_no_roll(params):
    sym = params.replace(c_m=0.75, d_m=0.75)
    run = simulate(sym, make_road("bump1"), damper="mr", voltage_v=1.0, duration_s=3.0)
    assert np.max(np.abs(run.q[:, 0, ROLL])) < 1e-12
    left, right = run.q[:, 0, 0], run.q[:, 0, 1]
    np.testing.assert_allclose(left, right, atol=1e-12)
    assert np.max(np.abs(run.q[:, 0, PITCH])) > 1e-3  # pitch is excited (front then rear)


def test_signs_of_pitch_and_roll(params):
    # bump2 lifts the left track: left body goes up first -> roll negative (+ lifts the right side).
    run = simulate(params, make_road("bump2"), duration_s=0.6)
    roll = run.q[:, 0, ROLL]
    first = roll[np.argmax(np.abs(roll) > 1e-4)]
    assert first < 0
    # The front wheels meet bump1 first: the front rises -> pitch positive first.
    run = simulate(params, make_road("bump1"), duration_s=0.6)
    pitch = run.q[:, 0, PITCH]
    assert pitch[np.argmax(np.abs(pitch) > 1e-4)] > 0
    assert run.q[-1, 0, 0] > 0 and abs(run.q[-1, 0, 2]) < 1e-3  # front wheel lifted, rear not yet


def test_steady_state_on_a_raised_road(params):
    # After the step, the whole car sits 0.10 m higher: every wheel and the body, no pitch/roll.
    run = simulate(params, make_road("step"), duration_s=8.0)
    q = run.q[-1, 0]
    np.testing.assert_allclose(q[:N_CORNERS], 0.10, atol=2e-5)
    assert q[HEAVE] == pytest.approx(0.10, abs=2e-5)
    assert abs(q[PITCH]) < 1e-5 and abs(q[ROLL]) < 1e-5


@pytest.mark.parametrize("damper", ["passive", "mr"])
def test_energy_balance(params, model, damper):
    """Work of the road = stored energy + work done by the dampers (to 1e-7 of the work)."""
    car = MatrixCar(params, damper)
    volts = np.array([[0.3, 1.1, 1.9, 2.4]])
    kt = model.params.tyre_stiffness_n_per_m
    amp = np.array([0.010, 0.007, 0.012, 0.005])
    omega = 2 * np.pi * np.array([1.1, 1.7, 2.9, 6.0])
    phase = np.array([0.0, 0.7, 1.9, 2.8])

    def road(t):  # a different sine under each corner, so every index is exercised
        return amp * np.sin(omega * t + phase) - amp * np.sin(phase), amp * omega * np.cos(omega * t + phase)

    n = 2 * N_DOF + N_CORNERS

    def rhs(t, y):
        q, qd, z = y[:N_DOF][None], y[N_DOF:2 * N_DOF][None], y[2 * N_DOF:n][None]
        zr, zr_dot = road(t)
        dq, dqd, dz, f = car.derivatives(q, qd, z, zr[None], volts)
        sd = qd @ model.T.T
        road_power = np.sum(kt * (zr - q[0, :N_CORNERS]) * zr_dot)
        damper_power = np.sum(f * sd)
        return np.concatenate([dq[0], dqd[0], dz[0], [road_power, damper_power]])

    sol = solve_ivp(rhs, (0, 2.0), np.zeros(n + 2), method="Radau", rtol=1e-10, atol=1e-13)
    y = sol.y[:, -1]
    stored = model.stored_energy_j(y[:N_DOF], y[N_DOF:2 * N_DOF], road(2.0)[0])[0]
    work_road, work_damper = y[n], y[n + 1]
    assert work_road > 1.0 and work_damper > 0.1
    assert abs(work_road - stored - work_damper) < 1e-7 * work_road


def test_lugre_steady_state_yield_and_viscous_slope(params):
    lg = params.lugre
    for v in (0.0, 0.76, 2.5):
        for xdot in (0.05, 0.3, -0.2):
            # integrate z at constant xdot to steady sliding (rate a0|xdot| -> well settled after 1 s)
            sol = solve_ivp(lambda t, z: lugre_zdot(xdot, z, lg.a0), (0, 1.0), [0.0], rtol=1e-12, atol=1e-15)
            z_ss = sol.y[0, -1]
            assert z_ss == pytest.approx(np.sign(xdot) / lg.a0, rel=1e-9)
            f = lugre_force(xdot, z_ss, v, lg)
            assert f == pytest.approx(lugre_steady_force(xdot, v, lg), rel=1e-9)
        assert lugre_steady_force(1e-9, v, lg) == pytest.approx((lg.sigma_a + lg.sigma_0 * v) / lg.a0, rel=1e-6)
        slope = (lugre_steady_force(0.4, v, lg) - lugre_steady_force(0.2, v, lg)) / 0.2
        assert slope == pytest.approx(lg.sigma_2 + lg.sigma_b * v, rel=1e-12)
    assert params.passive_equal_voltage_v() == pytest.approx(0.76, abs=0.005)


def test_voltage_is_clamped_by_the_damper(params):
    st = Stepper(params, [make_road("bump1")], damper="mr", duration_s=0.01, dt_s=1e-3, speed_kmh=10.0)
    st.set_voltage([-1.0, 0.5, 2.5, 9.0])
    np.testing.assert_array_equal(st.v, [[0.0, 0.5, 2.5, 2.5]])


def test_stays_stable_and_accurate_at_high_stroke_speed(params):
    # 0.10 m step at 60 km/h: stroke speeds of several m/s, a0|sd|dt far beyond RK3's limit.
    road = make_road("step", speed_kmh=60)
    coarse = simulate(params, road, damper="mr", voltage_v=2.5, duration_s=1.0, speed_kmh=60)
    fine = simulate(params, road, damper="mr", voltage_v=2.5, duration_s=1.0, speed_kmh=60, dt_s=2.5e-4)
    assert coarse.substeps > len(coarse.t) - 1  # the step was split where it had to be
    assert np.all(np.isfinite(coarse.q))
    peak = lambda r: np.max(np.abs(r.q[:, 0, HEAVE]))  # noqa: E731
    assert peak(coarse) == pytest.approx(peak(fine), rel=1e-3)


def test_road_heights_equal_numpy_interp(params):
    """The kernel's cursor interpolation is np.interp, front and rear, at every step time."""
    for name in ("bump2", "iso8608-C"):
        road = make_road(name, duration_s=3.0)
        run = simulate(params, road, duration_s=3.0)
        expected = road.corner_heights(run.t, 10.0 / 3.6, params.wheelbase_m)
        np.testing.assert_array_equal(run.zr[:, 0], expected)


SAME_RUN = """
import json, sys
from mr_hil.offline.closed_loop import run_law
from mr_hil.controller.config import load_calibration
from mr_hil.plant.params import load_parameters
from mr_hil.plant.roads import make_road
car = load_parameters().replace(speed_kmh=30.0)  # bump1 at 30 km/h: the front wheels leave the road
run, _ = run_law(car, make_road("bump1", speed_kmh=30.0), "skyhook", load_calibration(), duration_s=0.3)
m = run.metrics()
print(json.dumps({"sha": run.fingerprint(), "peak": m["peak_heave_m"], "lift_off": m["corners"]["FR"]["wheel_lift_off_s"]}))
"""


def test_the_kernels_run_as_plain_python_and_agree():
    """One source: with NUMBA_DISABLE_JIT=1 the same functions run as Python, same numbers."""
    results = {}
    for jit in ("0", "1"):
        env = dict(os.environ, NUMBA_DISABLE_JIT=jit)
        done = subprocess.run([sys.executable, "-c", SAME_RUN], capture_output=True, text=True, env=env, timeout=600)
        assert done.returncode == 0, done.stderr
        results[jit] = json.loads(done.stdout.strip().splitlines()[-1])
    assert results["0"]["peak"] == pytest.approx(results["1"]["peak"], rel=1e-12)
    assert results["0"]["lift_off"] == results["1"]["lift_off"] > 0.05  # through the unilateral tyre's clamp
    print(f"compiled and Python runs: states_sha256 {'equal' if results['0']['sha'] == results['1']['sha'] else 'differ'}")
