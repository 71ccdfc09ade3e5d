"""Plug-in laws: a law of the user's own, by file, module or entry point, on every command."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mr_hil.controller.config import CalibrationError, load_calibration
from mr_hil.controller.laws import INPUTS, LawError, calibration_sections, law_class, make_law
from mr_hil.offline.closed_loop import run_law
from mr_hil.plant.roads import make_road

ROOT = Path(__file__).resolve().parents[2]
EXAMPLE = ROOT / "examples" / "plugin_law.py"
SPEC = f"{EXAMPLE}:HybridOnOff"


def test_the_example_is_found_by_file_module_and_entry_point(tmp_path, monkeypatch):
    by_file = law_class(SPEC)
    monkeypatch.syspath_prepend(str(EXAMPLE.parent))
    assert law_class("plugin_law:HybridOnOff").name == by_file.name == "hybrid-onoff"
    # an installed package registers it by name (entry-point group mr_suspension_hil.laws)
    dist = tmp_path / "my_laws-1.0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: my-laws\nVersion: 1.0\n")
    (dist / "entry_points.txt").write_text("[mr_suspension_hil.laws]\nhybrid = plugin_law:HybridOnOff\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    assert law_class("hybrid").name == "hybrid-onoff"


@pytest.mark.parametrize("spec,message", [
    ("lqr", "unknown law 'lqr'; allowed: passive-mr, pid, fuzzy"),
    ("nowhere.py:Law", "no such file"),
    ("json:dumps", "is not a subclass of mr_hil.controller.laws.Law"),
    ("json:Nothing", "has no 'Nothing'"),
    ("no_such_module_here:Law", "failed to import"),
])
def test_a_bad_law_name_says_what_is_allowed(spec, message):
    with pytest.raises(LawError, match=message):
        law_class(spec)


def test_its_calibration_section_is_read_and_checked(tmp_path):
    cal = load_calibration(extra=calibration_sections(SPEC))
    law = make_law(SPEC, cal)
    assert law.settings == {"alpha": 0.5, "low_voltage_v": 0.0}
    own = tmp_path / "cal.toml"
    own.write_text((ROOT / "mr_hil" / "controller" / "data" / "controller.toml").read_text() + "\n[hybrid]\nalpha = 1.0\n")
    assert make_law(SPEC, load_calibration(own, extra=calibration_sections(SPEC))).settings["alpha"] == 1.0
    assert load_calibration(overrides={"hybrid.alpha": 0.25}, extra=calibration_sections(SPEC)).section("hybrid") == \
        {"alpha": 0.25, "low_voltage_v": 0.0}
    own.write_text(own.read_text() + "alpah = 2\n")
    with pytest.raises(CalibrationError, match=r"\[hybrid\] alpah: unknown key; did you mean \[hybrid\] alpha\?"):
        load_calibration(own, extra=calibration_sections(SPEC))
    with pytest.raises(CalibrationError, match=r"\[hybrid\]: unknown section"):  # without the law, a typo
        load_calibration(tmp_path / "cal.toml")


def test_with_alpha_1_it_is_on_off_skyhook_exactly(params):
    """The plug-in runs in Python through the offline loop; with alpha = 1 it is the built-in law."""
    cal = load_calibration(overrides={"hybrid.alpha": 1.0}, extra=calibration_sections(SPEC))
    ours, _ = run_law(params, make_road("bump2"), make_law(SPEC, cal), cal, duration_s=2.0)
    builtin, _ = run_law(params, make_road("bump2"), "skyhook-onoff", cal, duration_s=2.0)
    np.testing.assert_array_equal(ours.voltage_v, builtin.voltage_v)


# Laws that fail: the ECU and the offline loop must give the fail-safe voltage and go on.
BAD_LAWS = '''
import numpy as np
from mr_hil.controller.laws import Law

class Raises(Law):
    name = "raises"
    def voltage(self, dt_s, m, ok):
        if m["body_vel_m_s"].max() > 0.05:
            raise RuntimeError("boom")
        return np.full(ok.shape, 1.0)

class NaNs(Law):
    name = "nans"
    def voltage(self, dt_s, m, ok):
        return np.where(m["body_vel_m_s"] > 0.05, np.nan, 1.0)
'''


@pytest.fixture
def bad_laws(tmp_path):
    path = tmp_path / "bad_laws.py"
    path.write_text(BAD_LAWS + (ROOT / "tests" / "health_laws.py").read_text())  # and EveryHundredth, AlwaysNaN
    return path


@pytest.mark.parametrize("cls", ["Raises", "NaNs"])
def test_a_failing_plug_in_law_gets_fail_safe_offline_and_the_run_goes_on(tmp_path, bad_laws, cls):
    done = subprocess.run([sys.executable, "-m", "mr_hil.cli.plant_emulator", "--road", "bump1", "--law", f"{bad_laws}:{cls}",
                           "--out", tmp_path / "o", "--timeseries", "csv", "--quiet"], capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 3, done.stderr
    summary = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert summary["law"]["failed_ticks"] > 10 and not summary["interrupted"]
    v = np.genfromtxt(tmp_path / "o" / "timeseries.csv", delimiter=",", names=True)["v1"]
    assert np.isclose(v, load_calibration().failsafe_voltage_v).any() and np.isclose(v, 1.0).any()


# bump1 for 5 s at 500 Hz: 2500 ticks (0, 2, ..., 4998 ms)
@pytest.mark.parametrize("cls,failed,corners", [("EveryHundredth", 25, 25), ("AlwaysNaN", 2500, 2500)])
def test_a_broken_law_offline_is_a_degraded_run_that_says_why(tmp_path, bad_laws, cls, failed, corners):
    done = subprocess.run([sys.executable, "-m", "mr_hil.cli.plant_emulator", "--road", "bump1", "--law", f"{bad_laws}:{cls}",
                           "--out", tmp_path / "o", "--timeseries", "none", "--quiet"], capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 3, done.stdout + done.stderr
    line = f"plant-emulator: run DEGRADED: the law failed on {failed} ticks (fail-safe)"
    assert done.stdout.strip().splitlines()[-1] == line
    summary = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert summary["verdict"] == {"clean": False, "invalid": False, "line": line.removeprefix("plant-emulator: "),
                                  "reasons": [f"the law failed on {failed} ticks (fail-safe)"]}
    assert summary["law"]["failed_ticks"] == failed
    assert summary["law"]["failsafe_ticks"] == {"FL": corners, "FR": corners, "RL": corners, "RR": corners}


def test_a_broken_law_in_a_batch_is_counted_per_scenario(params, bad_laws):
    """NaN only where the body moves fast: the bump's scenario fails, the flat road's does not."""
    cal = load_calibration()
    roads = [make_road("bump1"), make_road("iso8608-A", seed=1, duration_s=5.0)]
    _, law = run_law(params, roads, make_law(f"{bad_laws}:NaNs", cal, batch=2), cal, duration_s=2.0)
    assert law.failed_ticks[0] > 10 and law.failed_ticks[1] == 0
    assert (law.failsafe_ticks[0] > 0).all() and (law.failsafe_ticks[1] == 0).all()
    _, builtin = run_law(params, roads, "pid", cal, duration_s=0.1)
    assert builtin.failed_ticks.tolist() == [0, 0]


def test_a_plug_in_law_on_the_ecu_in_lockstep_equals_it_offline(bench, params):
    summary, ctrl = bench.run("--lockstep", "--duration", 2, controller_args=("--law", SPEC))
    cal = load_calibration(extra=calibration_sections(SPEC))
    from mr_hil.dbc.contract import Contract

    offline, _ = run_law(params, make_road("bump1"), make_law(SPEC, cal), cal, duration_s=2.0, contract=Contract())
    assert summary["states_sha256"] == offline.fingerprint()
    assert ctrl["law"]["name"] == "hybrid-onoff" and ctrl["verdict"]["clean"]


def test_a_failing_plug_in_law_on_the_ecu_is_counted_and_the_ecu_goes_on(bench, bad_laws):
    summary, ctrl = bench.run("--lockstep", "--duration", 2, controller_args=("--law", f"{bad_laws}:Raises"),
                              plant_codes=(3,), controller_codes=(3,))
    assert ctrl["law_faults"] > 10 and "the law failed on" in ctrl["verdict"]["line"]
    assert summary["loop"]["unanswered_ticks"] == {"FL": 0, "FR": 0, "RL": 0, "RR": 0}  # it answered every tick
    # the plant takes the ECU's own report (ControllerStatus FaultInternal): the run is degraded
    assert summary["controller_report"]["law_faults"] > 0 and not summary["verdict"]["clean"]
    assert "the controller reported law faults (FaultInternal in" in summary["verdict"]["line"]


def test_a_law_raising_every_100th_tick_on_the_ecu_degrades_the_plant_run(bench, bad_laws):
    summary, ctrl = bench.run("--lockstep", "--duration", 2, controller_args=("--law", f"{bad_laws}:EveryHundredth"),
                              plant_codes=(3,), controller_codes=(3,))
    assert ctrl["law_faults"] >= 10
    # 2 s at 500 Hz: 10 raising ticks, each latched into the next status frame; one may fall before the plant's
    # run or after its last read
    assert summary["controller_report"]["law_faults"] >= 9
    # the raising ticks that fall on a status tick also put all four corners in fail-safe in that frame
    assert summary["verdict"]["reasons"][0] == (
        f"the controller reported law faults (FaultInternal in {summary['controller_report']['law_faults']} of "
        f"{summary['controller_report']['status_frames']} ControllerStatus frames)")
    assert all(r.startswith("the controller reported ") for r in summary["verdict"]["reasons"])


def test_the_example_documents_what_a_law_gets():
    text = EXAMPLE.read_text()
    assert "mr_hil.controller.laws.INPUTS" in text and all(k in (ROOT / "mr_hil" / "controller" / "laws.py").read_text() for k in INPUTS)
    assert "`ok`" in text and "settings" in text and "[hybrid]" in text
