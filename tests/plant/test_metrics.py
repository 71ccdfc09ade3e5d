"""Metrics: Wk weighting against ISO 2631-1, RMS/VDV, settling time, summary names."""

import numpy as np
import pytest

from mr_hil.plant.metrics import settling_time_s, wk_filter, wk_magnitude
from mr_hil.plant.roads import make_road
from mr_hil.plant.simulate import simulate

# ISO 2631-1:1997 Table 3, Wk column (factor x 1000 / 1000).
ISO_WK = {1.0: 0.482, 4.0: 0.967, 8.0: 1.036, 16.0: 0.768}


def test_wk_magnitude_matches_the_standard():
    for f, expected in ISO_WK.items():
        assert wk_magnitude([f])[0] == pytest.approx(expected, rel=0.01), f


def test_wk_time_domain_filter_at_1khz():
    fs = 1000.0
    t = np.arange(0, 20, 1 / fs)
    for f, expected in ISO_WK.items():
        y = wk_filter(np.sin(2 * np.pi * f * t), fs)
        steady = y[len(y) // 2 :]
        gain = np.sqrt(2) * np.sqrt(np.mean(steady**2))
        assert gain == pytest.approx(expected, rel=0.01), f
    with pytest.raises(ValueError, match="at least 1000 Hz"):
        wk_filter(np.zeros(10), 500.0)


def test_wk_filter_equals_scipys_bilinear_transform_and_sosfilt():
    """The per-section bilinear transform and the compiled cascade against scipy.signal's own
    (the analog product, tf2zpk, bilinear_zpk, zpk2sos, sosfilt), on noise and at 4 columns."""
    from scipy import signal

    from mr_hil.plant.metrics import wk_digital_magnitude, wk_sections

    fs = 1000.0
    num, den = np.array([1.0]), np.array([1.0])
    for b, a in wk_sections():
        num, den = np.polymul(num, b), np.polymul(den, a)
    sos = signal.zpk2sos(*signal.bilinear_zpk(*signal.tf2zpk(np.trim_zeros(num, "f"), den), fs))
    x = np.random.default_rng(0).normal(size=(20000, 4))
    ours, theirs = wk_filter(x, fs), signal.sosfilt(sos, x, axis=0)
    assert np.max(np.abs(ours - theirs)) < 1e-9 * np.max(np.abs(theirs))
    f = np.array([0.5, 1.0, 4.0, 8.0, 16.0, 40.0])
    _, h = signal.sosfreqz(sos, worN=f, fs=fs)
    np.testing.assert_allclose(wk_digital_magnitude(f, fs), np.abs(h), rtol=1e-9)
    np.testing.assert_allclose(wk_magnitude(f), np.abs(signal.freqs(num, den, worN=2 * np.pi * f)[1]), rtol=1e-12)


def test_settling_time():
    t = np.linspace(0, 10, 1001)
    x = np.where(t < 4, 0.01, 0.0)
    assert settling_time_s(t, x, 2.0) == pytest.approx(2.0, abs=0.011)
    assert settling_time_s(t, np.zeros_like(t), 2.0) == 0.0
    assert settling_time_s(t, np.full_like(t, 0.01), 2.0) is None
    assert settling_time_s(t, x, None) is None


def test_run_metrics_have_the_spec_names(params):
    run = simulate(params, make_road("bump1"))
    m = run.metrics()
    for key in ("peak_heave_m", "rms_heave_m", "peak_pitch_rad", "peak_roll_rad", "rms_heave_accel_m_s2",
                "wk_rms_heave_accel_m_s2", "wk_vdv_heave_m_s1_75", "settling_time_s"):
        assert np.isfinite(m[key]), key
    assert set(m["corners"]) == {"FL", "FR", "RL", "RR"}
    for corner in m["corners"].values():
        assert set(corner) >= {"peak_deflection_m", "rms_deflection_m", "rms_dynamic_tyre_load_ratio",
                               "mean_voltage_v", "peak_voltage_v"}
    assert 0 < m["settling_time_s"] < 3
    assert m["wk_rms_heave_accel_m_s2"] < m["rms_heave_accel_m_s2"] * 1.1


def test_static_tyre_loads_sum_to_the_weight(params):
    loads = params.static_tyre_load_n()
    weight = (params.body_mass_kg + params.wheel_mass_kg.sum()) * params.gravity_m_per_s2
    assert loads.sum() == pytest.approx(weight)
    assert loads[0] > loads[1]  # the COG is nearer the left track (c < d)
    assert loads[0] > loads[2]  # and nearer the front axle (a < b)
