"""examples/external_ecu.py, an ECU written from the contract alone, against the real plant."""

import ast
import json
import os
import subprocess
import sys
from pathlib import Path

from mr_hil.canbus.bus import free_port
from mr_hil.controller.config import load_calibration
from mr_hil.dbc.contract import Contract
from mr_hil.offline.closed_loop import run_law
from mr_hil.plant.roads import make_road

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "external_ecu.py"


def test_the_example_imports_nothing_from_this_project():
    tree = ast.parse(EXAMPLE.read_text())
    imported = {a.name.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    imported |= {n.module.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
    assert imported == {"argparse", "pathlib", "can", "cantools"}
    assert len(EXAMPLE.read_text().splitlines()) <= 80


def test_external_ecu_runs_the_plant_in_lockstep(tmp_path, params):
    port = str(free_port())
    env = dict(os.environ, CI="true", PYTHONUNBUFFERED="1")
    plant = subprocess.Popen([sys.executable, "-m", "mr_hil.cli.plant_emulator", "--road", "bump1", "--bus", "virtual",
                              "--port", port, "--lockstep", "--duration", "1", "--wait", "30", "--out", tmp_path],
                             stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    try:
        ecu = subprocess.run([sys.executable, str(EXAMPLE), "--port", port], capture_output=True, text=True,
                             timeout=120, env=env)
        p_out, _ = plant.communicate(timeout=60)
    finally:
        plant.kill()
        plant.wait()
    assert plant.returncode == 0, p_out
    assert ecu.returncode == 0 and "plant finished" in ecu.stdout, ecu.stdout + ecu.stderr
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["mode"] == "lockstep" and summary["duration_s"] == 1.0
    assert summary["bus_statistics"]["frames_rejected"] == {}  # every CRC and counter right
    assert summary["loop"]["unanswered_ticks"] == {"FL": 0, "FR": 0, "RL": 0, "RR": 0}
    # The same law built in, offline with the contract's quantization: the same car, bit for bit.
    offline, _ = run_law(params, make_road("bump1"), "skyhook-onoff", load_calibration(), contract=Contract(),
                         duration_s=1.0)
    assert summary["states_sha256"] == offline.fingerprint()
