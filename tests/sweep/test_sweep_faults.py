"""hil-sweep when the cluster fails under it, on real Dask clusters bound to 127.0.0.1: a worker
killed (SIGKILL) mid-sweep costs nothing (Dask reschedules its tasks, every row is written exactly
once); a scheduler that goes away ends the sweep with one line and exit 3, and --resume completes
it with no row missing or doubled; a Ctrl-C after the last row is a completed sweep (exit 0)."""

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from mr_hil.cli import hil_sweep
from mr_hil.sweep.file import load_sweep

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
ENV = dict(os.environ, CI="true", PYTHONUNBUFFERED="1", MR_HIL_THREADS="1")
DASK = str(Path(sys.executable).with_name("dask"))
WAIT_S = 180.0  # a cold start on a loaded machine can take long; every wait ends as soon as its event comes

# 6 road-seeds x 6 cars x (passive + 2 laws x 2 gains) = 180 scenarios of 20 s (some seconds of work)
SWEEP = """\
[sweep]
name = "faults"
laws = ["pid", "skyhook"]
roads = ["bump2", "iso8608-B"]
seeds = [1, 2, 3, 4, 5]
speeds_kmh = [20]
duration_s = 20.0
rate_hz = 250

[sweep.params]
"body.mass_kg" = [1000.0, 1050.0, 1100.0, 1150.0, 1200.0, 1300.0]

[sweep.calibration]
"pid.p_v_per_m" = [50.0, 100.0]
"""


@pytest.fixture(scope="module")
def cluster():
    """A LocalCluster of two single-threaded worker processes (with nannies, which restart a killed
    worker) on loopback, and a client of the test's own to watch it."""
    from distributed import Client, LocalCluster

    with LocalCluster(n_workers=2, processes=True, threads_per_worker=1, host="127.0.0.1", dashboard_address=None,
                      env={"MR_HIL_THREADS": "1"}) as c, Client(c) as client:
        yield c.scheduler_address, client


@pytest.fixture(scope="module")
def sweep_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("faults") / "sweep.toml"
    path.write_text(SWEEP)
    return path


@pytest.fixture(scope="module")
def reference(cluster, sweep_file, tmp_path_factory):
    """The sweep's rows with nothing going wrong."""
    out = tmp_path_factory.mktemp("reference") / "out"
    assert hil_sweep.main([str(sweep_file), "--out", str(out), "--scheduler", cluster[0], "--quiet",
                           "--no-figures"]) == 0
    return rows(out)


def rows(out: Path) -> list[dict]:
    return pq.read_table(out / "results.parquet").to_pylist()


def parts(out: Path) -> int:
    return len(list((out / "parts").glob("part-*.parquet"))) if (out / "parts").is_dir() else 0


class Sweeping:
    """hil-sweep as its own process; its stderr read in a thread (a test waits for a line, or for parts)."""

    def __init__(self, *args: str):
        self.popen = subprocess.Popen([sys.executable, "-m", "mr_hil.cli.hil_sweep", *args], cwd=ROOT, env=ENV,
                                      stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                      start_new_session=True)
        self.err: list[str] = []
        self.out = ""
        self._readers = [threading.Thread(target=self._read_err, daemon=True),
                         threading.Thread(target=self._read_out, daemon=True)]
        for t in self._readers:
            t.start()

    def _read_err(self):
        for line in self.popen.stderr:
            self.err.append(line)

    def _read_out(self):
        self.out = self.popen.stdout.read()

    def wait_until(self, condition, what: str) -> None:
        """Until condition() holds; fails if the sweep ends first."""
        end = time.monotonic() + WAIT_S
        while not condition():
            assert self.popen.poll() is None, f"hil-sweep ended before {what}:\n{''.join(self.err)}"
            assert time.monotonic() < end, f"no {what} in {WAIT_S:g} s:\n{''.join(self.err)}"
            time.sleep(0.02)  # polling for an event, not waiting a fixed time for it

    def finish(self) -> tuple[int, str]:
        try:
            code = self.popen.wait(WAIT_S)
        finally:
            self.kill()
        for t in self._readers:
            t.join(10)
        return code, "".join(self.err)

    def kill(self):
        with_group(self.popen, signal.SIGKILL)


def with_group(popen, signum):
    try:
        os.killpg(popen.pid, signum)
    except ProcessLookupError:
        pass
    popen.wait(30)


