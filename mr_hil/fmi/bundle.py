"""The FMU's own copy of the project's code, and how an FMU finds it; also the FMU's entry module.

An exported FMU carries in resources/ the mr_hil packages the car needs (jit, settings, dbc,
plant, fmi: sources and data files) and manifest.json (the variable table, each bundled file's
SHA-256). It needs from the Python that runs it only numpy, numba and scipy.

This file is copied into the FMU as its entry module, resources/mr_hil_car_<digest>.py (the
exporter appends the line that names the slave class): a name
of its own per content, because pythonfmu imports the entry by name and a second FMU of the same
name in one process would get the first one's module (pythonfmu issue 228). Loaded there, it
- uses the mr_hil already imported in the process when there is one (the project itself, or
  another of these FMUs), after checking that its files are the bundled ones (else it refuses,
  naming them: two versions of one package cannot share a process);
- else installs the bundle once into the user's cache (MR_HIL_CACHE_DIR, else
  $XDG_CACHE_HOME/mr-suspension-hil, else ~/.cache/mr-suspension-hil: mr_hil.jit's folder) under
  its digest and imports it from there: the importer extracts an FMU into a new temporary
  folder each time, numba's cache is keyed by the source's path, so importing the extracted copy
  would compile the kernels again (tens of seconds) on every load, and a module imported late
  from a folder the importer has deleted would not be found.
Only the standard library here: this runs before mr_hil can be imported.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import sys
from pathlib import Path

MODEL_NAME = "MrHilCar"  # modelIdentifier: the binaries' name in the FMU
MANIFEST = "manifest.json"
PACKAGES = ("jit", "settings", "dbc", "plant", "fmi")  # what the car imports (a test runs it without the rest)


class BundleError(RuntimeError):
    """The FMU's code cannot be used in this process (the message says why and what to do)."""


def bundled_files(root: Path, also=()) -> list[str]:
    """The files of the bundle under root (the folder holding mr_hil/), relative, sorted; `also`:
    more files by their path in mr_hil (the kernel modules mr_hil.jit hashes for its cache key)."""
    names = [root / "mr_hil" / "__init__.py", *(root / "mr_hil" / name for name in also)]
    for package in PACKAGES:
        names += [p for p in (root / "mr_hil" / package).rglob("*") if p.is_file() and "__pycache__" not in p.parts]
    return sorted({p.relative_to(root).as_posix() for p in names})


def digests(root: Path, files) -> dict[str, str]:
    return {f: hashlib.sha256((root / f).read_bytes()).hexdigest() for f in files}


def digest_of(files: dict[str, str]) -> str:
    """One digest of the bundle: its files' names and digests."""
    return hashlib.sha256(json.dumps(files, sort_keys=True).encode()).hexdigest()[:16]


def cache_root() -> Path:
    """mr_hil.jit.cache_root's folder (a test checks that both agree)."""
    base = os.environ.get("MR_HIL_CACHE_DIR")
    if base:
        return Path(base)
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "mr-suspension-hil"


def read_manifest(resources) -> dict:
    manifest = json.loads((Path(resources) / MANIFEST).read_text(encoding="utf-8"))
    from mr_hil.fmi.variables import Variable  # lazy: mr_hil is importable only once install() ran

    manifest["table"] = [Variable.from_json(v) for v in manifest["table"]]
    return manifest


def _check_loaded(files: dict[str, str]) -> None:
    root = Path(sys.modules["mr_hil"].__file__).resolve().parent.parent
    differ = [f for f, d in files.items() if not (root / f).is_file() or digests(root, [f])[f] != d]
    if differ:
        raise BundleError(f"this FMU's mr_hil differs from the mr_hil already loaded in this process (from {root}) "
                          f"in {', '.join(differ[:5])}{' ...' if len(differ) > 5 else ''}: load the FMU in a "
                          "process of its own (another Python, or FMPy's use_remoting=True on Windows)")


def leave_host_path(resources) -> None:
    """Take the FMU's extracted resources off the host's sys.path, where pythonfmu put them (at every
    instantiation) to import the entry module: they hold a partial mr_hil, which would shadow the
    host's own for every later import and for the processes it spawns, which inherit sys.path (a
    Dask worker would import this copy and fail)."""
    here = Path(resources).resolve()  # (not the exporter's staging folder, which its builder removes itself)
    if here.name == "resources" and here != Path(sys.modules["mr_hil"].__file__).resolve().parent.parent:
        sys.path[:] = [p for p in sys.path if not p or Path(p).resolve() != here]


def install(resources: Path) -> Path:
    """Make the FMU's mr_hil importable (see the module's text); the folder it comes from."""
    manifest = json.loads((resources / MANIFEST).read_text(encoding="utf-8"))
    files = manifest["files"]
    if "mr_hil" in sys.modules:
        _check_loaded(files)
        return Path(sys.modules["mr_hil"].__file__).resolve().parent.parent
    target = cache_root() / "fmu-sources" / digest_of(files)
    try:
        if not (target / "mr_hil").is_dir():
            staging = target.with_name(f"{target.name}.{os.getpid()}.tmp")
            shutil.rmtree(staging, ignore_errors=True)
            shutil.copytree(resources / "mr_hil", staging / "mr_hil")
            try:
                staging.rename(target)
            except OSError:  # another process installed it first: same content
                shutil.rmtree(staging, ignore_errors=True)
    except OSError:  # no writable cache: the extracted copy (the kernels compile on every load)
        target = resources
    sys.path.insert(0, str(target))
    return target


# Loaded as the FMU's entry module (the exporter appends the slave class). pythonfmu executes the
# file again in the module's namespace at every instantiation, and a module of this name (this
# content) already imported came from an extraction the importer may have deleted since: once.
if __name__.startswith("mr_hil_car_"):
    # pythonfmu 0.7's loader (findClass) also gives back, at every instantiation, a reference to this
    # module's namespace that it never took (Py_DECREF of PyModule_GetDict's borrowed dict): after a
    # few instances the namespace would be freed, and the next load fail or crash (issue 228's
    # "free(): corrupted"). Every execution of this file takes that one reference here.
    globals().setdefault("_LOADER_REFS", []).append(globals())
    if not globals().get("_INSTALLED"):
        _INSTALLED = install(Path(__file__).resolve().parent)
