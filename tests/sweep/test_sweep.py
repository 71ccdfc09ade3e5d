"""hil-sweep on a real Dask cluster (distributed.LocalCluster, two worker processes on 127.0.0.1):
every row equals its single run, chunks and workers change nothing, resume runs only what is
missing, Ctrl-C and SIGTERM keep the finished rows, and a bad sweep file exits 2 naming the key."""

import json
import math
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from mr_hil.cli import hil_sweep, hil_tune
from mr_hil.controller.config import DEFAULT_CALIBRATION, load_calibration
from mr_hil.plant.metrics import flat_metrics
from mr_hil.plant.params import DEFAULT_PARAMETERS, load_parameters
from mr_hil.sweep.file import PASSIVE, load_sweep

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]

SWEEP = """\
[sweep]
name = "test"
laws = ["pid", "skyhook", "sweep_plugin_law:StrokeDamping"]
roads = ["bump2", "iso8608-B"]
seeds = {seeds}
speeds_kmh = [20]
duration_s = 1.0
rate_hz = 250

[sweep.params]
"body.mass_kg" = [1000.0, 1300.0]

[sweep.calibration]
"pid.p_v_per_m" = [50.0, 100.0]
"""


@pytest.fixture(scope="module")
def cluster():
    """Two single-threaded worker processes on loopback, shared by the tests of this module."""
    from distributed import LocalCluster

    sys.path.insert(0, str(HERE))  # the plug-in law's module, for this process and the workers it spawns
    with LocalCluster(n_workers=2, processes=True, threads_per_worker=1, host="127.0.0.1", dashboard_address=None,
                      env={"MR_HIL_THREADS": "1"}) as c:
        yield c.scheduler_address
    sys.path.remove(str(HERE))


def write_sweep(tmp_path, seeds="[1, 2]", name="sweep.toml", text=SWEEP):
    path = tmp_path / name
    path.write_text(text.format(seeds=seeds))
    return path


def run(argv, cluster=None):
    extra = ["--scheduler", cluster] if cluster else []
    return hil_sweep.main([*argv, *extra, "--quiet"])


def rows(out):
    return pq.read_table(out / "results.parquet").to_pylist()


def single_run(s, sweep):
    """The scenario alone, as plant-emulator runs it (same road construction, same calls)."""
    from mr_hil.controller.laws import make_law
    from mr_hil.offline.closed_loop import run_law
    from mr_hil.plant.roads import make_road
    from mr_hil.plant.simulate import simulate
    from mr_hil.sweep.file import calibration_sections

    params = load_parameters(overrides=dict(s.params_values)).replace(speed_kmh=s.speed_kmh)
    road = make_road(s.road, speed_kmh=params.speed_kmh, duration_s=sweep.duration_s, seed=s.seed,
                     wheelbase_m=params.wheelbase_m)
    if s.law == PASSIVE:
        return simulate(params, road, damper="passive", duration_s=sweep.duration_s)
    spec = sweep.law_specs[s.law]
    cal = load_calibration(overrides=dict(s.calibration_values), extra=calibration_sections([spec]))
    law = make_law(spec, cal, 1)
    return run_law(params, road, law, cal, rate_hz=sweep.rate_hz, duration_s=sweep.duration_s)[0]


def assert_same_metrics(row, metrics):
    for key, value in flat_metrics(metrics).items():
        if value is None:
            assert row[key] is None, key
        else:
            assert row[key] == pytest.approx(value, rel=1e-12, abs=0.0), key


@pytest.fixture(scope="module")
def full_run(cluster, tmp_path_factory):
    """The test sweep, run once: its folder and the loaded sweep."""
    tmp = tmp_path_factory.mktemp("sweep")
    path = write_sweep(tmp)
    assert run([str(path), "--out", str(tmp / "out"), "--chunk", "7"], cluster) == 0
    return tmp / "out", load_sweep(path)


