"""The CAN FD contract (suspension_fd.dbc, suspension_fd_secoc.dbc): cantools sees FD frames, the
E2E Profile 4 protection is what the autosar-e2e package computes and checks, SecOC with a 32-bit
freshness and a 64-bit MAC, and the signal map the plant and the ECU read from the DBC."""

import os

import cantools
import e2e
import numpy as np
import pytest
from cryptography.hazmat.primitives import cmac
from cryptography.hazmat.primitives.ciphers import algorithms

from mr_hil.canbus.codec import ContractError, FrameRejected, Packer, Parser, crc32_p4
from mr_hil.canbus.secoc import Authenticator
from mr_hil.dbc import BODY, CORNERS, REQUIRED_SIGNALS, SENSOR_SIGNALS
from mr_hil.dbc.contract import DEFAULT_DBC, FD_DBC, FD_SECURED_DBC, Contract, secured_variant
from mr_hil.dbc.signals import SignalMap

KEY = bytes(range(16))
RUN_ID = 0x0A1B2C3D
COMMANDS = {f"{s}_{c}": v for c in CORNERS for s, v in (("Voltage", 1.25), ("SensorCounterEcho", 7), ("FailSafe", 0))}
SENSORS = {"BodyAccel": -1.23, "BodyVelocity": 0.045, "BodyDisplacement": 0.0123, "DeflectionRate": -0.2,
           "Deflection": 0.031}


@pytest.fixture(scope="module", params=[FD_DBC, FD_SECURED_DBC], ids=["plain", "secured"])
def fd(request):
    return Contract(request.param)


def test_cantools_reads_every_frame_as_can_fd_with_bit_rate_switch(fd):
    db = cantools.database.load_file(fd.path, strict=True)
    assert db.dbc.attributes["BusType"].value == "CAN FD"
    assert db.dbc.attributes["Baudrate"].value == 1_000_000 and db.dbc.attributes["BaudrateCANFD"].value == 2_000_000
    for m in db.messages:
        assert m.is_fd and m.length in (16, 20, 32, 48), m.name
        assert m.dbc.attributes["VFrameFormat"].value == 14  # StandardCAN_FD in the enum
        assert m.dbc.attributes["CANFD_BRS"].value == 1 and m.dbc.attributes["E2EProfile"].value == 4
    assert fd.is_fd and (fd.bitrate, fd.data_bitrate) == (1_000_000, 2_000_000)
    assert all(c.is_fd and c.e2e.number == 4 for c in fd.codecs.values())
    assert not Contract().is_fd and all(c.e2e.number == 1 for c in Contract().codecs.values())


