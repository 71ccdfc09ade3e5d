"""docs/contract.md against the DBC and the codec: its tables, worked examples and figures
are what runs, so the document an ECU is written from cannot drift."""

import re
from pathlib import Path

import pytest

from mr_hil.canbus.busload import frame_bits_worst_case
from mr_hil.canbus.codec import _CRC_TABLE, Packer, Parser
from mr_hil.canbus.secoc import Authenticator
from mr_hil.dbc.contract import SECURED_DBC, Contract

DOC = (Path(__file__).resolve().parents[2] / "docs" / "contract.md").read_text()
PLAIN, SECURED = Contract(), Contract(SECURED_DBC)


def number(x) -> str:
    return f"{x:.10g}"


def signal_row(s) -> str:
    return (f"| `{s.name}` | {s.start} | {s.length} | {'signed' if s.is_signed else 'unsigned'} | {number(s.scale)} | "
            f"{number(s.offset)} | {number(s.minimum)} | {number(s.maximum)} | {s.unit or ''} |")


def hexbytes(data) -> str:
    return " ".join(f"{b:02X}" for b in data)


@pytest.mark.parametrize("contract", [PLAIN, SECURED], ids=["plain", "secured"])
def test_every_signal_row_is_the_dbc(contract):
    for message in contract.db.messages:
        if contract is SECURED and message.name.startswith("DamperCmd_"):
            continue  # the secured command is the plain one plus bytes 4..7, in its own table
        for s in message.signals:
            assert signal_row(s) in DOC, (message.name, signal_row(s))


def test_frame_table_is_the_dbc():
    rows = re.findall(r"^\| `(\w+)` \| 0x([0-9A-F]{3}) \| (\d) \| (\d+) ms \| (\w+) → (\w+) \| 0x([0-9A-F]{4}) \|$",
                      DOC, re.M)
    assert {r[0] for r in rows} == set(PLAIN.codecs)
    for name, frame_id, dlc, cycle_ms, sender, receiver, data_id in rows:
        c, m = PLAIN[name], PLAIN.db.get_message_by_name(name)
        receivers = {r for s in m.signals for r in s.receivers}
        assert (int(frame_id, 16), int(dlc), int(cycle_ms) / 1e3, (sender,), {receiver}, int(data_id, 16)) == \
            (c.frame_id, c.length, c.cycle_time_s, c.senders, receivers, c.data_id), name
    sync = SECURED["SecOcSync"]
    assert f"`SecOcSync` (id 0x{sync.frame_id:03X}, DLC {sync.length}, every {sync.cycle_time_s * 1e3:g} ms, " \
           f"DataId 0x{sync.data_id:04X}" in DOC


def test_worked_damper_command():
    packer = Packer(PLAIN)
    for _ in range(5):
        packer.pack("DamperCmd_FL", {"Voltage": 0.0, "SensorCounterEcho": 0, "FailSafe": 0})
    frame_id, data = packer.pack("DamperCmd_FL", {"Voltage": 1.25, "SensorCounterEcho": 3, "FailSafe": 0})
    assert f"id 0x{frame_id:03X}, DLC 4, data **`{hexbytes(data)}`**" in DOC
    assert f"word = 5 << 8 | 125 << 12 | 3 << 24 | 0 << 28 = 0x{int.from_bytes(data[1:], 'little') << 8:08X}" in DOC
    crc_input = bytes([0x00, 0x0A]) + data[1:]
    steps, register = [], 0
    for byte in crc_input:
        register = _CRC_TABLE[register ^ byte]
        steps.append(f"after 0x{byte:02X} → 0x{register:02X}")
    assert f"CRC over `{hexbytes(crc_input)}`" in DOC and ", ".join(steps) + "." in DOC.replace("\n  ", " ")
    assert register == data[0] == 0x54


def test_worked_sensor_frame():
    text = DOC.replace("\n  ", " ")
    data = bytes.fromhex(re.search(r"`BodySensor_FL` \(DataId 0x0B00\), data `([0-9A-F ]+)`", text).group(1))
    name, values = Parser(PLAIN).check(PLAIN["BodySensor_FL"].frame_id, data)
    assert f"word = 0x{int.from_bytes(data, 'little'):016X}" in text
    assert values["AliveCounter"] == 0
    for signal, shown in (("BodyAccel", "−1.23 m/s²"), ("BodyVelocity", "0.045 m/s"),
                          ("BodyDisplacement", "0.0123 m"), ("DeflectionRate", "−0.200 m/s")):
        assert f"**{shown}**" in text
        assert values[signal] == pytest.approx(float(shown.split()[0].replace("−", "-")), abs=1e-12)


def test_worked_authenticated_command():
    auth = Authenticator(bytes(range(16)))
    auth.on_sync({"RunId": 0x0A1B2C3D, "ResetCounter": 1})
    pdu = bytes.fromhex("54D50703")
    frame = auth.secure(PLAIN["DamperCmd_FL"], pdu)
    text = DOC.replace("\n  ", " ")
    freshness = 0x0A1B2C3D << 32 | 1 << 16
    to_auth = (0x0A00).to_bytes(2, "big") + pdu + freshness.to_bytes(8, "big")
    assert f"DataToAuthenticator = `{hexbytes(to_auth)}`" in text
    assert f"truncated: `{hexbytes(frame[5:])}`" in text
    assert f"id 0x100, DLC 8, data **`{hexbytes(frame)}`**" in text
    # and the plant side accepts exactly that frame
    plant = Authenticator(bytes(range(16)))
    plant.start_trip(0x0A1B2C3D)
    plant.sync_values()
    assert plant.verify(SECURED["DamperCmd_FL"], frame) == freshness


def test_bus_load_figures():
    plain, secured = PLAIN.bus_load(), SECURED.bus_load()
    assert f"{plain.bits_per_s / 1e3:.1f} kbit/s, {100 * plain.fraction:.1f} % of 1 Mbit/s" in DOC
    flat = DOC.replace("\n", " ")
    assert f"**{100 * SECURED.bus_load(controller_rate_hz=500).fraction:.1f} %** of 1 Mbit/s" in flat
    assert SECURED["DamperCmd_FL"].cycle_time_s == 0.004 and "every **4 ms**" in flat
    assert f"for **{100 * secured.fraction:.1f} %**" in flat
    one_more_byte = plain.bits_per_s + 4 * (frame_bits_worst_case(5) - frame_bits_worst_case(4)) / 0.002
    assert f"already gives {100 * one_more_byte / plain.bitrate:.1f} %" in DOC.replace("\n", " ")
