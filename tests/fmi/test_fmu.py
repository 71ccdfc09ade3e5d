"""The car as an FMU, checked with FMPy (the reference FMI tool), not with the project's own readers:
FMPy's validation, its model description (names, units from the DBC as cantools reads it), its
simulation against the offline run with the same voltages, two instances in one process, the
FMU in a fresh Python without the project on its path, FMI 3.0."""

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import cantools
import fmpy
import numpy as np
import pytest
from fmpy import extract, read_model_description
from fmpy.fmi2 import FMU2Slave
from fmpy.validation import validate_fmu

from mr_hil.dbc import BODY, COMMANDS, CORNERS, DEFLECTION_MESSAGE, DEFLECTION_SIGNALS, SENSOR_SIGNALS
from mr_hil.dbc.contract import DEFAULT_DBC
from mr_hil.fmi.export import export_fmu
from mr_hil.fmi.variables import RoadSettings
from mr_hil.plant.params import load_parameters
from mr_hil.plant.roads import make_road
from mr_hil.plant.simulate import simulate_voltages

ROOT = Path(__file__).resolve().parents[2]
STATES = [f"x{j}" for j in range(1, 8)] + [f"xd{j}" for j in range(1, 8)] + [f"z{i}" for i in range(1, 5)]
VOLTS = [f"{c}.Voltage" for c in COMMANDS]
TICK_S, STEP_S = 0.002, 0.002  # the voltages change at 500 Hz; the master's communication step


@pytest.fixture(scope="module")
def fmu(tmp_path_factory):
    path = tmp_path_factory.mktemp("fmu") / "car.fmu"
    started = time.perf_counter()
    export_fmu(path)
    assert time.perf_counter() - started < 10  # building is seconds (about 1 s here)
    return path


def voltage_history(duration_s: float) -> np.ndarray:
    """Per corner a different time-varying command at 500 Hz ticks: steps, sines, a ramp past V_max
    (the driver's clamp at 2.5 V), held between ticks; one row per 1 ms plant step."""
    t = np.arange(round(duration_s / TICK_S)) * TICK_S
    cmds = np.stack([np.where(t < 0.7, 0.2, 1.8), 1.2 + 1.0 * np.sin(2 * np.pi * 3 * t),
                     0.76 + 0.5 * np.sign(np.sin(2 * np.pi * 5 * t)), 3.0 * t / duration_s + 0.1], axis=1)
    return np.repeat(cmds, round(TICK_S / 1e-3), axis=0)


def input_table(volts: np.ndarray) -> np.ndarray:
    """The history as FMPy's input: at each tick the old and the new value at the same time (a step,
    which FMPy applies from that time on), constant in between (interpolation gives it exactly)."""
    ticks = volts[:: round(TICK_S / 1e-3)]
    rows = [(0.0, *ticks[0])]
    for k in range(1, len(ticks)):
        rows += [(k * TICK_S, *ticks[k - 1]), (k * TICK_S, *ticks[k])]
    rows.append((len(ticks) * TICK_S, *ticks[-1]))
    return np.array(rows, dtype=[("time", float)] + [(name, float) for name in VOLTS])


def offline_states(volts, params=None, road="bump1", duration_s=2.0):
    p = params or load_parameters()
    r = make_road(road, speed_kmh=p.speed_kmh, duration_s=duration_s, wheelbase_m=p.wheelbase_m)
    return simulate_voltages(p, r, volts).states[0]


def test_fmpy_validates_it_and_reads_the_dbc_names_and_units(fmu):
    assert validate_fmu(str(fmu)) == []
    md = read_model_description(str(fmu))
    assert md.fmiVersion == "2.0" and md.coSimulation is not None
    unit = {v.name: v.unit for v in md.modelVariables}
    causality = {v.name: v.causality for v in md.modelVariables}
    db = cantools.database.load_file(str(DEFAULT_DBC))
    for i, corner in enumerate(CORNERS):
        assert causality[f"{COMMANDS[i]}.Voltage"] == "input"
        assert unit[f"{COMMANDS[i]}.Voltage"] == db.get_message_by_name(COMMANDS[i]).get_signal_by_name("Voltage").unit
        for s in SENSOR_SIGNALS:
            name = f"{BODY[i]}.{s}"
            assert causality[name] == "output"
            assert unit[name] == db.get_message_by_name(BODY[i]).get_signal_by_name(s).unit
        name = f"{DEFLECTION_MESSAGE}.{DEFLECTION_SIGNALS[i]}"
        assert unit[name] == "m" == db.get_message_by_name(DEFLECTION_MESSAGE).get_signal_by_name(
            DEFLECTION_SIGNALS[i]).unit
    assert all(causality[s] == "output" for s in STATES)
    assert (unit["x5"], unit["x6"], unit["xd7"], unit["z1"]) == ("m", "rad", "rad/s", "m")
    params = {v.name: v for v in md.modelVariables if v.causality == "parameter"}
    assert float(params["body.mass_kg"].start) == 1100.0 and params["body.mass_kg"].unit == "kg"
    assert float(params["corners.tyre_stiffness_n_per_m[4]"].start) == 2.5e6
    assert {"road", "seed", "vehicle.speed_kmh", "dt_s"} <= set(params)
    assert not {"zr1", "zr2", "zr3", "zr4"} & set(causality)  # road inputs: only exported with an external road


