"""The command-line layer: the only one that knows argparse.

Importing it prepares the process before numpy or python-can load (each saves start-up time, and
each leaves a setting the user made alone; docs/guide/startup.md):
- no BLAS thread pool: no kernel here uses BLAS, and OpenBLAS starts one thread per core when
  numpy loads (40-70 ms here);
- python-can without asammdf until an MF4 log is opened (mr_hil/canbus/pycan.py: 0.45 s).
"""

import os

from mr_hil.canbus.pycan import defer_mf4

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
defer_mf4()
