"""A controller FMU as the ECU's law (--law fmu:PATH.fmu): the PID of examples/pid_fmu.py, built with
pythonfmu here and run through FMPy, gives the built-in pid's commands offline and in lockstep; FMUs
that do not fit the convention are refused with one line; its compute time and overruns are the
ECU's like any law's."""

import hashlib
import json
import re
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest

from mr_hil.controller import fmu_law
from mr_hil.controller.config import CalibrationError, load_calibration
from mr_hil.controller.laws import FmuLaw, LawError, calibration_sections, law_class, make_law
from mr_hil.dbc import CORNERS, LAW_INPUTS
from mr_hil.dbc.contract import Contract
from mr_hil.offline.closed_loop import run_law
from mr_hil.plant.roads import make_road
from mr_hil.sweep.file import law_digest

ROOT = Path(__file__).resolve().parents[2]
EXAMPLE = ROOT / "examples" / "pid_fmu.py"
DOC = ROOT / "docs" / "guide" / "fmu-law.md"
SHIPPED = ROOT / "mr_hil" / "controller" / "data" / "controller.toml"


def build(script: Path, dest: Path) -> Path:
    """`pythonfmu build -f script -d dest`, as a user runs it; the FMU it wrote."""
    done = subprocess.run([sys.executable, "-m", "pythonfmu", "build", "-f", script, "-d", dest],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stdout + done.stderr
    (fmu,) = dest.glob("*.fmu")
    return fmu


@pytest.fixture(scope="module")
def pid_fmu(tmp_path_factory):
    dest = tmp_path_factory.mktemp("pid_fmu")
    started = time.perf_counter()
    fmu = build(EXAMPLE, dest)
    print(f"pythonfmu build of examples/pid_fmu.py: {time.perf_counter() - started:.2f} s, {fmu.stat().st_size} bytes")
    return fmu


# A controller FMU of any shape, for the refusals: inputs, outputs and parameters by name.
VARIANT = '''
import time
from pythonfmu import Fmi2Causality, Fmi2Slave, Fmi2Variability, Integer, Real


class {cls}(Fmi2Slave):
    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        for name in {inputs!r}:
            setattr(self, name, 0.0)
            self.register_variable(Real(name, causality=Fmi2Causality.input))
        for name in {outputs!r}:
            setattr(self, name, 0.5)
            self.register_variable(Real(name, causality=Fmi2Causality.output))
        self.gain, self.mode = 1.0, 0
        self.register_variable(Real("gain", causality=Fmi2Causality.parameter, variability=Fmi2Variability.tunable))
        self.register_variable(Integer("mode", causality=Fmi2Causality.parameter, variability=Fmi2Variability.tunable))

    def do_step(self, current_time, step_size):
        end = time.perf_counter() + {spin_s!r}  # a deliberately slow law: it spins
        while time.perf_counter() < end:
            pass
        return not {fails_after_s!r} <= current_time < {fails_after_s!r} + 0.1  # False: fmi2Error
'''
ALL_INPUTS = [n for names in fmu_law.INPUT_NAMES.values() for n in names]


def variant(tmp_path: Path, cls: str, inputs=ALL_INPUTS, outputs=fmu_law.OUTPUT_NAMES, spin_s=0.0,
            fails_after_s=1e9) -> Path:
    """An FMU built from VARIANT (its own module name: pythonfmu imports the script by its name)."""
    (tmp_path / cls).mkdir()
    script = tmp_path / cls / f"{cls.lower()}.py"
    script.write_text(VARIANT.format(cls=cls, inputs=list(inputs), outputs=list(outputs), spin_s=spin_s,
                                     fails_after_s=fails_after_s))
    return build(script, tmp_path / cls)


def test_the_convention_table_in_the_guide_is_the_codes():
    assert fmu_law.convention_table() in DOC.read_text()
    names = [row[0] for row in fmu_law.convention()]
    assert names[:16] == [f"{key}_{c}" for key in LAW_INPUTS for c in CORNERS]
    assert names[16:] == ["time_s"] + [f"voltage_v_{c}" for c in CORNERS]


def test_the_fmu_is_described_from_its_model_description(pid_fmu):
    cls = law_class(f"fmu:{pid_fmu}")
    assert issubclass(cls, FmuLaw) and cls.name == "fmu:PidFmu"
    assert cls.uses == ("body_disp_m", "body_vel_m_s") and cls.section == "fmu_PidFmu"
    cal = load_calibration()
    assert cls.defaults == {"p_v_per_m": cal.pid_p, "i_v_per_m_s": cal.pid_i, "d_v_s_per_m": cal.pid_d,
                            "voltage_max_v": cal.voltage_max_v, "one_sided": 0.0}  # the shipped calibration's
    assert calibration_sections(f"fmu:{pid_fmu}") == {"fmu_PidFmu": cls.defaults}
    assert law_digest(f"fmu:{pid_fmu}") == hashlib.sha256(pid_fmu.read_bytes()).hexdigest()  # a sweep row's id


def test_an_fmu_that_can_be_instantiated_once_per_process_runs_alone_not_in_a_batch(params, tmp_path, pid_fmu):
    once = tmp_path / "once.fmu"
    with zipfile.ZipFile(pid_fmu) as src, zipfile.ZipFile(once, "w") as dst:
        for item in src.infolist():
            data = src.read(item)
            if item.filename == "modelDescription.xml":
                data = data.replace(b'canBeInstantiatedOnlyOncePerProcess="false"',
                                    b'canBeInstantiatedOnlyOncePerProcess="true"')
            dst.writestr(item, data)
    spec = f"fmu:{once}"
    cal = load_calibration(extra=calibration_sections(spec))
    make_law(spec, cal)
    with pytest.raises(LawError, match="only once per process .* a batch of 2 scenarios needs 2 "):
        make_law(spec, cal, batch=2)


def pid_calibration(spec: str, **pid) -> tuple:
    """The calibration with the same [pid] for the built-in law and the FMU's section."""
    names = {"p": "p_v_per_m", "i": "i_v_per_m_s", "d": "d_v_s_per_m"}
    overrides = {}
    for short, value in pid.items():
        if short == "one_sided":
            overrides.update({"pid.voltage_map": "one-sided" if value else "abs", "fmu_PidFmu.one_sided": value})
        else:
            overrides.update({f"pid.{names[short]}": value, f"fmu_PidFmu.{names[short]}": value})
    return load_calibration(overrides=overrides, extra=calibration_sections(spec))


@pytest.mark.parametrize("gains", [{}, {"i": 40.0, "one_sided": 1}, {"p": 200.0, "i": 400.0}],
                         ids=["shipped", "integral-one-sided", "saturating-integral"])
def test_offline_on_bump1_it_gives_the_builtin_pids_commands(params, pid_fmu, gains):
    spec = f"fmu:{pid_fmu}"
    cal = pid_calibration(spec, **gains)
    ours, law = run_law(params, make_road("bump1"), spec, cal)
    builtin, _ = run_law(params, make_road("bump1"), "pid", cal)
    np.testing.assert_allclose(ours.voltage_v, builtin.voltage_v, rtol=0, atol=1e-9)
    np.testing.assert_allclose(ours.states, builtin.states, rtol=0, atol=1e-9)
    saturated = np.isclose(builtin.voltage_v, cal.voltage_max_v).mean()
    dv = np.abs(ours.voltage_v - builtin.voltage_v).max()
    print(f"{gains}: max |dv| {dv:.1e} V, saturated {100 * saturated:.1f} %")
    assert saturated > (0.05 if "p" in gains else 0)  # the anti-windup's branch is taken
    assert law.describe()["fmu"]["model_name"] == "PidFmu" and law.failed_ticks.tolist() == [0]


def test_two_scenarios_are_two_instances_and_a_second_run_starts_afresh(params, pid_fmu):
    spec = f"fmu:{pid_fmu}"
    cal = pid_calibration(spec, i=40.0)
    roads = [make_road("bump1"), make_road("iso8608-B", seed=3, duration_s=3.0)]
    law = make_law(spec, cal, batch=2)
    first, _ = run_law(params, roads, law, cal, duration_s=3.0)
    again, _ = run_law(params, roads, law, cal, duration_s=3.0)  # run_law resets: fmi2Reset, parameters, t = 0
    builtin, _ = run_law(params, roads, "pid", cal, duration_s=3.0)
    np.testing.assert_allclose(first.voltage_v, builtin.voltage_v, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(again.voltage_v, first.voltage_v)


def test_on_the_ecu_in_lockstep_it_gives_the_builtin_pids_commands(bench, params, pid_fmu, tmp_path):
    summary, ctrl = bench.run("--lockstep", "--duration", 2, "--timeseries", "csv",
                              controller_args=("--law", f"fmu:{pid_fmu}"))
    offline, _ = run_law(params, make_road("bump1"), "pid", load_calibration(), duration_s=2.0, contract=Contract())
    assert summary["states_sha256"] == offline.fingerprint()  # the built-in pid through the DBC: bit for bit
    hil = np.genfromtxt(tmp_path / "timeseries.csv", delimiter=",", names=True)
    v = np.column_stack([hil[f"v{i}"] for i in range(1, 5)])
    np.testing.assert_allclose(v, offline.voltage_v[: len(v), 0], rtol=0, atol=1e-9)
    assert ctrl["law"]["name"] == "fmu:PidFmu" and ctrl["law"]["fmu"]["path"] == str(pid_fmu.resolve())
    assert ctrl["law"]["settings"] == {"fmu_PidFmu": law_class(f"fmu:{pid_fmu}").defaults}
    update = ctrl["loops"]["lockstep"]["timing"]["update"]  # the doStep runs in the ECU's update: its compute time
    assert update["mean_us"] > 0 and ctrl["verdict"]["clean"]


@pytest.mark.realtime
def test_an_fmu_too_slow_for_the_rate_is_reported_as_overruns(bench, tmp_path):
    slow = variant(tmp_path, "SlowLaw", spin_s=0.004)  # 4 ms a step, the period 2 ms
    _, ctrl = bench.run("--duration", 1, controller_args=("--law", f"fmu:{slow}"), plant_codes=(0, 3),
                        controller_codes=(3,))
    fixed = ctrl["loops"]["fixed_rate"]
    assert fixed["timing"]["update"]["p50_us"] > 4000  # the doStep, measured in the ECU's tick
    assert fixed["overruns_while_running"] >= 0.9 * fixed["ticks_while_running"] > 0
    assert re.search(r"\d+ of \d+ fixed-rate ticks of the run overran", ctrl["verdict"]["line"])


def test_a_step_the_fmu_fails_is_a_law_failure_fail_safe_counted_and_the_run_goes_on(tmp_path):
    """doStep returns fmi2Error for 0.1 s of law time (50 ticks at 500 Hz): those ticks get the fail-safe voltage."""
    failing = variant(tmp_path, "Failing", fails_after_s=1.0)
    done = subprocess.run([sys.executable, "-m", "mr_hil.cli.plant_emulator", "--road", "bump1", "--law",
                           f"fmu:{failing}", "--duration", "2", "--out", tmp_path / "o", "--timeseries", "csv",
                           "--quiet"], capture_output=True, text=True, timeout=300)
    assert done.returncode == 3, done.stdout + done.stderr
    last = done.stdout.strip().splitlines()[-1]
    assert last == "plant-emulator: run DEGRADED: the law failed on 50 ticks (fail-safe)"
    v = np.genfromtxt(tmp_path / "o" / "timeseries.csv", delimiter=",", names=True)
    held = v["v1"][(v["t_s"] >= 1.0) & (v["t_s"] < 1.1)]
    assert np.allclose(held, load_calibration().failsafe_voltage_v) and np.allclose(v["v1"][v["t_s"] >= 1.1], 0.5)


# -- refusals: one line naming what is wrong, before any run ---------------------------------------

def refused(spec: str, *args) -> str:
    """plant-emulator --law SPEC ...: exit 2 and its one line."""
    done = subprocess.run([sys.executable, "-m", "mr_hil.cli.plant_emulator", "--road", "bump1", "--law", spec,
                           "--duration", "0.1", "--timeseries", "none", "--quiet", *map(str, args)],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 2, done.stdout + done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 or lines[0].startswith("usage:"), done.stderr
    return lines[-1]


def test_an_fmu_missing_an_input_or_an_output_or_with_a_mistyped_one_is_refused(tmp_path):
    rr = "body_vel_m_s_RR"
    no_rr = variant(tmp_path, "NoRR", inputs=[n for n in ALL_INPUTS if n != rr])
    typo = variant(tmp_path, "Typo", inputs=[n.replace("body_disp_m_FL", "body_dsp_m_FL") for n in ALL_INPUTS],
                   outputs=["voltage_v_FL", "voltage_v_FR", "voltage_v_RL", "voltage_RR"])
    with pytest.raises(LawError, match=rf"missing input {rr} \(it reads body_vel_m_s at FL, FR, RL: every corner"):
        law_class(f"fmu:{no_rr}")
    line = refused(f"fmu:{typo}")
    assert "input 'body_dsp_m_FL' is not a law input (did you mean 'body_disp_m_FL'?)" in line
    assert "missing input body_disp_m_FL" in line
    assert "no Real output 'voltage_v_RR' (did you mean 'voltage_RR'?)" in line


def test_a_mistyped_parameter_in_its_calibration_section_is_refused(tmp_path, pid_fmu):
    spec = f"fmu:{pid_fmu}"
    cal = tmp_path / "cal.toml"
    cal.write_text(SHIPPED.read_text() + "\n[fmu_PidFmu]\np_v_per_mm = 80.0\n")
    with pytest.raises(CalibrationError, match=r"\[fmu_PidFmu\] p_v_per_mm: unknown key; did you mean "
                                               r"\[fmu_PidFmu\] p_v_per_m\?"):
        load_calibration(cal, extra=calibration_sections(spec))
    assert "did you mean [fmu_PidFmu] p_v_per_m?" in refused(spec, "--calibration", cal)
    cal.write_text(SHIPPED.read_text() + "\n[fmu_PidFmu]\none_sided = 0.5\n")
    assert "[fmu_PidFmu] one_sided = 0.5: the FMU's Integer parameter takes a whole number" in \
        refused(spec, "--calibration", cal)
    good = load_calibration(overrides={"fmu_PidFmu.p_v_per_m": 80.0}, extra=calibration_sections(spec))
    assert make_law(spec, good).settings["p_v_per_m"] == 80.0


def test_what_is_not_a_co_simulation_fmu_is_refused(tmp_path, pid_fmu):
    text = tmp_path / "notes.fmu"
    text.write_text("not a zip\n")
    me = tmp_path / "me_only.fmu"  # the PID's FMU with its CoSimulation element made ModelExchange
    with zipfile.ZipFile(pid_fmu) as src, zipfile.ZipFile(me, "w") as dst:
        for item in src.infolist():
            data = src.read(item)
            if item.filename == "modelDescription.xml":
                data = re.sub(rb"<CoSimulation[^>]*/>", b'<ModelExchange modelIdentifier="PidFmu"/>', data)
            dst.writestr(item, data)
    assert "nowhere.fmu': no such file" in refused(f"fmu:{tmp_path / 'nowhere.fmu'}")
    assert "notes.fmu': not a valid FMU (" in refused(f"fmu:{text}")
    assert "me_only.fmu': a model-exchange FMU; the law needs co-simulation" in refused(f"fmu:{me}")


def test_the_controller_refuses_a_bad_fmu_before_it_starts(tmp_path, pid_fmu):
    bad = tmp_path / "bad.fmu"
    bad.write_text("")
    cal = tmp_path / "cal.toml"
    cal.write_text(SHIPPED.read_text() + "\n[fmu_PidFmu]\none_sided = 2.5\n")
    for args, line in (((f"fmu:{bad}",), "bad.fmu': not a valid FMU"),
                       ((f"fmu:{pid_fmu}", "--calibration", cal), "one_sided = 2.5: the FMU's Integer parameter")):
        done = subprocess.run([sys.executable, "-m", "mr_hil.cli.controller", "--bus", "virtual", "--law",
                               *map(str, args), "--once", "--wait", "5", "--out", tmp_path],
                              capture_output=True, text=True, timeout=300)
        assert done.returncode == 2 and line in done.stderr.strip().splitlines()[-1], done.stdout + done.stderr


def test_an_fmi3_fmu_of_the_same_pid_gives_the_same_commands(params, tmp_path):
    """The example as FMI 3.0 co-simulation (pythonfmu3: Float64, Int32, and the independent variable time)."""
    script = EXAMPLE.read_text().replace(
        "from pythonfmu import Fmi2Causality, Fmi2Slave, Fmi2Variability, Integer, Real",
        "from pythonfmu3 import Fmi3Causality, Fmi3Slave, Fmi3Variability, Float64 as Real, Int32 as Integer")
    script = script.replace("Fmi2", "Fmi3").replace("class PidFmu(", "class PidFmu3(").replace(
        "        super().__init__(**kwargs)\n", "        super().__init__(**kwargs)\n        self.time = 0.0\n"
        "        self.register_variable(Real('time', causality=Fmi3Causality.independent,"
        " variability=Fmi3Variability.continuous))\n", 1)
    (tmp_path / "pid_fmu3.py").write_text(script)
    done = subprocess.run([sys.executable, "-m", "pythonfmu3", "build", "-f", tmp_path / "pid_fmu3.py", "-d", tmp_path],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stdout + done.stderr
    spec = f"fmu:{tmp_path / 'PidFmu3.fmu'}"
    assert law_class(spec).fmu.fmi_version == "3.0" and law_class(spec).section == "fmu_PidFmu3"
    cal = load_calibration(overrides={"pid.i_v_per_m_s": 40.0, "fmu_PidFmu3.i_v_per_m_s": 40.0},
                           extra=calibration_sections(spec))
    law = make_law(spec, cal)
    ours, _ = run_law(params, make_road("bump1"), law, cal)
    again, _ = run_law(params, make_road("bump1"), law, cal)  # fmi3Reset
    builtin, _ = run_law(params, make_road("bump1"), "pid", cal)
    np.testing.assert_allclose(ours.voltage_v, builtin.voltage_v, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(again.voltage_v, ours.voltage_v)


def test_a_campaign_case_names_the_fmu_relative_to_its_file(tmp_path, pid_fmu):
    from mr_hil.cli.hil_test import main

    (tmp_path / "laws").mkdir()
    (tmp_path / "laws" / "pid.fmu").write_bytes(pid_fmu.read_bytes())
    path = tmp_path / "campaign.toml"
    path.write_text('[campaign]\nname = "fmu"\nlaw = "fmu:laws/pid.fmu"\n\n'
                    '[[case]]\nname = "fmu pid"\nroad = "bump1"\nduration_s = 1.0\n'
                    'calibration = { "fmu_PidFmu.p_v_per_m" = 60.0, "pid.p_v_per_m" = 60.0 }\n\n'
                    '[[case.expect]]\nmetric = "peak_heave_m"\nmin = 1.0\nmax = 1.0\nrelative_to = "pid"\n')
    assert main([str(path), "--out", str(tmp_path / "out")]) == 0
    stats = json.loads((tmp_path / "out" / "fmu-pid" / "controller_stats.json").read_text())
    assert stats["law"]["settings"]["fmu_PidFmu"]["p_v_per_m"] == 60.0
    assert stats["law"]["fmu"]["path"] == str((tmp_path / "laws" / "pid.fmu").resolve())


def test_sweep_rows_run_the_fmu_in_a_worker_with_each_rows_parameter(tmp_path, pid_fmu):
    """One batch of the FMU law, one instance per scenario, each with its row's value of the FMU's parameter:
    each row equals the built-in pid's row with that gain."""
    import pyarrow.parquet as pq  # lazy: only this test reads the sweep's table

    from mr_hil.cli.hil_sweep import main

    (tmp_path / "pid.fmu").write_bytes(pid_fmu.read_bytes())
    path = tmp_path / "sweep.toml"
    path.write_text('[sweep]\nname = "fmu"\nlaws = ["pid", "fmu:pid.fmu"]\nroads = ["bump1"]\nseeds = [1]\n'
                    'speeds_kmh = [10]\nduration_s = 2.0\nrate_hz = 500\n\n[sweep.calibration]\n'
                    '"pid.p_v_per_m" = [50.0, 100.0]\n"fmu_PidFmu.p_v_per_m" = [50.0, 100.0]\n')
    assert main([str(path), "--out", str(tmp_path / "out"), "--workers", "1", "--no-figures", "--quiet"]) == 0
    table = pq.read_table(tmp_path / "out" / "results.parquet").to_pylist()
    pid = {r["calibration.pid.p_v_per_m"]: r for r in table if r["law"] == "pid"}
    ours = [r for r in table if r["law"].startswith("fmu:")]
    assert len(ours) == 4 and ours[0]["law"] == "fmu:pid.fmu"
    same = ("road", "seed", "speed_kmh", "duration_s", "rate_hz", "law_failed_ticks")
    for row in ours:
        builtin = pid[row["calibration.fmu_PidFmu.p_v_per_m"]]
        metrics = [k for k in builtin if k in same or k.startswith(("peak_", "rms_", "wk_", "settling", "corners."))]
        assert len(metrics) > 20 and {k: row[k] for k in metrics} == {k: builtin[k] for k in metrics}
