"""hil-test --timeseries mf4: every plant run of the cases (the case's and its references') keeps
its time series as MDF4, which asammdf reads, and the report's figure is drawn from it."""

import textwrap

import numpy as np
from asammdf import MDF

from mr_hil.cli.hil_test import main


def test_a_campaign_keeps_every_run_in_mdf4_and_draws_its_figure_from_it(tmp_path):
    path = tmp_path / "campaign.toml"
    path.write_text(textwrap.dedent("""
        [campaign]
        name = "mdf4"
        law = "pid"
        mode = "offline"

        [[case]]
        name = "pid on bump1"
        road = "bump1"
        duration_s = 1.0
        """))
    out = tmp_path / "out"
    assert main([str(path), "--timeseries", "mf4", "--out", str(out), "--quiet"]) == 0
    folder = out / "pid-on-bump1"
    runs = [folder, *sorted(folder.glob("reference-*"))]
    assert len(runs) >= 2  # the case and its passive reference
    for run in runs:
        assert not (run / "timeseries.csv").exists()
        with MDF(run / "timeseries.mf4") as mdf:
            heave = mdf.get("x5")
            assert heave.unit == "m" and len(heave.samples) == 1001 and np.abs(heave.samples).max() > 0.01
    assert (folder / "figure.png").stat().st_size > 10_000
    assert "--timeseries mf4" in (folder / "case.json").read_text()  # the commands as run, to run by hand
