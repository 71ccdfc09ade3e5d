"""rerun: one recording from both processes, read back with rerun's own reader; the 3D scene
follows the state; rerun's flags without rerun; a viewer nobody answers; servers on loopback."""

import argparse
import json
import os
import queue
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from rerun.chunk import RrdReader

from mr_hil.recording.rerun_log import CONTROLLER_LAYOUT, PLANT_LAYOUT, PLANT_OPTIONAL
from mr_hil.recording.scene import RIDE_HEIGHT_M, WHEEL_RADIUS_M, body_quaternion

ROOT = Path(__file__).resolve().parents[2]
ENV = dict(os.environ, CI="true", PYTHONUNBUFFERED="1")  # CI=true: rerun sends no analytics


def free_port(kind=socket.SOCK_DGRAM) -> int:
    """A port nobody uses now (UDP for a bench, TCP for a viewer nobody answers on)."""
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Proc:
    """A process in its own group, its output read line by line; always ended at the end."""

    def __init__(self, *args, env=ENV):
        self.p = subprocess.Popen([sys.executable, "-m", *map(str, args)], stdout=subprocess.PIPE,
                                  stderr=subprocess.STDOUT, text=True, env=env, start_new_session=True)
        self.lines: list[str] = []
        self._q: queue.Queue = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self):
        for line in self.p.stdout:
            self._q.put(line)
        self._q.put(None)

    def wait_for(self, text: str, timeout: float = 60) -> str:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            try:
                line = self._q.get(timeout=0.1)
            except queue.Empty:
                continue
            if line is None:
                break
            self.lines.append(line)
            if text in line:
                return line
        raise AssertionError(f"no {text!r} in:\n{''.join(self.lines)}")

    def finish(self, timeout: float = 90) -> str:
        self.p.wait(timeout)
        while (line := self._q.get(timeout=10)) is not None:
            self.lines.append(line)
        return "".join(self.lines)

    def end(self):
        if self.p.poll() is None:
            os.killpg(self.p.pid, signal.SIGKILL)
            self.p.wait()


@pytest.fixture
def procs():
    started: list[Proc] = []
    yield lambda *args, **kw: started.append(Proc(*args, **kw)) or started[-1]
    for p in started:
        p.end()


def sim_rows(path):
    reader = RrdReader(str(path))
    rows = Counter()
    for chunk in reader.stream():
        if "sim_time" in chunk.timeline_names:
            rows[chunk.entity_path] += chunk.num_rows
    return reader.recordings(), rows


def timed(rrd, entity: str, suffix: str):
    """All temporal values of one component of an entity: sim times [s] and values, in time order."""
    out = []
    for chunk in RrdReader(str(rrd)).stream():
        if chunk.is_static or chunk.entity_path != entity:
            continue
        batch = chunk.to_record_batch()
        name = next(n for n in batch.schema.names if n.endswith(suffix))
        t = batch.column(batch.schema.names.index("sim_time")).to_numpy().astype("int64")
        out += list(zip(t, batch.column(batch.schema.names.index(name)).to_pylist()))
    out.sort(key=lambda x: x[0])
    return np.array([t for t, _ in out]) * 1e-9, [v for _, v in out]


def column(rrd, entity: str, suffix: str) -> list:
    """All temporal values of one component of an entity, in time order."""
    return timed(rrd, entity, suffix)[1]


