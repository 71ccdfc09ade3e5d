"""A CAN log in ASAM MDF4 (.mf4) that keeps a loop's time: python-can's MF4 writer, its data
frames gathered a block at a time.

python-can's MF4Writer hands every frame to asammdf on its own (`MDF.extend` with one record):
60-80 us a frame, stalls up to 50 ms, and one data block (and its bookkeeping in memory, 215 bytes)
per frame: an hour of this bench's 4,500 frames/s would hold 16 million blocks, 3.5 GB. Here a
frame is one tuple on a list (0.7 us) and a block of BLOCK frames goes to asammdf at once. The file
is python-can's own layout (CAN_DataFrame, CAN_ErrorFrame, CAN_RemoteFrame groups, the DBC
attached when given), which python-can's MF4Reader and asammdf's bus-logging extraction read. As
with python-can's writer, the file is complete when stop() saves it (a run's end, Ctrl-C and
SIGTERM included); a killed process leaves it empty (asammdf keeps the blocks in a temporary file
until then): for a log that survives SIGKILL, log .blf.
"""

from __future__ import annotations

import numpy as np
from can.io.mf4 import MF4Writer
from can.util import channel2int, len2dlc

BLOCK = 512  # frames a block: 0.1 s of a plant's traffic, 0.35 ms on the loop's thread to hand over


class BlockMF4Writer(MF4Writer):
    """python-can's MF4Writer with its data frames handed to asammdf BLOCK at a time; error and
    remote frames (rare) go through python-can's own path."""

    def __init__(self, file, database=None, block: int = BLOCK, **kwargs):
        super().__init__(file, database=database, **kwargs)  # NotImplementedError without asammdf
        self._block = block
        self._rows: list[tuple] = []  # per frame (time, channel, id, ide, dir, dlc, length, edl, brs, esi)
        self._payloads: list[bytes] = []

    def on_message_received(self, msg) -> None:
        if msg.is_remote_frame or msg.is_error_frame:
            super().on_message_received(msg)
            return
        timestamp = msg.timestamp
        if timestamp is None:
            timestamp = self.last_timestamp
        else:
            self.last_timestamp = max(self.last_timestamp, timestamp)
        data = bytes(msg.data)
        fd = msg.is_fd
        self._rows.append((timestamp - self._start_time, channel2int(msg.channel) or 0, msg.arbitration_id,
                           msg.is_extended_id, not msg.is_rx, len2dlc(msg.dlc) if fd else msg.dlc, len(data), fd,
                           fd and msg.bitrate_switch, fd and msg.error_state_indicator))
        self._payloads.append(data)
        if len(self._rows) >= self._block:
            self.flush_frames()

    def flush_frames(self) -> None:
        """Hand the gathered data frames to asammdf (one block) and start the next."""
        if not self._rows:
            return
        p = "CAN_DataFrame."
        columns = np.array(self._rows, dtype=float).T  # every field fits a float exactly (ids: 29 bits)
        records = np.zeros(len(self._rows), dtype=self._std_buffer.dtype)
        for i, field in enumerate(("BusChannel", "ID", "IDE", "Dir", "DLC", "DataLength", "EDL", "BRS", "ESI"), 1):
            records[p + field] = columns[i]
        payload = b"".join(d.ljust(64, b"\0") for d in self._payloads)
        records[p + "DataBytes"] = np.frombuffer(payload, dtype=np.uint8).reshape(-1, 64)
        self._mdf.extend(0, [(columns[0].copy(), None), (records, None)])
        self._rows, self._payloads = [], []

    def stop(self) -> None:
        self.flush_frames()
        super().stop()