def test_every_row_equals_its_single_run(full_run):
    out, sweep = full_run
    table = rows(out)
    # bump2 once (not random), iso8608-B for 2 seeds; x 2 cars; passive + pid and the plug-in x 2 calibrations
    # + skyhook once (it does not read pid.p_v_per_m)
    assert len(table) == len(sweep.scenarios) == 3 * 2 * (1 + 2 * 2 + 1)
    assert [r["scenario_id"] for r in table] == [s.id for s in sweep.scenarios]
    for row, s in zip(table, sweep.scenarios):
        assert (row["law"], row["road"], row["seed"], row["speed_kmh"]) == (s.law, s.road, s.seed, 20.0)
        assert row["params.body.mass_kg"] == dict(s.params_values)["body.mass_kg"]
        assert row["calibration.pid.p_v_per_m"] == dict(s.calibration_values).get("pid.p_v_per_m")
        assert_same_metrics(row, single_run(s, sweep).metrics())
    assert {r["seed"] for r in table if r["road"] == "bump2"} == {None}
    assert {r["rate_hz"] for r in table if r["law"] == PASSIVE} == {None}
    record = json.loads((out / "sweep.json").read_text())
    assert record["complete"] and record["computed_now"] == len(table) and record["workers"] == 2


def test_a_plug_in_law_with_its_own_calibration_section(cluster, tmp_path):
    """examples/plugin_law.py, named by file relative to the sweep file, its section swept: each row
    equals plant-emulator's run of that file with the value in its calibration file."""
    from mr_hil.cli.plant_emulator import main as plant_main

    text = (SWEEP.replace('laws = ["pid", "skyhook", "sweep_plugin_law:StrokeDamping"]',
                          'laws = ["plugin_law.py:HybridOnOff"]')
            .replace('"pid.p_v_per_m" = [50.0, 100.0]', '"hybrid.alpha" = [0.2, 0.8]')
            .replace('roads = ["bump2", "iso8608-B"]', 'roads = ["bump2"]'))
    (tmp_path / "plugin_law.py").write_text((ROOT / "examples" / "plugin_law.py").read_text())
    path = write_sweep(tmp_path, text=text)
    sweep = load_sweep(path)
    out = tmp_path / "out"
    assert run([str(path), "--out", str(out), "--no-figures"], cluster) == 0
    table = rows(out)
    assert {r["calibration.hybrid.alpha"] for r in table if r["law"] != PASSIVE} == {0.2, 0.8}
    for row, s in zip(table, sweep.scenarios):
        assert_same_metrics(row, single_run(s, sweep).metrics())
    row = next(r for r in table if r["calibration.hybrid.alpha"] == 0.8 and r["params.body.mass_kg"] == 1300.0)
    params_file = tmp_path / "car.toml"
    params_file.write_text(DEFAULT_PARAMETERS.read_text().replace("mass_kg = 1100.0", "mass_kg = 1300.0"))
    cal_file = tmp_path / "ecu.toml"
    cal_file.write_text(DEFAULT_CALIBRATION.read_text() + "\n[hybrid]\nalpha = 0.8\n")
    assert plant_main(["--road", "bump2", "--speed", "20", "--duration", "1", "--params", str(params_file),
                       "--law", f"{tmp_path / 'plugin_law.py'}:HybridOnOff", "--rate", "250",
                       "--calibration", str(cal_file), "--timeseries", "none", "--quiet",
                       "--out", str(tmp_path / "single")]) == 0
    assert_same_metrics(row, json.loads((tmp_path / "single" / "summary.json").read_text())["metrics"])


def test_rows_equal_plant_emulator_summaries(full_run, tmp_path):
    """The command line's own numbers: plant-emulator with a parameter and calibration file."""
    from mr_hil.cli.plant_emulator import main as plant_main

    out, sweep = full_run
    by_id = {r["scenario_id"]: r for r in rows(out)}
    params_file = tmp_path / "car.toml"
    params_file.write_text(DEFAULT_PARAMETERS.read_text().replace("mass_kg = 1100.0", "mass_kg = 1300.0"))
    cal_file = tmp_path / "ecu.toml"
    cal_file.write_text(DEFAULT_CALIBRATION.read_text().replace("p_v_per_m = 75.0", "p_v_per_m = 50.0"))
    picks = [s for s in sweep.scenarios if dict(s.params_values)["body.mass_kg"] == 1300.0 and s.road == "iso8608-B"
             and s.seed == 2 and (s.law == PASSIVE or (s.law == "pid" and dict(s.calibration_values)
                                                       ["pid.p_v_per_m"] == 50.0))]
    assert [s.law for s in picks] == [PASSIVE, "pid"]
    for s in picks:
        run_dir = tmp_path / s.law
        argv = ["--road", "iso8608-B", "--seed", "2", "--speed", "20", "--duration", "1", "--params", str(params_file),
                "--timeseries", "none", "--quiet", "--out", str(run_dir)]
        if s.law != PASSIVE:
            argv += ["--law", "pid", "--rate", "250", "--calibration", str(cal_file)]
        assert plant_main(argv) == 0
        assert_same_metrics(by_id[s.id], json.loads((run_dir / "summary.json").read_text())["metrics"])