def test_both_processes_record_one_run(tmp_path, procs):
    port = free_port()
    ctrl = procs("mr_hil.cli.controller", "--bus", "virtual", "--port", port, "--law", "fuzzy", "--once", "--out", tmp_path,
                 "--save", tmp_path / "controller.rrd")
    plant = procs("mr_hil.cli.plant_emulator", "--road", "bump1", "--bus", "virtual", "--port", port, "--lockstep",
                  "--out", tmp_path, "--save", tmp_path / "plant.rrd", "--duration", 2)
    p_out, c_out = plant.finish(), ctrl.finish()
    assert plant.p.returncode == 0 and ctrl.p.returncode == 0, p_out + c_out
    p_recs, p_rows = sim_rows(tmp_path / "plant.rrd")
    c_recs, c_rows = sim_rows(tmp_path / "controller.rrd")
    assert len(p_recs) == len(c_recs) == 1
    assert (p_recs[0].application_id, p_recs[0].recording_id) == (c_recs[0].application_id, c_recs[0].recording_id)
    summary = json.loads((tmp_path / "summary.json").read_text())
    stats = json.loads((tmp_path / "controller_stats.json").read_text())
    assert summary["rerun_recording_id"] == p_recs[0].recording_id == stats["rerun_recording_ids"][0]
    # every entity of both processes, with one sample per plant step / per controller tick
    for path in PLANT_LAYOUT:
        if not path.startswith("/_") and path not in PLANT_OPTIONAL:
            assert p_rows[path] == 2001, path  # 2 s at 1 kHz, t = 0 included
    for c in ("FL", "FR", "RL", "RR"):  # the 3D scene at 100 Hz (and at fail-safe changes)
        assert 201 <= p_rows["/world/car/wheels"] == p_rows[f"/world/car/damper_{c}"] == p_rows["/world/car"] < 240
    for path in CONTROLLER_LAYOUT:
        assert c_rows[path] == 1000, path  # 2 s of lockstep ticks at 500 Hz
    assert p_rows["/summary/plant"] and c_rows["/summary/controller"]
    # each sample at its own time: the recording is the run (a window of the running plant once
    # restarted its clock at 0, every 100 ms of the run drawn over the first 100 ms)
    run = np.genfromtxt(tmp_path / "timeseries.csv", delimiter=",", names=True)
    t, heave = timed(tmp_path / "plant.rrd", "/body/heave", "scalars")
    assert np.allclose(t, run["t_s"], rtol=0, atol=1e-9)
    assert np.array_equal(np.array([v[0] for v in heave]), run["x5"])
    t, loop = timed(tmp_path / "controller.rrd", "/controller/loop", "scalars")
    assert t[0] < 0.01 and 1.99 < t[-1] <= 2.0 and np.all(np.diff(t) > 0)
    assert np.isnan([v[:2] for v in loop]).all()  # lockstep: no period or wake-up lateness (the viewer shows the pace)
    merged = tmp_path / "merged.rrd"
    done = subprocess.run([os.path.join(os.path.dirname(sys.executable), "rerun"), "rrd", "merge",
                           tmp_path / "plant.rrd", tmp_path / "controller.rrd", "-o", merged],
                          capture_output=True, text=True, env=ENV)
    assert done.returncode == 0, done.stderr
    m_recs, m_rows = sim_rows(merged)
    assert len(m_recs) == 1 and m_rows["/body/heave"] == 2001 and m_rows["/controller/loop"] == 1000
    assert RrdReader(str(merged)).blueprints()  # the default blueprint travels with the recording


@pytest.mark.parametrize("scale", [1.0, 4.0])
def test_offline_run_records_and_the_3d_car_follows_the_state(tmp_path, scale):
    from mr_hil.cli.plant_emulator import main

    rrd = tmp_path / "offline.rrd"
    assert main(["--road", "bump2", "--damper", "mr", "--duration", "1.5", "--out", str(tmp_path), "--quiet",
                 "--save", str(rrd), "--recording-id", "my-run", "--vertical-scale", str(scale)]) == 0
    recs, rows = sim_rows(rrd)
    assert recs[0].recording_id == "my-run" and rows["/body/heave"] == 1501
    heave = np.array([v[0] for v in column(rrd, "/body/heave", "scalars")])[::10]  # the 3D scene is at 100 Hz
    body_z = np.array([v[0][2] for v in column(rrd, "/world/car/body", "translation")])
    car_x = np.array([v[0][0] for v in column(rrd, "/world/car", "translation")])
    np.testing.assert_allclose(body_z, WHEEL_RADIUS_M + RIDE_HEIGHT_M + scale * heave, atol=1e-5)  # float32
    t = np.arange(0, 1501, 10) * 1e-3
    np.testing.assert_allclose(car_x, 10 / 3.6 * t - 1.2, atol=1e-4)  # the front axle at road distance V t
    assert np.ptp(heave) > 0.01  # the bump moved the car


def test_body_quaternion_signs():
    def rotate(q, v):
        x, y, z, w = q
        u = np.array([x, y, z])
        return v + 2 * np.cross(u, np.cross(u, v) + w * v)

    front, right = np.array([1.2, 0, 0]), np.array([0, -1.0, 0])
    assert rotate(body_quaternion([0.05], [0.0])[0], front)[2] > 0  # + pitch lifts the front
    assert rotate(body_quaternion([0.0], [0.05])[0], right)[2] > 0  # + roll lifts the right side
    np.testing.assert_allclose(np.linalg.norm(body_quaternion([0.3], [-0.2])), 1.0)


def test_rerun_is_off_without_its_flags(tmp_path):
    from mr_hil.cli.plant_emulator import main

    assert main(["--road", "bump1", "--duration", "0.5", "--out", str(tmp_path), "--quiet"]) == 0
    assert "rerun_recording_id" not in json.loads((tmp_path / "summary.json").read_text())
    assert not list(tmp_path.glob("*.rrd"))
    assert os.environ.get("CI") == "true"  # conftest: rerun's analytics stay off in tests


