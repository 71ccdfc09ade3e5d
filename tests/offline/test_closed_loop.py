"""Offline closed loop, tuning, and the sine-dwell machinery against linear theory."""

import json

import numpy as np
import pytest

from mr_hil.cli.plant_emulator import main
from mr_hil.controller.config import load_calibration
from mr_hil.controller.laws import make_law
from mr_hil.offline.closed_loop import CalibrationChanges, run_law
from mr_hil.paper import tuning
from mr_hil.paper.frequency import sine_dwell
from mr_hil.plant.roads import make_road
from mr_hil.plant.simulate import control_every

CAL = load_calibration()


def test_law_runs_at_its_rate_with_zero_order_hold(params):
    run, _ = run_law(params, make_road("bump1"), "fuzzy", CAL, rate_hz=250, duration_s=1.0)
    v = run.voltage_v[:-1, 0, 0]
    assert np.all(v.reshape(-1, 4) == v.reshape(-1, 4)[:, :1])  # held for 4 plant steps
    assert len(np.unique(v)) > 10
    assert control_every(500) == 2
    with pytest.raises(ValueError, match="must divide the plant rate 1000 Hz"):
        control_every(300)


def test_cli_closed_loop_summary_names_law_and_gains(tmp_path):
    out = tmp_path / "fz"
    assert main(["--road", "bump2", "--law", "fuzzy", "--duration", "2", "--out", str(out), "--quiet"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["law"]["name"] == "fuzzy" and summary["law"]["gains"]["kde_s_per_m"] == 14.0
    assert summary["law"]["rate_hz"] == 500 and summary["damper"] == "mr"


@pytest.mark.parametrize("argv,message", [
    (["--road", "bump1", "--law", "lqr"], "unknown law 'lqr'; allowed"),
    (["--road", "bump1", "--law", "pid", "--rate", "300"], "must divide the plant rate"),
    (["--road", "bump1", "--law", "pid", "--damper", "passive"], "drop --damper passive"),
])
def test_cli_law_usage_errors(argv, message, capsys):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2 and message in capsys.readouterr().err


def test_tuning_improves_on_a_small_grid(params, monkeypatch):
    monkeypatch.setitem(tuning.SEARCH, "pid", {"pid_p": [0, 75], "pid_i": [0, 80], "pid_d": [0.5, 2]})
    monkeypatch.setattr(tuning, "REFINE_FACTORS", (0.8, 1.0, 1.25))
    result = tuning.Tuner(params, CAL).tune("pid")
    assert result.cost <= result.paper_cost
    assert set(result.gains) == {"P", "I", "D"}


def test_sine_dwell_of_the_passive_car_matches_its_transfer_function(params, model):
    freqs = [0.8, 1.5, 5.0, 12.0]
    got = sine_dwell(params, None, frequencies_hz=freqs)["heave_m_per_m"]
    for f, g in zip(freqs, got):
        w = 2 * np.pi * f
        H = np.linalg.solve(model.K - w**2 * model.M + 1j * w * model.C_passive, model.B_road @ np.ones(4))
        assert g == pytest.approx(abs(H[4]), rel=0.01), f


def test_a_calibration_change_at_a_tick_runs_the_same_kernels_from_that_tick_on(params):
    """CalibrationChanges (what an XCP write does in the ECU, offline): no change is the compiled run bit
    for bit; a change of P at tick n leaves the states before tick n's update as they were."""
    cal, road = load_calibration(), make_road("bump1", duration_s=1.0)
    plain, _ = run_law(params, road, "pid", cal, duration_s=1.0)
    same, _ = run_law(params, road, CalibrationChanges(make_law("pid", cal), {}), cal, duration_s=1.0)
    assert same.fingerprint() == plain.fingerprint()
    law = CalibrationChanges(make_law("pid", cal), {200: {"pid.p_v_per_m": 150.0}})
    changed, _ = run_law(params, road, law, cal, duration_s=1.0)
    every = control_every(500.0, plain.dt_s)
    first = np.flatnonzero(np.any(changed.states[0] != plain.states[0], axis=1))[0]
    assert first == 200 * every + 1  # the state after tick 200's update: its voltage took the new P
    assert law.law.cal.pid_p == 150.0 and law.law.cal_vector[0, 3] == 150.0
