"""Control laws: defining properties, the inverse damper map, bounds under any input."""

import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from mr_hil.controller import law_kernel as lk
from mr_hil.controller.config import CalibrationError, load_calibration
from mr_hil.controller.fuzzy import build_skfuzzy_system, mamdani, surface_table
from mr_hil.controller.laws import INPUTS, LAWS, Law, calibration_vector, make_law

CAL = load_calibration()
VMAX = CAL.voltage_max_v
C = calibration_vector(CAL)[0]
TABLE = surface_table()[2]


def compiled_fuzzy(e, de):
    """The law kernel's fuzzy surface over arrays of scaled inputs."""
    e, de = np.broadcast_arrays(np.asarray(e, float), np.asarray(de, float))
    out = np.empty(e.size)
    lk.fuzzy_surface_many(TABLE, np.ascontiguousarray(e.ravel()), np.ascontiguousarray(de.ravel()), out)
    return out.reshape(e.shape)


def meas(rng, batch=1, scale=1.0):
    return {
        "body_disp_m": rng.normal(0, 0.03 * scale, (batch, 4)),
        "body_vel_m_s": rng.normal(0, 0.3 * scale, (batch, 4)),
        "body_accel_m_s2": rng.normal(0, 3 * scale, (batch, 4)),
        "deflection_rate_m_s": rng.normal(0, 0.4 * scale, (batch, 4)),
    }


def test_compiled_fuzzy_matches_scikit_fuzzy_and_is_faster():
    from skfuzzy import control as ctrl

    system, *_ = build_skfuzzy_system()
    sim = ctrl.ControlSystemSimulation(system)
    # a dense grid that is offset from the compiled table's grid, plus the edges
    grid = np.concatenate([np.linspace(-1, 1, 41) * 0.993, [-1.0, 1.0]])
    e, de = np.meshgrid(grid, grid, indexing="ij")
    sim.input["e"], sim.input["de"] = e.ravel(), de.ravel()
    sim.compute()
    reference = np.asarray(sim.output["u"])
    compiled = compiled_fuzzy(e.ravel(), de.ravel())
    span = 2.0
    err = np.max(np.abs(compiled - reference)) / span
    print(f"compiled vs scikit-fuzzy on {e.size} points: max error {100 * err:.3f} % of the output span")
    assert err <= 0.005
    assert np.max(np.abs(mamdani(e.ravel(), de.ravel()) - reference)) < 1e-4  # the inference itself


    x = np.array([[0.1, -0.4, 0.7, -0.95]])
    y = np.array([[0.3, 0.2, -0.6, 0.05]])
    sim1 = ctrl.ControlSystemSimulation(system)
    t0 = time.perf_counter()
    for _ in range(20):
        sim1.input["e"], sim1.input["de"] = x.ravel(), y.ravel()
        sim1.compute()
    t_sk = (time.perf_counter() - t0) / 20
    law = make_law("fuzzy", CAL)
    m = {k: np.zeros((1, 4)) for k in INPUTS}
    m["body_disp_m"], m["body_vel_m_s"] = -x / CAL.fuzzy_ke, -y / CAL.fuzzy_kde
    t0 = time.perf_counter()
    for _ in range(2000):
        law.update(0.002, m)
    t_c = (time.perf_counter() - t0) / 2000
    print(f"four corners: scikit-fuzzy {t_sk * 1e3:.2f} ms, the compiled law {t_c * 1e6:.1f} us, {t_sk / t_c:.0f}x")
    assert t_c < t_sk  # the measured ratio is in the benchmark; here only the direction


def test_fuzzy_surface_is_odd_and_saturates():
    rng = np.random.default_rng(0)
    e, de = rng.uniform(-1, 1, 500), rng.uniform(-1, 1, 500)
    np.testing.assert_allclose(compiled_fuzzy(-e, -de), -compiled_fuzzy(e, de), atol=1e-12)
    assert compiled_fuzzy([0.0], [0.0])[0] == pytest.approx(0.0, abs=1e-12)
    np.testing.assert_allclose(compiled_fuzzy([3.0], [9.0]), compiled_fuzzy([1.0], [1.0]))