def test_crc32_p4_is_autosars():
    rng = np.random.default_rng(1)
    assert crc32_p4(b"123456789") == 0x1697D06A == e2e.crc.calculate_crc32_p4(b"123456789")
    for n in (0, 1, 7, 64, 300):
        data = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
        assert crc32_p4(data) == e2e.crc.calculate_crc32_p4(data)
        assert crc32_p4(data[n // 2:], crc32_p4(data[: n // 2])) == crc32_p4(data)  # continued like IsFirstCall false


def test_every_frame_is_e2e_profile_4_as_autosar_e2e_protects_and_checks_it():
    contract = Contract(FD_DBC)
    packer = Packer(contract)
    samples = {"DamperCmd": COMMANDS, "ControllerStatus": {"Law": 1, "FailSafeMask": 5, "FaultStaleSensor": 1,
               "FaultInvalidFrame": 0, "FaultOverrun": 0, "FaultInternal": 0, "Overruns": 9},
               **{n: SENSORS for n in BODY}, "PlantStatus": {"RunState": 1, "Lockstep": 1, "RoadId": 2,
               "SimTime": 1.5, "FailSafeMask": 0}, "RunInfo": {"RunId": RUN_ID, "Duration": 5.0}}
    assert set(samples) == set(contract.codecs)
    for name, values in samples.items():
        codec = contract[name]
        for counter in range(3):
            _, data = packer.pack(name, values)
            assert e2e.p04.e2e_p04_check(bytearray(data), codec.data_id, length=codec.length)
            assert int.from_bytes(data[2:4], "big") == counter and int.from_bytes(data[0:2], "big") == codec.length
            # the library's own protect of the same payload (its counter field as ours) gives the same bytes
            ref = bytearray(data)
            ref[8:12] = bytes(4)
            e2e.p04.e2e_p04_protect(ref, codec.data_id, length=codec.length, increment_counter=False)
            assert bytes(ref) == data


def test_parser_rejects_what_e2e_p04_check_rejects():
    contract = Contract(FD_DBC)
    packer, parser = Packer(contract), Parser(contract)
    codec = contract["BodySensor_FL"]
    frame_id, data = packer.pack("BodySensor_FL", SENSORS)
    name, values = parser.check(frame_id, data)
    assert name == "BodySensor_FL" and values == pytest.approx({**SENSORS, "AliveCounter": 0}, abs=1e-4)
    for bit in range(0, 8 * len(data), 13):  # a bit flip anywhere, header included
        bad = bytearray(data)
        bad[bit // 8] ^= 1 << (bit % 8)
        assert not e2e.p04.e2e_p04_check(bytearray(bad), codec.data_id, length=codec.length)
        with pytest.raises(FrameRejected) as err:
            Parser(contract).check(frame_id, bytes(bad))
        assert err.value.reason == "crc"
    other = bytearray(data)  # the frame of another DataId, its CRC valid for that id: a masquerade
    e2e.p04.e2e_p04_protect(other, codec.data_id + 1, length=codec.length, increment_counter=False)
    with pytest.raises(FrameRejected, match="E2E Profile 4"):
        Parser(contract).check(frame_id, bytes(other))


def test_the_16_bit_counter_wraps_after_65535_and_a_gap_counts_as_lost():
    contract = Contract(FD_DBC)
    packer, parser = Packer(contract), Parser(contract)
    assert contract["BodySensor_FL"].counter_modulo == 1 << 16
    packer._counters["BodySensor_FL"] = 65534  # two frames before the wrap
    seen = [parser.parse(*packer.pack("BodySensor_FL", SENSORS))[1]["AliveCounter"] for _ in range(3)]
    assert seen == [65535, 0, 1]
    packer.pack("BodySensor_FL", SENSORS)  # lost on the way
    assert parser.parse(*packer.pack("BodySensor_FL", SENSORS)) is not None
    assert parser.lost["BodySensor_FL"] == 1


def test_classic_frames_are_byte_for_byte_as_before():
    """Profile 1 stays the classic contract's (absent E2EProfile): a frame packed today (docs/contract.md's
    worked example) and the parser's Profile 1 checks."""
    contract = Contract(DEFAULT_DBC)
    codec = contract["DamperCmd_FL"]
    assert codec.e2e.number == 1 and codec.counter_modulo == 15 and not codec.is_fd
    packer = Packer(contract)
    packer._counters["DamperCmd_FL"] = 4  # the example's alive counter is 5
    _, data = packer.pack("DamperCmd_FL", {"Voltage": 1.25, "SensorCounterEcho": 3, "FailSafe": 0})
    assert data == bytes.fromhex("54D50703")
    assert e2e.p01.e2e_p01_check(bytearray(data), contract["DamperCmd_FL"].data_id)


def test_authenticated_fd_command_carries_32_bit_freshness_and_64_bit_mac():
    contract = Contract(FD_SECURED_DBC)
    codec = contract["DamperCmd"]
    assert (codec.length, codec.authentic_length, codec.freshness_bytes, codec.mac_bytes) == (48, 36, 4, 8)
    plant, ecu = Authenticator(KEY), Authenticator(KEY)
    plant.start_trip(RUN_ID)
    ecu_rx = Parser(contract, contract.receives("ECU"), ecu)
    plant_rx = Parser(contract, contract.receives("PLANT"), plant)
    plant_tx = Packer(contract)
    assert ecu_rx.parse(*plant_tx.pack("SecOcSync", plant.sync_values())) is not None
    sender = Packer(contract, authenticator=ecu)
    frames = [sender.pack("DamperCmd", COMMANDS) for _ in range(3)]
    frame_id, data = frames[2]
    pdu = data[:36]
    assert e2e.p04.e2e_p04_check(bytearray(pdu), codec.data_id, length=36)  # E2E covers the authentic PDU
    fv = RUN_ID << 32 | 1 << 16 | 2  # trip | reset counter 1 | message counter 2
    assert data[36:40] == (fv & 0xFFFFFFFF).to_bytes(4, "big")
    ref = cmac.CMAC(algorithms.AES(KEY))
    ref.update(codec.data_id.to_bytes(2, "big") + pdu + fv.to_bytes(8, "big"))
    assert data[40:] == ref.finalize()[:8]
    for f in frames:
        assert plant_rx.parse(*f) is not None
    values = plant_rx.values["DamperCmd"]
    assert values["Voltage_RR"] == pytest.approx(1.25) and "SecOcMac" not in values
    # a replay, a forged MAC (E2E valid), a delayed older frame
    assert plant_rx.parse(*frames[1]) is None and plant_rx.rejected["replayed"] == 1
    forged = bytearray(data[:40]) + os.urandom(8)
    assert plant_rx.parse(frame_id, bytes(forged)) is None and plant_rx.rejected["mac"] == 1
    late = sender.pack("DamperCmd", COMMANDS)
    assert plant_rx.parse(*sender.pack("DamperCmd", COMMANDS)) is not None
    assert plant_rx.parse(*late) is None and plant_rx.rejected["stale"] == 1
    # the next reset period: its message counters start again at 0 and verify
    assert ecu_rx.parse(*plant_tx.pack("SecOcSync", plant.sync_values())) is not None
    assert plant_rx.parse(*sender.pack("DamperCmd", COMMANDS)) is not None
    assert plant_rx.accepted["DamperCmd"] == 5


def test_signal_map_follows_the_dbc():
    classic, fd = Contract().signal_map, Contract(FD_DBC).signal_map
    assert classic == SignalMap() and classic.required == REQUIRED_SIGNALS
    assert classic.commands == tuple(f"DamperCmd_{c}" for c in CORNERS) and classic.deflection_frames == {
        "SuspensionDeflection": tuple((i, f"Deflection_{c}") for i, c in enumerate(CORNERS))}
    assert fd.sensors == BODY and fd.commands == ("DamperCmd",) * 4 and fd.deflection_frames == {}
    assert [fd.deflection_in_sensor_frame(i) for i in range(4)] == ["Deflection"] * 4
    assert fd.command_signals[2] == ("Voltage_RL", "SensorCounterEcho_RL", "FailSafe_RL")
    assert fd.corners_of("DamperCmd") == (0, 1, 2, 3) and fd.command_label(1) == "DamperCmd (FR)"
    assert Contract(FD_SECURED_DBC).signal_map == fd
    assert secured_variant(Contract(FD_DBC)) == "suspension_fd_secoc.dbc"
    assert secured_variant(Contract()) == "suspension_secoc.dbc"


def test_an_fd_contract_missing_a_corners_command_names_it(tmp_path):
    broken = tmp_path / "broken.dbc"
    broken.write_text(FD_DBC.read_text().replace("SensorCounterEcho_RR", "EchoRR"))
    with pytest.raises(ContractError, match="message DamperCmd_FL"):  # no four-corner frame: the classic map's needs
        Contract(broken)
    wrong = tmp_path / "wrong.dbc"
    wrong.write_text(FD_DBC.read_text().replace("E2EDataId : 39|32@0+", "E2EDataId : 39|16@0+"))
    with pytest.raises(ContractError, match="E2E Profile 4 needs the big-endian header"):
        Contract(wrong)


def test_a_sensor_row_reaches_the_law_input_and_a_command_the_plant_over_fd():
    """The plant packs each corner's rows (deflection included) in its FD frame; the ECU reads the
    law inputs back and answers with the one four-corner command frame, which the plant takes."""
    from harness import FakeBus

    from mr_hil.canbus.port import BusPort
    from mr_hil.controller.config import load_calibration
    from mr_hil.controller.laws import make_law
    from mr_hil.controller.runtime import ECU
    from mr_hil.plant.runtime import PlantFrames, PlantRun

    contract = Contract(FD_DBC)
    cal = load_calibration()
    plant_bus, ecu_bus = FakeBus(), FakeBus()
    frames = PlantFrames(BusPort(plant_bus, contract, "PLANT"), PlantRun(1, True, 7, 2.0),
                         failsafe_voltage_v=cal.failsafe_voltage_v)
    rows = 0.01 * np.arange(1, 21).reshape(5, 4)  # distinct per row and corner, all in range
    frames.send_sensors(rows, faults=False)
    assert [m.is_fd and m.bitrate_switch for m in plant_bus.sent] == [True] * 4
    ecu = ECU(contract, make_law("skyhook", cal), cal, 500.0, port=BusPort(ecu_bus, contract, "ECU"))
    ecu_bus.inbox = list(plant_bus.sent)
    ecu.read(0.0)
    ecu.update(0.0)
    resolution = np.array([[contract[BODY[0]].signals[s].scale] for s in SENSOR_SIGNALS])
    assert np.all(np.abs(ecu.inputs - rows[:4]) <= resolution / 2) and not ecu.failsafe_mask.any()
    deflection = [contract.db.decode_message(m.arbitration_id, m.data)["Deflection"] for m in plant_bus.sent]
    assert deflection == pytest.approx(rows[4], abs=1e-4)
    ecu.write(0.0)
    sent = [m for m in ecu_bus.sent if m.arbitration_id == contract["DamperCmd"].frame_id]
    assert len(sent) == 1 and sent[0].is_fd
    plant_bus.inbox = list(ecu_bus.sent)
    frames.drain(0.0)
    assert frames.command_voltage() == pytest.approx(ecu.voltages, abs=5e-4)
    echoes = [frames.parser.values["DamperCmd"][f"SensorCounterEcho_{c}"] for c in CORNERS]
    assert echoes == list(frames.sensor_counters)


def test_a_range_fault_on_any_fd_sensor_signal_is_rejected():
    """Every sensor signal's DBC range is narrower than its raw range (the sender saturates at the
    range), so --fault range, which writes a raw extreme and a valid CRC, is always caught."""
    from mr_hil.plant.faults import FaultInjector, parse_faults

    contract = Contract(FD_DBC)
    packer, parser = Packer(contract), Parser(contract)
    injector = FaultInjector(parse_faults("range=1"), seed=2)
    for _ in range(100):
        frame_id, data = packer.pack("BodySensor_RR", SENSORS)
        bad, _ = injector.sensor_frame(contract["BodySensor_RR"], data, 0.0)
        assert e2e.p04.e2e_p04_check(bytearray(bad), contract["BodySensor_RR"].data_id, length=20)
        assert parser.parse(frame_id, bad) is None
    assert parser.rejected == {"range": 100}
