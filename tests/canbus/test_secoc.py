"""Authenticated damper commands at the codec level: forged, replayed and stale frames are
rejected whole and counted by reason; key files must be private."""

import os
import stat
import subprocess
import sys
import time

import pytest
from cryptography.hazmat.primitives import cmac
from cryptography.hazmat.primitives.ciphers import algorithms

from mr_hil.canbus.codec import ContractError, FrameRejected, Packer, Parser
from mr_hil.canbus.secoc import Authenticator, FreshnessUnavailable, KeyFileError, load_key, new_key_file
from mr_hil.dbc.contract import SECURED_DBC, Contract

KEY = bytes(range(16))
CMD = {"Voltage": 1.25, "SensorCounterEcho": 3, "FailSafe": 0}
RUN_ID = 0x0A1B2C3D


@pytest.fixture(scope="module")
def secured():
    return Contract(SECURED_DBC)


class Bench:
    """A plant (freshness master, verifier) and an ECU (sender) on the authenticated contract."""

    def __init__(self, contract, ecu_key=KEY):
        self.contract = contract
        self.plant_auth, self.ecu_auth = Authenticator(KEY), Authenticator(ecu_key)
        self.plant_auth.start_trip(RUN_ID)
        self.plant_tx = Packer(contract)
        self.plant_rx = Parser(contract, accept=contract.receives("PLANT"), authenticator=self.plant_auth)
        self.ecu_tx = Packer(contract, authenticator=self.ecu_auth)
        self.ecu_rx = Parser(contract, accept=contract.receives("ECU"), authenticator=self.ecu_auth)

    def sync(self, deliver=True):
        frame = self.plant_tx.pack("SecOcSync", self.plant_auth.sync_values())
        if deliver:
            assert self.ecu_rx.parse(*frame) is not None

    def command(self, name="DamperCmd_FL", **values):
        return self.ecu_tx.pack(name, {**CMD, **values})


def test_secured_frame_is_the_plain_frame_plus_freshness_and_mac(secured):
    bench = Bench(secured)
    bench.sync()
    frame_id, data = bench.command()
    plain_id, plain = Packer(Contract()).pack("DamperCmd_FL", CMD)
    assert (frame_id, len(data), data[:4]) == (plain_id, 8, plain)  # the authentic PDU is today's frame
    assert data[4] == 0  # the 8 low bits of message counter 0
    # The MAC is the first 3 bytes of AES-128-CMAC over DataId (big-endian) | PDU | 64-bit freshness.
    fv = RUN_ID << 32 | 1 << 16 | 0
    ref = cmac.CMAC(algorithms.AES(KEY))
    ref.update(secured["DamperCmd_FL"].data_id.to_bytes(2, "big") + plain + fv.to_bytes(8, "big"))
    assert data[5:] == ref.finalize()[:3]
    name, values = bench.plant_rx.check(frame_id, data)
    assert name == "DamperCmd_FL" and values["Voltage"] == pytest.approx(1.25)
    assert "SecOcMac" not in values and "SecOcFreshness" not in values


def test_forged_frame_with_valid_crc_and_counter_is_rejected_whole(secured):
    bench = Bench(secured)
    bench.sync()
    assert bench.plant_rx.parse(*bench.command()) is not None
    # A sender without the key: the E2E CRC and the alive counter are right, the MAC is not.
    forger = Bench(secured, ecu_key=bytes(16))
    forger.ecu_auth.on_sync({"RunId": RUN_ID, "ResetCounter": 1})
    forger.ecu_tx.pack("DamperCmd_FL", CMD)  # counter 0, as the genuine ECU used
    frame_id, forged = forger.command(Voltage=2.5)  # counter 1: the next one the plant expects
    codec = secured["DamperCmd_FL"]
    assert forged[0] == codec.crc(forged)
    with pytest.raises(FrameRejected, match="MAC does not verify") as err:
        bench.plant_rx.check(frame_id, forged)
    assert err.value.reason == "mac"
    assert bench.plant_rx.parse(frame_id, forged) is None
    # Nothing of it was taken: the genuine next frame (same counters) is accepted, no loss counted.
    name, values = bench.plant_rx.check(*bench.command())
    assert values["Voltage"] == pytest.approx(1.25) and values["AliveCounter"] == 1
    assert dict(bench.plant_rx.rejected) == {"mac": 1} and sum(bench.plant_rx.lost.values()) == 0


