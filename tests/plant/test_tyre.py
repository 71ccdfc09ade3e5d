"""The unilateral tyre (docs/guide/tyre.md): its law, its static loads, a drop test against the
analytic flight time, energy through lift-offs and landings, a piecewise Radau reference with
contact events, and the lift-off metrics."""

import math

import numpy as np
import pytest

from mr_hil.plant import kernel as pk
from mr_hil.plant.model import HEAVE, N_CORNERS, N_DOF, FullCarModel
from mr_hil.plant.params import DEFAULT_PARAMETERS, ParameterError, load_parameters
from mr_hil.plant.reference import radau_reference
from mr_hil.plant.roads import Road, make_road
from mr_hil.plant.simulate import Stepper, simulate

FLAT = Road("flat", np.array([-10.0, 1e4]), np.zeros(2), np.zeros(2), 5.0)


def _asymmetric(params):
    """Every corner different (as in test_model), so an index error cannot hide behind symmetry."""
    return params.replace(wheel_mass_kg=np.array([24.0, 26.0, 27.0, 23.0]),
                          tyre_stiffness_n_per_m=np.array([2.4e6, 2.6e6, 2.5e6, 2.7e6]),
                          spring_stiffness_n_per_m=np.array([14000.0, 16000.0, 15500.0, 13500.0]),
                          passive_damping_n_s_per_m=np.array([1200.0, 1300.0, 1250.0, 1350.0]))


def _run_from(params, y0, duration_s, dt_s=1e-3, road=FLAT):
    """The kernel from the state y0 (passive dampers) over `road`."""
    st = Stepper(params, [road], damper="passive", duration_s=duration_s, dt_s=dt_s, speed_kmh=params.speed_kmh)
    st.y[0] = y0
    st.step(0, st.n_steps)
    return st.result(st.n_steps)


def _crossings(t, contact):
    """Times where a contact force changes sign, linearly interpolated: (time, +1 landing / -1 lift-off)."""
    sign = contact > 0
    k = np.flatnonzero(sign[1:] != sign[:-1])
    tc = t[k] + (t[k + 1] - t[k]) * contact[k] / (contact[k] - contact[k + 1])
    return tc, np.where(sign[k + 1], 1, -1)


def test_the_default_is_unilateral_and_the_switch_is_checked(tmp_path):
    assert load_parameters().tyre_model == "unilateral"
    assert load_parameters(overrides={"tyre.model": "linear"}).tyre_model == "linear"
    with pytest.raises(ParameterError, match=r"tyre.model' = 'elastic'; allowed: unilateral, linear"):
        load_parameters(overrides={"tyre.model": "elastic"})
    with pytest.raises(ParameterError, match="did you mean 'tyre.model'"):
        load_parameters(overrides={"tyre.modle": "linear"})
    bad = tmp_path / "car.toml"
    bad.write_text(DEFAULT_PARAMETERS.read_text().replace('model = "unilateral"',
                                                                                          'modl = "linear"'))
    with pytest.raises(ParameterError, match=r"\[tyre\] modl: unknown key; did you mean \[tyre\] model\?"):
        load_parameters(bad)


def test_the_tyre_law():
    kt, static = 2.5e6, 4000.0
    for unilateral in (0.0, 1.0):  # on the road (compressed beyond static or not): kt (zr - x), both laws
        for x, zr in ((0.001, 0.0), (-0.002, 0.0), (0.0, 0.0011), (0.0015, 0.0)):
            assert pk.tyre_force(kt, static, unilateral, x, zr) == kt * (zr - x)
    assert pk.tyre_force(kt, static, 1.0, 0.01, 0.0) == -static  # 10 mm above the road: in the air
    assert pk.tyre_force(kt, static, 0.0, 0.01, 0.0) == pytest.approx(-25000.0)  # the linear tyre pulls
    assert pk.tyre_force(kt, static, 1.0, 0.0, -0.01) == -static  # the road falls away under it
    assert pk.tyre_force(kt, static, 1.0, static / kt, 0.0) == pytest.approx(-static)  # the edge: no contact force


