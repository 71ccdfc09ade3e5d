"""Writing the car as an FMU: `plant-emulator --export-fmu car.fmu [--fmi 2|3]`.

The FMU is pythonfmu's (FMI 2.0) or pythonfmu3's (FMI 3.0) co-simulation wrapper around
mr_hil.fmi.slave2 / slave3, with the project's code bundled (mr_hil.fmi.bundle) and the variable
table (mr_hil.fmi.variables) in resources/manifest.json; the parameters' start values are the car,
road and settings given at export (the shipped Table 1 car and bump1 by default).
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

from mr_hil import __version__, jit

from . import bundle
from .variables import RoadSettings, dbc_units, parameter_values, variables

FMI_VERSIONS = (2, 3)
DESCRIPTION = ("7-DOF full car with four MR (LuGre) dampers, mr-suspension-hil {version}: inputs the damper "
               "voltages, outputs the DBC sensors and the states; the plant's fixed {dt:g} s RK3 step inside")
# The line after the bundle that names the slave class for each builder: pythonfmu takes the
# Fmi2Slave subclass in the module, pythonfmu3 reads the first `class X(... Fmi3Slave ...):` line.
SLAVE_LINES = {
    2: "from mr_hil.fmi.slave2 import CarSlave2  # noqa: E402,F401\n",
    3: "from pythonfmu3 import Fmi3Slave  # noqa: E402\n"
       "from mr_hil.fmi.slave3 import CarSlave3  # noqa: E402\n\n\n"
       "class MrHilCar(CarSlave3, Fmi3Slave):  # pythonfmu3 finds the slave class by this line\n"
       '    """The car: mr_hil.fmi.slave3.CarSlave3."""\n',
}


def manifest(fmi: int, values: dict, settings: RoadSettings, duration_s: float, root: Path, dbc=None) -> dict:
    """What resources/manifest.json holds: the FMI version, the variable table, the default
    experiment and the digest of every bundled file under root."""
    files = bundle.digests(root, bundle.bundled_files(root, jit.KERNEL_MODULES + jit.KEYED_MODULES))
    return {"fmi": fmi, "table": [v.to_json() for v in variables(values, settings, dbc_units(dbc))],
            "description": DESCRIPTION.format(version=__version__, dt=settings.dt_s),
            "experiment": {"start_time": 0.0, "stop_time": duration_s, "step_size": settings.dt_s}, "files": files}


def _stage(folder: Path, content: dict, fmi: int) -> Path:
    """The bundle, the manifest and the entry module in folder; the entry's path."""
    source = Path(bundle.__file__).resolve().parent.parent.parent  # the folder holding mr_hil/
    for rel in content["files"]:
        (folder / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(source / rel, folder / rel)
    text = json.dumps(content, indent=1, sort_keys=True)
    (folder / bundle.MANIFEST).write_text(text, encoding="utf-8")
    entry = folder / f"mr_hil_car_{bundle.digest_of({'manifest': text})}.py"
    entry.write_text(Path(bundle.__file__).read_text(encoding="utf-8") + "\n\n" + SLAVE_LINES[fmi], encoding="utf-8")
    return entry


def export_fmu(path, *, fmi: int = 2, params_path=None, overrides: dict | None = None, settings=RoadSettings(),
               duration_s: float = 5.0, dbc=None) -> Path:
    """Write the FMU to path. The car: the parameter file (default the shipped one) with the dotted
    overrides, checked (ParameterError); settings: the road and step; duration_s: the default
    experiment's stop time."""
    if fmi not in FMI_VERSIONS:
        raise ValueError(f"FMI version {fmi!r}; allowed: {', '.join(map(str, FMI_VERSIONS))}")
    path = Path(path)
    values = parameter_values(params_path, overrides)
    root = Path(bundle.__file__).resolve().parent.parent.parent
    content = manifest(fmi, values, settings, duration_s, root, dbc)
    with tempfile.TemporaryDirectory(prefix="mr_hil_fmu_") as tmp:
        entry = _stage(Path(tmp), content, fmi)
        project = [Path(tmp) / "mr_hil", Path(tmp) / bundle.MANIFEST]
        built = _build(fmi, entry, Path(tmp) / "out", project)
        path.parent.mkdir(parents=True, exist_ok=True)
        shutil.move(built, path)
    return path


def _build(fmi: int, entry: Path, dest: Path, project: list[Path]) -> Path:
    """The builder's command line in a process of its own: in this process a pythonfmu FMU that ran
    here (a controller FMU's law) may have left its own bundled copy of pythonfmu imported, which has
    no binaries to package (the FMU would be built without them); and the builder leaves its staging
    folder on sys.path and the entry module imported."""
    builder = "pythonfmu" if fmi == 2 else "pythonfmu3"
    done = subprocess.run([sys.executable, "-m", builder, "build", "-f", str(entry), "-d", str(dest), *map(str, project)],
                          capture_output=True, text=True, check=False)
    fmus = sorted(dest.glob("*.fmu"))
    if done.returncode != 0 or len(fmus) != 1:
        raise RuntimeError(f"{builder} build failed (exit {done.returncode}): {done.stderr.strip()[-500:]}")
    return fmus[0]