def test_skyhook_onoff_high_exactly_when_velocities_agree():
    rng = np.random.default_rng(1)
    law = make_law("skyhook-onoff", CAL, batch=50)
    m = meas(rng, 50)
    v = law.update(0.002, m)
    agree = m["body_vel_m_s"] * m["deflection_rate_m_s"] > 0
    np.testing.assert_array_equal(v == VMAX, agree)
    np.testing.assert_array_equal(v == 0.0, ~agree)


def test_continuous_skyhook_and_groundhook_only_dissipate():
    rng = np.random.default_rng(2)
    for name, demand in (("skyhook", lambda m: m["body_vel_m_s"]),
                         ("groundhook", lambda m: -(m["body_vel_m_s"] - m["deflection_rate_m_s"]))):
        law = make_law(name, CAL, batch=200)
        for _ in range(5):
            m = meas(rng, 200)
            v = law.update(0.002, m)
            infeasible = demand(m) * m["deflection_rate_m_s"] <= 0
            assert np.all(v[infeasible] == 0.0), name
            assert np.any(v[~infeasible] > 0), name


forward = np.vectorize(lambda v, sd, z: lk.forward_force(C, v, sd, z))
inverse = np.vectorize(lambda f, sd, z: lk.inverse_voltage(C, f, sd, z))


def test_inverse_damper_map_reproduces_reachable_forces():
    rng = np.random.default_rng(3)
    n = 2000
    a0 = CAL.damper.a0
    z = rng.uniform(-1, 1, n) / a0
    sd = rng.uniform(-1.5, 1.5, n)
    v_true = rng.uniform(0, VMAX, n)
    force = forward(v_true, sd, z)
    lo, hi = forward(0.0, sd, z), forward(VMAX, sd, z)
    reachable = (force * sd > 0) & (np.minimum(lo, hi) <= force) & (force <= np.maximum(lo, hi))
    assert reachable.sum() > n / 4
    v = inverse(force, sd, z)
    np.testing.assert_allclose(forward(v, sd, z)[reachable], force[reachable], rtol=1e-9, atol=1e-6)
    # beyond reach the map saturates at the nearest limit
    big = inverse(1e6 * np.sign(sd), sd, z)
    assert np.all((big == VMAX) | (np.abs(sd) < 1e-12))


def test_inverse_map_observer_tracks_z_stably_at_any_rate():
    z = 0.0
    for _ in range(10):
        z = lk.observe_z(C, z, 5.0, 0.002)  # a0|sd|dt = 14: explicit Euler would blow up
    assert z == pytest.approx(1 / CAL.damper.a0, rel=1e-9)


def test_pid_output_and_voltage_maps():
    m = {"body_disp_m": np.array([[0.02, -0.02, 0.001, 0.0]]), "body_vel_m_s": np.array([[0.0, 0.0, 0.1, -0.3]]),
         "body_accel_m_s2": np.zeros((1, 4)), "deflection_rate_m_s": np.zeros((1, 4))}
    u = 75 * -m["body_disp_m"] + 2 * -m["body_vel_m_s"]
    np.testing.assert_allclose(make_law("pid", CAL).update(0.002, m), np.clip(np.abs(u), 0, VMAX))
    one_sided = make_law("pid", CAL.replace(pid_voltage_map="one-sided"))
    np.testing.assert_allclose(one_sided.update(0.002, m), np.clip(u, 0, VMAX))


def test_pid_anti_windup_holds_the_integral_in_saturation():
    law = make_law("pid", CAL.replace(pid_p=0.0, pid_d=0.0, pid_i=100.0))
    m = {k: np.zeros((1, 4)) for k in INPUTS}
    m["body_disp_m"] = np.full((1, 4), -0.5)
    for _ in range(1000):
        v = law.update(0.002, m)
    assert np.all(v == VMAX)
    assert np.all(law.integral <= VMAX / 100.0 + 0.5 * 0.002 + 1e-12)  # stopped at saturation


