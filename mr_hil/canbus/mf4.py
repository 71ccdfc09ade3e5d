"""A CAN log in ASAM MDF4 (.mf4) that keeps a loop's time: python-can's MF4 writer, its data
frames gathered a block at a time.

python-can's MF4Writer hands every frame to asammdf on its own (`MDF.extend` with one record):
83 us a frame, stalls up to 30 ms, and one data block (and its bookkeeping in memory) per frame,
so an hour of this bench's 4,500 frames/s would hold 16 million blocks. Here a frame costs a few
array stores (3 us) and a block of BLOCK frames goes to asammdf at once (0.25 ms). The file is python-can's
own layout (CAN_DataFrame, CAN_ErrorFrame, CAN_RemoteFrame groups, the DBC attached when given),
which python-can's MF4Reader and asammdf's bus-logging extraction read. As with python-can's
writer, the file is complete when stop() saves it (a run's end, Ctrl-C and SIGTERM included); a
killed process leaves it empty (asammdf keeps the blocks in a temporary file until then).
"""

from __future__ import annotations

import numpy as np
from can.io.mf4 import MF4Writer
from can.util import channel2int, len2dlc

BLOCK = 1024  # frames a block: 0.25 s of a plant's traffic, 0.25 ms on the loop's thread (4096: 0.6 ms)


class BlockMF4Writer(MF4Writer):
    """python-can's MF4Writer with its data frames handed to asammdf BLOCK at a time; error and
    remote frames (rare) go through python-can's own path."""

    def __init__(self, file, database=None, block: int = BLOCK, **kwargs):
        super().__init__(file, database=database, **kwargs)  # NotImplementedError without asammdf
        self._records = np.zeros(block, dtype=self._std_buffer.dtype)
        self._times = np.zeros(block)
        self._data = np.zeros((block, 64), dtype=np.uint8)
        self._n = 0

    def on_message_received(self, msg) -> None:
        if msg.is_remote_frame or msg.is_error_frame:
            super().on_message_received(msg)
            return
        n, r, p = self._n, self._records[self._n], "CAN_DataFrame."
        timestamp = msg.timestamp
        if timestamp is None:
            timestamp = self.last_timestamp
        else:
            self.last_timestamp = max(self.last_timestamp, timestamp)
        self._times[n] = timestamp - self._start_time
        channel = channel2int(msg.channel)
        r[p + "BusChannel"] = 0 if channel is None else channel
        r[p + "ID"], r[p + "IDE"], r[p + "Dir"] = msg.arbitration_id, msg.is_extended_id, not msg.is_rx
        size = len(msg.data)
        r[p + "DataLength"] = size
        self._data[n, :size] = msg.data
        if msg.is_fd:
            r[p + "DLC"], r[p + "EDL"] = len2dlc(msg.dlc), 1
            r[p + "BRS"], r[p + "ESI"] = msg.bitrate_switch, msg.error_state_indicator
        else:
            r[p + "DLC"] = msg.dlc
        self._n = n + 1
        if self._n == len(self._times):
            self.flush_frames()

    def flush_frames(self) -> None:
        """Hand the gathered data frames to asammdf (one block) and start the next."""
        n = self._n
        if not n:
            return
        records = self._records[:n].copy()
        records["CAN_DataFrame.DataBytes"] = self._data[:n]
        self._mdf.extend(0, [(self._times[:n].copy(), None), (records, None)])
        self._records[:n] = 0
        self._data[:n] = 0
        self._n = 0

    def stop(self) -> None:
        self.flush_frames()
        super().stop()
