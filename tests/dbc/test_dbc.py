"""The bus contract: strict DBC, E2E counter and CRC, whole-frame rejection, bus load."""

import math

import cantools
import numpy as np
import pytest

from mr_hil.canbus.busload import BUS_LOAD_LIMIT, bus_load, check_bus_load, frame_bits_worst_case
from mr_hil.canbus.codec import ContractError, FrameRejected, Packer, Parser, crc8_sae_j1850
from mr_hil.dbc import COMMANDS, REQUIRED_SIGNALS
from mr_hil.dbc.contract import DEFAULT_DBC, Contract


@pytest.fixture(scope="module")
def contract():
    return Contract()


def random_values(codec, rng):
    values = {}
    for s in codec.data_signals:
        lo, hi = s.minimum, s.maximum
        values[s.name] = round(rng.uniform(lo, hi) / s.scale) * s.scale
    return values


def test_loads_strict_with_every_required_message(contract):
    db = cantools.database.load_file(str(DEFAULT_DBC), strict=True)
    names = {m.name for m in db.messages}
    assert set(REQUIRED_SIGNALS) <= names
    assert contract.bitrate == 1_000_000
    assert all(m.length <= 8 for m in db.messages)  # classic CAN
    assert len([n for n in names if n.startswith("DamperCmd_")]) == 4
    for codec in contract.codecs.values():
        assert codec.cycle_time_s > 0 and codec.data_id > 0
    assert len({c.data_id for c in contract.codecs.values()}) == len(contract.codecs)


def test_crc8_sae_j1850_check_value():
    assert crc8_sae_j1850(b"123456789") == 0x4B  # the catalogued check value of CRC-8/SAE-J1850


def test_round_trip_every_message(contract):
    rng = np.random.default_rng(0)
    packer, parser = Packer(contract), Parser(contract)
    for codec in contract.codecs.values():
        for _ in range(40):
            values = random_values(codec, rng)
            frame_id, data = packer.pack(codec.name, values)
            name, decoded = parser.check(frame_id, data)
            assert name == codec.name
            for key, value in values.items():
                assert decoded[key] == pytest.approx(value, abs=codec.signals[key].scale / 2 + 1e-12)


def test_compiled_codec_agrees_with_cantools(contract):
    rng = np.random.default_rng(1)
    for codec in contract.codecs.values():
        message = contract.db.get_message_by_name(codec.name)
        for _ in range(50):
            data = codec.encode(random_values(codec, rng), int(rng.integers(16)))
            ours = codec.decode_unchecked(data)
            theirs = message.decode(data, decode_choices=False)
            for key in ours:
                assert ours[key] == pytest.approx(theirs[key], abs=1e-9), (codec.name, key)


def test_counter_owned_by_packer_and_wraps(contract):
    packer, parser = Packer(contract), Parser(contract)
    counters = []
    for _ in range(20):
        _, values = parser.check(*packer.pack("DamperCmd_FL", {"Voltage": 1.0, "SensorCounterEcho": 0, "FailSafe": 0}))
        counters.append(values["AliveCounter"])
    assert counters == [i % 15 for i in range(20)]  # E2E Profile 1: 0..14, never 15


def test_repeated_counter_is_rejected_and_gaps_are_counted(contract):
    packer, parser = Packer(contract), Parser(contract)
    cmd = {"Voltage": 1.0, "SensorCounterEcho": 0, "FailSafe": 0}
    first = packer.pack("DamperCmd_FL", cmd)
    assert parser.parse(*first) is not None
    assert parser.parse(*first) is None  # the same frame again: frozen counter
    assert parser.rejected["counter"] == 1
    packer.pack("DamperCmd_FL", cmd)
    packer.pack("DamperCmd_FL", cmd)  # two frames lost on the way
    assert parser.parse(*packer.pack("DamperCmd_FL", cmd)) is not None
    assert parser.lost["DamperCmd_FL"] == 2


