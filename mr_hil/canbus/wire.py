"""python-can's `udp_multicast` datagrams, written and read byte for byte without python-can.

python-can (can/interfaces/udp_multicast/utils.py, pack_message) sends a can.Message as a msgpack
map of eleven fields in a fixed order: timestamp, arbitration_id, is_extended_id, is_remote_frame,
is_error_frame, channel, dlc, data, is_fd, bitrate_switch, error_state_indicator. A data frame
with an 11-bit id and no channel is a constant head, the timestamp, the id, a constant middle, the
DLC, the data and a constant tail: `encode` writes exactly what pack_message writes for
can.Message(arbitration_id=id, data=data, is_extended_id=False, is_fd=fd, bitrate_switch=fd)
(timestamp 0.0, as python-can sends a Message made without one), and `decode` reads such
datagrams with one regular expression; any other shape (an extended id, a channel, an error or
remote frame, another timestamp encoding) falls back to msgpack, as python-can reads it.
tests/canbus/test_wire.py checks both against python-can's own functions and its bus.
"""

from __future__ import annotations

import re
import struct

import msgpack

EXTENDED = 0x80000000  # SocketCAN's CAN_EFF_FLAG: an extended id is not one of the contract's 11-bit ids
SKIP = -1  # decode(): an error or remote frame (no data for a node)
MAX_DATAGRAM = 4096  # python-can's receive buffer


def _key(name: str) -> bytes:
    return bytes([0xA0 | len(name)]) + name.encode()


def _uint(value: int) -> bytes:
    """msgpack's shortest encoding of a non-negative int (what msgpack.packb writes)."""
    if value < 0x80:
        return bytes([value])
    if value < 0x100:
        return b"\xcc" + bytes([value])
    if value < 0x10000:
        return b"\xcd" + value.to_bytes(2, "big")
    return b"\xce" + value.to_bytes(4, "big")


FALSE, TRUE, NIL = b"\xc2", b"\xc3", b"\xc0"
HEAD = b"\x8b" + _key("timestamp")
MIDDLE = (_key("is_extended_id") + FALSE + _key("is_remote_frame") + FALSE + _key("is_error_frame") + FALSE
          + _key("channel") + NIL + _key("dlc"))
_FD, _BRS, _ESI = _key("is_fd"), _key("bitrate_switch"), _key("error_state_indicator")
_ZERO_TIME = b"\xcb" + struct.pack(">d", 0.0)
_ID_FIELD = {i: HEAD + _ZERO_TIME + _key("arbitration_id") + _uint(i) + MIDDLE for i in range(0x800)}
_TAILS = {fd: _FD + (TRUE if fd else FALSE) + _BRS + (TRUE if fd else FALSE) + _ESI + FALSE for fd in (False, True)}
_ID_OF = {_uint(i): i for i in range(0x800)}

_FRAME = re.compile(
    re.escape(HEAD) + rb"(?:\xcb.{8}|\xca.{4}|[\x00-\x7f])" + re.escape(_key("arbitration_id"))
    + rb"([\x00-\x7f]|\xcc.|\xcd..)" + re.escape(MIDDLE) + rb"([\x00-\x7f])" + re.escape(_key("data"))
    + rb"\xc4(.)(.*)" + re.escape(_FD) + rb"[\xc2\xc3]" + re.escape(_BRS) + rb"[\xc2\xc3]" + re.escape(_ESI)
    + rb"[\xc2\xc3]", re.DOTALL)


def encode(frame_id: int, data: bytes, fd: bool = False) -> bytes:
    """The datagram python-can's pack_message makes of can.Message(arbitration_id=frame_id, data=data,
    is_extended_id=False, is_fd=fd, bitrate_switch=fd): a CAN FD frame (`fd`, or longer than 8 bytes)
    with the bit-rate switch, as BusPort sends one through python-can (a python-can bus opened with
    fd=True reads it; one without drops it)."""
    n = len(data)
    return b"".join((_ID_FIELD[frame_id], _uint(n), b"\xa4data\xc4", bytes([n]), data, _TAILS[fd or n > 8]))


# What `encode` writes, read back without the expression: the head up to the DLC (by its length: an id
# of 1, 2 or 3 bytes), then the DLC, the data's key and length, the data and one of the two tails.
_HEAD_OF = {head: i for i, head in _ID_FIELD.items()}
_HEAD_LENGTHS = sorted({len(head) for head in _ID_FIELD.values()})
_DATA_KEY = b"\xa4data\xc4"
_TAIL_SET = frozenset(_TAILS.values())


def decode(datagram: bytes) -> tuple[int, bytes]:
    """(frame id, data) of a python-can datagram; the id | EXTENDED for an extended one, SKIP for an
    error or remote frame. ValueError for what is not a python-can frame."""
    for at in _HEAD_LENGTHS:  # the datagrams `encode` writes (this project's nodes): 0.5 us, the expression 1.5
        frame_id = _HEAD_OF.get(datagram[:at])
        if frame_id is not None:
            if len(datagram) > at + 7 and datagram[at] < 0x80 and datagram[at + 1:at + 7] == _DATA_KEY:
                n, start = datagram[at + 7], at + 8
                if datagram[start + n:] in _TAIL_SET:
                    return frame_id, datagram[start:start + n]
            break
    m = _FRAME.fullmatch(datagram)
    if m is not None:
        id_bytes, length, data = m.group(1, 3, 4)
        if len(data) == length[0] and id_bytes in _ID_OF:  # (an 11-bit id above 0x7FF is python-can's to judge)
            return _ID_OF[id_bytes], data
    return _decode_any(datagram)


def _decode_any(datagram: bytes) -> tuple[int, bytes]:
    """As python-can reads it: msgpack, whatever the field encodings."""
    try:
        fields = msgpack.unpackb(datagram, raw=False)
        frame_id, data = int(fields["arbitration_id"]), bytes(fields.get("data") or b"")
    except Exception as exc:  # msgpack raises several types for what is not msgpack
        raise ValueError(f"not a python-can udp_multicast frame ({exc})") from None
    if fields.get("is_error_frame") or fields.get("is_remote_frame"):
        return SKIP, b""
    return (frame_id | EXTENDED if fields.get("is_extended_id") else frame_id), data
