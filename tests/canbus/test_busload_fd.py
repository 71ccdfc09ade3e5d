"""CAN FD bus load: the worst-case formula of mr_hil.canbus.busload against frames counted by hand
and against a bit-level stuffer, the two bit rates, and the command line."""

import subprocess
import sys

import pytest

from mr_hil.canbus.busload import check_bus_load, fd_frame_bits_worst_case, frame_bits_worst_case
from mr_hil.canbus.codec import ContractError
from mr_hil.cli import busload as cli
from mr_hil.dbc.contract import FD_DBC, FD_SECURED_DBC, Contract


def test_fd_frames_counted_by_hand():
    # 24 bytes, 11-bit id: arbitration SOF 1 + id 11 + RRS, IDE, FDF, res, BRS 5 = 17 bits, with
    # floor(16 / 4) = 4 stuff bits, + 13 (CRC delimiter, ACK, ACK delimiter, EOF 7, IFS 3) = 34;
    # data ESI + DLC 5 + 192 + stuff floor((17 + 5 + 192 - 1) / 4) - 4 = 49 + stuff count 4 + CRC-21
    # + 7 fixed stuff bits = 278.
    assert fd_frame_bits_worst_case(24) == (34, 278)
    # 8 bytes: data 5 + 64 + (floor(85 / 4) - 4 = 17) + 4 + CRC-17 + 6 = 113
    assert fd_frame_bits_worst_case(8) == (34, 113)
    # 16 bytes is the last length with CRC-17: 5 + 128 + (floor(149 / 4) - 4 = 33) + 4 + 17 + 6 = 193
    assert fd_frame_bits_worst_case(16) == (34, 193)
    # 64 bytes: 5 + 512 + (floor(533 / 4) - 4 = 129) + 4 + 21 + 7 = 678
    assert fd_frame_bits_worst_case(64) == (34, 678)
    # 29-bit id: arbitration 36 bits + floor(35 / 4) = 8 stuff bits + 13 = 57; data 5 + 64 + (floor(104 / 4) - 8) + 27
    assert fd_frame_bits_worst_case(8, extended=True) == (57, 114)
    assert frame_bits_worst_case(8) == 135  # classic unchanged


def _stuffed(bits: list[int]) -> int:
    """Stuff bits a transmitter inserts into `bits` (after 5 equal bits, one of the other value,
    which starts the next run)."""
    count, run, last = 0, 0, None
    for b in bits:
        run = run + 1 if b == last else 1
        last = b
        if run == 5:
            count, last, run = count + 1, 1 - b, 1
    return count


@pytest.mark.parametrize("length", [0, 8, 20, 48, 64])
def test_dynamic_stuffing_bound_is_reached_and_never_exceeded(length):
    """The worst case floor((L - 1) / 4) over SOF..data is what the stuffer inserts for the
    pattern 5 equal bits then runs of 4, and no random frame gets more."""
    import random

    n = 17 + 5 + 8 * length
    worst = [0] * 5
    while len(worst) < n:  # after the stuff bit (1), four 1s make a run of 5 again, then four 0s ...
        worst += [1 - worst[-1]] * 4
    worst = worst[:n]
    bound = (n - 1) // 4
    assert _stuffed(worst) == bound
    rng = random.Random(length)
    assert all(_stuffed([rng.getrandbits(1) for _ in range(n)]) <= bound for _ in range(200))
    nominal, data = fd_frame_bits_worst_case(length)
    assert nominal + data - 13 - 17 - 5 - 8 * length - 4 - (17 if length <= 16 else 21) - (6 if length <= 16 else 7) \
        == bound


def test_fd_load_at_two_bit_rates():
    contract = Contract(FD_SECURED_DBC)
    load = contract.bus_load()
    assert (load.bitrate, load.data_bitrate) == (1_000_000, 2_000_000)
    row = next(r for r in load.rows if r.name == "BodySensor_FL")
    assert (row.dlc, row.bits, row.data_bits) == (20, 34, 238)
    assert row.frame_time_s(1e6, 2e6) == pytest.approx(34e-6 + 119e-6)
    assert load.fraction == pytest.approx(sum(r.frame_time_s(1e6, 2e6) / r.cycle_time_s for r in load.rows))
    slow = contract.bus_load(bitrate=500_000, data_bitrate=2_000_000)
    assert slow.fraction > load.fraction > contract.bus_load(data_bitrate=5_000_000).fraction
    check_bus_load(load)
    with pytest.raises(ContractError, match=r"of 500 kbit/s arbitration, 2000 kbit/s data exceeds the 50 % limit"):
        check_bus_load(slow)
    print(load.table())


def test_busload_command_line(capsys):
    assert cli.main(["--dbc", str(FD_DBC)]) == 0
    out = capsys.readouterr().out
    assert "DamperCmd" in out and "of the time at 1000 kbit/s arbitration, 2000 kbit/s data" in out
    assert cli.main(["--dbc", str(FD_SECURED_DBC), "--arbitration-bitrate", "500000",
                     "--data-bitrate", "2000000"]) == 1  # over the 50 % limit: exit 1
    for args, message in ((["--data-bitrate", "2000000"], "is a classic CAN contract"),
                          (["--dbc", str(FD_DBC), "--data-bitrate", "250000"], "below the arbitration bit rate")):
        done = subprocess.run([sys.executable, "-m", "mr_hil.cli.busload", *args], capture_output=True, text=True)
        assert done.returncode == 2 and message in done.stderr