def test_our_flags_are_rerun_script_flags():
    """The flags are defined without importing rerun; an upgrade of rerun that changes its own is caught."""
    import rerun as rr

    from mr_hil.cli.options import add_script_args

    def flags(parser):
        return {a.dest: (tuple(a.option_strings), type(a).__name__, a.nargs, a.const, a.default, a.type, a.choices,
                         a.required) for a in parser._actions if a.dest != "help"}

    ours, theirs = argparse.ArgumentParser(), argparse.ArgumentParser()
    add_script_args(ours)
    rr.script_add_args(theirs)
    assert flags(ours) == flags(theirs)


def test_building_the_parsers_does_not_import_rerun():
    code = ("import sys, mr_hil.cli.plant_emulator as p, mr_hil.cli.controller as c; p.build_parser(); c.build_parser(); "
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ('rerun', 'rerun_bindings')))")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=ENV, timeout=60)
    assert done.returncode == 0 and done.stdout.strip() == "[]", done.stdout + done.stderr


@pytest.mark.parametrize("argv, message", [
    (["--stdout", "--save", "x.rrd"], "--stdout"),
    (["--serve", "--connect"], "pick one"),
    (["--url", "http://127.0.0.1:9876"], "rerun URL"),
    (["--vertical-scale", "0"], "between"),
])
def test_rerun_flags_that_would_be_dropped_are_refused(argv, message, capsys):
    from mr_hil.cli.plant_emulator import main

    with pytest.raises(SystemExit) as exc:
        main(["--road", "bump1", *argv])
    assert exc.value.code == 2 and message in capsys.readouterr().err


def test_a_viewer_nobody_answers_neither_hangs_the_run_nor_costs_its_files(tmp_path, procs):
    """Both processes stream to a loopback port nobody listens on: they run, write their files first,
    exit promptly after them with one warning each."""
    port, url = free_port(), f"rerun+http://127.0.0.1:{free_port(socket.SOCK_STREAM)}/proxy"
    ctrl = procs("mr_hil.cli.controller", "--bus", "virtual", "--port", port, "--law", "fuzzy", "--once", "--out", tmp_path,
                 "--connect", "--url", url)
    plant = procs("mr_hil.cli.plant_emulator", "--road", "bump1", "--bus", "virtual", "--port", port, "--lockstep",
                  "--out", tmp_path, "--url", url, "--duration", 1)
    p_out = plant.finish(timeout=120)
    p_exit = time.time()
    c_out = ctrl.finish(timeout=60)
    c_exit = time.time()
    assert plant.p.returncode == 0 and ctrl.p.returncode == 0, p_out + c_out
    for out in (p_out, c_out):
        warnings = [line for line in out.splitlines() if line.startswith("rerun:")]
        assert len(warnings) == 1, out
    # outputs first, then a bounded wait for the recorder (CLOSE_S + TERM_S), then the exit
    assert p_exit - (tmp_path / "summary.json").stat().st_mtime < 5
    assert c_exit - (tmp_path / "controller_stats.json").stat().st_mtime < 5
    assert (tmp_path / "timeseries.csv").stat().st_size > 0


def test_sigterm_ends_a_recorded_run_within_a_second_with_its_files(tmp_path, procs):
    port, url = free_port(), f"rerun+http://127.0.0.1:{free_port(socket.SOCK_STREAM)}/proxy"
    ctrl = procs("mr_hil.cli.controller", "--bus", "virtual", "--port", port, "--law", "fuzzy", "--once", "--out", tmp_path,
                 "--save", tmp_path / "c.rrd", "--url", url)
    plant = procs("mr_hil.cli.plant_emulator", "--road", "bump1", "--bus", "virtual", "--port", port, "--out", tmp_path,
                  "--save", tmp_path / "p.rrd", "--url", url)
    plant.wait_for("running")
    ctrl.wait_for("plant running")
    time.sleep(0.5)
    for proc in (plant, ctrl):
        t0 = time.monotonic()
        proc.p.send_signal(signal.SIGTERM)
        proc.p.wait(30)
        took = time.monotonic() - t0
        out = proc.finish(timeout=30)  # (the output ends when a recorder left to finish its file ends too)
        # 0, or 3 when the controller (--once) saw the plant's end first and its run had been degraded
        assert proc.p.returncode in ((0,) if proc is plant else (0, 3)), out
        assert took < 1.5, f"{took:.2f} s:\n{out}"  # by design <= 0.6 s after the files; 1.5 for a busy machine
    assert {"summary.json", "timeseries.csv", "controller_stats.json"} <= {p.name for p in tmp_path.iterdir()}
    for rrd in ("p.rrd", "c.rrd"):  # finished, if in the background, within LAST_S
        assert sim_rows(tmp_path / rrd)[1]["/summary/" + ("plant" if rrd == "p.rrd" else "controller")], rrd