finite_or_not = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.floats(-1e3, 1e3))


@settings(max_examples=60, deadline=None)
@given(arrays(np.float64, (4, 4), elements=finite_or_not))
def test_every_law_stays_in_range_for_any_input(x):
    m = {k: x[i][None, :] for i, k in enumerate(INPUTS)}
    for name in LAWS:
        law = make_law(name, CAL)
        for _ in range(3):
            v = law.update(0.002, m)
            assert v.shape == (1, 4)
            assert np.all(np.isfinite(v)) and np.all((v >= 0) & (v <= VMAX)), name
        used = [INPUTS.index(k) for k in law.uses]
        bad = ~np.all(np.isfinite(x[used]), axis=0) if used else np.zeros(4, bool)
        np.testing.assert_array_equal(v[0, bad], CAL.failsafe_voltage_v)


def test_nan_corner_gets_failsafe_and_does_not_poison_state():
    law = make_law("pid", CAL.replace(pid_i=50.0))
    rng = np.random.default_rng(4)
    m = meas(rng)
    m["body_disp_m"][0, 2] = np.nan
    v = law.update(0.002, m)
    assert v[0, 2] == CAL.failsafe_voltage_v
    assert np.all(np.isfinite(law.integral)) and law.integral[0, 2] == 0.0
    assert np.all(v[0, [0, 1, 3]] != CAL.failsafe_voltage_v)


def test_calibration_errors_name_the_key(tmp_path):
    from mr_hil.controller.config import DEFAULT_CALIBRATION

    text = DEFAULT_CALIBRATION.read_text()
    bad = tmp_path / "c.toml"
    bad.write_text(text.replace("kf_v = 20.0", "kf_v = -1"))
    with pytest.raises(CalibrationError, match=r"\[fuzzy\] kf_v = -1 must be > 0"):
        load_calibration(bad)
    bad.write_text(text.replace('voltage_map = "abs"          # "abs"', 'voltage_map = "both"  # "abs"'))
    with pytest.raises(CalibrationError, match="allowed: abs, one-sided"):
        load_calibration(bad)
    with pytest.raises(ValueError, match="unknown law 'lqr'; allowed: passive-mr, pid, fuzzy"):
        make_law("lqr", CAL)


class BangBang(Law):
    """A law written in plain Python (numpy), as a user would: on when the body moves up."""

    name = "bang-bang"
    uses = ("body_vel_m_s",)

    def voltage(self, dt_s, m, ok):
        return np.where(m["body_vel_m_s"] > 0, self.cal.voltage_max_v, 0.0)


def test_a_python_law_runs_through_the_same_interface_and_gets_failsafe_for_nan():
    law = BangBang(CAL)
    m = {k: np.zeros((1, 4)) for k in INPUTS}
    m["body_vel_m_s"] = np.array([[0.1, -0.1, np.nan, 0.2]])
    np.testing.assert_array_equal(law.update(0.002, m), [[VMAX, 0.0, CAL.failsafe_voltage_v, VMAX]])


def test_python_and_compiled_forms_of_a_law_agree_in_the_closed_loop(params):
    """The offline loop runs a Python law tick by tick and a built-in law compiled: same numbers."""
    from mr_hil.controller.laws import SkyhookOnOff
    from mr_hil.offline.closed_loop import run_law
    from mr_hil.plant.roads import make_road

    class PythonSkyhookOnOff(Law):
        name = "skyhook-onoff (python)"
        uses = SkyhookOnOff.uses

        def voltage(self, dt_s, m, ok):
            return np.where(m["body_vel_m_s"] * m["deflection_rate_m_s"] > 0, self.cal.voltage_max_v, 0.0)

    road = make_road("bump2")
    compiled, _ = run_law(params, road, "skyhook-onoff", CAL, duration_s=2.0)
    python, _ = run_law(params, road, PythonSkyhookOnOff(CAL), CAL, duration_s=2.0)
    np.testing.assert_array_equal(python.voltage_v, compiled.voltage_v)
    np.testing.assert_array_equal(python.q, compiled.q)
