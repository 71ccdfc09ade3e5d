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

Ahead of time. `python -m mr_hil.cli.kernels --build` compiles the same functions with numba.pycc
into one extension module in that folder (jit/aot.py, docs/guide/startup.md), for this CPU (the
JIT's instructions) under this CPU's key (cpu_key). When it is there (and NUMBA_DISABLE_JIT and
MR_HIL_AOT=0 are not set), `@kernel` returns its functions and numba is never imported: a process
starts 0.8 s sooner. An edit or an upgrade changes the folder, another CPU the file name, so a
stale module or one for other instructions is never found and the JIT takes over. An exported
kernel's argument types are the annotations of its parameters (F1, Int, ... below); the module
checks them on every call (numba's own unboxing checks no more than an element's size).

Compiling is reported on stderr: one line when the first kernel starts compiling in a process
(which happens once per machine and source version) and, through `warm()`, the time it took.
"""

from __future__ import annotations

import hashlib
import importlib.machinery
import importlib.util
import os
import platform
import re
import sys
import time
from pathlib import Path

import numpy

ROOT = Path(__file__).resolve().parent.parent  # the mr_hil package
# Every module that defines a @kernel, relative to the installed packages' root. A test checks
# that no other module uses the decorator, so the cache key covers all compiled code.
KERNEL_MODULES = (
    "plant/kernel.py",
    "plant/wk_kernel.py",
    "plant/metrics_kernel.py",
    "controller/law_kernel.py",
    "offline/loop_kernel.py",
)
# Modules that compile nothing but whose module-level constants kernels read (frozen into the
# machine code): the signal map's quantization table layout; and the set-up that compiles (the
# options below, the ahead-of-time build's flags). A test checks that kernel modules import no
# other mr_hil module.
KEYED_MODULES = ("dbc/__init__.py", "jit/__init__.py", "jit/aot.py")
# No reference counting (_nrt=False): with it, every call from one kernel to another costs two
# atomic operations per array argument, about 50 ns a call here, most of a plant step. So a
# kernel allocates nothing; its scratch space comes from the caller (numba refuses to compile an
# allocation without it). Small kernels called in inner loops are marked inline="always" (numba
# inlines them in its own IR, so LLVM sees one function; called from Python they are ordinary
# compiled functions); inlining everything doubles speed in places but makes the first compile
# several times longer. fastmath stays off: results must not depend on what the compiler fuses.
OPTIONS = dict(cache=True, nogil=True, fastmath=False, error_model="numpy", _nrt=False)
# Argument types of a kernel, written as the annotations of its parameters (`def f(S: F1, k: Int) -> Int`;
# strings under `from __future__ import annotations`, read only by the ahead-of-time build and its
# argument check): numba type expressions. Arrays are C-contiguous (strided ones would cost a
# quarter of the closed loop's speed; the check refuses them, naming the argument).
Float, Int, Bool = "f8", "i8", "b1"
F1, F2, F3 = "f8[::1]", "f8[:, ::1]", "f8[:, :, ::1]"
I1, I2 = "i8[::1]", "i8[:, ::1]"
TYPES = {"Float": Float, "Int": Int, "Bool": Bool, "F1": F1, "F2": F2, "F3": F3, "I1": I1, "I2": I2, "None": "none"}
# Lanes of a block in the batch kernels (plant.kernel, controller.law_kernel, offline.loop_kernel):
# scenarios side by side, structure of arrays, each lane loop one or two vector instructions wide.
LANES = 8
AOT_NAME = "mr_hil_aot"  # the extension module's name (its file: mr_hil_aot.<cpu key>.cpython-311-....so)
_STATE = {"compiling_since": None, "depth": 0, "compiled_s": 0.0, "announced": False}
KERNELS: list = []  # (function, options) of every @kernel, in definition order (the build's list)


def _numba_version() -> str:
    """numba's version without importing numba (0.3 s): from its versioneer file."""
    spec = importlib.util.find_spec("numba")
    try:
        text = (Path(spec.origin).parent / "_version.py").read_text(encoding="utf-8")
        return re.search(r'"version": "([^"]+)"', text).group(1)
    except (AttributeError, OSError, TypeError):  # no such file, or another layout: ask numba itself
        import numba  # lazy: only where numba's version file is not where it is expected

        return numba.__version__


numba_version = _numba_version  # for the sweep's code version: the version without importing numba


def _source_key() -> str:
    h = hashlib.sha256()
    for name in KERNEL_MODULES + KEYED_MODULES:
        h.update(name.encode())
        h.update((ROOT / name).read_bytes())
    h.update(f"{_numba_version()}|{numpy.__version__}|{sys.version}|{platform.machine()}".encode())
    return h.hexdigest()[:16]


def cache_root() -> Path:
    base = os.environ.get("MR_HIL_CACHE_DIR")
    if base:
        return Path(base)
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "mr-suspension-hil"


def _env_flag(name: str, default: str) -> bool:
    return os.environ.get(name, default).strip() not in ("", "0")


# The CPU facts that decide which instructions compiled code may use (Linux: the first processor of
# /proc/cpuinfo; its clock, microcode and other lines are left out).
CPU_FIELDS = ("vendor_id", "cpu family", "model", "model name", "stepping", "flags", "Features", "CPU implementer",
              "CPU architecture", "CPU variant", "CPU part", "isa")


def cpu_key(cpuinfo: str | None = None) -> str:
    """A key of this CPU's model and instruction-set features, "generic" where they cannot be read.

    The ahead-of-time module is built for the CPU it is built on (its vector instructions: AVX2 or
    AVX-512 where there are) and carries this key in its file name, so it is only ever loaded on a
    CPU with the same model and features; elsewhere the JIT serves (or a build for that CPU)."""
    if cpuinfo is None:
        try:
            with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as fh:
                lines = []
                for line in fh:  # the first processor only: a many-core machine's file is long
                    if not line.strip() and lines:
                        break
                    lines.append(line)
            cpuinfo = "".join(lines)
        except OSError:
            return "generic"
    facts = sorted(line.split(":", 1)[0].strip() + ":" + " ".join(sorted(line.split(":", 1)[1].split()))
                   for line in cpuinfo.split("\n\n")[0].splitlines()
                   if ":" in line and line.split(":", 1)[0].strip() in CPU_FIELDS)
    if not facts:
        return "generic"
    return "cpu-" + hashlib.sha256("\n".join(facts).encode()).hexdigest()[:12]


def aot_path(cache_dir: Path, cpu: str) -> Path:
    """Where the ahead-of-time module of a source version (its cache folder) and a CPU key lies."""
    return cache_dir / f"{AOT_NAME}.{cpu}{importlib.machinery.EXTENSION_SUFFIXES[0]}"


CACHE_DIR = cache_root() / f"numba-{_source_key()}"
CPU_KEY = cpu_key()
AOT_PATH = aot_path(CACHE_DIR, CPU_KEY)
JIT_DISABLED = _env_flag("NUMBA_DISABLE_JIT", "0")


def _load_aot():
    """The ahead-of-time module of this source, or None (not built, disabled, or unloadable)."""
    if JIT_DISABLED or not _env_flag("MR_HIL_AOT", "1") or not AOT_PATH.is_file():
        return None
    spec = importlib.util.spec_from_file_location(AOT_NAME, AOT_PATH)
    module = importlib.util.module_from_spec(spec)
    try:
        spec.loader.exec_module(module)
    except ImportError as exc:  # built against another numpy ABI, or damaged: the JIT serves
        print(f"mr-suspension-hil: ignoring {AOT_PATH} ({exc}); the JIT compiles instead", file=sys.stderr)
        return None
    return module


os.environ["NUMBA_CACHE_DIR"] = str(CACHE_DIR)  # child processes that import numba before this module
AOT = _load_aot()
_numba = None  # the numba module, once the JIT is in use


def _start_numba():
    """Import numba, point its cache at the source-keyed folder, watch its compile events."""
    global _numba
    import numba  # lazy: 0.3 s, plus 0.5 s for its CPU target; never imported when AOT serves
    from numba.core import config as numba_config  # lazy: with numba
    from numba.core import event as numba_event  # lazy: with numba

    class CompileWatcher(numba_event.Listener):
        """numba's compile events: announce the first compilation, time the top-level ones."""

        def on_start(self, ev):
            pass

        def on_end(self, ev):
            pass

        def notify(self, ev):
            _compile_event(ev.is_start, ev.is_end)

    numba_config.CACHE_DIR = str(CACHE_DIR)
    numba_event.register("numba:compile", CompileWatcher())
    _numba = numba


def _compile_event(is_start: bool, is_end: bool) -> None:
    if is_start:
        if _STATE["depth"] == 0:
            _STATE["compiling_since"] = time.perf_counter()
            if not _STATE["announced"]:
                _STATE["announced"] = True
                print(f"mr-suspension-hil: compiling the numerical kernels for this machine (once; cached in "
                      f"{CACHE_DIR}) ...", file=sys.stderr, flush=True)
        _STATE["depth"] += 1
    elif is_end:
        _STATE["depth"] -= 1
        if _STATE["depth"] == 0 and _STATE["compiling_since"] is not None:
            _STATE["compiled_s"] += time.perf_counter() - _STATE["compiling_since"]
            _STATE["compiling_since"] = None


if AOT is None:
    _start_numba()  # before any kernel is decorated


def symbol(fn) -> str:
    """A kernel's name in the ahead-of-time module: plant_kernel__step for mr_hil.plant.kernel.step."""
    return f"{fn.__module__.removeprefix('mr_hil.').replace('.', '_')}__{fn.__name__}"


def _type(note) -> str | None:
    """The numba type expression of an annotation: a name of TYPES (a string under `from __future__
    import annotations`), or its value (evaluated annotations); None if it is neither."""
    note = str(note)
    return TYPES.get(note, note if note in TYPES.values() else None)


def argument_types(fn) -> tuple[list[str], str] | None:
    """A kernel's argument types and result type as numba type expressions, from its annotations;
    None if it has none. A ValueError names what is missing or not one of TYPES."""
    names = fn.__code__.co_varnames[: fn.__code__.co_argcount]
    notes = fn.__annotations__
    if not notes:
        return None
    missing = [n for n in (*names, "return") if n not in notes]
    unknown = [f"{n}: {notes[n]}" for n in notes if _type(notes[n]) is None]
    if missing or unknown:
        raise ValueError(f"kernel {fn.__module__}.{fn.__name__}: "
                         + (f"no type annotation on {', '.join(missing)}" if missing else "")
                         + ("; " if missing and unknown else "")
                         + (f"types not among {', '.join(TYPES)}: {', '.join(unknown)}" if unknown else ""))
    return [_type(notes[n]) for n in names], _type(notes["return"])


def kernel(fn=None, **overrides):
    """numba.njit with the project's options (cached, nogil, no fastmath, no reference counting);
    the ahead-of-time module's function instead when that module serves (see the module doc)."""
    if fn is None:
        return lambda f: kernel(f, **overrides)
    options = {**OPTIONS, **overrides}
    KERNELS.append((fn, options))
    if AOT is None:
        return _numba.njit(**options)(fn)
    native = getattr(AOT, symbol(fn), None)
    if native is None:  # a helper without annotations: inlined into the exported kernels; from Python, Python
        return fn
    return checked(fn, native)


_DTYPES = {"f8": numpy.dtype(numpy.float64), "i8": numpy.dtype(numpy.int64)}
_SCALARS = {Int: (int, numpy.integer), Bool: (bool, numpy.bool_), Float: (float, int, numpy.floating, numpy.integer)}


def _ndim(t: str) -> int:
    """Dimensions of an array type expression of TYPES (0: a scalar)."""
    return t.count(",") + 1 if "[" in t else 0


def _fits(value, t: str) -> bool:
    """Does value pass as numba type expression t (one of TYPES)? The slow form of checked()'s test."""
    if "[" in t:
        return (value.__class__ is numpy.ndarray and value.dtype is _DTYPES[t[:2]] and value.ndim == _ndim(t)
                and value.flags.c_contiguous)
    return isinstance(value, _SCALARS[t])


def checked(fn, native):
    """`native` (fn compiled ahead of time) behind a check of fn's annotated argument types.

    numba's unboxing of an AOT function's arguments checks an array's element size only (another
    dimension count overwrites memory, a strided view is read as if contiguous), so this refuses
    what the compiled code cannot take: a TypeError naming the argument. About 0.1 µs an argument.
    """
    names = fn.__code__.co_varnames[: fn.__code__.co_argcount]
    types, _ = argument_types(fn)
    tests = []
    for name, t in zip(names, types):
        if "[" in t:  # exactly an ndarray of this dtype and this many dimensions, C-contiguous
            tests.append(f"{name}.__class__ is ndarray and {name}.dtype is {t[:2]} and {name}.ndim == {_ndim(t)} "
                         f"and {name}.flags.c_contiguous")
        else:
            tests.append(f"isinstance({name}, scalar_{t})")
    args = ", ".join(names)
    source = (f"def {fn.__name__}({args}):\n"
              f"    if not ({' and '.join(tests) or 'True'}):\n"
              f"        refuse(({args}{',' if len(names) == 1 else ''}))\n"
              f"    return native({args})\n")
    space = dict(ndarray=numpy.ndarray, native=native, refuse=lambda values: _refuse(fn, names, types, values),
                 **_DTYPES, **{f"scalar_{t}": kinds for t, kinds in _SCALARS.items()})
    exec(source, space)  # straight-line tests: a loop over the arguments costs 3 times as much a call
    wrapper = space[fn.__name__]
    wrapper.__doc__, wrapper.__module__, wrapper.__qualname__ = fn.__doc__, fn.__module__, fn.__qualname__
    wrapper.__wrapped__ = fn
    return wrapper


def _refuse(fn, names, types, values):
    for name, t, value in zip(names, types, values):
        if not _fits(value, t):
            kind = (f"{value.dtype}, {value.ndim}-D{'' if value.flags.c_contiguous else ', strided'}"
                    if isinstance(value, numpy.ndarray) else type(value).__name__)
            raise TypeError(f"{fn.__module__}.{fn.__name__}: argument {name} is {kind}; the compiled kernel takes {t} "
                            f"(its annotation; MR_HIL_AOT=0 runs the JIT instead)")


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
        print(f"{who}: kernels compiled in {spent:.1f} s (later runs load them from the cache; "
              "`python -m mr_hil.cli.kernels --build` compiles them ahead of time, for starts 0.6 s faster)",
              file=sys.stderr, flush=True)
    return time.perf_counter() - started
