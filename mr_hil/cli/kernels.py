"""`python -m mr_hil.cli.kernels`: the kernels compiled ahead of time, for starts without numba.

`--build` compiles every kernel into one extension module in the cache folder of this source
(mr_hil.jit.aot; nothing to do when it is there) and the package's Python modules to bytecode (where
PYTHONDONTWRITEBYTECODE is set, Python never writes it, and every process compiles the twenty
modules it imports: 30-60 ms of each start), `--clear` removes such modules, and without an
option it says which compiled code this machine's processes run. docs/guide/startup.md.
"""

from __future__ import annotations

import argparse
import compileall
import os
import sys
from pathlib import Path

from .options import Parser, exit_status

EXIT_STATUS = {0: "done (or nothing to do)", 1: "the module could not be built (the reason on stderr; the JIT serves)",
               2: "a usage error"}


def build_parser() -> Parser:
    ap = Parser(prog="python -m mr_hil.cli.kernels",
                description="Build, clear or show the kernels compiled ahead of time (a start without numba: "
                            "docs/guide/startup.md).",
                epilog=exit_status(EXIT_STATUS), formatter_class=argparse.RawDescriptionHelpFormatter)
    what = ap.add_mutually_exclusive_group()
    what.add_argument("--build", action="store_true",
                      help="compile the ahead-of-time module for the current source (about 4 minutes; nothing to do "
                           "when it is built) and the package's bytecode")
    what.add_argument("--clear", action="store_true",
                      help="remove the ahead-of-time modules of every source version (the JIT cache stays)")
    ap.add_argument("--force", action="store_true", help="with --build: build again even if it is there")
    return ap


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    if args.force and not args.build:
        ap.error("--force goes with --build")
    if args.force:
        os.environ["MR_HIL_AOT"] = "0"  # this process compiles from the JIT's functions, not the old module's
    from mr_hil import jit  # lazy: numba (0.8 s) when no ahead-of-time module serves; --help must not wait
    from mr_hil.jit import aot  # lazy: with jit

    if args.clear:
        removed = aot.clear(jit.cache_root())
        print(f"removed {len(removed)} ahead-of-time module(s) under {jit.cache_root()}")
        return 0
    if args.build:
        compileall.compile_dir(Path(__file__).resolve().parent.parent, quiet=1)  # in place, as an import would
        try:
            aot.build(force=args.force)
        except aot.BuildError as exc:
            print(f"{ap.prog}: {exc}", file=sys.stderr)
            return 1
        return 0
    print(status(jit))
    return 0


def status(jit) -> str:
    """Which compiled code a process started now runs, and where it is."""
    if jit.AOT is not None:
        return f"ahead of time: {jit.AOT_PATH} (numba is not imported)"
    why = ("NUMBA_DISABLE_JIT is set: the kernels run as Python" if jit.JIT_DISABLED else
           "MR_HIL_AOT=0: the JIT serves" if jit.AOT_PATH.is_file() else
           f"the JIT (cache {jit.CACHE_DIR}); not built ahead of time for this source: python -m mr_hil.cli.kernels "
           "--build")
    return why


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