def test_replayed_frame_is_rejected_even_where_e2e_alone_accepts_it(secured):
    bench = Bench(secured)
    bench.sync()
    recorded = [bench.command() for _ in range(15)]  # alive counters 0..14
    plain = Contract()
    e2e_only = Parser(plain, accept=plain.receives("PLANT"))  # what CRC and counter alone decide
    for frame_id, data in recorded:
        assert bench.plant_rx.parse(frame_id, data) is not None
        assert e2e_only.parse(frame_id, data[:4]) is not None
    # Frame 0 played back: its alive counter (0) is the one E2E expects after 14, and its CRC is
    # right, so E2E alone takes it; the freshness shows it is a replay.
    frame_id, data = recorded[0]
    assert e2e_only.parse(frame_id, data[:4]) is not None
    with pytest.raises(FrameRejected, match="accepted before") as err:
        bench.plant_rx.check(frame_id, data)
    assert err.value.reason == "replayed"
    assert bench.plant_rx.parse(frame_id, data) is None and bench.plant_rx.parse(*recorded[7]) is None
    assert dict(bench.plant_rx.rejected) == {"replayed": 2}


def test_stale_freshness_is_rejected(secured):
    bench = Bench(secured)
    bench.sync()
    first, second = bench.command(), bench.command()
    assert bench.plant_rx.parse(*second) is not None  # the newer frame overtook the older one
    with pytest.raises(FrameRejected, match="older than the last accepted") as err:
        bench.plant_rx.check(*first)
    assert err.value.reason == "stale"
    # A sender that missed two SecOcSync frames keeps a freshness the plant no longer accepts.
    late = Bench(secured)
    late.sync()
    late.plant_tx.pack("SecOcSync", late.plant_auth.sync_values())  # reset 2, lost on the way
    late.plant_tx.pack("SecOcSync", late.plant_auth.sync_values())  # reset 3, lost as well
    with pytest.raises(FrameRejected) as err:
        late.plant_rx.check(*late.command())
    assert err.value.reason == "stale"


def test_freshness_follows_the_reset_counter_and_a_restarted_ecu_resyncs(secured):
    bench = Bench(secured)
    bench.sync()
    for _ in range(300):  # past the 8-bit wrap of the transmitted freshness
        assert bench.plant_rx.parse(*bench.command()) is not None
    bench.sync(deliver=False)  # the plant moved on; the ECU keeps the previous reset: still fresh
    assert bench.plant_rx.parse(*bench.command()) is not None
    bench.sync()  # the ECU adopts the new reset counter, message counter from 0
    assert bench.plant_rx.parse(*bench.command()) is not None
    # The ECU restarts: a new Authenticator, nothing remembered. After the next SecOcSync its
    # frames are fresh again (the plant's reset counter moved past the one the old ECU used).
    bench.ecu_auth = Authenticator(KEY)
    bench.ecu_tx = Packer(secured, authenticator=bench.ecu_auth)
    bench.ecu_rx = Parser(secured, accept=secured.receives("ECU"), authenticator=bench.ecu_auth)
    with pytest.raises(FreshnessUnavailable):
        bench.command()
    bench.sync()
    bench.plant_rx.reset("DamperCmd_FL")  # its alive counter starts again too
    assert bench.plant_rx.parse(*bench.command()) is not None
    assert dict(bench.plant_rx.rejected) == {}


def test_no_sync_no_command_and_the_counter_stays(secured):
    bench = Bench(secured)
    with pytest.raises(FreshnessUnavailable, match="no SecOcSync received yet"):
        bench.command()
    bench.sync()
    _, data = bench.command()
    assert data[1] & 0x0F == 0  # the refused attempt did not use an alive counter value


