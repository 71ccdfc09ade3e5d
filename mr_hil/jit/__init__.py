"""The project's numba set-up: one decorator for every compiled kernel, and a cache that cannot go stale.

Every hot path (the plant step, the control laws, the closed loop, the Wk filter) is one plain
Python function compiled with numba by `@kernel`. With NUMBA_DISABLE_JIT=1 the same functions run
as Python: slow, but the same source, for debugging and coverage.

The cache. numba's own cache checks only the file a function is defined in, not the files of the
kernels it calls: an edit to the plant kernel would leave the closed loop's cached machine code
stale (numba issue 6845). Here the cache folder carries a hash of the source of every kernel
module (KERNEL_MODULES), of the modules whose constants kernels read (KEYED_MODULES: numba freezes
a global at compile time) and of the numba, numpy and Python versions, so any edit or upgrade
starts an empty cache and nothing stale can be loaded. The folder is
$MR_HIL_CACHE_DIR, else $XDG_CACHE_HOME/mr-suspension-hil, else ~/.cache/mr-suspension-hil.

Compiling is reported on stderr: one line when the first kernel starts compiling in a process
(which happens once per machine and source version) and, through `warm()`, the time it took.
"""

from __future__ import annotations

import hashlib
import os
import platform
import sys
import time
from pathlib import Path

import numba
import numpy
from numba.core import config as _numba_config
from numba.core import event as _numba_event

ROOT = Path(__file__).resolve().parent.parent  # the mr_hil package
# Every module that defines a @kernel, relative to the installed packages' root. A test checks
# that no other module uses the decorator, so the cache key covers all compiled code.
KERNEL_MODULES = (
    "plant/kernel.py",
    "plant/wk_kernel.py",
    "controller/law_kernel.py",
    "offline/loop_kernel.py",
)
# Modules that compile nothing but whose module-level constants kernels read (frozen into the
# machine code): the signal map's quantization table layout. A test checks that kernel modules
# import no other mr_hil module.
KEYED_MODULES = ("dbc/__init__.py",)
# No reference counting (_nrt=False): with it, every call from one kernel to another costs two
# atomic operations per array argument, about 50 ns a call here, most of a plant step. So a
# kernel allocates nothing; its scratch space comes from the caller (numba refuses to compile an
# allocation without it). Small kernels called in inner loops are marked inline="always" (numba
# inlines them in its own IR, so LLVM sees one function; called from Python they are ordinary
# compiled functions); inlining everything doubles speed in places but makes the first compile
# several times longer. fastmath stays off: results must not depend on what the compiler fuses.
OPTIONS = dict(cache=True, nogil=True, fastmath=False, error_model="numpy", _nrt=False)
_STATE = {"compiling_since": None, "depth": 0, "compiled_s": 0.0, "announced": False}


def _source_key() -> str:
    h = hashlib.sha256()
    for name in KERNEL_MODULES + KEYED_MODULES:
        h.update(name.encode())
        h.update((ROOT / name).read_bytes())
    h.update(f"{numba.__version__}|{numpy.__version__}|{sys.version}|{platform.machine()}".encode())
    return h.hexdigest()[:16]


def cache_root() -> Path:
    base = os.environ.get("MR_HIL_CACHE_DIR")
    if base:
        return Path(base)
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "mr-suspension-hil"


class _CompileWatcher(_numba_event.Listener):
    """numba's compile events: announce the first compilation, time the top-level ones."""

    def on_start(self, ev):
        pass

    def on_end(self, ev):
        pass

    def notify(self, ev):
        if ev.is_start:
            if _STATE["depth"] == 0:
                _STATE["compiling_since"] = time.perf_counter()
                if not _STATE["announced"]:
                    _STATE["announced"] = True
                    print(f"mr-suspension-hil: compiling the numerical kernels for this machine (once; cached in "
                          f"{CACHE_DIR}) ...", file=sys.stderr, flush=True)
            _STATE["depth"] += 1
        elif ev.is_end:
            _STATE["depth"] -= 1
            if _STATE["depth"] == 0 and _STATE["compiling_since"] is not None:
                _STATE["compiled_s"] += time.perf_counter() - _STATE["compiling_since"]
                _STATE["compiling_since"] = None


# Point numba's cache at the source-keyed folder before any kernel is decorated.
CACHE_DIR = cache_root() / f"numba-{_source_key()}"
_numba_config.CACHE_DIR = str(CACHE_DIR)
os.environ["NUMBA_CACHE_DIR"] = str(CACHE_DIR)  # child processes that import numba before this module
_numba_event.register("numba:compile", _CompileWatcher())
JIT_DISABLED = bool(_numba_config.DISABLE_JIT)


def kernel(fn=None, **overrides):
    """numba.njit with the project's options (cached, nogil, no fastmath, no reference counting)."""
    options = {**OPTIONS, **overrides}
    if fn is None:
        return lambda f: numba.njit(**options)(f)
    return numba.njit(**options)(fn)


def compile_seconds() -> float:
    """Seconds this process has spent compiling kernels (0 when everything came from the cache)."""
    return _STATE["compiled_s"]


def warm(calls, who: str = "mr-suspension-hil") -> float:
    """Run `calls()` (kernel calls on tiny inputs) so compiling or loading happens now, not in a loop.

    Reports on stderr how long compiling took when it happened. Returns the seconds spent.
    """
    before = compile_seconds()
    started = time.perf_counter()
    calls()
    spent = compile_seconds() - before
    if spent > 0:
        print(f"{who}: kernels compiled in {spent:.1f} s (later runs load them from the cache)", file=sys.stderr,
              flush=True)
    return time.perf_counter() - started