def test_static_loads_are_the_models_equilibrium(params):
    """The loads at q = 0 are those of K q_s = gravity (the model's own statics), for an
    asymmetric car, and not the lever split (which twists the body on four springs)."""
    car = _asymmetric(params)
    model = FullCarModel.from_params(car)
    g = car.gravity_m_per_s2
    weights = -g * np.concatenate([car.wheel_mass_kg, [car.body_mass_kg, 0.0, 0.0]])
    q_static = np.linalg.solve(model.K, weights)
    np.testing.assert_allclose(car.static_tyre_load_n(), -car.tyre_stiffness_n_per_m * q_static[:N_CORNERS], rtol=1e-12)
    # Equilibrium of the free car: the loads carry the weight and put no moment on it.
    loads = params.static_tyre_load_n()
    assert loads.sum() == pytest.approx((params.body_mass_kg + params.wheel_mass_kg.sum()) * g, rel=1e-12)
    body_loads = loads - params.wheel_mass_kg * g  # what the springs carry: the body's weight, at its COG
    assert body_loads @ params.pitch_lever_m == pytest.approx(0.0, abs=1e-9)
    assert body_loads @ params.roll_lever_m == pytest.approx(0.0, abs=1e-9)
    split = np.outer([params.b_m, params.a_m], [params.d_m, params.c_m]).ravel() / params.wheelbase_m / (
        params.c_m + params.d_m) * params.body_mass_kg * g + params.wheel_mass_kg * g
    assert np.max(np.abs(loads - split)) > 60.0  # 69 N a corner on Table 1
    # The kernel carries them: S holds them, and at q = 0 on a flat road nothing moves.
    run = simulate(car, FLAT, damper="passive", duration_s=0.05)
    np.testing.assert_array_equal(run.S[0, pk.STATIC_LOAD:pk.STATIC_LOAD + 4], car.static_tyre_load_n())
    assert np.max(np.abs(run.states)) == 0.0


def _free_wheel(params, corner):
    """A car whose corner's wheel hangs on nothing but its tyre (no spring, no damper there): a ball
    on the tyre spring, in free flight under gravity while it is in the air. The body stands on the
    other three, its centre of gravity moved towards the opposite corner so that it stays inside them."""
    car = _asymmetric(params)
    alone = np.arange(N_CORNERS) == corner
    front, left = corner < 2, corner % 2 == 0
    car = car.replace(spring_stiffness_n_per_m=np.where(alone, 0.0, car.spring_stiffness_n_per_m),
                      passive_damping_n_s_per_m=np.where(alone, 0.0, car.passive_damping_n_s_per_m),
                      a_m=1.6 if front else 1.0, b_m=1.0 if front else 1.6, c_m=1.0 if left else 0.5,
                      d_m=0.5 if left else 1.0)
    assert np.all(car.static_tyre_load_n() > 0)
    return car


def _drop(params, corner, dt_s):
    """Wheel `corner` of a _free_wheel car released 50 mm above its static place; the analytic and
    the measured times of its first landing, lift-off, landing and lift-off, and the run."""
    car = _free_wheel(params, corner)
    g, m, kt = car.gravity_m_per_s2, car.wheel_mass_kg[corner], car.tyre_stiffness_n_per_m[corner]
    static = car.static_tyre_load_n()[corner]
    assert static == pytest.approx(m * g, rel=1e-9)  # nothing but its own weight on it
    h, delta = 0.05, static / kt
    t1 = math.sqrt(2 * (h - delta) / g)  # free fall from h to where the contact force returns
    v1, w = g * t1, math.sqrt(kt / m)
    # On the road the wheel swings about its static place on the tyre spring, x = A cos(w t + alpha),
    # from x = N/kt back to it: 2 (pi - alpha) / w with tan(alpha) = v1 / (w N/kt).
    t_contact = 2 * (math.pi - math.atan(v1 / (w * delta))) / w
    expected = np.array([t1, t1 + t_contact, 3 * t1 + t_contact, 3 * t1 + 2 * t_contact])
    y0 = np.zeros(pk.N_STATES)
    y0[corner] = h
    run = _run_from(car, y0, duration_s=0.5, dt_s=dt_s)
    contact = static - kt * run.q[:, 0, corner]  # the contact force of the linear law: > 0 on the road
    times, kinds = _crossings(run.t, contact)
    assert kinds[:4].tolist() == [1, -1, 1, -1]  # landing, lift-off, landing, lift-off
    return car, expected, times[:4], run


