"""The sine dwell's analysis: the fundamental's gain and phase, the distortion, the other components,
against signals whose answer is known and against the passive car's exact transfer function."""

import csv
import math
from pathlib import Path

import numpy as np
import pytest

from mr_hil.paper.frequency import MEASURES, OUTPUTS, analyse, sine_dwell, window
from mr_hil.paper.report import write_frequency

F = 7.953  # a dwell frequency of the report's grid: its window is not a whole number of 1 ms steps
T = np.arange(0.0, window(F) + 1e-9, 1e-3)
U = 0.01 * np.sin(2 * np.pi * F * T)
REPORT = Path(__file__).resolve().parents[2] / "docs" / "report" / "frequency_response.csv"


def wave(gain, phase_rad, f=F, t=T):
    return 0.01 * gain * np.sin(2 * np.pi * f * t + phase_rad)


def test_a_pure_sine_has_its_gain_and_phase_and_no_distortion():
    got = analyse(T, U, wave(0.37, math.radians(-123.0)), F)
    assert got["gain"] == pytest.approx(0.37, rel=1e-9)
    assert got["phase_deg"] == pytest.approx(-123.0, abs=1e-7)
    assert got["rms_ratio"] == pytest.approx(0.37, rel=1e-3)  # the window is whole periods within one step
    assert got["distortion"] < 1e-9 and abs(got["offset_rel"]) < 1e-9
    assert got["period_change"] < 1e-3  # y(t) against y(t - T), linearly interpolated between steps


def test_a_harmonic_and_an_offset_are_told_apart_from_the_fundamental():
    y = wave(0.5, 0.3) + 0.1 * wave(0.5, 1.1, f=3 * F) + 0.002
    got = analyse(T, U, y, F)
    assert got["gain"] == pytest.approx(0.5, rel=1e-4) and got["phase_deg"] == pytest.approx(math.degrees(0.3), abs=0.01)
    assert got["other_hz"] == pytest.approx(3 * F, abs=0.1) and got["other_rel"] == pytest.approx(0.1, rel=0.01)
    assert got["offset_rel"] == pytest.approx(0.002 / 0.005, rel=1e-3)
    rest = math.sqrt((0.1 * 0.005) ** 2 / 2 + 0.002**2)
    assert got["distortion"] == pytest.approx(rest / math.sqrt(0.005**2 / 2 + rest**2), rel=1e-3)


def test_a_subharmonic_is_found_below_the_dwell_frequency():
    t = np.arange(0.0, 2 * window(F) + 1e-9, 1e-3)  # an even number of periods
    y = wave(0.2, 0.0, t=t) + 0.3 * wave(0.2, 0.5, f=F / 2, t=t)
    got = analyse(t, 0.01 * np.sin(2 * np.pi * F * t), y, F)
    assert got["other_hz"] == pytest.approx(F / 2, abs=0.05) and got["other_rel"] == pytest.approx(0.3, rel=0.01)
    assert got["period_change"] > 0.3  # not periodic with the dwell period


def test_the_fundamental_and_the_distortion_make_up_the_rms_ratio():
    y = wave(0.8, 1.0) + 0.4 * wave(0.8, 0.2, f=2 * F) + 0.003 + 0.001 * np.sin(2 * np.pi * 0.7 * T)
    got = analyse(T, U, y, F)
    assert got["gain"] == pytest.approx(got["rms_ratio"] * math.sqrt(1 - got["distortion"] ** 2), rel=2e-3)


def test_the_passive_car_has_the_gain_and_phase_of_its_transfer_function(params, model):
    freqs = [0.8, 1.5, 5.0, 12.0]
    got = sine_dwell(params, None, frequencies_hz=freqs)["analysis"]
    for n, f in enumerate(freqs):
        w = 2 * np.pi * f
        H = np.linalg.solve(model.K - w**2 * model.M + 1j * w * model.C_passive, model.B_road @ np.ones(4))
        for key, dof in OUTPUTS.items():
            g = got[key]["gain"][n] * np.exp(1j * math.radians(got[key]["phase_deg"][n]))
            assert abs(g - H[dof]) <= 0.01 * abs(H[dof]), (f, key, g, H[dof])
            assert got[key]["distortion"][n] < 0.01, (f, key)


def test_the_report_writes_the_analysis_beside_the_rms_ratio(tmp_path):
    freqs = np.array([1.0, 2.0])
    point = {"frequency_hz": freqs, **{k: np.array([0.5, 0.25]) for k in OUTPUTS},
             "analysis": {k: {m: np.array([0.4, 0.125]) for m in MEASURES} for k in OUTPUTS}}
    write_frequency({"passive": point, "sh-add": point}, tmp_path)
    with open(tmp_path / "frequency_response.csv", newline="") as fh:
        header, first = list(csv.reader(fh))[:2]
    old = ["frequency_hz"] + [f"{lab} {k}" for lab in ("passive", "sh-add") for k in OUTPUTS]
    assert header[: len(old)] == old  # the RMS columns where they were
    assert header[len(old)] == "passive heave_m_per_m gain" and "sh-add roll_rad_per_m period_change" in header
    assert first[header.index("sh-add pitch_rad_per_m distortion")] == "0.4"
    md = (tmp_path / "frequency_response.md").read_text()
    assert "| 1 | 0.500 | 0.500 |" in md  # the RMS table as before
    assert "### pitch [rad/m]: fundamental gain (distortion)" in md and "| 2 | 0.125 (12 %) | 0.125 (12 %) |" in md


def test_the_committed_report_is_consistent():
    """docs/report's own numbers (hil-report --out docs/report): every point's fundamental and distortion
    make up its RMS ratio, and the passive car, a linear system, has no distortion once settled."""
    with open(REPORT, newline="") as fh:
        rows = list(csv.DictReader(fh))
    labels = {name.split(" heave_m_per_m")[0] for name in rows[0] if name.endswith(" heave_m_per_m")}
    assert {"passive", "fuzzy", "sh-add"} <= labels
    for row in rows:
        for lab in labels:
            for key in OUTPUTS:
                rms, gain, d = (float(row[f"{lab} {key}{m}"]) for m in ("", " gain", " distortion"))
                # gain^2 = rms^2 (1 - d^2); d has 5 digits in the file, which matters where d is near 1
                assert abs(gain**2 - rms**2 * (1 - d**2)) <= 0.02 * gain**2 + 1e-4 * rms**2, (row["frequency_hz"], lab, key)
        assert float(row["passive heave_m_per_m distortion"]) < 0.01
