"""The kernels compiled ahead of time: one extension module, built by numba.pycc from the @kernels.

What is exported: every @kernel whose parameters are annotated with their types (jit.F1, jit.Int,
...), under jit.symbol(fn). A kernel that is not inline="always" must be annotated (the build
refuses otherwise, naming it), so every kernel Python calls is in the module; inline helpers need
annotations only if Python calls them too (without, they run as Python when the module serves).
The exported functions are compiled from the same Python functions as the JIT's, with the same
options: the kernels they call are numba's own dispatchers (inlined or linked in), error model
numpy, no fastmath, no reference counting, and the GIL released as with nogil=True. And for the
same CPU as the JIT's: this machine's CPU model and instruction-set features (AVX2, AVX-512 where
there are; the batch's lanes are vector loops), where pycc alone would target a generic x86-64
(SSE2). The module's file name carries jit.cpu_key(), so it is loaded only on a CPU with the same
model and features; where the CPU cannot be read (no /proc/cpuinfo) it is built for the generic
target under the key "generic".

The module lands in jit.CACHE_DIR, the folder keyed by the kernels' source and the numba, numpy and
Python versions, so an edit or an upgrade can only miss it. It is written to a temporary folder and
moved into place in one rename: a process starting meanwhile finds the whole module or none.
"""

from __future__ import annotations

import contextlib
import importlib
import os
import shutil
import sys
import tempfile
import time
import warnings
from pathlib import Path

from . import (AOT, AOT_NAME, AOT_PATH, CACHE_DIR, CPU_KEY, JIT_DISABLED, KERNEL_MODULES, KERNELS, OPTIONS,
               _source_key, argument_types, cpu_key, symbol)


class BuildError(RuntimeError):
    """The module cannot be built here (the reason in one line)."""


def kernel_module_names() -> list[str]:
    """The importable names of jit.KERNEL_MODULES (plant/kernel.py -> mr_hil.plant.kernel)."""
    return ["mr_hil." + m.removesuffix(".py").replace("/", ".") for m in KERNEL_MODULES]


def exports() -> list[tuple[str, object, str]]:
    """(symbol, Python function, numba signature) of every annotated kernel, in definition order.

    Imports the kernel modules (by name: jit lies below them and knows them only as KERNEL_MODULES).
    """
    for name in kernel_module_names():
        importlib.import_module(name)
    out, unannotated = [], []
    for fn, options in KERNELS:
        odd = {k: v for k, v in options.items() if k != "inline" and OPTIONS.get(k) != v}
        if odd:  # the build compiles with OPTIONS: another option would give other machine code than the JIT's
            raise BuildError(f"kernel {fn.__module__}.{fn.__name__}: options {odd} are not built ahead of time "
                             f"(only inline= may differ from jit.OPTIONS)")
        types = argument_types(fn)
        if types is None:
            if options.get("inline") != "always":
                unannotated.append(f"{fn.__module__}.{fn.__name__}")
            continue
        args, result = types
        out.append((symbol(fn), fn, f"{result}({', '.join(args)})"))
    if unannotated:
        raise BuildError(f"kernels without type annotations on their parameters: {', '.join(unannotated)} "
                         "(each parameter and the result need one of jit.TYPES, e.g. `S: F1, k: Int) -> None`)")
    return out


@contextlib.contextmanager
def _project_flags(host: bool):
    """pycc compiles an exported function with numba's default flags; give it @kernel's options and,
    with host, the JIT's CPU: pycc's "host" target names this CPU's model but no features (LLVM
    would take the model's defaults), so the features are the JIT's own (numba's host features,
    NUMBA_CPU_NAME / NUMBA_CPU_FEATURES honoured as the JIT honours them)."""
    from numba.core.codegen import AOTCPUCodegen  # lazy: numba, only when building
    from numba.core.compiler import Flags  # lazy: numba, only when building
    from numba.pycc import compiler  # lazy: numba, only when building

    class KernelFlags(Flags):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            self.error_model = OPTIONS["error_model"]
            self.release_gil = OPTIONS["nogil"]
            self.nrt = OPTIONS["_nrt"]
            self.fastmath = OPTIONS["fastmath"]

    saved, features = compiler.Flags, AOTCPUCodegen._customize_tm_features
    compiler.Flags = KernelFlags
    if host:
        AOTCPUCodegen._customize_tm_features = lambda self: self._get_host_cpu_features()
    try:
        yield
    finally:
        compiler.Flags, AOTCPUCodegen._customize_tm_features = saved, features


def build(force: bool = False, log=print) -> Path:
    """Build the module for the current source into jit.AOT_PATH (unless it is there); its path."""
    if AOT_PATH.is_file() and not force:
        log(f"up to date: {AOT_PATH}")
        return AOT_PATH
    if JIT_DISABLED:
        raise BuildError("NUMBA_DISABLE_JIT is set: nothing can be compiled (unset it to build)")
    if AOT is not None:  # its kernels are bound to the module's functions: nothing left to compile from
        raise BuildError("this process runs the ahead-of-time module; build with MR_HIL_AOT=0")
    key = _source_key()
    started = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # numba.pycc's pending deprecation, said once in the docs instead
        from numba.pycc import CC  # lazy: numba and its AOT compiler, only when building

    entries = exports()
    log(f"compiling {len(entries)} kernels ahead of time for this CPU ({CPU_KEY}) into {AOT_PATH} "
        "(about 4 minutes on 2 cores) ...")
    CACHE_DIR.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="aot-", dir=CACHE_DIR) as tmp:
        try:
            cc = CC(AOT_NAME)  # looks for the C compiler that links the module
            cc.output_dir = tmp
            cc.use_nrt = OPTIONS["_nrt"]
            host = CPU_KEY != "generic"
            cc.target_cpu = "host" if host else ""  # "": pycc's generic target for the architecture
            for name, fn, signature in entries:
                cc.export(name, signature)(fn)
            with _project_flags(host), contextlib.redirect_stdout(sys.stderr):
                cc.compile()
        except BuildError:
            raise
        except Exception as exc:  # no C compiler or linker, most often
            first = (str(exc).strip().split(". ")[0].splitlines() or [type(exc).__name__])[0]
            raise BuildError(f"numba.pycc could not build the module: {first} (it needs a C compiler, cc: "
                             "apt-get install gcc; the JIT keeps serving)") from exc
        if _source_key() != key or cpu_key() != CPU_KEY:
            raise BuildError("the kernels' source (or this CPU's key) changed during the build; run it again")
        os.replace(Path(tmp) / cc.output_file, AOT_PATH)
    log(f"built in {time.perf_counter() - started:.0f} s: {AOT_PATH}")
    return AOT_PATH


def clear(root: Path) -> list[Path]:
    """Remove every ahead-of-time module under the cache root (all source versions); what was removed."""
    removed = sorted(root.glob(f"numba-*/{AOT_NAME}*"))
    for path in removed:
        path.unlink()
    for tmp in root.glob("numba-*/aot-*"):  # a build that was killed
        shutil.rmtree(tmp, ignore_errors=True)
    return removed
