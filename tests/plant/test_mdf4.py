"""`--timeseries mf4`: the plant's time series as ASAM MDF4, read back with asammdf (not the
project's code): every column a channel with its name, unit and description, the simulated time
the master channel, the values those of the CSV and Parquet files bit for bit, in every mode."""

import subprocess
import sys

import numpy as np
import pyarrow.csv
import pyarrow.parquet
import pytest
from asammdf import MDF

from mr_hil.cli.plant_emulator import main
from mr_hil.plant.columns import describe, help_text

OFFLINE = ["--road", "bump1", "--duration", "1", "--quiet"]


def read_mf4(path) -> tuple[dict, dict]:
    """{column: values} with t_s from the master channel, and {column: (unit, comment)}, by asammdf."""
    mdf = MDF(path)
    try:
        assert len(mdf.groups) == 1
        group = mdf.groups[0]
        master = group.channels[mdf.masters_db[0]]
        assert (master.name, master.unit, master.comment, master.channel_type) == ("t_s", "s", "simulated time", 2)
        names = [ch.name for ch in group.channels if ch.name != "t_s"]
        signals = mdf.select([(name, 0, None) for name in names])
        values = {"t_s": signals[0].timestamps, **{s.name: s.samples for s in signals}}
        meta = {"t_s": (master.unit, master.comment), **{s.name: (s.unit, s.comment) for s in signals}}
        for s in signals:
            np.testing.assert_array_equal(s.timestamps, values["t_s"])  # one time base: the master
        return values, meta
    finally:
        mdf.close()


def read_csv(path) -> dict:
    table = pyarrow.csv.read_csv(path)
    return {name: table.column(name).to_numpy() for name in table.column_names}


def check_equal(mf4: dict, other: dict) -> None:
    assert list(mf4) == list(other)  # every column, in the file's order
    for name, values in other.items():
        assert mf4[name].dtype == np.float64, name
        np.testing.assert_array_equal(mf4[name], values, err_msg=name)


def check_described(meta: dict) -> None:
    for name, (unit, comment) in meta.items():
        assert (unit, comment) == describe(name) and comment, name  # describe() raises for a column it lacks


@pytest.mark.parametrize("mode", [["--damper", "mr", "--voltage", "1.1"], ["--law", "pid", "--quantize"]],
                         ids=["offline", "law"])
def test_offline_mf4_equals_csv_and_parquet_with_units_and_descriptions(tmp_path, mode):
    for kind in ("csv", "parquet", "mf4"):
        assert main(OFFLINE + mode + ["--timeseries", kind, "--out", str(tmp_path / kind)]) == 0
    values, meta = read_mf4(tmp_path / "mf4" / "timeseries.mf4")
    check_equal(values, read_csv(tmp_path / "csv" / "timeseries.csv"))
    parquet = pyarrow.parquet.read_table(tmp_path / "parquet" / "timeseries.parquet")
    check_equal(values, {n: parquet.column(n).to_numpy() for n in parquet.column_names})
    check_described(meta)
    assert meta["x6"] == ("rad", "body pitch angle from static equilibrium, positive lifts the front")
    assert meta["v1"][0] == "V" and meta["zbdd4"][0] == "m/s^2" and meta["tyre_dyn2"][0] == "N"
    assert len(values["t_s"]) == 1001 and values["t_s"][-1] == pytest.approx(1.0)
    assert (tmp_path / "mf4" / "summary.json").exists()


def test_lockstep_mf4_equals_the_lockstep_csv(bench, tmp_path):
    """Lockstep runs are repeatable bit for bit: the mf4 of one equals the csv of the other."""
    bench.run("--lockstep", "--duration", 1, out=tmp_path / "csv")
    bench.run("--lockstep", "--duration", 1, "--timeseries", "mf4", out=tmp_path / "mf4")
    values, meta = read_mf4(tmp_path / "mf4" / "timeseries.mf4")
    check_equal(values, read_csv(tmp_path / "csv" / "timeseries.csv"))
    check_described(meta)
    assert {f"failsafe{i}" for i in range(1, 5)} <= set(meta)


def test_realtime_mf4_has_every_column_described(bench, tmp_path):
    """In real time the plant adds command ages; the file holds them like every column (the values
    of a real-time run are not repeatable: their equality is the lockstep test's)."""
    bench.run("--duration", 1, "--timeseries", "mf4", plant_codes=(0, 3), controller_codes=(0, 3))
    values, meta = read_mf4(tmp_path / "timeseries.mf4")
    check_described(meta)
    assert {f"cmd_age_ms{i}" for i in range(1, 5)} | {f"failsafe{i}" for i in range(1, 5)} <= set(meta)
    assert meta["cmd_age_ms1"][0] == "ms" and len(values["t_s"]) == 1001


def test_without_asammdf_mf4_is_refused_before_the_run(tmp_path):
    out = tmp_path / "run"
    code = (f"import sys; sys.modules['asammdf'] = None; from mr_hil.cli.plant_emulator import main; "
            f"sys.exit(main({OFFLINE + ['--timeseries', 'mf4', '--out', str(out)]!r}))")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert done.returncode == 2, done.stdout + done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "--timeseries mf4: needs asammdf (pip install '.[mdf]')" in lines[0], done.stderr
    assert not out.exists()  # refused before anything ran


def test_help_lists_every_column_from_the_one_table_and_loads_no_asammdf():
    code = ("import sys, mr_hil.cli.plant_emulator as m; print(m.build_parser().format_help()); "
            "print('asammdf' in sys.modules)")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0 and done.stdout.strip().endswith("False"), done.stderr
    assert help_text(96) in done.stdout and "mf4 (ASAM MDF4, needs asammdf)" in " ".join(done.stdout.split())


def test_a_column_the_table_lacks_is_named():
    with pytest.raises(KeyError, match="'lift9'"):
        describe("lift9")
    with pytest.raises(KeyError, match="'x8'"):
        describe("x8")
