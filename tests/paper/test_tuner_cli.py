"""The tuner's command line: its law choices are the tuner's, and its --help loads no kernels."""

import subprocess
import sys

from mr_hil.paper import TUNED_LAWS, tuning


def test_the_command_offers_the_laws_the_tuner_searches():
    assert TUNED_LAWS == tuple(sorted(tuning.SEARCH))


def test_help_loads_neither_numba_nor_dask():
    code = ("import sys, mr_hil.cli.hil_tune as t; t.build_parser().format_help(); "
            "print(sorted({m.split('.')[0] for m in sys.modules} & {'numba', 'distributed', 'dask', 'numpy'}))")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0 and done.stdout.strip() == "[]", done.stdout + done.stderr