def test_fmpy_simulation_gives_the_offline_states_for_the_same_voltages(fmu):
    volts = voltage_history(2.0)
    result = fmpy.simulate_fmu(str(fmu), stop_time=2.0, step_size=STEP_S, output_interval=STEP_S,
                               input=input_table(volts), output=STATES + ["substeps"])
    ours = np.stack([result[name] for name in STATES], axis=1)
    reference = offline_states(volts)[:: round(STEP_S / 1e-3)]
    assert ours.shape == reference.shape == (1001, 18)
    peak = np.max(np.abs(reference[:, 4]))
    assert peak > 0.02  # the bump moved the car
    assert np.max(np.abs(ours - reference)) <= 1e-9 * peak
    assert np.max(np.abs(reference[:, 14:])) > 0  # the LuGre states took part
    assert result["substeps"][-1] >= 2000  # at least one substep per 1 ms plant step


def _instance(fmu_path, name, start: dict):
    md = read_model_description(str(fmu_path))
    vr = {v.name: v.valueReference for v in md.modelVariables}
    slave = FMU2Slave(guid=md.guid, unzipDirectory=extract(str(fmu_path)),
                      modelIdentifier=md.coSimulation.modelIdentifier, instanceName=name)
    slave.instantiate()
    slave.setupExperiment(startTime=0.0, stopTime=1.0)
    slave.enterInitializationMode()
    for key, value in start.items():
        slave.setReal([vr[key]], [value])
    slave.exitInitializationMode()
    return slave, vr


def test_two_instances_in_one_process_step_interleaved_each_with_its_own_car(fmu, tmp_path):
    """Two instances of one FMU, and a second FMU with other defaults (a module of its own:
    pythonfmu issue 228), stepped in turn, each give their own car's offline states."""
    heavy = tmp_path / "heavy.fmu"
    export_fmu(heavy, overrides={"body.mass_kg": 1500.0})
    cars = [(fmu, {}, load_parameters()),
            (fmu, {"corners.spring_stiffness_n_per_m[1]": 30000.0},
             load_parameters(overrides={"corners.spring_stiffness_n_per_m": [30000.0, 15000, 15000, 15000]})),
            (heavy, {}, load_parameters(overrides={"body.mass_kg": 1500.0}))]
    slaves = [_instance(path, f"car{i}", start) for i, (path, start, _) in enumerate(cars)]
    volts = voltage_history(1.0)
    got = np.zeros((len(cars), len(volts) + 1, 18))
    for k in range(len(volts)):
        for i, (slave, vr) in enumerate(slaves):
            slave.setReal([vr[n] for n in VOLTS], list(volts[k]))
            slave.doStep(currentCommunicationPoint=k * 1e-3, communicationStepSize=1e-3)
            got[i, k + 1] = slave.getReal([vr[s] for s in STATES])
    for slave, _ in slaves:
        slave.terminate()
        slave.freeInstance()
    for i, (_, _, params) in enumerate(cars):
        reference = offline_states(volts, params, duration_s=1.0)
        assert np.array_equal(got[i], reference), f"car {i}"  # the values handed over as they are: bit for bit
    assert np.max(np.abs(got[0] - got[1])) > 1e-4 and np.max(np.abs(got[0] - got[2])) > 1e-4


def test_the_fmu_runs_in_a_fresh_python_without_the_project(fmu, tmp_path):
    """No PYTHONPATH, another folder: the FMU's own copy of mr_hil is what runs (installed once into
    the cache, under its digest), and it gives the in-process result."""
    script = (
        "import sys, json, fmpy\n"
        f"r = fmpy.simulate_fmu({str(fmu)!r}, stop_time=0.5, step_size=0.001, output=['x5', 'x6'])\n"
        "print(json.dumps({'x5': float(r['x5'][-1]), 'mr_hil': sys.modules['mr_hil'].__file__}))\n")
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, cwd=tmp_path, env=env,
                          timeout=300)  # the first run of these sources compiles their kernels (about 15 s)
    assert done.returncode == 0, done.stderr
    out = json.loads(done.stdout.strip().splitlines()[-1])
    assert "fmu-sources" in out["mr_hil"] and str(ROOT) not in out["mr_hil"]
    r = fmpy.simulate_fmu(str(fmu), stop_time=0.5, step_size=0.001, output=["x5"])
    assert out["x5"] == float(r["x5"][-1])