@pytest.mark.parametrize("corner", range(4))
def test_drop_test_the_flight_time_is_the_analytic_one(params, corner):
    """A wheel on nothing but its tyre, released 50 mm above its static place: free fall until its
    contact force returns (t1 = sqrt(2 (h - N/kt) / g)), half a swing on the tyre spring, then a
    flight of 2 t1 (no damping: it leaves as fast as it landed). The other wheels stay put."""
    car, expected, times, run = _drop(params, corner, 1e-3)
    err = np.abs(times - expected)
    t1, rebound = expected[0], times[2] - times[1]
    print(f"corner {corner}, 1 ms: landing {times[0]:.6f} s (analytic {t1:.6f}, error {err[0] * 1e6:.2f} us), "
          f"on the road {(times[1] - times[0]) * 1e3:.4f} ms (analytic {(expected[1] - t1) * 1e3:.4f}), "
          f"next flight {rebound:.6f} s (analytic {2 * t1:.6f}, {100 * (rebound / (2 * t1) - 1):+.2f} %)")
    assert err[0] < 2e-6  # free fall: RK3 integrates a parabola exactly; the rest is the interpolation
    assert abs((times[1] - times[0]) - (expected[1] - expected[0])) < 1e-5
    # RK3 at 1 ms damps the 50 Hz swing on the tyre a little (|R(iwh)|^2 = 1 - (wh)^4/12 a step):
    # the wheel leaves 0.4 % slower than it landed, its next flight 0.4 % shorter.
    assert -0.006 < rebound / (2 * t1) - 1 < 0
    others = [i for i in range(N_CORNERS) if i != corner]
    assert np.max(np.abs(run.q[:, 0, others])) == 0.0 and np.max(np.abs(run.q[:, 0, HEAVE:])) == 0.0
    # The metrics see the same flights, to the sample (the last one still in the air at 0.5 s).
    airborne = expected[0] + (expected[2] - expected[1]) + (0.5 - expected[3])
    m = run.metrics()["corners"]
    name = ("FL", "FR", "RL", "RR")[corner]
    assert m[name]["wheel_lift_off_s"] == pytest.approx(airborne, abs=3e-3)
    assert m[name]["wheel_lift_off_m"] == pytest.approx(m[name]["wheel_lift_off_s"] * car.speed_kmh / 3.6, rel=1e-12)
    assert m[name]["longest_wheel_lift_off_s"] == pytest.approx(rebound, abs=1.5e-3)
    assert all(m[c]["wheel_lift_off_s"] == 0.0 for c in m if c != name)


def test_drop_test_converges_with_the_step(params):
    """The same drop at 0.1 ms: every landing and lift-off within 2 us of the analytic (1 ms: 0.6 %)."""
    _, expected, times, _ = _drop(params, 3, 1e-4)
    err = np.abs(times - expected)
    print(f"0.1 ms: errors of the four times {np.array2string(err * 1e6, precision=3)} us")
    assert err.max() < 2e-6


def _undamped(params):
    return _asymmetric(params).replace(passive_damping_n_s_per_m=np.zeros(4))


def _dropped_car(height_m=0.03):
    """The whole car raised by height_m, at rest: every wheel in the air, then landings and lift-offs."""
    y0 = np.zeros(pk.N_STATES)
    y0[:N_CORNERS] = height_m
    y0[HEAVE] = height_m
    return y0


