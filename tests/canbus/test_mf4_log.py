"""CAN logs in ASAM MDF4 (`--can-log FILE.mf4`): read back by python-can's MF4 reader and decoded
by asammdf's bus-logging extraction with the bench's DBC, which must give what cantools gives for
the same frames, signal for signal, message for message; complete after a run's end, Ctrl-C and
SIGTERM. The files are read with asammdf, python-can and cantools only, never the project's code."""

import json
import signal
import subprocess
import sys
from collections import Counter
from pathlib import Path

import can
import cantools
import numpy as np
import pytest
from asammdf import MDF
from harness import Listener

from mr_hil.canbus.mf4 import BlockMF4Writer
from mr_hil.canbus.secoc import new_key_file
from mr_hil.dbc.contract import SECURED_DBC, Contract

PLAIN_DBC = Contract().path


def decoded_by_cantools(db, frames, name: str, choices: bool) -> dict:
    """Every signal of message `name` over its frames in the log, as cantools decodes them."""
    frame_id = db.get_message_by_name(name).frame_id
    rows = [db.decode_message(frame_id, m.data, decode_choices=choices) for m in frames if m.arbitration_id == frame_id]
    return {sig: [row[sig] for row in rows] for sig in (rows[0] if rows else ())}


def check_asammdf_decodes_like_cantools(path, dbc_path, expected_messages) -> Counter:
    """asammdf's extraction with the DBC equals cantools on the frames python-can reads back:
    every signal of every message, physical values (scaling), raw values and the VAL_ labels of
    choices, and the frame times. Returns the frames per (message, direction)."""
    db = cantools.database.load_file(dbc_path)
    frames = list(can.LogReader(str(path)))
    mdf = MDF(path)
    ext = mdf.extract_bus_logging({"CAN": [(str(dbc_path), 0)]})
    start = mdf.header.start_time.timestamp()
    seen = {db.get_message_by_frame_id(m.arbitration_id).name for m in frames}
    assert seen == set(expected_messages), seen
    for message in db.messages:
        if message.name not in seen:
            continue
        physical = decoded_by_cantools(db, frames, message.name, choices=False)
        labels = decoded_by_cantools(db, frames, message.name, choices=True)
        assert set(physical) == {s.name for s in message.signals}  # every signal of the message
        times = np.array([m.timestamp - start for m in frames if m.arbitration_id == message.frame_id])
        for sig in message.signals:
            channel = f"{message.name}.{sig.name}"
            got = ext.get(channel, raw=sig.choices is not None)  # a VAL_ table: raw numbers, then the labels
            np.testing.assert_array_equal(got.samples, np.array(physical[sig.name]), err_msg=channel)
            np.testing.assert_allclose(got.timestamps, times, rtol=0, atol=1e-6, err_msg=channel)
            assert got.unit == (sig.unit or ""), channel
            if sig.choices is not None:
                text = ext.get(channel).samples
                assert [t.decode() for t in text] == [str(v) for v in labels[sig.name]], channel
    return Counter((db.get_message_by_frame_id(m.arbitration_id).name, "rx" if m.is_rx else "tx") for m in frames)


def check_complete(counts: Counter, stats: dict) -> None:
    """Every frame the node sent and took is in its log: the counts of its own statistics."""
    assert {n: k for (n, d), k in counts.items() if d == "tx"} == stats["frames_sent"]
    taken = Counter(stats["frames_received"]) + Counter(stats["frames_rejected"])
    assert {n: k for (n, d), k in counts.items() if d == "rx"} == dict(taken)
    assert stats["frames_ignored"] == 0


PLANT_MESSAGES = ("BodySensor_FL", "BodySensor_FR", "BodySensor_RL", "BodySensor_RR", "PlantStatus", "RunInfo",
                  "SuspensionDeflection")
ECU_MESSAGES = ("DamperCmd_FL", "DamperCmd_FR", "DamperCmd_RL", "DamperCmd_RR", "ControllerStatus")


@pytest.mark.parametrize("secured", [False, True], ids=["plain", "secoc"])
def test_lockstep_mf4_logs_of_both_processes_decode_in_asammdf_as_in_cantools(bench, tmp_path, secured):
    key = ("--key", new_key_file(tmp_path / "bench.key")) if secured else ()
    summary, stats = bench.run("--lockstep", "--duration", 1, "--can-log", tmp_path / "plant.mf4", *key,
                               controller_args=("--can-log", tmp_path / "ecu.mf4", *key))
    dbc = SECURED_DBC if secured else PLAIN_DBC
    messages = PLANT_MESSAGES + ECU_MESSAGES + (("SecOcSync",) if secured else ())
    for log, node_stats in ((tmp_path / "plant.mf4", summary["bus_statistics"]), (tmp_path / "ecu.mf4", stats)):
        counts = check_asammdf_decodes_like_cantools(log, dbc, messages)
        check_complete(counts, node_stats)
        data, name, _ = MDF(log).extract_attachment(0)
        assert (str(name), data) == (Path(dbc).name, Path(dbc).read_bytes())  # the DBC it was sent under
    assert summary["can_log"] == str(tmp_path / "plant.mf4") and summary["verdict"]["clean"]


