"""Opening the bus: the documented fallback without configuration, hop limit 0 whatever the
configuration says, free ports, and the real processes on a machine with no python-can setup."""

import ipaddress
import json
import os
import socket
import subprocess
import sys

import pytest

from mr_hil.canbus.bus import (
    BusError,
    BusOptions,
    bus_config,
    describe,
    free_port,
    multicast_socket,
    open_bus,
    python_can_config,
    socket_hop_limit,
)


def options(bus=None, channel=None, port=None, hop_limit=0):
    return BusOptions(interface=bus, channel=channel, port=port, hop_limit=hop_limit)


@pytest.fixture
def no_can_config(tmp_path, monkeypatch):
    """An empty HOME and no CAN_* variables: a machine where python-can was never configured."""
    home = tmp_path / "home"
    home.mkdir()
    monkeypatch.setenv("HOME", str(home))
    for name in list(os.environ):
        if name.startswith("CAN_"):
            monkeypatch.delenv(name)
    return home


def canrc(home, **entries):
    (home / ".canrc").write_text("[default]\n" + "".join(f"{k} = {v}\n" for k, v in entries.items()))


def assert_host_local(bus):
    sock = multicast_socket(bus)
    assert sock is not None
    assert socket_hop_limit(sock) == 0  # the kernel delivers what it sends on this host only
    if sock.family == socket.AF_INET:  # and the raw option agrees (the check the kernel applies)
        assert sock.getsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL) == 0
    address = ipaddress.ip_address(sock.getsockname()[0])
    assert address.is_unspecified or address.is_loopback or address.is_multicast, address


def test_no_configuration_falls_back_to_virtual_and_config_is_refused(no_can_config):
    assert python_can_config() == {}
    cfg = bus_config(options())
    assert (cfg["interface"], cfg["channel"], cfg["hop_limit"], cfg["source"]) == ("udp_multicast", "239.74.163.2", 0,
                                                                                   "virtual")
    with pytest.raises(BusError, match="--bus config: python-can's configuration names no interface"):
        bus_config(options("config"))


def test_virtual_bus_socket_is_host_local(no_can_config):
    bus = open_bus(options("virtual", port=free_port()))
    try:
        assert_host_local(bus)
    finally:
        bus.shutdown()


@pytest.mark.parametrize("bus_option", [None, "config"])
def test_canrc_naming_udp_multicast_gets_hop_limit_0(no_can_config, bus_option):
    port = free_port()
    canrc(no_can_config, interface="udp_multicast", channel="239.74.163.2", port=port, hop_limit=1)
    cfg = bus_config(options(bus_option))
    assert (cfg["source"], cfg["port"], cfg["hop_limit"]) == ("config", port, 0)
    bus = open_bus(options(bus_option))
    try:
        assert_host_local(bus)
    finally:
        bus.shutdown()
    assert "hop limit 0, host-local" in describe(options(bus_option))


def test_can_interface_variable_naming_udp_multicast_gets_hop_limit_0(no_can_config, monkeypatch):
    monkeypatch.setenv("CAN_INTERFACE", "udp_multicast")
    monkeypatch.setenv("CAN_CHANNEL", "239.74.163.2")
    monkeypatch.setenv("CAN_CONFIG", json.dumps({"port": free_port(), "hop_limit": 3}))
    bus = open_bus(options())
    try:
        assert_host_local(bus)
    finally:
        bus.shutdown()


def test_ipv6_group_from_configuration_gets_hop_limit_0(no_can_config):
    canrc(no_can_config, interface="udp_multicast", port=free_port())  # python-can's default group is IPv6
    try:
        bus = open_bus(options())
    except BusError as exc:  # pragma: no cover - a host without IPv6 multicast
        pytest.skip(f"no IPv6 multicast here: {exc}")
    try:
        assert multicast_socket(bus).family == socket.AF_INET6
        assert_host_local(bus)
    finally:
        bus.shutdown()


def test_reaching_other_hosts_takes_an_explicit_hop_limit(no_can_config):
    # Resolved only, never opened: a hop limit above 0 would put frames on the network.
    assert bus_config(options("virtual", hop_limit=1))["hop_limit"] == 1
    assert "LEAVES THIS HOST" in describe(options("virtual", hop_limit=1))
    with pytest.raises(BusError, match="--hop-limit 256 is not a hop limit"):
        bus_config(options("virtual", hop_limit=256))