def _listeners(ports) -> list[tuple[str, int]]:
    """(address, port) of the TCP sockets listening on these ports, from /proc/net/tcp and tcp6."""
    found = []
    for name in ("tcp", "tcp6"):
        path = Path("/proc/net") / name
        if not path.exists():
            continue
        for line in path.read_text().splitlines()[1:]:
            local, state = line.split()[1], line.split()[3]
            addr, port = local.rsplit(":", 1)
            if state == "0A" and int(port, 16) in ports:  # 0A: LISTEN
                found.append((addr, int(port, 16)))
    return found


@pytest.mark.skipif(not Path("/proc/net/tcp").exists(), reason="reads the listening sockets from Linux's /proc")
def test_serve_listens_on_loopback_only_and_sends_no_usage_data(tmp_path, procs):
    """--serve: rerun's web viewer and gRPC server on 127.0.0.1, run so that rerun records no usage data
    (with CI unset and an empty HOME, where rerun would keep its analytics), closed on Ctrl-C."""
    grpc_port, web_port = free_port(socket.SOCK_STREAM), free_port(socket.SOCK_STREAM)
    env = {k: v for k, v in ENV.items() if k not in ("CI", "XDG_CONFIG_HOME", "XDG_DATA_HOME")}
    env["HOME"] = str(tmp_path)
    plant = procs("mr_hil.cli.plant_emulator", "--road", "bump1", "--duration", "0.5", "--out", tmp_path / "out",
                  "--serve", "--serve-port", grpc_port, "--web-viewer-port", web_port, env=env)
    line = plant.wait_for("web viewer at")
    assert f"http://127.0.0.1:{web_port}/" in line
    plant.wait_for("Ctrl-C to stop")  # the run is over; the server stays until Ctrl-C
    listening = _listeners({grpc_port, web_port})
    assert sorted(p for _, p in listening) == sorted([grpc_port, web_port])
    assert all(addr == "0100007F" for addr, _ in listening), listening  # 127.0.0.1, nothing on any other address
    os.killpg(plant.p.pid, signal.SIGINT)
    assert plant.finish(timeout=30) and plant.p.returncode == 0
    assert not _listeners({grpc_port, web_port})
    assert (tmp_path / "out" / "summary.json").exists()
    assert not list(tmp_path.glob(".local/share/rerun/analytics/*")), "rerun recorded usage data"


def test_make_demo_runs_rerun_without_usage_data():
    done = subprocess.run(["make", "-n", "demo"], cwd=ROOT, capture_output=True, text=True)
    merge = [line for line in done.stdout.splitlines() if "rrd merge" in line]
    assert merge and all("CI=true" in line for line in merge), done.stdout


def test_a_long_running_ecu_records_each_plant_run_without_stopping_its_loop(tmp_path, procs):
    """Two plant runs in a row against one controller: one recording per run, the first closed
    without waiting in the loop (it finishes on its own), both complete."""
    port = free_port()
    ctrl = procs("mr_hil.cli.controller", "--bus", "virtual", "--port", port, "--law", "fuzzy", "--out", tmp_path,
                 "--save", tmp_path / "c.rrd")
    ctrl.wait_for("waiting for the plant")
    for run in (1, 2):
        plant = procs("mr_hil.cli.plant_emulator", "--road", "bump1", "--bus", "virtual", "--port", port, "--lockstep",
                      "--out", tmp_path / f"p{run}", "--duration", 0.5, "--quiet")
        assert plant.finish(timeout=120) is not None and plant.p.returncode == 0, "".join(plant.lines)
    ctrl.p.send_signal(signal.SIGTERM)
    out = ctrl.finish(timeout=60)
    assert ctrl.p.returncode == 0, out
    ids = json.loads((tmp_path / "controller_stats.json").read_text())["rerun_recording_ids"]
    assert len(set(ids)) == 2
    for rrd, rec_id in ((tmp_path / "c.rrd", ids[0]), (tmp_path / "c-run2.rrd", ids[1])):
        recs, rows = sim_rows(rrd)
        assert recs[0].recording_id == rec_id and rows["/controller/loop"] == 250, (rrd, rows)
