"""The compiled metrics pass against the numpy version it replaced (kept here only), and the
chunked fingerprint against the hash of the whole arrays' bytes."""

import hashlib

import numpy as np
import pytest

from mr_hil.controller.config import load_calibration
from mr_hil.dbc import CORNERS
from mr_hil.offline.closed_loop import run_law
from mr_hil.plant import kernel as pk
from mr_hil.plant import metrics as pm
from mr_hil.plant.metrics import Tyres, compute_metrics, wk_filter
from mr_hil.plant.model import HEAVE, PITCH, ROLL
from mr_hil.plant.roads import make_road
from mr_hil.plant.simulate import Stepper, simulate


def _rms(x, axis=0):
    return np.sqrt(np.mean(np.square(x), axis=axis))


def numpy_settling(t, heave_m, t_ref_s, band_m=pm.SETTLING_BAND_M):
    if t_ref_s is None:
        return None
    outside = np.nonzero((t >= t_ref_s) & (np.abs(heave_m) > band_m))[0]
    if outside.size == 0:
        return 0.0
    last = outside[-1]
    if last >= len(t) - 1:
        return None
    return float(t[last + 1] - t_ref_s)


def numpy_longest_run(mask):
    edges = np.diff(np.pad(mask, ((1, 1), (0, 0))).astype(np.int8), axis=0)
    out = np.zeros(mask.shape[1], dtype=np.int64)
    for i in range(mask.shape[1]):
        starts, ends = np.flatnonzero(edges[:, i] == 1), np.flatnonzero(edges[:, i] == -1)
        if starts.size:
            out[i] = np.max(ends - starts)
    return out


def numpy_metrics(t, q, qdd, deflection_m, voltage_v, tyres, *, settle_ref_s=None, dt_s=None):
    """The metrics as numpy computed them before the compiled pass (the reference)."""
    fs = 1.0 / (dt_s if dt_s is not None else float(np.median(np.diff(t))))
    heave, pitch, roll, heave_acc = q[:, HEAVE], q[:, PITCH], q[:, ROLL], qdd[:, HEAVE]
    weighted = wk_filter(heave_acc, fs)
    dt = 1.0 / fs
    ratio = np.asarray(tyres.load_ratio)
    airborne = ratio <= -1.0
    lift_off_s = np.sum(airborne, axis=0) * dt
    per_corner = {
        "peak_deflection_m": np.max(np.abs(deflection_m), axis=0), "rms_deflection_m": _rms(deflection_m),
        "rms_dynamic_tyre_load_ratio": _rms(ratio), "peak_dynamic_tyre_load_ratio": np.max(np.abs(ratio), axis=0),
        "wheel_lift_off_s": lift_off_s, "wheel_lift_off_m": lift_off_s * tyres.speed_m_s,
        "longest_wheel_lift_off_s": numpy_longest_run(airborne) * dt,
        "mean_voltage_v": np.mean(voltage_v, axis=0), "peak_voltage_v": np.max(voltage_v, axis=0),
    }
    return {
        "peak_heave_m": float(np.max(np.abs(heave))), "rms_heave_m": float(_rms(heave)),
        "peak_pitch_rad": float(np.max(np.abs(pitch))), "peak_roll_rad": float(np.max(np.abs(roll))),
        "rms_heave_accel_m_s2": float(_rms(heave_acc)), "wk_rms_heave_accel_m_s2": float(_rms(weighted)),
        "wk_vdv_heave_m_s1_75": float(np.sum(weighted**4) * dt) ** 0.25,
        "settling_time_s": numpy_settling(t, heave, settle_ref_s),
        "corners": {name: {key: float(v[i]) for key, v in per_corner.items()} for i, name in enumerate(CORNERS)},
    }


def numpy_run_metrics(run, b=0):
    """RunResult.metrics as it was: the whole derived array, then numpy."""
    d, p, speed = run.derived, run.params[b], run.speed_kmh[b] / 3.6
    static = run.S[b, pk.STATIC_LOAD : pk.STATIC_LOAD + 4]
    return numpy_metrics(run.t, run.q[:, b], run.qdd[:, b], d["s"][:, b], run.voltage_v[:, b],
                         Tyres(d["tyre_dyn"][:, b] / static, speed),
                         settle_ref_s=run.roads[b].rear_exit_time_s(speed, p.wheelbase_m), dt_s=run.dt_s)


def assert_close(ours, ref, rel=1e-12, where=""):
    if isinstance(ref, dict):
        assert set(ours) == set(ref), where
        for key in ref:
            assert_close(ours[key], ref[key], rel, f"{where}.{key}")
    elif ref is None:
        assert ours is None, where
    else:
        assert ours == pytest.approx(ref, rel=rel, abs=0.0), f"{where}: {ours!r} vs numpy {ref!r}"