def test_bad_configuration_and_options_are_one_line_errors(no_can_config, monkeypatch):
    monkeypatch.setenv("CAN_INTERFACE", "nonsense")
    with pytest.raises(BusError, match="names interface 'nonsense', which is not a python-can interface"):
        bus_config(options())
    monkeypatch.delenv("CAN_INTERFACE")
    with pytest.raises(BusError, match="--channel 192.0.2.7 is not an IPv4 multicast group"):
        bus_config(options("virtual", channel="192.0.2.7"))
    with pytest.raises(BusError, match="--channel 192.0.2.7 is not a multicast group"):
        bus_config(options("udp_multicast", channel="192.0.2.7"))
    with pytest.raises(BusError, match="--port 70000 is not a UDP port"):
        bus_config(options("virtual", port=70000))


def test_free_port_is_not_in_use():
    port = free_port()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", port))  # exclusive bind: fails if any socket holds the port
    out = subprocess.run([sys.executable, "-m", "mr_hil.cli.bus", "--free-port"], capture_output=True, text=True, timeout=30)
    assert out.returncode == 0 and 1024 <= int(out.stdout) <= 65535


# -- the real commands on a machine with no python-can configuration ---------------------------

def clean_env(home):
    env = {k: v for k, v in os.environ.items() if not k.startswith("CAN_")}
    env.update(HOME=str(home), CI="true", PYTHONUNBUFFERED="1")
    return env


def run_pair(tmp_path, home, plant_bus_args, controller_bus_args):
    env = clean_env(home)
    ctrl = subprocess.Popen([sys.executable, "-m", "mr_hil.cli.controller", "--once", "--law", "pid", "--out", tmp_path / "c",
                             *controller_bus_args], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    try:
        plant = subprocess.run([sys.executable, "-m", "mr_hil.cli.plant_emulator", "--road", "bump1", "--lockstep",
                                "--duration", "0.1", "--wait", "30", "--out", tmp_path / "p", *plant_bus_args],
                               capture_output=True, text=True, env=env, timeout=90)
        c_out, _ = ctrl.communicate(timeout=30)
    finally:
        ctrl.kill()
        ctrl.wait()
    assert plant.returncode == 0, plant.stdout + plant.stderr
    assert ctrl.returncode == 0, c_out
    assert "Traceback" not in plant.stderr + c_out
    return json.loads((tmp_path / "p" / "summary.json").read_text()), c_out


def test_commands_without_bus_and_without_configuration_use_the_virtual_bus(tmp_path, no_can_config):
    port = str(free_port())
    summary, c_out = run_pair(tmp_path, no_can_config, ["--port", port], ["--port", port])
    assert summary["bus"] == f"virtual bus (udp_multicast 239.74.163.2:{port}, hop limit 0, host-local)"
    assert "on the virtual bus" in c_out


def test_commands_without_bus_use_a_canrc(tmp_path, no_can_config):
    port = free_port()
    canrc(no_can_config, interface="udp_multicast", channel="239.74.163.2", port=port)
    summary, _ = run_pair(tmp_path, no_can_config, [], [])
    assert summary["bus"].endswith("(python-can configuration)") and f":{port}," in summary["bus"]


@pytest.mark.parametrize("command", [["mr_hil.cli.controller"], ["mr_hil.cli.plant_emulator", "--road", "bump1"]])
def test_bus_config_without_configuration_is_a_usage_error(tmp_path, no_can_config, command):
    out = subprocess.run([sys.executable, "-m", *command, "--bus", "config", "--out", tmp_path],
                         capture_output=True, text=True, env=clean_env(no_can_config), timeout=60)
    assert out.returncode == 2, out.stdout + out.stderr
    assert "Traceback" not in out.stderr
    assert out.stderr.strip().splitlines()[-1].endswith(
        "error: --bus config: python-can's configuration names no interface (set one in ~/.canrc or CAN_INTERFACE, "
        "or use --bus virtual) (see " + ("controller" if command[0].endswith("controller") else "plant-emulator")
        + " --help)")
