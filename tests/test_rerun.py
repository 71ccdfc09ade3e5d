"""rerun: one recording from both processes, read back with rerun's own reader."""

import json
import os
import subprocess
import sys
from collections import Counter

import numpy as np
from rerun.chunk import RrdReader

from recording.rerun_log import CONTROLLER_LAYOUT, PLANT_LAYOUT, RIDE_HEIGHT_M, WHEEL_RADIUS_M, body_quaternion

PORT = 42000 + (os.getpid() % 1500) * 10 + 7
ENV = dict(os.environ, CI="true", PYTHONUNBUFFERED="1")  # CI=true: rerun sends no analytics


def run(*args, timeout=90):
    return subprocess.Popen([sys.executable, "-m", *map(str, args)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, env=ENV)


def sim_rows(path):
    reader = RrdReader(str(path))
    rows = Counter()
    for chunk in reader.stream():
        if "sim_time" in chunk.timeline_names:
            rows[chunk.entity_path] += chunk.num_rows
    return reader.recordings(), rows


def test_both_processes_record_one_run(tmp_path):
    ctrl = run("controller.cli", "--bus", "virtual", "--port", PORT, "--law", "fuzzy", "--once", "--out", tmp_path,
               "--save", tmp_path / "controller.rrd")
    plant = run("plant_emulator.cli", "--road", "bump1", "--bus", "virtual", "--port", PORT, "--lockstep",
                "--out", tmp_path, "--save", tmp_path / "plant.rrd", "--duration", 2)
    p_out, _ = plant.communicate(timeout=90)
    c_out, _ = ctrl.communicate(timeout=60)
    assert plant.returncode == 0 and ctrl.returncode == 0, p_out + c_out
    p_recs, p_rows = sim_rows(tmp_path / "plant.rrd")
    c_recs, c_rows = sim_rows(tmp_path / "controller.rrd")
    assert len(p_recs) == len(c_recs) == 1
    assert (p_recs[0].application_id, p_recs[0].recording_id) == (c_recs[0].application_id, c_recs[0].recording_id)
    summary = json.loads((tmp_path / "summary.json").read_text())
    stats = json.loads((tmp_path / "controller_stats.json").read_text())
    assert summary["rerun_recording_id"] == p_recs[0].recording_id == stats["rerun_recording_ids"][0]
    # every entity of both processes, with one sample per plant step / per controller tick
    for path in PLANT_LAYOUT:
        if not path.startswith("/_"):
            assert p_rows[path] == 2001, path  # 2 s at 1 kHz, t = 0 included
    for c in ("FL", "FR", "RL", "RR"):
        assert p_rows[f"/world/car/wheel_{c}"] == 2001
    for path in CONTROLLER_LAYOUT:
        assert c_rows[path] == 1000, path  # 2 s of lockstep ticks at 500 Hz
    merged = tmp_path / "merged.rrd"
    done = subprocess.run([sys.executable, "-m", "rerun", "rrd", "merge", tmp_path / "plant.rrd",
                           tmp_path / "controller.rrd", "-o", merged], capture_output=True, text=True, env=ENV)
    if done.returncode != 0:  # the CLI may not be runnable as a module; use the installed script
        done = subprocess.run([os.path.join(os.path.dirname(sys.executable), "rerun"), "rrd", "merge",
                               tmp_path / "plant.rrd", tmp_path / "controller.rrd", "-o", merged],
                              capture_output=True, text=True, env=ENV)
    assert done.returncode == 0, done.stderr
    m_recs, m_rows = sim_rows(merged)
    assert len(m_recs) == 1 and m_rows["/body/heave"] == 2001 and m_rows["/controller/loop"] == 1000
    assert RrdReader(str(merged)).blueprints()  # the default blueprint travels with the recording


def test_offline_run_records_and_the_3d_car_follows_the_state(tmp_path):
    from plant_emulator.cli import main

    rrd = tmp_path / "offline.rrd"
    assert main(["--road", "bump2", "--damper", "mr", "--duration", "1.5", "--out", str(tmp_path), "--quiet",
                 "--save", str(rrd), "--recording-id", "my-run"]) == 0
    recs, rows = sim_rows(rrd)
    assert recs[0].recording_id == "my-run" and rows["/body/heave"] == 1501
    heave, body_z = [], []
    for chunk in RrdReader(str(rrd)).stream():
        if chunk.is_static:
            continue
        batch = chunk.to_record_batch()
        names = batch.schema.names
        if chunk.entity_path == "/body/heave":
            heave += [v[0] for v in batch.column(names.index("Scalars:scalars")).to_pylist()]
        if chunk.entity_path == "/world/car/body":
            col = next(n for n in names if n.endswith("translation"))
            body_z += [v[0][2] for v in batch.column(names.index(col)).to_pylist()]
    np.testing.assert_allclose(np.array(body_z) - WHEEL_RADIUS_M - RIDE_HEIGHT_M, heave, atol=1e-6)  # float32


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
    from plant_emulator.cli import main

    assert main(["--road", "bump1", "--duration", "0.5", "--out", str(tmp_path), "--quiet"]) == 0
    assert "rerun_recording_id" not in json.loads((tmp_path / "summary.json").read_text())
    assert not list(tmp_path.glob("*.rrd"))
    assert os.environ.get("CI") == "true"  # conftest: rerun's analytics stay off in tests