def test_energy_is_conserved_through_lift_offs_and_landings(params):
    """No damping, no road: the car dropped from 30 mm keeps its energy (kinetic + springs + the
    unilateral tyre's potential, model.stored_energy_j) to the integrator's accuracy while its
    wheels land and leave the road again and again: the drift falls with the step as RK3's
    (third order), and is 1e-6 of the energy at 0.01 ms. (At the product's 1 ms the drop's hard
    landings ring the undamped 50 Hz wheel hop, which RK3 damps by (wh)^4/12 a step: 30 % of the
    energy in 2 s here; in a car with its dampers that mode is damped 60 times faster anyway.)"""
    car = _undamped(params)
    model = FullCarModel.from_params(car)
    drift = {}
    for dt_s in (1e-3, 1e-4, 1e-5):
        run = _run_from(car, _dropped_car(), duration_s=2.0, dt_s=dt_s)
        q, qd = run.q[:, 0], run.qd[:, 0]
        energy = model.stored_energy_j(q, qd, np.zeros((len(q), 4)))
        drift[dt_s] = np.max(np.abs(energy - energy[0])) / energy[0]
    contact = car.static_tyre_load_n() - car.tyre_stiffness_n_per_m * q[:, :N_CORNERS]
    switches = sum(len(_crossings(run.t, contact[:, i])[0]) for i in range(N_CORNERS))
    print(f"energy {energy[0]:.1f} J, {switches} lift-offs and landings in 2 s; largest drift "
          + ", ".join(f"{v:.1e} at {k * 1e3:g} ms" for k, v in drift.items()))
    assert switches >= 8
    assert drift[1e-5] < 3e-6
    assert drift[1e-3] / drift[1e-4] > 300 and drift[1e-4] / drift[1e-5] > 100  # about h^3
    # The same trajectory does not keep the linear tyre's energy (the check tells the laws apart),
    linear = FullCarModel.from_params(car.replace(tyre_model="linear"))
    assert np.max(np.abs(linear.stored_energy_j(q, qd, np.zeros((len(q), 4))) - energy[0])) / energy[0] > 0.1
    # and a tyre that pulled would have run another way.
    pulled = _run_from(car.replace(tyre_model="linear"), _dropped_car(), duration_s=2.0, dt_s=1e-5)
    assert np.max(np.abs(pulled.q[:, 0, HEAVE] - q[:, HEAVE])) > 0.01


@pytest.mark.parametrize("damper,voltage", [("passive", 0.0), ("mr", 0.76)])
def test_the_kernel_against_the_piecewise_radau_reference(params, damper, voltage):
    """bump1 at 30 km/h throws every wheel off the road, some several times: the kernel (RK3, the
    clamp inside the step) at 1 ms and 0.1 ms against Radau (rtol 1e-9) integrated piece by piece
    between contact events: states and lift-off and landing times."""
    car, duration = _asymmetric(params).replace(speed_kmh=30.0), 0.8
    road = make_road("bump1", speed_kmh=30.0, duration_s=duration)
    fine = simulate(car, road, damper=damper, voltage_v=voltage, duration_s=duration, dt_s=1e-4)
    ref = radau_reference(car, road, damper=damper, voltage_v=voltage, duration_s=duration, t_eval=fine.t)
    assert ref.y.shape[1] == len(fine.t)
    assert {corner for _, corner, kind in ref.switches if kind == "off"} == {0, 1, 2, 3}
    theirs = sorted((t, i) for t, i, _ in ref.switches)
    for dt_s, every, bounds in ((1e-3, 10, (2e-3, 1e-3)), (1e-4, 1, (1e-5, 5e-6))):
        run = fine if every == 1 else simulate(car, road, damper=damper, voltage_v=voltage, duration_s=duration)
        y = ref.y[:N_DOF, ::every]
        err = np.max(np.abs(run.q[:, 0, :] - y.T), axis=0) / np.max(np.abs(y), axis=1)
        zr, x = run.zr[:, 0], run.q[:, 0, :N_CORNERS]
        contact = car.static_tyre_load_n() + car.tyre_stiffness_n_per_m * (zr - x)
        ours = sorted((t, i) for i in range(N_CORNERS) for t in _crossings(run.t, contact[:, i])[0])
        assert [i for _, i in ours] == [i for _, i in theirs]
        late = max(abs(a - b) for (a, _), (b, _) in zip(ours, theirs))
        print(f"{damper} {voltage} V, {dt_s * 1e3:g} ms: {len(theirs)} lift-offs and landings within "
              f"{late * 1e6:.1f} us of Radau's; largest error / peak {err.max():.1e} (per dof "
              f"{np.array2string(err, formatter={'float_kind': lambda v: f'{v:.1e}'})})")
        assert err.max() < bounds[0] and late < bounds[1]


