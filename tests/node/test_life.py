"""The process life both bus processes share: setup errors in one line (with the hint a user needs),
SIGTERM as Ctrl-C, one verdict shape and one exit-code mapping."""

import os
import signal

import pytest

from mr_hil.canbus.bus import BusOptions
from mr_hil.canbus.secoc import new_key_file
from mr_hil.dbc.contract import DEFAULT_DBC
from mr_hil.node.life import (
    EXIT_CLEAN,
    EXIT_DEGRADED,
    EXIT_INVALID,
    SECOND_NODE_HINT,
    NodeSettings,
    SetupError,
    exit_code,
    interrupt_on_sigterm,
    verdict,
)
from mr_hil.node import life
from mr_hil.node.process import NodeProcess


@pytest.mark.parametrize("node", ["ECU", "PLANT"])
def test_a_key_with_a_contract_that_authenticates_nothing_names_the_one_that_does(tmp_path, node):
    key = new_key_file(tmp_path / "k.key")
    process = NodeProcess(NodeSettings(node, BusOptions(), dbc=str(DEFAULT_DBC), key_file=str(key)))
    with pytest.raises(SetupError, match="authenticates nothing this receiver takes.*; the authenticated contract "
                                         "is suspension_secoc.dbc$"):
        process.open()
    assert process.bus is None  # refused before the bus was opened


def test_a_key_alone_takes_the_authenticated_contract(tmp_path):
    key = new_key_file(tmp_path / "k.key")
    process = NodeProcess(NodeSettings("ECU", BusOptions(), key_file=str(key)))
    assert process.contract.path.endswith("suspension_secoc.dbc") and process.auth is not None
    assert process.command_rate_hz == 250.0


def test_setup_problems_are_setup_errors(tmp_path):
    with pytest.raises(SetupError, match="no such key file"):
        NodeProcess(NodeSettings("ECU", BusOptions(), key_file=str(tmp_path / "missing.key")))
    process = NodeProcess(NodeSettings("ECU", BusOptions(), bus_load_limit_pct=1.0))
    with pytest.raises(SetupError, match="exceeds the 1 % limit"):
        process.check_bus_load(controller_rate_hz=500.0)
    process = NodeProcess(NodeSettings("ECU", BusOptions(interface="virtual", port=70000)))
    with pytest.raises(SetupError, match="--port 70000 is not a UDP port"):
        process.open()


def test_sigterm_is_an_interrupt():
    previous = interrupt_on_sigterm()
    try:
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGTERM)  # the handler runs as soon as the call returns
    finally:
        signal.signal(signal.SIGTERM, previous)


def test_one_verdict_shape_and_one_exit_code_mapping():
    clean, degraded = verdict([]), verdict(["a", "b"], hint="; try x")
    invalid = verdict(["ignored"], invalid="a second plant", hint=SECOND_NODE_HINT)
    assert clean == {"clean": True, "invalid": False, "reasons": [], "line": "run clean"}
    assert degraded["line"] == "run DEGRADED: a; b; try x" and not degraded["clean"]
    assert invalid["line"].startswith("run INVALID, stopped: a second plant; give each bench its own port")
    assert [exit_code(v, interrupted=False) for v in (clean, degraded, invalid)] == [EXIT_CLEAN, EXIT_DEGRADED,
                                                                                   EXIT_INVALID]
    assert exit_code(degraded, interrupted=True) == EXIT_CLEAN  # Ctrl-C is a clean stop
    assert exit_code(invalid, interrupted=True) == EXIT_INVALID


def test_steal_is_read_from_the_proc_stat_steal_column(tmp_path):
    """The eighth number of /proc/stat's cpu line is steal, in clock ticks: a wrong column would give
    user or idle time (large, and growing on any machine) instead."""
    stat = tmp_path / "stat"
    stat.write_text("cpu  1887121 21 184733 2121303 4911 0 5076 4317 0 0\ncpu0 1 2 3 4 5 6 7 8 0 0\n")
    assert life.steal_ms(str(stat)) == pytest.approx(4317 * 1000.0 / os.sysconf("SC_CLK_TCK"))
    stat.write_text("cpu  1 2 3\n")  # an old kernel without the column
    assert life.steal_ms(str(stat)) is None
    assert life.steal_ms(str(tmp_path / "absent")) is None
    here = life.steal_ms()
    assert here is None or here >= 0


def test_a_degraded_real_time_verdict_names_the_hypervisors_share_when_it_took_any():
    assert life.realtime_hint(None) == life.realtime_hint(0.0) == "; on a loaded machine try --lockstep"
    assert "the hypervisor took 42 ms" in life.realtime_hint(41.6) and life.realtime_hint(41.6).endswith("--lockstep")
