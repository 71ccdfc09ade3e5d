"""Roads: bump geometry, wheelbase delay, ISO 8608 spectrum, road files."""

import numpy as np
import pytest
from scipy import signal

from mr_hil.plant.roads import ISO_CLASSES, RoadError, iso8608_direct, iso8608_gd0, iso8608_profile, make_road


def test_bump1_geometry_and_rear_delay(params):
    road = make_road("bump1")
    x = np.array([0.0, 0.99, 1.5, 2.01, 3.0])
    left, right = road.tracks(x)
    np.testing.assert_allclose(left, [0, 0, 0.10, 0, 0], atol=1e-6)
    np.testing.assert_array_equal(left, right)
    v = params.speed_kmh / 3.6
    t_front_peak = 1.5 / v
    t_rear_peak = (1.5 + params.wheelbase_m) / v
    zr = road.corner_heights(np.array([t_front_peak, t_rear_peak]), v, params.wheelbase_m)
    np.testing.assert_allclose(zr[0], [0.1, 0.1, 0, 0], atol=1e-6)
    np.testing.assert_allclose(zr[1], [0, 0, 0.1, 0.1], atol=1e-6)


def test_bump2_left_only_and_step():
    left, right = make_road("bump2").tracks(np.linspace(0, 3, 301))
    assert left.max() == pytest.approx(0.1, abs=1e-6) and np.all(right == 0)
    step = make_road("step")
    h, _ = step.tracks(np.array([0.99, 1.025, 1.06, 10.0]))
    np.testing.assert_allclose(h, [0, 0.05, 0.10, 0.10], atol=1e-6)


def test_iso8608_psd_matches_class():
    road_class = "C"
    dx = 0.02
    x = np.arange(0, 2400.0, dx)
    left, right = iso8608_profile(0.0, dx, len(x), road_class, seed=3)
    gd0 = iso8608_gd0(road_class)
    for track in (left, right):
        n, psd = signal.welch(track, fs=1 / dx, nperseg=2**14)  # one-sided, m^3
        # third-octave band averages over the synthesis band
        edges = 0.02 * 2 ** (np.arange(0, 25) / 3)
        for lo, hi in zip(edges[:-1], edges[1:]):
            if hi > 2.5:
                break
            sel = (n >= lo) & (n < hi)
            target = np.mean(gd0 * (n[sel] / 0.1) ** -2)
            assert np.mean(psd[sel]) == pytest.approx(target, rel=0.20), (road_class, lo)
    assert np.corrcoef(left, right)[0, 1] < 0.1  # independent phases
    # Every other class is the same synthesis scaled by sqrt(Gd0): check the scale on a short piece.
    for other in "ABDEFGH":
        scaled, _ = iso8608_profile(0.0, dx, 5000, other, seed=3)
        np.testing.assert_allclose(scaled, left[:5000] * np.sqrt(iso8608_gd0(other) / gd0), rtol=1e-9, atol=1e-15)


def test_iso8608_fast_synthesis_equals_the_direct_sum_of_cosines():
    """The chirp-z (FFT) evaluation is the plain sum of the same cosines, across block edges."""
    x0, dx, count = -0.01, 0.01, 40000  # more than two blocks
    left, right = iso8608_profile(x0, dx, count, "D", seed=11)
    pick = np.r_[0:50, 16370:16400, 32760:32790, count - 50 : count]
    x = x0 + pick * dx
    left_d, right_d = iso8608_direct(x, "D", seed=11)
    scale = np.max(np.abs(left_d))
    assert np.max(np.abs(left[pick] - left_d)) < 1e-10 * scale
    assert np.max(np.abs(right[pick] - right_d)) < 1e-10 * scale


def test_iso_roads_are_seeded_and_start_flat():
    a = make_road("iso8608-D", seed=5)
    b = make_road("iso8608-D", seed=5)
    c = make_road("iso8608-D", seed=6)
    np.testing.assert_array_equal(a.left_m, b.left_m)
    assert not np.array_equal(a.left_m, c.left_m)
    assert abs(a.tracks(0.0)[0]) < 1e-12
    assert set(ISO_CLASSES) == set("ABCDEFGH")


def test_road_csv(tmp_path):
    good = tmp_path / "road.csv"
    good.write_text("distance_m,left_m,right_m\n0,0,0\n1,0.01,0.02\n2,0,0\n")
    road = make_road(str(good))
    left, right = road.tracks(np.array([0.5, 1.0, 5.0]))
    np.testing.assert_allclose(left, [0.005, 0.01, 0.0])
    np.testing.assert_allclose(right, [0.01, 0.02, 0.0])
    cases = {
        "dist,left,right\n0,0,0\n": ":1: header",
        "distance_m,left_m,right_m\n0,0,0\n1,x,0\n": ":3: not a number",
        "distance_m,left_m,right_m\n0,0,0\n0,0,0\n": ":3: distance 0.0 is not greater",
        "distance_m,left_m,right_m\n0,0,0\n1,nan,0\n": ":3: NaN",
        "distance_m,left_m,right_m\n0,0,0\n1,0\n": ":3: expected 3 values",
        "distance_m,left_m,right_m\n0,0,0\n": "at least 2 data rows",
    }
    for i, (text, expected) in enumerate(cases.items()):
        bad = tmp_path / f"bad{i}.csv"
        bad.write_text(text)
        with pytest.raises(RoadError, match=expected.replace("(", r"\(")):
            make_road(str(bad))
    with pytest.raises(RoadError, match="no such road file"):
        make_road(str(tmp_path / "missing.csv"))


def test_unknown_road_lists_what_is_allowed():
    with pytest.raises(RoadError, match="unknown road 'bump3'; allowed: bump1, bump2"):
        make_road("bump3")