def test_mf4_logs_are_complete_after_sigterm_and_ctrl_c(bench, tmp_path):
    """The plant stopped by SIGTERM, the ECU (serving, no --once) by Ctrl-C: both logs saved whole."""
    ecu = bench.controller("--can-log", tmp_path / "ecu.mf4", law="pid")
    plant = bench.plant("--lockstep", "--duration", 60, "--can-log", tmp_path / "plant.mf4")
    listener = Listener(bench.port)
    try:
        listener.poll_until_sim_time(0.5)
    finally:
        listener.close()
    plant.signal(signal.SIGTERM)
    code, out = plant.finish(timeout=60)
    assert code == 0, out
    ecu.signal(signal.SIGINT)
    e_code, e_out = ecu.finish(timeout=60)
    assert e_code in (0, 3), e_out
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["interrupted"] and 0.5 <= summary["duration_s"] < 60
    plant_counts = check_asammdf_decodes_like_cantools(tmp_path / "plant.mf4", PLAIN_DBC,
                                                       PLANT_MESSAGES + ECU_MESSAGES)
    check_complete(plant_counts, summary["bus_statistics"])
    ecu_counts = check_asammdf_decodes_like_cantools(tmp_path / "ecu.mf4", PLAIN_DBC, PLANT_MESSAGES + ECU_MESSAGES)
    check_complete(ecu_counts, json.loads((tmp_path / "controller_stats.json").read_text()))
    assert plant_counts[("BodySensor_FL", "tx")] > 250  # 0.5 s of sensor frames at least


def test_block_writer_keeps_every_frame_as_python_can_reads_it(tmp_path):
    """More frames than a block, every length, FD, error and remote frames: python-can's own MF4
    reader gives back what was logged (the block writer's records are python-can's layout)."""
    path = tmp_path / "bus.mf4"
    log = BlockMF4Writer(path, block=64)
    sent = [can.Message(timestamp=1000.0 + 1e-4 * i, arbitration_id=0x100 + i % 50, data=bytes(range(i % 9)),
                        is_extended_id=i % 7 == 0, is_rx=i % 3 == 0, channel=i % 2) for i in range(300)]
    sent.append(can.Message(timestamp=1000.04, arbitration_id=0x12345, data=bytes(range(20)), is_fd=True,
                            bitrate_switch=True, is_extended_id=True, is_rx=False))
    sent.append(can.Message(timestamp=1000.05, arbitration_id=0x7, is_remote_frame=True, dlc=3, is_extended_id=False))
    sent.append(can.Message(timestamp=1000.06, is_error_frame=True, arbitration_id=0x80, is_extended_id=True))
    for msg in sent:
        log(msg)
    log.stop()
    back = list(can.LogReader(str(path)))
    key = lambda m: (m.is_error_frame, m.is_remote_frame, m.timestamp)  # noqa: E731 - the reader gives one group, then the next
    assert len(back) == len(sent)
    for got, want in zip(sorted(back, key=key), sorted(sent, key=key)):
        assert got.timestamp == pytest.approx(want.timestamp, abs=1e-5)  # to a float's precision after a year
        assert (got.arbitration_id, got.is_extended_id, got.is_rx, got.is_fd, got.is_remote_frame, got.is_error_frame) \
            == (want.arbitration_id, want.is_extended_id, want.is_rx, want.is_fd, want.is_remote_frame,
                want.is_error_frame)
        if not (want.is_remote_frame or want.is_error_frame):
            assert (bytes(got.data), got.dlc, got.channel) == (bytes(want.data), want.dlc, want.channel or 0)
            assert got.bitrate_switch == want.bitrate_switch


def test_without_asammdf_an_mf4_log_is_refused_before_the_run():
    for module, args in (("mr_hil.cli.controller", ["--bus", "virtual"]),
                         ("mr_hil.cli.plant_emulator", ["--road", "bump1", "--bus", "virtual"])):
        code = (f"import sys; sys.modules['asammdf'] = None; from {module} import main; "
                f"sys.exit(main({args + ['--can-log', 'x/bus.mf4']!r}))")
        done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
        assert done.returncode == 2, done.stdout + done.stderr
        assert "--can-log x/bus.mf4: needs asammdf (pip install '.[mdf]')" in done.stderr.strip().splitlines()[-1]