def test_linear_and_unilateral_are_the_same_car_while_the_wheels_touch(params):
    """Bit for bit where no wheel leaves the road (bump2 at 10 km/h, passive), apart where one does
    (bump1: the right rear wheel of the passive car)."""
    linear = params.replace(tyre_model="linear")
    for name, same in (("bump2", True), ("bump1", False)):
        road = make_road(name)
        a, b = simulate(params, road, damper="passive"), simulate(linear, road, damper="passive")
        assert (a.fingerprint() == b.fingerprint()) is same, name
        m = a.metrics()["corners"]
        assert (m["RR"]["wheel_lift_off_s"] > 0) is not same
        if not same:  # the linear tyre's ratio goes below -1 (it pulls); the unilateral's stops at -1
            assert np.min(b.derived["tyre_dyn"][:, 0, 3] / params.static_tyre_load_n()[3]) < -1.0
            assert np.min(a.derived["tyre_dyn"][:, 0, 3] / params.static_tyre_load_n()[3]) == -1.0


def test_a_car_that_cannot_stand_on_its_wheels_is_refused(params):
    """A static tyre load at or below zero (the centre of gravity outside the wheels that carry it)
    would leave a unilateral tyre in the air at rest: refused with the corner and the load."""
    with pytest.raises(ParameterError, match=r"RR tyre's static load is -1967 N: the car does not stand"):
        load_parameters(overrides={"corners.spring_stiffness_n_per_m": [1.0, 15000.0, 15000.0, 15000.0]})
    tipping = params.replace(spring_stiffness_n_per_m=np.array([0.0, 15000.0, 15000.0, 15000.0]))
    with pytest.raises(ValueError, match="RR tyre's static load"):
        simulate(tipping, FLAT, duration_s=0.01)


def test_the_kernel_against_radau_on_a_rough_road(params):
    """The issue's road, ISO 8608 class D at 60 km/h (Table 1 car, passive): wheels in the air much
    of the time, 56 lift-offs and landings in 0.4 s. Measured: at 1 ms the wheels within 5.1e-3 of
    their peaks, the body within 8.3e-4; at 0.1 ms 2.2e-5 and 2.2e-6."""
    car, duration = params.replace(speed_kmh=60.0), 0.4
    road = make_road("iso8608-D", speed_kmh=60.0, seed=1, duration_s=duration)
    fine = simulate(car, road, damper="passive", duration_s=duration, dt_s=1e-4)
    ref = radau_reference(car, road, damper="passive", duration_s=duration, t_eval=fine.t)
    assert len(ref.switches) > 40
    coarse = simulate(car, road, damper="passive", duration_s=duration)
    for run, every, (wheels, body) in ((coarse, 10, (2e-2, 3e-3)), (fine, 1, (1e-4, 1e-5))):
        y = ref.y[:N_DOF, ::every]
        err = np.max(np.abs(run.q[:, 0, :] - y.T), axis=0) / np.max(np.abs(y), axis=1)
        print(f"{run.dt_s * 1e3:g} ms: {len(ref.switches)} lift-offs and landings; error / peak, wheels "
              f"{err[:N_CORNERS].max():.1e}, body {err[N_CORNERS:].max():.1e}")
        assert err[:N_CORNERS].max() < wheels and err[N_CORNERS:].max() < body
