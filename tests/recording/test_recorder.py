"""The recorder child: the loop pays a row copy, never imports rerun, never waits on it; a full ring
drops (and counts) instead of blocking; closing is bounded even with a child that does not move."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from rerun.chunk import RrdReader

from mr_hil.recording import recorder, rerun_log
from mr_hil.recording.options import RerunOptions

ENV = dict(os.environ, CI="true")


def session(tmp_path):
    return rerun_log.start(RerunOptions(save=str(tmp_path / "r.rrd"), recording_id="test"), "test")


def controller_rows(rrd) -> int:
    return sum(c.num_rows for c in RrdReader(str(rrd)).stream()
               if c.entity_path == "/controller/loop" and not c.is_static)


def test_the_loop_process_never_imports_rerun(tmp_path):
    """PlantLog and ControllerLog with a file: rerun runs in the child only, and the file is complete."""
    code = f"""
import sys
import numpy as np
from mr_hil.recording import rerun_log
from mr_hil.recording.options import RerunOptions, RunContext
from mr_hil.plant.params import load_parameters
from mr_hil.plant.roads import make_road
from mr_hil.plant.simulate import simulate
p = load_parameters()
road = make_road("bump1", speed_kmh=p.speed_kmh, duration_s=0.5, seed=None, sine_amplitude_m=0.01,
                 sine_frequency_hz=1.0, wheelbase_m=p.wheelbase_m)
run = simulate(p, road, damper="mr", voltage_v=0.76, duration_s=0.5, dt_s=0.001)
options = RerunOptions(save={str(tmp_path / "p.rrd")!r}, recording_id="x", vertical_scale=2.0)
s = rerun_log.start(options, "x", RunContext(dt_s=0.001, duration_s=0.5))
log = rerun_log.PlantLog(s, p, road, p.speed_kmh / 3.6)
for i in range(0, len(run.t), 100):
    w = slice(i, i + 100)
    log.add(run.t[w], {{k: v[w] for k, v in run.signals().items()}})
c = rerun_log.ControllerLog(rerun_log.start(RerunOptions(save={str(tmp_path / "c.rrd")!r}, recording_id="x"), "x"))
for k in range(250):
    c.add(k * 0.002, 1e9 + k * 0.002, [1.0] * 4, [0.0] * 4, 0.002, 1e-5, 1e-4)
rerun_log.stop(s)
c.close()
print(sorted(m for m in sys.modules if m.split(".")[0] in ("rerun", "rerun_bindings")))
"""
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=ENV, timeout=120)
    assert done.returncode == 0 and done.stdout.strip() == "[]", done.stdout + done.stderr
    rows = sum(c.num_rows for c in RrdReader(str(tmp_path / "p.rrd")).stream()
               if c.entity_path == "/body/heave" and not c.is_static)
    assert rows == 501
    assert controller_rows(tmp_path / "c.rrd") == 250


def test_a_full_ring_drops_and_counts_instead_of_blocking(tmp_path, capfd, monkeypatch):
    monkeypatch.setattr(recorder, "RING_ROWS", 50)
    log = rerun_log.ControllerLog(session(tmp_path))
    rec = log.recorder
    os.kill(rec.proc.pid, signal.SIGSTOP)  # a child that does not move: nothing is consumed
    try:
        started = time.perf_counter()
        for k in range(80):
            log.add(k * 0.002, k * 0.002, [1.0] * 4, [0.0] * 4, 0.002, 0.0, 1e-4)
        assert time.perf_counter() - started < 0.5  # never waited
        assert rec.dropped == 30
    finally:
        os.kill(rec.proc.pid, signal.SIGCONT)
    log.close()
    assert "30 samples were not recorded" in capfd.readouterr().err
    assert controller_rows(tmp_path / "r.rrd") == 50


def test_waiting_when_full_records_every_row(tmp_path, monkeypatch):
    monkeypatch.setattr(recorder, "RING_ROWS", 64)
    log = rerun_log.ControllerLog(session(tmp_path), wait_when_full=True)
    rows = np.zeros((1000, log.recorder.width))
    rows[:, 0] = np.arange(1000) * 0.002
    log.recorder.put(rows)
    log.close()
    assert log.recorder.dropped == 0 and controller_rows(tmp_path / "r.rrd") == 1000


@pytest.mark.parametrize("hurry", [True, False])
def test_closing_is_bounded_with_a_child_that_does_not_move(tmp_path, hurry, capfd, monkeypatch):
    """Normally a late child is stopped (SIGTERM, then SIGKILL); after Ctrl-C the process does not
    wait longer than HURRY_S and leaves the child to finish in the background."""
    monkeypatch.setattr(recorder, "CLOSE_FILE_S", 1.0)  # the normal bound for a file, shortened for the test
    log = rerun_log.ControllerLog(session(tmp_path))
    child = log.recorder.proc
    os.kill(child.pid, signal.SIGSTOP)
    try:
        started = time.monotonic()
        log.close(hurry=hurry)
        took = time.monotonic() - started
        bound = recorder.HURRY_S if hurry else recorder.CLOSE_FILE_S + recorder.TERM_S
        assert bound - 0.05 < took < bound + 0.5
        err = capfd.readouterr().err
        if hurry:
            assert "finished in the background" in err and child.poll() is None
        else:
            assert "did not finish" in err and child.poll() is not None  # ended, not left behind
    finally:
        child.kill()
        child.wait()


def test_the_recorder_runs_without_usage_data(tmp_path, monkeypatch):
    monkeypatch.delenv("CI")
    log = rerun_log.ControllerLog(session(tmp_path))
    proc = Path(f"/proc/{log.recorder.proc.pid}")
    try:
        if not proc.exists():
            pytest.skip("reads a process's environment from Linux's /proc")
        end = time.monotonic() + 30
        while b"mr_hil.recording.recorder_main" not in (proc / "cmdline").read_bytes():  # until the child has exec'd
            assert time.monotonic() < end
            time.sleep(0.01)
        environ = (proc / "environ").read_bytes().split(b"\0")
    finally:
        log.close()
    assert b"CI=true" in environ  # rerun honours CI: no analytics


def test_per_call_cost_on_the_loop_thread_is_small(tmp_path):
    """CPU time of the loop's thread per call (thread_time: not inflated by a busy machine)."""
    log = rerun_log.ControllerLog(session(tmp_path))
    cost = []
    for k in range(3000):
        t0 = time.thread_time_ns()
        log.add(k * 0.002, k * 0.002, [1.0, 1.1, 1.2, 1.3], [0.0] * 4, 0.002, 1e-5, 1e-4)
        cost.append(time.thread_time_ns() - t0)
    log.close()
    p99_us = np.percentile(cost, 99) / 1e3
    assert p99_us < 50, p99_us  # a row copy; the conversion and sending happen in the child
