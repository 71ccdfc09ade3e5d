"""The fixed-step integrator against a tight scipy reference (Radau, rtol 1e-9) on bump1."""

import numpy as np
import pytest

from mr_hil.plant.model import HEAVE
from mr_hil.plant.reference import radau_reference
from mr_hil.plant.roads import make_road
from mr_hil.plant.simulate import simulate


@pytest.mark.parametrize("damper,voltage", [("passive", 0.0), ("mr", 0.76)])
def test_bump1_peak_heave_matches_radau(params, damper, voltage):
    road = make_road("bump1")
    run = simulate(params, road, damper=damper, voltage_v=voltage)
    ref = radau_reference(params, road, damper=damper, voltage_v=voltage, t_eval=run.t)
    ours, theirs = np.max(np.abs(run.q[:, 0, HEAVE])), np.max(np.abs(ref.y[HEAVE]))
    rel = abs(ours - theirs) / theirs
    print(f"{damper}: peak heave {ours:.9f} m vs Radau {theirs:.9f} m, relative error {rel:.2e}")
    assert rel < 1e-3  # target 0.1 %; measured about 1e-8
    # The whole trajectory, every dof, relative to that dof's peak (measured below 1e-4).
    err = np.max(np.abs(run.q[:, 0, :] - ref.y[:7].T), axis=0) / np.max(np.abs(ref.y[:7]), axis=1)
    print("per-dof max error / peak:", np.array2string(err, precision=2))
    assert np.all(err < 1e-3)
