"""The catalogue of bad input (issue 24): every tool refuses it before the run, with exit 2 and one
line that names the option, the file and the reason; never a traceback, never argparse's usage block.

Tests run as root, so a folder without write permission would still be writable: a path under a
regular file is the unwritable one here. Bus runs get their own port (nothing is opened, but a
regression must not wander onto another test's bench) and --wait 1, so that a regression fails
in a second instead of waiting for a controller.
"""

import subprocess
import sys

import pytest

from mr_hil.canbus.bus import free_port

PLANT, ECU = "mr_hil.cli.plant_emulator", "mr_hil.cli.controller"
TEST, SWEEP, REPORT = "mr_hil.cli.hil_test", "mr_hil.cli.hil_sweep", "mr_hil.cli.hil_report"
PROGS = {PLANT: "plant-emulator", ECU: "controller", TEST: "hil-test", SWEEP: "hil-sweep", REPORT: "hil-report"}


@pytest.fixture
def files(tmp_path):
    """A regular file (nothing can be written under it), a binary file and a folder."""
    (tmp_path / "file").write_text("x\n")
    (tmp_path / "binary.toml").write_bytes(bytes(range(256)) * 4)
    (tmp_path / "folder").mkdir()
    return tmp_path


def refused(module: str, args: list, cwd, hint: bool = True, without: str | None = None) -> str:
    """The one line `module args` answers with: exit 2, nothing else on stderr, no traceback; with
    `hint`, the line says where the options are explained (a usage error, not a bad settings file);
    `without`: a package the process is to see as not installed."""
    args = [free_port() if a == "PORT" else a for a in args]  # each run its own port
    start = ["-m", module] if without is None else [  # a None in sys.modules: find_spec and import say missing
        "-c", f"import runpy, sys; sys.modules[{without!r}] = None; runpy.run_module({module!r}, run_name='__main__', "
              "alter_sys=True)"]
    done = subprocess.run([sys.executable, *start, *map(str, args)], capture_output=True, text=True,
                          timeout=120, cwd=cwd)
    lines = done.stderr.strip().splitlines()
    assert done.returncode == 2 and "Traceback" not in done.stderr, done.stdout + done.stderr
    assert len(lines) == 1 and "usage:" not in done.stderr, done.stderr
    prog = PROGS[module]
    assert lines[0].startswith(f"{prog}: ") and (f"{prog} --help" in lines[0] or not hint), lines[0]
    return lines[0]


def on_bus(*args) -> list:
    return ["--bus", "virtual", "--port", "PORT", *args]


LOCKSTEP = ["--road", "bump1", "--lockstep", "--wait", "1"]
OFFLINE = ["--road", "bump1", "--duration", "0.1", "--timeseries", "none"]


@pytest.mark.parametrize("module, args", [
    (PLANT, OFFLINE),
    (PLANT, [*OFFLINE, "--law", "pid"]),
    (PLANT, LOCKSTEP + on_bus()),
    (ECU, on_bus("--once")),
    (TEST, ["CAMPAIGN", "--mode", "offline"]),
    (SWEEP, ["SWEEP"]),
    (REPORT, ["--no-frequency"]),
])
def test_an_out_folder_under_a_file_is_refused_before_the_run(files, module, args):
    campaign = files / "c.toml"
    campaign.write_text('[campaign]\nname = "c"\nlaw = "pid"\n[[case]]\nname = "pid"\nroad = "bump1"\nduration_s = 0.1\n'
                        '[[case.expect]]\nmetric = "peak_heave_m"\nmax = 1.0\n')
    sweep = files / "s.toml"
    sweep.write_text('[sweep]\nname = "s"\nlaws = ["pid"]\nroads = ["bump1"]\nduration_s = 0.1\n')
    args = [{"CAMPAIGN": campaign, "SWEEP": sweep}.get(a, a) for a in args]
    line = refused(module, [*args, "--out", files / "file" / "run"], files)
    assert f"--out {files / 'file' / 'run'}: {files / 'file'} is a file, not a folder" in line
    assert not list(files.glob("**/summary.json")) and not (files / "results").exists()


def test_an_out_folder_that_is_a_file_is_refused(files):
    line = refused(PLANT, [*OFFLINE, "--out", files / "file"], files)
    assert f"--out {files / 'file'}: is a file, not a folder" in line