def test_any_single_bit_flip_is_rejected_whole(contract):
    rng = np.random.default_rng(2)
    for codec in contract.codecs.values():
        packer = Packer(contract)
        frame_id, data = packer.pack(codec.name, random_values(codec, rng))
        for bit in range(8 * len(data)):
            bad = bytearray(data)
            bad[bit // 8] ^= 1 << (bit % 8)
            parser = Parser(contract)
            with pytest.raises(FrameRejected) as err:
                parser.check(frame_id, bytes(bad))
            assert err.value.reason == "crc"


def test_length_unknown_id_and_range_are_rejected(contract):
    packer, parser = Packer(contract), Parser(contract)
    frame_id, data = packer.pack("DamperCmd_FL", {"Voltage": 1.0, "SensorCounterEcho": 0, "FailSafe": 0})
    assert parser.parse(frame_id, data + b"\x00") is None
    assert parser.parse(0x7FF, data) is None
    # A raw voltage of 4095 (40.95 V) is a valid CRC but outside the DBC range [0, 2.5].
    codec = contract["DamperCmd_FL"]
    word = int.from_bytes(data, "little") | (0xFFF << 12)
    bad = bytearray(word.to_bytes(4, "little"))
    bad[0] = codec.crc(bad)
    assert parser.parse(frame_id, bytes(bad)) is None
    assert dict(parser.rejected) == {"length": 1, "unknown_id": 1, "range": 1}


def test_sender_saturates_out_of_range_and_refuses_nan(contract):
    packer, parser = Packer(contract), Parser(contract)
    values = {"BodyAccel": 99.0, "BodyVelocity": -9.0, "BodyDisplacement": 0.01, "DeflectionRate": 0.0}
    _, decoded = parser.check(*packer.pack("BodySensor_FL", values))
    assert decoded["BodyAccel"] == pytest.approx(40.0) and decoded["BodyVelocity"] == pytest.approx(-2.0)
    with pytest.raises(ValueError, match="refusing to send nan"):
        packer.pack("BodySensor_FL", {**values, "BodyAccel": math.nan})


def test_contract_names_missing_messages_and_signals(tmp_path):
    text = DEFAULT_DBC.read_text()
    broken = text.replace("BO_ 288 PlantStatus", "BO_ 288 PlantState").replace(" SG_ Voltage :", " SG_ Volts :")
    path = tmp_path / "broken.dbc"
    path.write_text(broken)
    with pytest.raises(ContractError) as err:
        Contract(path)
    assert "message PlantStatus" in str(err.value) and "signal DamperCmd_FL.Voltage" in str(err.value)
    with pytest.raises(ContractError, match="no such DBC file"):
        Contract(tmp_path / "none.dbc")


def test_bus_load_at_default_rates(contract, capsys):
    assert frame_bits_worst_case(8) == 135 and frame_bits_worst_case(4) == 95 and frame_bits_worst_case(0) == 55
    load = contract.bus_load()
    print(load.table())
    assert load.fraction < BUS_LOAD_LIMIT
    check_bus_load(load)
    too_fast = contract.bus_load(controller_rate_hz=1000)
    with pytest.raises(ContractError, match=r"bus load 67\.\d % of 1000 kbit/s exceeds the 50 % limit"):
        check_bus_load(too_fast)
    # the generic bus_load knows no damper commands: the contract maps the controller rate onto them
    assert bus_load(contract) == load
    assert bus_load(contract, {name: 1e-3 for name in COMMANDS}) == too_fast
    assert {r.name for r in too_fast.rows if r.cycle_time_s == 1e-3} == set(COMMANDS)


def test_bus_load_table_command(capsys):
    from mr_hil.cli.busload import main

    assert main([]) == 0
    out = capsys.readouterr().out
    assert "DamperCmd_FL" in out and "48.6 %" in out
    assert main(["--controller-rate", "1000"]) == 1
    assert "67." in capsys.readouterr().out


def test_frames_are_e2e_profile_1_bit_for_bit(contract):
    """An independent AUTOSAR E2E Profile 1 implementation (autosar-e2e) accepts every frame we
    pack and computes the same bytes from the same counter (DATAID_BOTH, CRC byte 0, counter in
    the low nibble of byte 1, 0..14)."""
    from e2e.p01 import E2E_P01_DATAID_BOTH, e2e_p01_check, e2e_p01_protect

    rng = np.random.default_rng(5)
    for codec in contract.codecs.values():
        packer = Packer(contract)
        for _ in range(31):  # past the counter wrap
            _, data = packer.pack(codec.name, random_values(codec, rng))
            assert e2e_p01_check(bytearray(data), codec.data_id, data_id_mode=E2E_P01_DATAID_BOTH)
            theirs = bytearray(data)
            theirs[0] = 0
            e2e_p01_protect(theirs, codec.data_id, data_id_mode=E2E_P01_DATAID_BOTH, increment_counter=False)
            assert bytes(theirs) == data


def test_profile_1_crc_through_autosar_crc_library_calls():
    """E2E_P01Protect's own formulation: Crc_CalculateCRC8(x, n, start, FALSE) runs the register
    from start ^ 0xFF; the chain over DataId low, high and the data is XORed with 0xFF at the end."""
    from mr_hil.canbus.codec import crc8_e2e_p01

    def crc_calculate_crc8_not_first(data, start):
        return crc8_sae_j1850(data, crc=start ^ 0xFF)

    rng = np.random.default_rng(6)
    for _ in range(200):
        data_id, data = int(rng.integers(1 << 16)), bytes(rng.integers(0, 256, int(rng.integers(0, 8))).tolist())
        crc = crc_calculate_crc8_not_first(bytes([data_id & 0xFF]), 0xFF)
        crc = crc_calculate_crc8_not_first(bytes([data_id >> 8]), crc)
        crc = crc_calculate_crc8_not_first(data, crc) ^ 0xFF
        assert crc8_e2e_p01(data_id, data) == crc


def test_counter_value_15_is_refused(contract):
    packer, parser = Packer(contract), Parser(contract)
    codec = contract["DamperCmd_FL"]
    _, data = packer.pack("DamperCmd_FL", {"Voltage": 1.0, "SensorCounterEcho": 0, "FailSafe": 0})
    bad = bytearray(data)
    bad[1] = (bad[1] & 0xF0) | 15
    bad[0] = codec.crc(bad)
    with pytest.raises(FrameRejected, match="alive counter 15 is outside 0..14") as err:
        parser.check(codec.frame_id, bytes(bad))
    assert err.value.reason == "counter"


def test_damper_voltage_range_is_what_the_dampers_accept(contract, params):
    """The contract carries 0..V_max of the shipped damper, and a command beyond it is rejected."""
    for c in ("FL", "FR", "RL", "RR"):
        s = contract[f"DamperCmd_{c}"].signals["Voltage"]
        assert (s.minimum, s.maximum, s.unit) == (0.0, params.lugre.voltage_max_v, "V")
    codec = contract["DamperCmd_FL"]
    word = 251 << 12 | 1 << 8  # 2.51 V, counter 1
    bad = bytearray(word.to_bytes(4, "little"))
    bad[0] = codec.crc(bad)
    with pytest.raises(FrameRejected) as err:
        Parser(contract).check(codec.frame_id, bytes(bad))
    assert err.value.reason == "range"


def test_one_order_for_kernel_rows_signals_and_law_inputs():
    """Row j of the plant kernel's sensors is BodySensor signal j is law input j (the signal map)."""
    from mr_hil.controller import law_kernel as lk
    from mr_hil.controller.laws import INPUTS
    from mr_hil.dbc import BODY, LAW_INPUTS, SENSOR_SIGNALS
    from mr_hil.plant import kernel as pk
    from mr_hil.plant.simulate import SENSOR_KEYS

    plant_rows = (pk.BODY_DISP, pk.BODY_VEL, pk.BODY_ACCEL, pk.DEFLECTION_RATE)
    law_rows = (lk.BODY_DISP, lk.BODY_VEL, lk.BODY_ACCEL, lk.DEFLECTION_RATE)
    assert plant_rows == law_rows == tuple(range(len(SENSOR_SIGNALS)))
    assert SENSOR_SIGNALS == ("BodyDisplacement", "BodyVelocity", "BodyAccel", "DeflectionRate")
    assert LAW_INPUTS == ("body_disp_m", "body_vel_m_s", "body_accel_m_s2", "deflection_rate_m_s")
    assert lk.INPUTS is LAW_INPUTS and INPUTS is LAW_INPUTS and SENSOR_KEYS[: len(LAW_INPUTS)] == LAW_INPUTS
    assert pk.DEFLECTION not in plant_rows  # the deflection goes out in SuspensionDeflection, not to the law
    assert all(REQUIRED_SIGNALS[name] == SENSOR_SIGNALS for name in BODY)


def test_a_sensor_row_reaches_the_law_input_of_the_same_name(contract):
    """The plant packs a corner's kernel rows with the map, the ECU reads them back with it:
    row j of corner i arrives as input j of corner i (within the DBC resolution)."""
    from harness import FakeBus

    from mr_hil.canbus.port import BusPort
    from mr_hil.controller.config import load_calibration
    from mr_hil.controller.laws import make_law
    from mr_hil.controller.runtime import ECU
    from mr_hil.dbc import BODY, SENSOR_SIGNALS
    from mr_hil.plant.runtime import PlantFrames, PlantRun

    cal = load_calibration()
    plant_bus, ecu_bus = FakeBus(), FakeBus()
    frames = PlantFrames(BusPort(plant_bus, contract, "PLANT"), PlantRun(1, True, 7, 2.0),
                         failsafe_voltage_v=cal.failsafe_voltage_v)
    rows = np.zeros((5, 4))
    rows[:4] = 0.01 * np.arange(1, 17).reshape(4, 4)  # distinct per row and corner, all in range
    frames.send_sensors(rows, faults=False)
    ecu = ECU(contract, make_law("skyhook", cal), cal, 500.0, port=BusPort(ecu_bus, contract, "ECU"))
    ecu_bus.inbox = list(plant_bus.sent)
    ecu.read(0.0)
    ecu.update(0.0)
    resolution = np.array([[contract[BODY[0]].signals[s].scale] for s in SENSOR_SIGNALS])
    assert np.all(np.abs(ecu.inputs - rows[:4]) <= resolution / 2)
    assert not ecu.failsafe_mask.any()


@pytest.mark.parametrize("secured", [False, True])
def test_the_compiled_quantize_is_the_codecs_encode_and_decode(secured):
    """offline.loop_kernel.quantize over Contract.quantization() == decode(encode(v)), for every
    quantized signal (the four sensors and the voltage of each corner), in and out of range."""
    from hypothesis import given, settings
    from hypothesis import strategies as st

    from mr_hil.dbc import BODY, COMMAND_SIGNAL, COMMANDS, Q_COMMAND, SENSOR_SIGNALS
    from mr_hil.offline.loop_kernel import quantize

    contract = Contract(secured=secured)
    table = contract.quantization()
    rows = [(i, j, BODY[i], s) for i in range(4) for j, s in enumerate(SENSOR_SIGNALS)]
    rows += [(i, Q_COMMAND, COMMANDS[i], COMMAND_SIGNAL) for i in range(4)]

    @settings(max_examples=300, deadline=None)
    @given(st.sampled_from(rows), st.floats(-2.0, 2.0), st.integers(0, 14))
    def check(row, where, counter):
        i, j, message, signal = row
        codec = contract[message]
        s = codec.signals[signal]
        value = s.minimum + (s.maximum - s.minimum) * (where + 0.5)  # half a range beyond either end
        values = {d.name: max(d.minimum or 0.0, 0.0) for d in codec.data_signals} | {signal: value}
        decoded = codec.decode_unchecked(codec.encode(values, counter))[signal]
        assert quantize(table[i, j], value) == decoded, (message, signal, value)

    check()