def test_chunks_and_workers_change_nothing(full_run, cluster, tmp_path):
    out, sweep = full_run
    assert run([str(sweep.path), "--out", str(tmp_path / "one"), "--chunk", "1", "--no-figures"], cluster) == 0
    assert rows(tmp_path / "one") == rows(out)


def test_summary_and_figures_compare_with_the_passive_car(full_run):
    out, sweep = full_run
    text = (out / "summary.md").read_text()
    assert "## bump2" in text and "## iso8608-B" in text
    table = rows(out)
    passive = {r["plant_id"]: r["peak_heave_m"] for r in table if r["law"] == PASSIVE}
    pid = [r["peak_heave_m"] / passive[r["plant_id"]] for r in table if r["law"] == "pid" and r["road"] == "bump2"]
    lo, hi = np.percentile(pid, (10, 90))
    section = text.split("## bump2")[1].split("## iso8608-B")[0]
    line = next(x for x in section.splitlines() if x.startswith("| pid |"))
    assert f"{np.median(pid):.3f} [{lo:.3f}, {hi:.3f}]" in line
    for name in ("peak_heave", "wk_rms_accel", "tyre_load", "deflection"):
        assert (out / "figures" / f"{name}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_resume_runs_only_the_missing_scenarios(full_run, cluster, tmp_path):
    out, sweep = full_run
    folder = tmp_path / "grow"
    first = write_sweep(tmp_path, seeds="[1]", name="first.toml")
    assert run([str(first), "--out", str(folder), "--no-figures"], cluster) == 0
    done_first = len(rows(folder))
    with pytest.raises(SystemExit) as exc:  # a folder with results is never overwritten by accident
        run([str(sweep.path), "--out", str(folder)], cluster)
    assert exc.value.code == 2
    assert run([str(sweep.path), "--out", str(folder), "--resume", "--no-figures"], cluster) == 0
    record = json.loads((folder / "sweep.json").read_text())
    assert record["from_earlier_runs"] == done_first and record["computed_now"] == len(sweep.scenarios) - done_first
    assert rows(folder) == rows(out)
    assert not (folder / "parts").exists()
    assert run([str(sweep.path), "--out", str(folder), "--resume"], cluster) == 0  # nothing left: no work
    assert json.loads((folder / "sweep.json").read_text())["computed_now"] == 0


def test_rows_of_other_code_are_not_taken(full_run, cluster, tmp_path, monkeypatch):
    """A scenario id includes the version of the code: after an edit of the plant, resume recomputes."""
    import mr_hil.sweep.file as sf

    out, sweep = full_run
    folder = tmp_path / "edited"
    assert run([str(sweep.path), "--out", str(folder), "--no-figures"], cluster) == 0
    monkeypatch.setattr(sf, "code_version", lambda: "another-version")
    assert run([str(sweep.path), "--out", str(folder), "--resume", "--no-figures"], cluster) == 0
    record = json.loads((folder / "sweep.json").read_text())
    assert record["from_earlier_runs"] == 0 and record["dropped_rows"] == len(sweep.scenarios)
    assert record["computed_now"] == len(sweep.scenarios)


def test_a_failing_chunk_exits_1_and_says_why(cluster, tmp_path, capsys):
    path = write_sweep(tmp_path, text=SWEEP.replace('"sweep_plugin_law:StrokeDamping"', '"sweep_plugin_law:Broken"'))
    assert run([str(path), "--out", str(tmp_path / "out"), "--no-figures"], cluster) == 1
    err = capsys.readouterr().err
    assert "a chunk failed (law sweep_plugin_law:Broken, " in err and "RuntimeError: this law always fails" in err
    assert json.loads((tmp_path / "out" / "sweep.json").read_text())["error"]


@pytest.mark.parametrize("signum, code, engine", [(signal.SIGINT, 130, ["--workers", "2"]),
                                                  (signal.SIGTERM, 143, ["--workers", "2"]),
                                                  (signal.SIGINT, 130, []), (signal.SIGTERM, 143, [])])
def test_a_stopped_sweep_keeps_its_rows_and_resumes(cluster, tmp_path, signum, code, engine):
    """The whole command with its own local cluster (--workers 2), or in its own process (small: no
    option): stopped after the first progress line, it exits with 128 + the signal and keeps every
    finished chunk; --resume completes it."""
    text = SWEEP.replace("duration_s = 1.0", "duration_s = 2.0").replace(
        '"body.mass_kg" = [1000.0, 1300.0]', '"body.mass_kg" = [1000.0, 1050.0, 1100.0, 1150.0, 1200.0, 1300.0]')
    path = write_sweep(tmp_path, seeds="[1, 2, 3, 4, 5]", text=text)
    sweep = load_sweep(path)
    out = tmp_path / "out"
    env = dict(os.environ, CI="true", PYTHONPATH=os.pathsep.join([str(HERE), os.environ.get("PYTHONPATH", "")]))
    proc = subprocess.Popen([sys.executable, "-m", "mr_hil.cli.hil_sweep", str(path), "--out", str(out), *engine,
                             "--chunk", "2", "--no-figures"], cwd=ROOT, env=env, stderr=subprocess.PIPE, text=True)
    try:
        for line in proc.stderr:
            n = len(sweep.scenarios)
            if "scenarios (" in line and "%)" in line and not line.startswith(f"{n}/{n} "):
                proc.send_signal(signum)
                break
        err = proc.stderr.read()
        assert proc.wait(timeout=120) == code, err
    finally:
        proc.kill()
        proc.wait()
    kept = rows(out)
    assert 0 < len(kept) < len(sweep.scenarios)
    assert "run again with --resume" in err
    assert f"**Incomplete**: {len(kept)} of {len(sweep.scenarios)} scenarios" in (out / "summary.md").read_text()
    assert run([str(path), "--out", str(out), "--resume", "--no-figures"], cluster) == 0
    record = json.loads((out / "sweep.json").read_text())
    assert record["from_earlier_runs"] == len(kept)
    assert [r["scenario_id"] for r in rows(out)] == [s.id for s in sweep.scenarios]
    again = rows(out)
    by_id = {s.id: s for s in sweep.scenarios}
    for row in again[:: max(1, len(again) // 6)]:
        assert_same_metrics(row, single_run(by_id[row["scenario_id"]], sweep).metrics())


BAD = [
    ("", "no [sweep] table"),
    ("[sweeps]\nname = 'x'\n", "[sweeps]: unknown table; a sweep file has one [sweep] table; did you mean [sweep]?"),
    ("[sweep]\nlaws = ['pid']\nroads = ['bump1']\n", "[sweep] name is missing"),
    ("[sweep]\nname = 'x'\nroads = ['bump1']\n", "[sweep] laws is missing"),
    ("[sweep]\nname = 'x'\nlaws = []\nroads = ['bump1']\n", "[sweep] laws is empty"),
    ("[sweep]\nname = 'x'\nlaws = 'pid'\nroads = ['bump1']\n", "[sweep] laws = 'pid': must be a non-empty list"),
    ("[sweep]\nname = 'x'\nlaws = ['pdi']\nroads = ['bump1']\n", "[sweep] laws: unknown law 'pdi'; did you mean 'pid'?"),
    ("[sweep]\nname = 'x'\nlaws = ['pid', 'pid']\nroads = ['bump1']\n", "[sweep] laws: 'pid' is listed twice"),
    ("[sweep]\nname = 'x'\nlaws = ['nosuchmodule:Law']\nroads = ['bump1']\n", "module 'nosuchmodule' failed to import"),
    ("[sweep]\nname = 'x'\nlaws = ['nofile.py:Law']\nroads = ['bump1']\n", "nofile.py': no such file"),
    ("[sweep]\nname = 'x'\nlaws = ['pid']\nroads = ['bump7']\n", "[sweep] roads: unknown road 'bump7'; did you mean"),
    ("[sweep]\nname = 'x'\nlaws = ['pid']\nroads = ['missing.csv']\n", "missing.csv: no such road file"),
    ("[sweep]\nname = 'x'\nlaw = ['pid']\nroads = ['bump1']\n", "[sweep] law: unknown key; did you mean laws?"),
    ("[sweep]\nname = 'x'\nlaws = ['pid']\nroads = ['bump1']\nseeds = [1.5]\n", "[sweep] seeds: 1.5 is not an integer"),
    ("[sweep]\nname = 'x'\nlaws = ['pid']\nroads = ['bump1']\nspeeds_kmh = [10, -5]\n",
     "[sweep] speeds_kmh = -5: must be a positive number of km/h"),
    ("[sweep]\nname = 'x'\nlaws = ['pid']\nroads = ['bump1']\nduration_s = 'long'\n",
     "[sweep] duration_s = 'long': must be a positive number"),
    ("[sweep]\nname = 'x'\nlaws = ['pid']\nroads = ['bump1']\nrate_hz = 300\n",
     "[sweep] rate_hz: controller rate 300 Hz must divide the plant rate 1000 Hz"),
    ("[sweep]\nname = 'x'\nlaws = ['pid']\nroads = ['bump1']\n[sweep.params]\n'body.mass' = [1000.0]\n",
     "[sweep.params] parameter override 'body.mass': unknown key; did you mean 'body.mass_kg'?"),
    ("[sweep]\nname = 'x'\nlaws = ['pid']\nroads = ['bump1']\n[sweep.params]\n'body.mass_kg' = [1000.0, -1.0]\n",
     "[sweep.params] parameter override 'body.mass_kg' = -1.0 must be positive"),
    ("[sweep]\nname = 'x'\nlaws = ['pid']\nroads = ['bump1']\n[sweep.params]\n'body.mass_kg' = []\n",
     "[sweep.params] 'body.mass_kg' is empty"),
    ("[sweep]\nname = 'x'\nlaws = ['pid']\nroads = ['bump1']\n[sweep.calibration]\n'pid.p_v_per_mm' = [1.0]\n",
     "[sweep.calibration] calibration override 'pid.p_v_per_mm': unknown key; did you mean 'pid.p_v_per_m'?"),
    ("[sweep]\nname = 'x'\nlaws = ['pid']\nroads = ['bump1']\n[sweep.calibration]\npid.voltage_map = ['abs', 'both']\n",
     "calibration override 'pid.voltage_map' = 'both'; allowed: abs, one-sided"),
    ("[sweep]\nname = 'x'\nlaws = ['pid']\nroads = ['bump1']\nspeeds_kmh = [10]\n[sweep.params]\n"
     "'vehicle.speed_kmh' = [20.0]\n", "give the speed in speeds_kmh or in [sweep.params] 'vehicle.speed_kmh'"),
    ("[sweep]\nname = 'x'\nlaws = ['pid']\nroads = ['bump1']\nparams_file = 'nope.toml'\n", "no such parameter file"),
    ("[sweep\n", "not valid TOML"),
]


@pytest.mark.parametrize("text, message", BAD)
def test_a_bad_sweep_file_exits_2_naming_the_key(tmp_path, capsys, text, message):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(SystemExit) as exc:
        hil_sweep.main([str(path), "--out", str(tmp_path / "out")])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith(f"hil-sweep: error: {path}: ") and message in err[-1], err[-1]
    assert not (tmp_path / "out").exists()  # refused before anything is written


def test_an_unreachable_scheduler_exits_2(tmp_path, capsys):
    import socket

    import dask
    import distributed  # noqa: F401 - its config defaults loaded first, so leaving the override below keeps them

    with socket.socket() as sock:  # a port nobody listens on
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    path = write_sweep(tmp_path, text=SWEEP.replace('"sweep_plugin_law:StrokeDamping", ', ""))
    with dask.config.set({"distributed.comm.timeouts.connect": "1s"}):
        code = hil_sweep.main([str(path), "--out", str(tmp_path / "out"), "--quiet",
                               "--scheduler", f"tcp://127.0.0.1:{port}"])
    assert code == 2
    assert f"cannot reach the Dask scheduler at tcp://127.0.0.1:{port}" in capsys.readouterr().err


def test_the_shipped_example_sweep_is_valid():
    sweep = load_sweep(ROOT / "sweeps" / "robustness.toml")
    plants = sweep.counts()[PASSIVE]  # only skyhook reads the damper model's sigma_b (3 values)
    assert sweep.counts() == {PASSIVE: plants, "passive-mr": plants, "pid": plants, "fuzzy": plants,
                              "skyhook": 3 * plants}
    assert math.isclose(sum(1 for s in sweep.scenarios if s.road == "bump1") * 3,
                        sum(1 for s in sweep.scenarios if s.road == "iso8608-C"))


# Robust tuning ------------------------------------------------------------------------------

SMALL_PID = {"pid_p": [25, 75], "pid_i": [0, 30], "pid_d": [0.5, 2]}


@pytest.fixture
def small_search(monkeypatch):
    from mr_hil.paper import tuning

    monkeypatch.setitem(tuning.SEARCH, "pid", dict(SMALL_PID))
    monkeypatch.setattr(tuning, "REFINE_FACTORS", (0.8, 1.0))
    return tuning


def test_the_two_bumps_as_scenarios_give_the_two_bump_cost(small_search, params):
    tuning = small_search
    cal = load_calibration()
    default = tuning.Tuner(params, cal)
    explicit = tuning.Tuner(params, cal, scenarios=list(default.scenarios))
    candidates = [{"pid_p": 75.0, "pid_i": 0.0, "pid_d": 2.0}, {"pid_p": 30.0, "pid_i": 10.0, "pid_d": 1.0}]
    assert np.array_equal(default.costs("pid", candidates), explicit.costs("pid", candidates))


@pytest.mark.parametrize("quantile", [None, 1.0])
def test_robust_cost_is_the_criterion_over_single_runs(small_search, tmp_path, quantile):
    """The batched search's J of the gains it chose equals J rebuilt from single runs, scenario by scenario."""
    from mr_hil.offline.closed_loop import run_law
    from mr_hil.plant.simulate import simulate

    tuning = small_search
    text = SWEEP.replace('laws = ["pid", "skyhook", "sweep_plugin_law:StrokeDamping"]', 'laws = ["pid"]').replace(
        '"pid.p_v_per_m" = [50.0, 100.0]', '"damper_model.sigma_b_n_s_per_m_v" = [1000.0, 1500.0]')
    sweep = load_sweep(write_sweep(tmp_path, seeds="[3]", text=text))
    scenarios = tuning.sweep_scenarios(sweep, "pid")
    assert len(scenarios) == 2 * 2 * 2  # (bump2, iso8608-B seed 3) x 2 cars x 2 damper models
    tuner = tuning.Tuner(load_parameters(), load_calibration(), sweep.rate_hz, scenarios=scenarios,
                         quantile=quantile, dt_s=sweep.dt_s)
    result = tuner.tune("pid")
    gains = tuning.fields_of(result.gains)
    J = []
    for s in scenarios:
        passive = simulate(s.params, s.road, damper="passive", duration_s=s.duration_s)
        run = run_law(s.params, s.road, "pid", s.cal.replace(**gains), rate_hz=sweep.rate_hz,
                      duration_s=s.duration_s)[0]
        (p0,), (w0,) = tuning.comfort_terms(passive)
        (p,), (w,) = tuning.comfort_terms(run)
        J.append(0.5 * p / p0 + 0.5 * w / w0)
    expected = np.mean(J) if quantile is None else np.max(J)
    assert result.cost == pytest.approx(expected, rel=1e-12)


def test_a_sweep_that_sweeps_a_tuned_gain_is_refused(small_search, tmp_path):
    from mr_hil.sweep.file import SweepError

    sweep = load_sweep(write_sweep(tmp_path))
    with pytest.raises(SweepError, match=r"\[sweep.calibration\] pid.p_v_per_m: the tuner chooses these gains"):
        small_search.sweep_scenarios(sweep, "pid")


def test_robust_tuning_on_dask_compares_both_gain_sets(small_search, cluster, tmp_path, capsys):
    text = SWEEP.replace('"pid.p_v_per_m" = [50.0, 100.0]', '"pid.d_v_s_per_m" = [2.0]').replace(
        '"pid.d_v_s_per_m" = [2.0]', "").replace("[sweep.calibration]", "")
    path = write_sweep(tmp_path, seeds="[1]", text=text)
    assert hil_tune.main(["--law", "pid", "--sweep", str(path), "--quantile", "0.9", "--scheduler", cluster]) == 0
    out = capsys.readouterr().out
    assert "robust gains P" in out and "J (q0.9 over 4 scenarios)" in out
    table = out.split("under both criteria")[1]
    for label in ("paper gains", "tuned on the two bumps", "tuned on the sweep (q0.9)"):
        assert label in table
    assert "robust against two-bump gains: P" in out


def test_a_calibration_key_multiplies_only_the_laws_that_read_it(tmp_path):
    laws = ["passive-mr", "pid", "fuzzy", "skyhook", "groundhook", "skyhook-onoff", "sh-add",
            "sweep_plugin_law:StrokeDamping"]
    sys.path.insert(0, str(HERE))
    try:
        path = write_sweep(tmp_path, text=f"""[sweep]
name = "reads"
laws = {json.dumps(laws)}
roads = ["bump1"]
[sweep.calibration]
"damper_model.sigma_b_n_s_per_m_v" = [1000.0, 1500.0]
"pid.p_v_per_m" = [50.0, 100.0, 150.0]
"limits.voltage_max_v" = [4.0, 5.0]
""".replace("{", "{{").replace("}", "}}"))
        sweep = load_sweep(path)
    finally:
        sys.path.remove(str(HERE))
    # limits multiply every law; pid the PID; the damper model the force-demand laws; a plug-in every key
    assert sweep.counts() == {PASSIVE: 1, "passive-mr": 2, "pid": 2 * 3, "fuzzy": 2, "skyhook": 2 * 2,
                              "groundhook": 2 * 2, "skyhook-onoff": 2, "sh-add": 2,
                              "sweep_plugin_law:StrokeDamping": 2 * 3 * 2}
    assert len({s.id for s in sweep.scenarios}) == len(sweep.scenarios)
    for s in sweep.scenarios:  # each row names the keys it ran with, and its calibration has them
        values = dict(s.calibration_values)
        if s.law == "skyhook":
            assert set(values) == {"damper_model.sigma_b_n_s_per_m_v", "limits.voltage_max_v"}
            assert s.calibration.damper.sigma_b == values["damper_model.sigma_b_n_s_per_m_v"]
            assert s.calibration.pid_p == load_calibration().pid_p
        if s.law == "fuzzy":
            assert set(values) == {"limits.voltage_max_v"} and s.calibration.voltage_max_v == values[
                "limits.voltage_max_v"]
    assert len(sweep.calibrations) == 2 * 3 * 2  # the whole grid of calibrations (the tuner's)


def test_whole_numbers_and_floats_are_one_scenario(tmp_path):
    a = load_sweep(write_sweep(tmp_path, name="a.toml"))
    b = load_sweep(write_sweep(tmp_path, name="b.toml", text=SWEEP.replace("[1000.0, 1300.0]", "[1000, 1300]")))
    assert [s.id for s in a.scenarios] == [s.id for s in b.scenarios]


def test_a_gain_searched_only_at_zero_stays_zero(small_search, params, monkeypatch):
    monkeypatch.setitem(small_search.SEARCH, "pid", {"pid_p": [25, 75], "pid_i": [0], "pid_d": [0.5, 2]})
    result = small_search.Tuner(params, load_calibration()).tune("pid")
    assert result.gains["I"] == 0.0 and result.cost <= result.paper_cost


@pytest.mark.filterwarnings("ignore:Port 8787 is already in use")  # the module's cluster has the default port
def test_the_local_cluster_listens_on_loopback_only():
    """Scheduler and workers of hil-sweep's own cluster bind 127.0.0.1 (no dashboard unless asked)."""
    import psutil

    from mr_hil.sweep.engine import Engine

    with Engine(workers=1, scheduler=None) as engine:
        info = engine.client.scheduler_info()
        addresses = [info["address"], *info["workers"]]
        assert all(a.startswith("tcp://127.0.0.1:") for a in addresses), addresses
        pids = {os.getpid(), *(p.pid for p in psutil.Process().children(recursive=True))}
        listening = [c.laddr for c in psutil.net_connections(kind="inet")
                     if c.status == psutil.CONN_LISTEN and c.pid in pids]
        assert listening and all(ip == "127.0.0.1" for ip, _ in listening), listening



def test_rows_carry_the_health_and_summary_counts_the_unhealthy_ones(cluster, tmp_path):
    """A law that raises on every 100th tick and one that is NaN always: their rows say so, per corner."""
    (tmp_path / "health_laws.py").write_text((HERE.parent / "health_laws.py").read_text())
    text = (SWEEP.replace('laws = ["pid", "skyhook", "sweep_plugin_law:StrokeDamping"]',
                          'laws = ["pid", "health_laws.py:EveryHundredth", "health_laws.py:AlwaysNaN"]')
            .replace('roads = ["bump2", "iso8608-B"]', 'roads = ["bump2"]')
            .replace('[sweep.calibration]\n"pid.p_v_per_m" = [50.0, 100.0]\n', ""))
    out = tmp_path / "out"
    assert run([str(write_sweep(tmp_path, text=text)), "--out", str(out), "--no-figures"], cluster) == 0
    table = rows(out)
    ticks = 250  # 1 s at 250 Hz
    expected = {PASSIVE: 0, "pid": 0, "health_laws.py:EveryHundredth": ticks // 100, "health_laws.py:AlwaysNaN": ticks}
    assert len(table) == 2 * 4  # 2 cars; passive and the three laws
    for row in table:
        assert row["law_failed_ticks"] == expected[row["law"]], row["law"]
        assert [row[f"failsafe_ticks.{c}"] for c in ("FL", "FR", "RL", "RR")] == [expected[row["law"]]] * 4
    summary = (out / "summary.md").read_text()
    assert ("**Unhealthy rows**: 4 of 8 (health_laws.py:EveryHundredth 2, health_laws.py:AlwaysNaN 2)"
            in summary), summary


def test_a_small_sweep_runs_in_this_process_with_the_rows_of_dask(full_run, tmp_path):
    """No --scheduler, --workers or --dashboard and little work: in this process on threads (the
    rule in sweep.json), other chunks, the same rows to the last bit as on the Dask cluster."""
    out, sweep = full_run
    folder = tmp_path / "here"
    assert run([str(sweep.path), "--out", str(folder), "--chunk", "5", "--no-figures"]) == 0
    record = json.loads((folder / "sweep.json").read_text())
    assert record["engine"] == "threads" and record["engine_rule"].endswith("in this process, on threads")
    assert record["workers"] >= 1 and record["engine_start_s"] == 0.0 and len(record["warm"]) == 1
    assert json.loads((out / "sweep.json").read_text())["engine"] == "dask"
    assert rows(folder) == rows(out)


def test_resume_in_this_process(full_run, tmp_path):
    out, sweep = full_run
    folder = tmp_path / "grow"
    first = write_sweep(tmp_path, seeds="[1]", name="first.toml")
    assert run([str(first), "--out", str(folder), "--no-figures"]) == 0
    done_first = len(rows(folder))
    assert run([str(sweep.path), "--out", str(folder), "--resume", "--no-figures"]) == 0
    record = json.loads((folder / "sweep.json").read_text())
    assert record["engine"] == "threads" and record["from_earlier_runs"] == done_first
    assert record["computed_now"] == len(sweep.scenarios) - done_first and rows(folder) == rows(out)


def test_the_rule_that_chooses_where_a_sweep_runs(tmp_path):
    from mr_hil.sweep.engine import LOCAL_LIMIT_S, UNKNOWN_DURATION_S, SweepOptions, choose_engine, simulated_estimate

    sweep = load_sweep(write_sweep(tmp_path))  # 36 scenarios of 1 s
    todo, out = sweep.scenarios, tmp_path / "out"
    assert choose_engine(sweep, todo, SweepOptions(out))[0] == "threads"
    assert choose_engine(sweep, todo, SweepOptions(out, workers=2))[0] == "dask"
    assert choose_engine(sweep, todo, SweepOptions(out, dashboard=8787))[0] == "dask"
    assert choose_engine(sweep, todo, SweepOptions(out, scheduler="tcp://127.0.0.1:1"))[0] == "dask"
    many = todo * int(LOCAL_LIMIT_S // len(todo) + 1)  # over the limit: the local cluster, unless --in-process
    kind, why = choose_engine(sweep, many, SweepOptions(out))
    assert kind == "dask" and why.endswith("the local Dask cluster")
    assert choose_engine(sweep, many, SweepOptions(out, in_process=True))[0] == "threads"
    no_duration = write_sweep(tmp_path, name="d.toml", text=SWEEP.replace("duration_s = 1.0\n", ""))
    undated = load_sweep(no_duration)
    assert simulated_estimate(undated, undated.scenarios) == UNKNOWN_DURATION_S * len(undated.scenarios)


def test_in_process_with_a_dashboard_is_refused(tmp_path, capsys):
    path = write_sweep(tmp_path)
    with pytest.raises(SystemExit) as exc:
        hil_sweep.main([str(path), "--out", str(tmp_path / "o"), "--in-process", "--dashboard", "8787"])
    assert exc.value.code == 2 and "--dashboard" in capsys.readouterr().err


def test_a_sweep_imports_no_pandas(tmp_path):
    """pyarrow imports pandas (1-2 s) for pa.array of a list, pq.read_table and to_numpy: the rows,
    the merge and the summary go around them."""
    path = write_sweep(tmp_path, text=SWEEP.replace('"sweep_plugin_law:StrokeDamping"', '"fuzzy"'))
    code = ("import sys; from mr_hil.cli import hil_sweep; "
            f"code = hil_sweep.main([{str(path)!r}, '--out', {str(tmp_path / 'out')!r}, '--quiet']); "
            "print(code, 'pandas' in sys.modules)")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert done.stdout.split()[-2:] == ["0", "False"], done.stdout + done.stderr
    assert (tmp_path / "out" / "figures" / "peak_heave.png").stat().st_size > 1000
