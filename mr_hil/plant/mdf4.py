"""A plant run's time series as ASAM MDF4 (timeseries.mf4), for asammdf, CANape and the tools of
the automotive trade: one channel group, the simulated time t_s its master channel, every other
column a float64 channel with its unit and what it is (mr_hil.plant.columns), values as in the
CSV and Parquet files, bit for bit.
"""

from __future__ import annotations

import numpy as np

from mr_hil import __version__

from .columns import describe

SYNC_TIME = 1  # MDF4's cn_sync_type of a time master channel
COMPRESSION = 0  # asammdf's levels: 0 none (the data blocks as they are, fastest), 1 deflate, 2 transposed + deflate


def write_mf4(path, columns: dict[str, np.ndarray]) -> None:
    """`columns` (t_s first, then the others, as RunResult.columns gives them) to an MDF4 file."""
    from asammdf import MDF, Signal  # lazy: asammdf costs 0.5 s to import; only runs that write MDF4 need it

    t = np.ascontiguousarray(columns["t_s"], dtype=float)
    signals = []
    for name, values in columns.items():
        if name == "t_s":
            continue
        try:
            unit, what = describe(name)
        except KeyError:  # a column new to mr_hil.plant.columns (a test names it): written all the same
            unit, what = "", ""
        signals.append(Signal(np.ascontiguousarray(values, dtype=float), t, name=name, unit=unit, comment=what,
                              master_metadata=("t_s", SYNC_TIME)))
    mdf = MDF(version="4.10")
    try:
        mdf.header.comment = f"plant-emulator {__version__}; the run's settings: summary.json beside this file"
        mdf.append(signals, acq_name="plant-emulator", comment="time series of a plant run, one row per step",
                   common_timebase=True)
        mdf.groups[0].channels[0].comment = describe("t_s")[1]  # the master channel: the simulated time
        mdf.save(path, overwrite=True, compression=COMPRESSION)
    finally:
        mdf.close()
