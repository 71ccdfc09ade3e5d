"""Pictures of the rerun viewer, made from fresh lockstep runs (`python -m mr_hil.cli.screenshots`).

For each road: the controller and the plant run in lockstep on a free port of the host-local
bus, each saving its half of the recording; rerun merges them; `mr_hil/recording/tools/rrd-screenshot`
opens the result in rerun's web viewer in headless Chromium (loopback only) with the time
cursor at the given simulated time, and saves a PNG. `make screenshots` writes the guide's (docs/viewer/).
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

from .serve import rerun_cli

TOOL = Path(__file__).with_name("tools") / "rrd-screenshot"
# simulated time of each picture: the front wheels on the bump (1 m to 2 m ahead at 10 km/h)
SHOTS = {"bump1": 0.60, "bump2": 0.60}
ENV = dict(os.environ, CI="true")  # rerun honours CI: no usage data


class ScreenshotError(RuntimeError):
    pass


def chromium() -> str | None:
    return next(filter(None, map(shutil.which, ("chromium", "chromium-browser", "google-chrome-stable",
                                                "google-chrome"))), None)


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def record(road: str, out_dir: Path, duration_s: float | None = None, timeout_s: float = 300) -> Path:
    """A lockstep run of road with the fuzzy law, both halves merged: out_dir/ROAD.rrd."""
    out_dir.mkdir(parents=True, exist_ok=True)
    port = str(_free_udp_port())
    run = out_dir / f"{road}-run"
    common = ["--bus", "virtual", "--port", port, "--out", str(run), "--quiet"]
    extra = ["--duration", str(duration_s)] if duration_s else []
    ctrl = subprocess.Popen([sys.executable, "-m", "mr_hil.cli.controller", "--law", "fuzzy", "--once", *common,
                             "--save", str(run / "controller.rrd")], env=ENV)
    try:
        subprocess.run([sys.executable, "-m", "mr_hil.cli.plant_emulator", "--road", road, "--lockstep", *common, *extra,
                        "--save", str(run / "plant.rrd")], env=ENV, check=True, timeout=timeout_s)
        ctrl.wait(timeout_s)
    finally:
        if ctrl.poll() is None:
            ctrl.kill()
            ctrl.wait()
    if ctrl.returncode:
        raise ScreenshotError(f"controller exited {ctrl.returncode}")
    merged = out_dir / f"{road}.rrd"
    subprocess.run([rerun_cli(), "rrd", "merge", str(run / "plant.rrd"), str(run / "controller.rrd"), "-o",
                    str(merged)], env=ENV, check=True, capture_output=True, timeout=timeout_s)
    return merged


def screenshot(rrd: Path, png: Path, time_s: float, size: str = "1600x1000", wait_s: float = 300) -> str:
    """rrd-screenshot at sim time time_s; returns what the tool reported (views, 3D eye, warnings)."""
    if chromium() is None:
        raise ScreenshotError("no Chromium (Debian: apt-get install chromium libegl-mesa0 libgl1-mesa-dri "
                              "fonts-dejavu-core)")
    env = dict(ENV, RERUN=rerun_cli(), RRD_SHOT_TIME=f"{time_s:g}", RRD_SHOT_SIZE=size)
    done = subprocess.run([str(TOOL), str(rrd), str(png), f"{wait_s:g}"], env=env, capture_output=True, text=True,
                          timeout=wait_s + 120)
    if done.returncode != 0:
        raise ScreenshotError(f"rrd-screenshot exited {done.returncode}:\n{done.stderr}")
    return done.stderr