def test_a_worker_killed_mid_sweep_costs_nothing(cluster, sweep_file, reference, tmp_path):
    address, client = cluster
    out = tmp_path / "out"
    total = len(load_sweep(sweep_file).scenarios)
    sweep = Sweeping(str(sweep_file), "--out", str(out), "--scheduler", address, "--chunk", "2", "--no-figures")
    try:
        sweep.wait_until(lambda: parts(out) >= 3, "three parts written")
        busy = []
        sweep.wait_until(lambda: busy.extend(w for w, keys in client.processing().items()
                                             if any("run_chunk" in str(k) for k in keys)) or busy,
                         "a worker running a chunk")
        pid = client.run(os.getpid, workers=busy[:1])[busy[0]]  # the worker process (scheduler_info has no pid)
        assert parts(out) < total // 2, "the sweep ended before the kill: make it longer"
        os.kill(pid, signal.SIGKILL)  # in the middle of a chunk
        code, err = sweep.finish()
    finally:
        sweep.kill()
    assert code == 0, err
    got = rows(out)
    assert [r["scenario_id"] for r in got] == [r["scenario_id"] for r in reference]  # each once, in grid order
    assert got == reference
    assert json.loads((out / "sweep.json").read_text())["complete"]
    client.wait_for_workers(2, timeout=WAIT_S)  # the nanny restarted it: the module's cluster is whole again


def test_a_lost_scheduler_ends_the_sweep_with_one_line_and_resume_completes_it(cluster, sweep_file, reference,
                                                                               tmp_path):
    """`dask scheduler` and `dask worker` as docs/guide/sweeps.md starts them (127.0.0.1 only); the scheduler
    killed while the sweep runs; --resume on another cluster finishes it."""
    scheduler = subprocess.Popen([DASK, "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard"],
                                 env=ENV, stderr=subprocess.PIPE, text=True, start_new_session=True)
    workers = None
    out = tmp_path / "out"
    try:
        address = None
        for line in scheduler.stderr:  # readiness: "Scheduler at:   tcp://127.0.0.1:PORT"
            if m := re.search(r"Scheduler at:\s+(tcp://127\.0\.0\.1:\d+)", line):
                address = m.group(1)
                break
        assert address, "dask scheduler said no address"
        threading.Thread(target=scheduler.stderr.read, daemon=True).start()  # drain it
        workers = subprocess.Popen([DASK, "worker", address, "--host", "127.0.0.1", "--nworkers", "2",
                                    "--nthreads", "1", "--no-dashboard"], env=ENV, stderr=subprocess.DEVNULL,
                                   start_new_session=True)
        from distributed import Client

        with Client(address) as watcher:
            watcher.wait_for_workers(2, timeout=WAIT_S)
        sweep = Sweeping(str(sweep_file), "--out", str(out), "--scheduler", address, "--chunk", "2", "--no-figures")
        try:
            sweep.wait_until(lambda: parts(out) >= 3, "three parts written")
            with_group(scheduler, signal.SIGKILL)
            started = time.monotonic()
            code, err = sweep.finish()
        finally:
            sweep.kill()
    finally:
        with_group(scheduler, signal.SIGKILL)
        if workers is not None:
            with_group(workers, signal.SIGKILL)
    assert code == 3, err
    assert time.monotonic() - started < 60, "the sweep took long to see its scheduler gone"
    errors = [line for line in err.splitlines() if "error" in line.lower() or "Traceback" in line]
    assert errors == [f"hil-sweep: error: the Dask scheduler at {address} went away: the finished rows are kept; "
                      "--resume finishes the sweep"], err
    kept = rows(out)
    assert 0 < len(kept) < len(reference)
    assert hil_sweep.main([str(sweep_file), "--out", str(out), "--resume", "--scheduler", cluster[0], "--quiet",
                           "--no-figures"]) == 0
    assert json.loads((out / "sweep.json").read_text())["from_earlier_runs"] == len(kept)
    assert rows(out) == reference  # none missing, none doubled


def test_ctrl_c_after_the_last_row_is_a_completed_sweep(sweep_file, tmp_path):
    """The whole command with its own local cluster: a SIGINT once every row is in (while it closes
    the cluster and writes the summary and figures) exits 0 and says nothing of --resume."""
    out = tmp_path / "out"
    total = len(load_sweep(sweep_file).scenarios)
    sweep = Sweeping(str(sweep_file), "--out", str(out), "--workers", "2", "--chunk", "32")
    try:
        sweep.wait_until(lambda: any(line.startswith(f"{total}/{total} scenarios") for line in sweep.err),
                         "the last row")
        sweep.popen.send_signal(signal.SIGINT)
        code, err = sweep.finish()
    finally:
        sweep.kill()
    assert code == 0, err
    assert "--resume" not in err and "Traceback" not in err, err
    assert len(rows(out)) == total and json.loads((out / "sweep.json").read_text())["complete"]
    assert f"{total}/{total} scenarios" in sweep.out