@pytest.fixture(scope="module")
def runs(params):
    """A bump with a flying wheel, a random road under fuzzy (longer than a chunk), and a batch."""
    bump = simulate(params, make_road("bump1", speed_kmh=40.0, wheelbase_m=params.wheelbase_m), damper="passive",
                    speed_kmh=40.0)
    road = make_road("iso8608-D", speed_kmh=60.0, duration_s=30.0, seed=4, wheelbase_m=params.wheelbase_m)
    fuzzy = run_law(params.replace(speed_kmh=60.0), road, "fuzzy", load_calibration(), duration_s=30.0)[0]
    return {"bump": bump, "fuzzy": fuzzy}


def test_the_compiled_pass_gives_numpys_metrics(runs):
    for name, run in runs.items():
        ours, ref = run.metrics(), numpy_run_metrics(run)
        assert_close(ours, ref, where=name)
        # the per-corner sums are numpy's own order, the maxima exact: equal to the last bit
        for corner in CORNERS:
            for key in ("peak_deflection_m", "rms_deflection_m", "peak_voltage_v", "mean_voltage_v",
                        "wheel_lift_off_s", "longest_wheel_lift_off_s", "peak_dynamic_tyre_load_ratio"):
                assert ours["corners"][corner][key] == ref["corners"][corner][key], (name, corner, key)
        assert ours["peak_heave_m"] == ref["peak_heave_m"] and ours["settling_time_s"] == ref["settling_time_s"]
    assert runs["bump"].metrics()["corners"]["FL"]["wheel_lift_off_s"] > 0  # the lift-off paths ran
    assert runs["fuzzy"].samples > 3 * pm.CHUNK_ROWS  # and the chunk boundaries


def test_metrics_after_the_time_series_reuse_its_derived_signals(runs):
    run = runs["fuzzy"]
    before = run.metrics()
    run.columns()  # computes every derived column
    assert "_derived" in run.__dict__ and run.metrics() == before


def test_compute_metrics_on_given_arrays_and_edge_cases():
    rng = np.random.default_rng(3)
    n = 2 * pm.CHUNK_ROWS + 17
    t = np.arange(n) * 1e-3
    q, qdd = rng.normal(size=(n, 7)) * 0.01, rng.normal(size=(n, 7))
    s, v = rng.normal(size=(n, 4)) * 0.02, rng.uniform(0, 2, size=(n, 4))
    ratio = rng.uniform(-0.9, 0.9, size=(n, 4))
    ratio[100:350, 1] = -1.0  # a flight of 250 samples, another of 3, one at the very end
    ratio[900:903, 1] = -1.0
    ratio[-5:, 2] = -1.0
    q[:, HEAVE] = np.where(t < 7.0, 0.01, 0.0)  # settles at 7 s
    for ref_s in (None, 2.0, 40.0):
        args = (t, q, qdd, s, v, Tyres(ratio, 12.0))
        assert_close(compute_metrics(*args, settle_ref_s=ref_s), numpy_metrics(*args, settle_ref_s=ref_s))
    m = compute_metrics(t, q, qdd, s, v, Tyres(ratio, 12.0), settle_ref_s=2.0)["corners"]
    assert m["FR"]["longest_wheel_lift_off_s"] == pytest.approx(0.25) and m["RL"]["wheel_lift_off_s"] == pytest.approx(0.005)
    never = np.full(n, 0.01)
    assert pm.settling_time_s(t, never, 1.0) is None and pm.settling_time_s(t, never * 0, 1.0) == 0.0
    q[n // 2, PITCH] = np.nan  # a run that diverged: NaN, as numpy says, not the largest finite value
    assert np.isnan(compute_metrics(t, q, qdd, s, v, Tyres(ratio, 12.0))["peak_pitch_rad"])


def whole_hash(run):
    h = hashlib.sha256()
    for arr in (run.t, run.q[:, 0], run.qd[:, 0], run.z[:, 0], run.voltage_v[:, 0]):
        h.update(np.ascontiguousarray(arr, dtype=np.float64).tobytes())
    return h.hexdigest()


def test_the_chunked_fingerprint_is_the_hash_of_the_whole_arrays(runs, params):
    for run in runs.values():
        assert run.fingerprint() == whole_hash(run)
    st = Stepper(params, [make_road("bump1")] * 2, damper="mr", duration_s=3.0, dt_s=1e-3, speed_kmh=20.0)
    st.set_voltage([[0.5] * 4, [1.0] * 4])
    st.step(0, st.n_steps)
    window = st.window(700, 2900)  # a running plant's window: it starts later, in a larger array
    assert window.fingerprint() == whole_hash(window) and window.t[0] == 700 * 1e-3
    assert window.end_s == window.t[-1] and window.samples == len(window.t)
