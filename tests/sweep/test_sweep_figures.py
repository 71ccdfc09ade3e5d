"""hil-sweep's box plots drawn by its helper process (mr_hil.sweep.figures): the same bytes as drawn
in hil-sweep's own process, drawn here when the helper is gone, skipped with one line when
matplotlib is missing, and a helper never asked is not waited for."""

import os
import signal
import subprocess
import sys
import time
import pytest

from mr_hil.cli import hil_sweep
from mr_hil.sweep import figures
from mr_hil.sweep.file import load_sweep
from mr_hil.sweep.report import MAIN_METRICS, box_plots
from mr_hil.sweep.store import read_table

SWEEP = """\
[sweep]
name = "figures"
laws = ["pid", "skyhook"]
roads = ["bump2", "iso8608-B"]
seeds = [1, 2]
speeds_kmh = [20]
duration_s = 0.5

[sweep.params]
"body.mass_kg" = [1000.0, 1300.0]
"""


@pytest.fixture(scope="module")
def swept(tmp_path_factory):
    """The sweep run once with its figures (in this process: a small sweep), and the loaded sweep."""
    tmp = tmp_path_factory.mktemp("figures")
    path = tmp / "sweep.toml"
    path.write_text(SWEEP)
    out = tmp / "out"
    assert hil_sweep.main([str(path), "--out", str(out), "--quiet"]) == 0
    return out, load_sweep(path)


def test_the_helper_draws_the_bytes_this_process_draws(swept, tmp_path):
    out, sweep = swept
    drawn_here = box_plots(sweep, read_table(out / "results.parquet"), tmp_path / "here")
    assert sorted(p.name for p in drawn_here) == sorted(f"{key}.png" for key in MAIN_METRICS)
    for path in drawn_here:
        assert (out / "figures" / path.name).read_bytes() == path.read_bytes(), path.name


def test_a_helper_gone_before_drawing_leaves_the_figures_to_this_process(swept, tmp_path, capsys, monkeypatch):
    out, sweep = swept
    started = figures.FigureHelper

    class Killed(started):
        def ask(self, *args):
            self.proc.kill()
            self.proc.wait()
            super().ask(*args)

    monkeypatch.setattr(hil_sweep, "FigureHelper", Killed)
    folder = tmp_path / "again"
    assert hil_sweep.main([str(sweep.path), "--out", str(folder)]) == 0
    assert "the figures' helper process ended without drawing them" in capsys.readouterr().err
    for key in MAIN_METRICS:
        assert (folder / "figures" / f"{key}.png").read_bytes() == (out / "figures" / f"{key}.png").read_bytes()


def test_without_matplotlib_the_figures_are_skipped_with_one_line(swept, tmp_path):
    """The helper finds no matplotlib (a module of that name that fails to import): it says so, the
    sweep completes without figures."""
    out, sweep = swept
    blocker = tmp_path / "block"
    blocker.mkdir()
    (blocker / "matplotlib.py").write_text("raise ImportError('no matplotlib here')\n")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(blocker), os.environ.get("PYTHONPATH", "")]))
    done = subprocess.run([sys.executable, "-m", "mr_hil.cli.hil_sweep", str(sweep.path), "--out", str(tmp_path / "o")],
                          env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert "figures skipped: matplotlib is not installed" in done.stderr
    assert not (tmp_path / "o" / "figures").exists() and (tmp_path / "o" / "summary.md").exists()


def test_the_helper_runs_this_code_from_any_working_directory(swept, tmp_path):
    """Started from a folder holding another mr_hil (a second checkout), the helper still imports
    the mr_hil of the hil-sweep that started it."""
    out, sweep = swept
    other = tmp_path / "mr_hil" / "sweep"
    other.mkdir(parents=True)
    (other / "__init__.py").write_text("")
    (other.parent / "__init__.py").write_text("")
    (other / "figures.py").write_text("raise SystemExit('another checkout')\n")
    helper = figures.FigureHelper.__new__(figures.FigureHelper)
    cwd = os.getcwd()
    os.chdir(tmp_path)
    try:
        helper.__init__()
    finally:
        os.chdir(cwd)
    try:
        helper.ask(sweep, out / "results.parquet", tmp_path / "f")
        assert len(helper.figures()) == len(MAIN_METRICS)
    finally:
        helper.close()


def test_a_refused_sweep_file_does_not_wait_for_the_helper(tmp_path, capsys):
    """The helper is started first (it imports matplotlib meanwhile); a sweep file refused at once
    kills it rather than waiting for its imports."""
    bad = tmp_path / "bad.toml"
    bad.write_text("[sweep]\nname = 'x'\nlaws = ['pdi']\nroads = ['bump1']\n")
    t0 = time.perf_counter()
    with pytest.raises(SystemExit) as exc:
        hil_sweep.main([str(bad), "--out", str(tmp_path / "o")])
    assert exc.value.code == 2 and "unknown law 'pdi'" in capsys.readouterr().err
    assert time.perf_counter() - t0 < 5.0


def test_the_helper_ignores_ctrl_c_and_ends_with_its_stdin():
    """Started as hil-sweep starts it: a SIGINT (a Ctrl-C reaches the whole process group) changes
    nothing, the end of its stdin ends it with status 0 and no output."""
    helper = figures.FigureHelper()
    try:
        helper.proc.send_signal(signal.SIGINT)
        helper.proc.stdin.close()
        assert helper.proc.wait(timeout=60) == 0
        assert helper.proc.stdout.read() == ""
    finally:
        helper.asked = True  # ended already: close() need not kill it
        helper.close()


def test_the_exchange_is_one_line_each_way(swept, tmp_path):
    out, sweep = swept
    helper = figures.FigureHelper()
    try:
        helper.ask(sweep, out / "results.parquet", tmp_path / "f")
        written = helper.figures()
    finally:
        helper.close()
    assert sorted(p.name for p in written) == sorted(f"{key}.png" for key in MAIN_METRICS)
    assert helper.proc.returncode == 0
    assert all(p.parent == tmp_path / "f" and p.stat().st_size > 1000 for p in written)