def test_every_single_bit_flip_of_a_secured_frame_is_rejected(secured):
    bench = Bench(secured)
    bench.sync()
    frame_id, data = bench.command()
    for bit in range(64):
        bad = bytearray(data)
        bad[bit // 8] ^= 1 << (bit % 8)
        with pytest.raises(FrameRejected) as err:
            bench.plant_rx.check(frame_id, bytes(bad))
        assert err.value.reason == ("crc" if bit < 32 else "mac")


def test_key_and_contract_must_agree(secured):
    with pytest.raises(ContractError, match="are authenticated; this receiver needs the key"):
        Parser(secured, accept=secured.receives("PLANT"))
    with pytest.raises(ContractError, match="is authenticated; this sender needs the key"):
        Packer(secured).pack("DamperCmd_FL", CMD)
    plain = Contract()
    with pytest.raises(ContractError, match="authenticates nothing this receiver takes"):
        Parser(plain, accept=plain.receives("PLANT"), authenticator=Authenticator(KEY))
    # An unauthenticated command (4 bytes) on the authenticated contract is the wrong length.
    bench = Bench(secured)
    frame_id, data = Packer(plain).pack("DamperCmd_FL", CMD)
    assert bench.plant_rx.parse(frame_id, data) is None and dict(bench.plant_rx.rejected) == {"length": 1}


def test_the_authenticated_contract_is_the_plain_one_plus_security(secured):
    plain = Contract()
    assert set(secured.codecs) == set(plain.codecs) | {"SecOcSync"}
    for name, codec in plain.codecs.items():
        other = secured[name]
        assert (other.frame_id, other.data_id, other.authentic_length) == (codec.frame_id, codec.data_id, codec.length)
        # authenticated commands are 8 bytes: at 1 Mbit/s they fit the 50 % bus-load limit at 250 Hz
        assert other.cycle_time_s == (2 * codec.cycle_time_s if other.secured else codec.cycle_time_s)
        assert {n: s for n, s in other.signals.items() if not n.startswith("SecOc")} == codec.signals
        assert other.secured == name.startswith("DamperCmd_")


def test_key_files(tmp_path):
    path = new_key_file(tmp_path / "bench.key")
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert len(load_key(path)) == 16
    with pytest.raises(KeyFileError, match="exists already"):
        new_key_file(path)
    os.chmod(path, 0o644)
    with pytest.raises(KeyFileError, match=r"can be read or written by others \(mode 0644\); make it private with: "
                                           r"chmod 600"):
        load_key(path)
    os.chmod(path, 0o600)
    path.write_text("not a key\n")
    with pytest.raises(KeyFileError, match="32 hexadecimal digits"):
        load_key(path)
    with pytest.raises(KeyFileError, match="no such key file"):
        load_key(tmp_path / "none.key")
    out = subprocess.run([sys.executable, "-m", "mr_hil.cli.key", "--new-key", tmp_path / "cli.key"], capture_output=True,
                         text=True, timeout=30)
    assert out.returncode == 0 and len(load_key(tmp_path / "cli.key")) == 16


def test_cost_per_frame_against_the_plain_codec(secured, capsys):
    """pack + check of one damper command, authenticated against plain, in the same run:
    alternating rounds, the best round of each (a shared machine only ever adds time)."""
    plain = Contract()
    bench = Bench(secured)
    bench.sync()
    sides = {"plain": (Packer(plain), Parser(plain, accept=plain.receives("PLANT"))),
             "authenticated": (bench.ecu_tx, bench.plant_rx)}
    best = dict.fromkeys(sides, float("inf"))
    n = 500
    for _ in range(15):
        for kind, (packer, parser) in sides.items():
            t0 = time.perf_counter()
            for _ in range(n):
                parser.parse(*packer.pack("DamperCmd_FL", CMD))
            best[kind] = min(best[kind], (time.perf_counter() - t0) / n)
    assert all(sum(parser.rejected.values()) == 0 for _, parser in sides.values())
    t_plain, t_sec = best["plain"], best["authenticated"]
    with capsys.disabled():
        print(f"\nDamperCmd pack + check: plain {t_plain * 1e6:.1f} us, authenticated {t_sec * 1e6:.1f} us "
              f"({t_sec / t_plain:.2f}x, +{(t_sec - t_plain) * 1e6:.1f} us per frame)")
    assert t_sec < 10 * t_plain  # two AES-CMACs (one per side) on top of the codec


def test_what_the_mac_costs_on_the_wire(secured):
    """Classic CAN keeps the frames at 8 bytes, but four 8-byte commands every 2 ms do not fit
    the 50 % budget at 1 Mbit/s: authenticated, the controller runs at 250 Hz (or the limit is
    raised on a bus without a wire)."""
    from mr_hil.canbus.busload import BUS_LOAD_LIMIT, check_bus_load

    plain = Contract().bus_load()
    at_500 = secured.bus_load(controller_rate_hz=500)
    at_250 = secured.bus_load(controller_rate_hz=250)
    assert round(100 * plain.fraction, 1) == 48.6
    assert round(100 * at_500.fraction, 1) == 56.7 and round(100 * at_250.fraction, 1) == 43.2
    with pytest.raises(ContractError, match=r"bus load 56\.7 % of 1000 kbit/s exceeds the 50 % limit"):
        check_bus_load(at_500)
    check_bus_load(at_250, BUS_LOAD_LIMIT)


def test_a_spoofer_and_a_recording_are_rejected_100_percent(secured, capsys):
    """2000 forged commands (right CRC and counters, random MACs) and a whole recorded stream
    played back: nothing accepted, everything counted by reason, the genuine stream unharmed."""
    import random

    bench = Bench(secured)
    bench.sync()
    rng = random.Random(7)
    codec = secured["DamperCmd_FL"]
    spoofer = Packer(Contract())  # computes CRC and counters like the genuine ECU
    recorded, genuine_ok = [], 0
    for i in range(2000):
        frame = bench.command()
        recorded.append(frame)
        genuine_ok += bench.plant_rx.parse(*frame) is not None
        frame_id, pdu = spoofer.pack("DamperCmd_FL", {**CMD, "Voltage": 2.5})
        forged = pdu + bytes([i & 0xFF]) + rng.randbytes(3)
        assert forged[0] == codec.crc(forged)
        assert bench.plant_rx.parse(frame_id, forged) is None
    for frame in recorded:
        assert bench.plant_rx.parse(*frame) is None
    assert genuine_ok == 2000
    assert dict(bench.plant_rx.rejected) == {"mac": 2000, "replayed": 2000}
    with capsys.disabled():
        print("\n2000 forged + 2000 replayed commands: 0 accepted; 2000 genuine: all accepted")