@pytest.mark.parametrize("module, args", [(PLANT, LOCKSTEP + on_bus()), (ECU, on_bus("--once"))])
def test_can_log_problems_are_refused_before_the_run(files, module, args):
    line = refused(module, [*args, "--can-log", files / "bus.xyz", "--out", files / "o"], files)
    assert f"--can-log {files / 'bus.xyz'}: " in line and '".xyz"' in line
    assert ".asc, .blf" in line and ".mf4" in line  # python-can's own list of writers
    line = refused(module, [*args, "--can-log", files / "file" / "bus.blf", "--out", files / "o"], files)
    assert f"--can-log {files / 'file' / 'bus.blf'}: {files / 'file'} is a file, not a folder" in line
    assert not (files / "o").exists()


@pytest.mark.parametrize("module, args", [(PLANT, LOCKSTEP + on_bus()), (ECU, on_bus("--once"))])
def test_an_mf4_log_without_asammdf_is_refused(files, module, args):
    line = refused(module, [*args, "--can-log", files / "bus.mf4", "--out", files / "o"], files, without="asammdf")
    assert f"--can-log {files / 'bus.mf4'}: needs asammdf (pip install '.[mdf]')" in line
    assert not (files / "bus.mf4").exists() and not (files / "o").exists()


@pytest.mark.parametrize("module, args", [(PLANT, OFFLINE), (PLANT, [*OFFLINE, "--law", "pid"]),
                                          (ECU, on_bus("--once"))])
def test_a_rerun_file_under_a_file_is_refused(files, module, args):
    line = refused(module, [*args, "--save", files / "file" / "run.rrd", "--out", files / "o"], files)
    assert f"--save {files / 'file' / 'run.rrd'}: {files / 'file'} is a file, not a folder" in line


@pytest.mark.parametrize("module, args, what", [
    (PLANT, [*OFFLINE, "--params", "BINARY"], "not a text file (a parameter file is TOML text)"),
    (PLANT, [*OFFLINE, "--params", "FOLDER"], "is a folder, not a parameter file"),
    (PLANT, [*OFFLINE, "--law", "pid", "--calibration", "BINARY"], "not a text file (a calibration file is TOML text)"),
    (ECU, [*on_bus("--once"), "--calibration", "BINARY"], "not a text file (a calibration file is TOML text)"),
    (REPORT, ["--params", "BINARY"], "not a text file (a parameter file is TOML text)"),
    (REPORT, ["--calibration", "BINARY"], "not a text file (a calibration file is TOML text)"),
    (SWEEP, ["BINARY", "--out", "OUT"], "not a text file (a sweep file is TOML text)"),
    (TEST, ["BINARY"], "not a text file (a campaign file is TOML text)"),
])
def test_an_input_that_is_not_a_settings_file_is_named(files, module, args, what):
    names = {"BINARY": files / "binary.toml", "FOLDER": files / "folder", "OUT": files / "o"}
    line = refused(module, [names.get(a, a) for a in args], files, hint=module != TEST)
    path = names["FOLDER" if "FOLDER" in args else "BINARY"]
    assert f"{path}: {what}" in line


@pytest.mark.parametrize("flag, value", [("--port", 47000), ("--hop-limit", 1), ("--channel", "239.0.0.1"),
                                         ("--bus-load-limit", 60)])
@pytest.mark.parametrize("law", [[], ["--law", "pid"]])
def test_offline_runs_refuse_bus_options(files, flag, value, law):
    line = refused(PLANT, [*OFFLINE, *law, flag, value, "--out", files / "o"], files)
    assert f"{flag} does not apply to an offline" in line and "it is for a --lockstep run or a real-time run on a bus" in line
    assert not (files / "o").exists()


@pytest.mark.parametrize("module, args", [(PLANT, ["--road", "bump1"]), (ECU, []), (TEST, ["c.toml"]),
                                          (SWEEP, ["s.toml", "--out", "o"]), (REPORT, [])])
def test_a_usage_error_is_one_line_without_the_usage_block(files, module, args):
    line = refused(module, [*args, "--no-such-option"], files)
    assert "unrecognized arguments: --no-such-option" in line
