"""The FMU in a master that is not Python (tests/fmi/native_host.c, compiled here), as Simulink or
OMSimulator load it: the FMU's binary embeds no interpreter, so the master's process must have
Python's symbols loaded globally (LD_PRELOAD of libpython), and PYTHONHOME/PYTHONPATH name the
interpreter and the packages (numpy, numba, scipy). With those, the FMU starts Python itself,
imports numpy (pythonfmu issue 152), runs two instances interleaved and a third after freeing
one (issue 213); without the preload it cannot even be loaded.

Known, not fixed here: at the master's exit, after all FMI calls, the process aborts in scipy's
libgfortran finalizer (free(): corrupted unsorted chunks; numba imports scipy when it is
installed). An FMU of pythonfmu's that imports scipy does the same; one that imports only numpy
exits cleanly; the same imports in a plain embedded Python exit cleanly."""

import os
import re
import shutil
import signal
import subprocess
import sys
import sysconfig
from pathlib import Path

import numpy as np
import pytest

from mr_hil import jit
from fmpy import extract, read_model_description

from mr_hil.plant.params import load_parameters
from mr_hil.plant.roads import make_road
from mr_hil.plant.simulate import simulate_voltages

HERE = Path(__file__).resolve().parent
LIBPYTHON = Path(sysconfig.get_config_var("LIBDIR") or "") / (sysconfig.get_config_var("INSTSONAME") or "")
STEPS = 800  # the bump is under the front wheels from 0.36 s

pytestmark = pytest.mark.skipif(not (shutil.which("cc") and sys.platform == "linux" and LIBPYTHON.is_file()),
                                reason="needs a C compiler, Linux and a shared libpython")


@pytest.fixture(scope="module")
def host(tmp_path_factory):
    """The compiled master and its arguments for an FMU exported here."""
    from mr_hil.fmi.export import export_fmu

    tmp = tmp_path_factory.mktemp("native")
    exe = tmp / "native_host"
    subprocess.run(["cc", "-O1", "-o", str(exe), str(HERE / "native_host.c"), "-ldl"], check=True)
    fmu = export_fmu(tmp / "car.fmu")
    md = read_model_description(str(fmu))
    vr = {v.name: str(v.valueReference) for v in md.modelVariables}
    folder = extract(str(fmu), unzipdir=str(tmp / "car"))
    args = [str(exe), str(Path(folder) / "binaries" / "linux64" / "MrHilCar.so"),
            (Path(folder) / "resources").as_uri(), md.guid, vr["body.mass_kg"], vr["x5"],
            *(vr[f"DamperCmd_{c}.Voltage"] for c in ("FL", "FR", "RL", "RR")), str(STEPS)]
    return args


def _env(preload: bool) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "LD_PRELOAD")}
    env.update(PYTHONHOME=sys.base_prefix, PYTHONPATH=os.pathsep.join(p for p in sys.path if "site-packages" in p))
    if preload:
        env["LD_PRELOAD"] = str(LIBPYTHON)
    return env


def _volts() -> np.ndarray:
    """native_host.c's commands: per corner a square wave of 100 ms on 500 Hz ticks."""
    k = np.arange(STEPS)
    high = ((k // 2) % 50 < 25)[:, None]
    i = np.arange(4)
    return np.where(high, 0.2 + 0.4 * i, 1.8 - 0.3 * i)


@pytest.fixture(scope="module")
def hosted(host):
    return subprocess.run(host, capture_output=True, text=True, env=_env(preload=True), timeout=300)


def test_a_native_master_runs_instances_interleaved_and_again_after_a_free(hosted):
    done = hosted
    # 0, or the abort at exit (module text) once the last instance is freed and every value printed
    assert done.returncode in (0, -signal.SIGABRT), done.stderr[-3000:]
    assert done.stdout.splitlines()[-1].startswith(f"three {STEPS} ")
    got: dict = {}
    for line in done.stdout.splitlines():
        name, k, x5 = line.split()
        got.setdefault(name, []).append(float(x5))
    road = make_road("bump1", duration_s=1.0)
    for name, mass in (("one", 1100.0), ("two", 1500.0), ("three", 1300.0)):
        run = simulate_voltages(load_parameters(overrides={"body.mass_kg": mass}), road, _volts())
        assert np.max(np.abs(np.array(got[name]) - run.q[1:, 0, 4])) <= 1e-9 * np.max(np.abs(run.q[:, 0, 4])), name
    assert got["one"] != got["two"]


@pytest.mark.xfail(jit.AOT is None, strict=True, reason="pythonfmu 0.7 with scipy loaded (numba's JIT imports it): "
                   "abort in libgfortran's finalizer at exit; with the kernels built ahead of time (make kernels) "
                   "nothing imports scipy and the master exits cleanly")
def test_the_native_master_exits_cleanly(hosted):
    assert hosted.returncode == 0, hosted.stderr[-500:]


def test_without_pythons_symbols_the_native_master_cannot_load_it(host):
    done = subprocess.run(host, capture_output=True, text=True, env=_env(preload=False), timeout=60)
    assert done.returncode == 7 and re.search(r"undefined symbol: _?Py", done.stderr), done.stderr