def test_fmi3_fmu_validates_and_gives_the_same_states(fmu, tmp_path):
    path = tmp_path / "car3.fmu"
    export_fmu(path, fmi=3)
    assert validate_fmu(str(path)) == []
    md = read_model_description(str(path))
    assert md.fmiVersion == "3.0"
    assert {v.name: v.unit for v in md.modelVariables}["BodySensor_FL.BodyAccel"] == "m/s^2"
    volts = voltage_history(1.0)
    kw = dict(stop_time=1.0, step_size=STEP_S, output_interval=STEP_S, input=input_table(volts), output=STATES)
    three, two = fmpy.simulate_fmu(str(path), **kw), fmpy.simulate_fmu(str(fmu), **kw)
    assert all(np.array_equal(three[s], two[s]) for s in STATES)


def test_a_step_off_the_plant_grid_is_refused_with_the_reason(fmu):
    messages = []
    with pytest.raises(Exception):
        fmpy.simulate_fmu(str(fmu), stop_time=0.01, output_interval=0.0015,
                          logger=lambda *args: messages.append(args[-1].decode()), debug_logging=True)
    assert any("not a whole multiple of the plant step dt_s = 0.001 s" in m for m in messages), messages


def test_an_external_road_moves_each_wheel_by_its_own_input(tmp_path):
    """Exported with an external road, zr1..zr4 are the road under FL, FR, RL, RR; a wheel follows
    its road (the tyre is 170 times stiffer than the spring) and the others barely move."""
    fmu = export_fmu(tmp_path / "external.fmu", settings=RoadSettings(external_road=True))
    assert validate_fmu(str(fmu)) == []
    assert "road" not in {v.name for v in read_model_description(str(fmu)).modelVariables}
    for corner in range(4):
        table = np.array([(0.0, *(0.01 * (np.arange(4) == corner)))],
                         dtype=[("time", float)] + [(f"zr{i}", float) for i in range(1, 5)])
        r = fmpy.simulate_fmu(str(fmu), stop_time=0.3, step_size=0.001, input=table,
                              output=[f"x{i}" for i in range(1, 8)])
        wheels = np.array([r[f"x{i}"][-1] for i in range(1, 5)])
        assert abs(wheels[corner] - 0.01) < 1e-3
        assert np.max(np.abs(np.delete(wheels, corner))) < 2e-3
        pitch = r["x6"][-1]  # nose up (+) when a front wheel rises
        assert pitch > 0 if corner < 2 else pitch < 0


@pytest.mark.parametrize("fmi", [2, 3])
def test_an_fmu_loads_again_and_again_in_one_process(fmu, tmp_path, fmi):
    """pythonfmu 0.7 gives back a reference to the entry module's namespace it never took at every
    instantiation (mr_hil.fmi.bundle takes one each time): without that, the eighth load or so
    fails or crashes the process. Twelve loads, each from its own extraction, all work."""
    path = fmu if fmi == 2 else export_fmu(tmp_path / "car3.fmu", fmi=3)
    first = None
    for _ in range(12):
        r = fmpy.simulate_fmu(str(path), stop_time=0.05, output=["x5"], start_values={"vehicle.speed_kmh": 100.0})
        first = r["x5"][-1] if first is None else first
        assert r["x5"][-1] == first != 0.0  # at 100 km/h the bump is under the front wheels by then


def test_an_export_after_a_controller_fmu_ran_in_this_process_still_holds_its_binaries(tmp_path):
    """A pythonfmu controller FMU run as a law leaves its own bundled copy of pythonfmu imported
    (without binaries); an export in-process with it built a car FMU with no binaries at all."""
    from mr_hil.controller.config import load_calibration
    from mr_hil.offline.closed_loop import run_law

    subprocess.run([sys.executable, "-m", "pythonfmu", "build", "-f", ROOT / "examples" / "pid_fmu.py", "-d",
                    tmp_path], check=True, capture_output=True)
    run_law(load_parameters(), make_road("bump1"), f"fmu:{tmp_path / 'PidFmu.fmu'}", load_calibration(),
            duration_s=0.05)
    assert "linux64" in fmpy.supported_platforms(str(export_fmu(tmp_path / "car.fmu")))


def test_the_fmu_leaves_the_host_processes_sys_path_as_it_was(fmu):
    """pythonfmu puts each extraction's resources (a partial mr_hil) on sys.path; left there, they
    shadowed the host's mr_hil for the processes it spawned (a Dask worker failed to import, and a
    sweep waited for it for ever)."""
    before = list(sys.path)
    for _ in range(2):
        fmpy.simulate_fmu(str(fmu), stop_time=0.01)
    assert sys.path == before
