"""The generated per-frame codec against the interpreted plan it was generated from, bit for bit,
for every message of the shipped contracts, classic and CAN FD (E2E Profile 4) (the replay references
check the frames on the bus)."""

import math

import numpy as np
import pytest

from mr_hil.canbus.codec import COUNTER_SIGNAL, FrameRejected, Parser
from mr_hil.dbc.contract import FD_DBC, FD_SECURED_DBC, Contract

CONTRACTS = {"plain": Contract(), "secured": Contract(secured=True), "fd": Contract(FD_DBC),
             "fd-secured": Contract(FD_SECURED_DBC)}


def random_values(codec, rng):
    """Values around and beyond each signal's range (saturation), whole ones where the scale is 1."""
    out = {}
    for s in codec.data_signals:
        lo, hi = s.bounds
        lo, hi = (lo if math.isfinite(lo) else -1e3), (hi if math.isfinite(hi) else 1e3)
        v = rng.uniform(lo - 0.2 * (hi - lo), hi + 0.2 * (hi - lo))
        out[s.name] = round(v) if s.scale == 1 and rng.random() < 0.5 else v
    return out


@pytest.mark.parametrize("which", CONTRACTS)
def test_generated_encode_and_read_equal_the_plan(which):
    rng = np.random.default_rng(7)
    for codec in CONTRACTS[which].codecs.values():
        for k in range(300):
            values = random_values(codec, rng)
            data = codec.encode(values, k)
            assert data == codec.encode_planned(values, k), (codec.name, values)
            full = bytes(data) + bytes(codec.length - len(data))  # a secured frame's PDU without its MAC
            reference = codec.decode_unchecked(full)
            wrong = codec.out_of_range(reference)
            if wrong is None:
                decoded, counter = codec.read(full)
                assert counter == int(reference[COUNTER_SIGNAL]) == k % codec.counter_modulo
                assert list(decoded) == [s.name for s in codec.data_signals]
                assert all(decoded[n] == reference[n] for n in decoded)
            else:
                with pytest.raises(FrameRejected, match="outside") as exc:
                    codec.read(full)
                assert str(exc.value) == wrong


def test_generated_encode_refuses_what_the_plan_refuses():
    codec = CONTRACTS["plain"]["BodySensor_FL"]
    good = {"BodyAccel": 0.5, "BodyVelocity": 0.1, "BodyDisplacement": 0.01, "DeflectionRate": 0.05}
    with pytest.raises(ValueError, match=r"BodySensor_FL.BodyVelocity: refusing to send nan"):
        codec.encode({**good, "BodyVelocity": math.nan}, 0)
    with pytest.raises(KeyError, match="BodySensor_FL: no value given for signal BodyAccel"):
        codec.encode({k: v for k, v in good.items() if k != "BodyAccel"}, 0)


def test_raw_values_beyond_the_dbc_range_are_rejected_whole():
    contract = CONTRACTS["plain"]
    codec = contract["BodySensor_FL"]  # BodyAccel: 13 bits of 0.01, raw to +-40.96; the DBC's range +-40
    good = {"BodyAccel": 0.5, "BodyVelocity": 0.1, "BodyDisplacement": 0.01, "DeflectionRate": 0.05}
    word = int.from_bytes(codec.encode(good, 2), "little") & ~(8191 << 12) | (4095 << 12)
    data = bytearray(word.to_bytes(codec.length, "little"))
    data[codec.crc_byte] = codec.crc(data)
    parser = Parser(contract)
    assert parser.parse(codec.frame_id, bytes(data)) is None and parser.rejected == {"range": 1}
    with pytest.raises(FrameRejected, match=r"BodySensor_FL.BodyAccel = 40.95 outside \[-40.0, 40.0\]"):
        codec.read(bytes(data))
