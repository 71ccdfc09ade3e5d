"""ISO-TP (ISO 15765-2) for a node that owns its bus: can-isotp's transport logic, fed the frames
of its two CAN ids by the node's bus port and processed when the node says, never blocking.

The node's port reads the bus (one reader: the loop's drain), hands the frames of the request id
to `take` and the echoes of our own responses too (they are ignored); `process()` at a tick
boundary runs the ISO-TP state machines once: a complete request comes out of `requests()`, a
response goes in with `send()` and leaves as single, first and consecutive frames (after the
tester's flow control) on later calls. Frames go out through the node's `send_frame(id, data)`,
so its CAN log has them.
"""

from __future__ import annotations

from collections import deque

DEFAULT_REQUEST_ID, DEFAULT_RESPONSE_ID = 0x7E0, 0x7E8  # the physical ids of ECU #1 (ISO 15765-4)
RX_QUEUE = 256  # ISO-TP frames waiting for the next process(); beyond it the oldest go (a flood)
PADDING = 0xCC  # classic CAN: every ISO-TP frame padded to 8 bytes


class IsoTpLink:
    """One ISO-TP channel: requests on `request_id`, responses on `response_id` (11-bit ids)."""

    def __init__(self, request_id: int, response_id: int, send_frame):
        import isotp  # lazy: can-isotp is an optional extra (diag), loaded only with --uds

        if request_id == response_id:
            raise ValueError(f"the ISO-TP request and response ids must differ (both 0x{request_id:X})")
        self.request_id, self.response_id = request_id, response_id
        self._send_frame = send_frame
        self._inbox: deque = deque(maxlen=RX_QUEUE)
        self.errors: list[str] = []
        address = isotp.Address(isotp.AddressingMode.Normal_11bits, rxid=request_id, txid=response_id)
        params = {"stmin": 0, "blocksize": 0, "tx_padding": PADDING, "tx_data_min_length": 8,
                  "max_frame_size": 4095, "can_fd": False}
        self.stack = isotp.TransportLayerLogic(rxfn=self._next, txfn=self._out, address=address,
                                               error_handler=self._error, params=params)
        self.frames_in = self.frames_out = 0

    @property
    def ids(self) -> tuple[int, int]:
        return self.request_id, self.response_id

    def take(self, msg) -> bool:
        """A frame of one of our ids, from the port's drain: True for a request's frame, False for the
        echo of one of our own (a multicast bus returns them)."""
        if msg.arbitration_id != self.request_id:
            return False
        self._inbox.append(msg)
        self.frames_in += 1
        return True

    def _next(self, timeout: float):
        import isotp  # lazy: as above (already loaded)

        if not self._inbox:
            return None
        msg = self._inbox.popleft()
        return isotp.CanMessage(arbitration_id=msg.arbitration_id, data=bytes(msg.data), dlc=len(msg.data),
                                extended_id=False)

    def _out(self, msg) -> None:
        self._send_frame(msg.arbitration_id, bytes(msg.data))
        self.frames_out += 1

    def _error(self, exc) -> None:
        self.errors.append(f"{type(exc).__name__}: {exc}")
        del self.errors[:-20]  # the latest few

    def process(self) -> None:
        """Run the ISO-TP state machines once, without waiting."""
        self.stack.process(rx_timeout=0.0)

    def requests(self):
        """The complete requests received so far."""
        while self.stack.available():
            yield bytes(self.stack.recv())

    def send(self, payload: bytes) -> None:
        self.stack.send(payload)

    @property
    def has_work(self) -> bool:
        """Frames wait to be processed or a transfer is under way."""
        return bool(self._inbox) or self.busy or self.stack.available()

    @property
    def busy(self) -> bool:
        """A response is still going out (or a request coming in)."""
        return self.stack.transmitting() or self.stack.is_rx_active()
