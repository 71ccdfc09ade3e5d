"""Opening the CAN bus for either process, the python-can way.

`--bus virtual` is the host-local cross-process bus: python-can's `udp_multicast` interface
on an IPv4 multicast group with hop limit (TTL) 0, so no frame ever leaves this machine.
`--bus INTERFACE --channel CH` is any python-can interface (socketcan, pcan, vector, ...).
`--bus config` (and, for the controller, no `--bus` at all) uses python-can's own
configuration (~/.canrc, CAN_INTERFACE / CAN_CHANNEL, ...); the controller falls back to
`virtual` when that names no interface.
"""

from __future__ import annotations

import argparse
import ipaddress

import can

VIRTUAL = "virtual"
CONFIG = "config"
VIRTUAL_GROUP = "239.74.163.2"  # python-can's own default IPv4 group
VIRTUAL_PORT = 43113
RECEIVE_BUFFER_BYTES = 4 * 1024 * 1024  # ride out bursts (about 256 frames fit by default)


class BusError(ValueError):
    """A bus that cannot be opened as asked (message names the argument and what is allowed)."""


def add_bus_arguments(ap: argparse.ArgumentParser, default_note: str = "") -> None:
    g = ap.add_argument_group("CAN bus")
    g.add_argument("--bus", metavar="INTERFACE", default=None,
                   help="'virtual' (host-local, between processes, no setup), 'config' (python-can's "
                        "configuration: ~/.canrc, CAN_INTERFACE), or any python-can interface (socketcan, pcan, "
                        "vector, ...)" + default_note)
    g.add_argument("--channel", metavar="CH", default=None,
                   help=f"interface channel; for virtual, the IPv4 multicast group (default {VIRTUAL_GROUP})")
    g.add_argument("--port", type=int, metavar="N", default=VIRTUAL_PORT,
                   help=f"UDP port of the virtual bus (default {VIRTUAL_PORT}); give each test bench its own")


def describe(ns: argparse.Namespace) -> str:
    if ns.bus in (None, CONFIG) and can.util.load_config().get("interface"):
        cfg = can.util.load_config()
        return f"{cfg['interface']} {cfg.get('channel') or ''} (python-can configuration)".strip()
    if ns.bus in (None, VIRTUAL):
        return f"virtual bus (udp_multicast {ns.channel or VIRTUAL_GROUP}:{ns.port}, hop limit 0)"
    return f"{ns.bus} {ns.channel or ''}".strip()


def _virtual(group: str, port: int) -> can.BusABC:
    try:
        address = ipaddress.ip_address(group)
    except ValueError:
        raise BusError(f"--channel {group!r} is not an IP address; the virtual bus needs an IPv4 multicast group "
                       f"such as {VIRTUAL_GROUP}") from None
    if address.version != 4 or not address.is_multicast:
        raise BusError(f"--channel {group} is not an IPv4 multicast group (224.0.0.0/4), e.g. {VIRTUAL_GROUP}")
    if not 1 <= port <= 65535:
        raise BusError(f"--port {port} is not a UDP port (1..65535)")
    bus = can.Bus(interface="udp_multicast", channel=group, port=port, hop_limit=0, fd=False)
    sock = getattr(getattr(bus, "_multicast", None), "_socket", None)
    if sock is not None:
        import socket

        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECEIVE_BUFFER_BYTES)
        except OSError:
            pass
    return bus


def open_bus(ns: argparse.Namespace, bitrate: int | None = None) -> can.BusABC:
    """Open the bus named by add_bus_arguments' options."""
    interface = ns.bus
    if interface in (None, CONFIG):
        configured = can.util.load_config().get("interface")
        if configured:
            try:
                return can.Bus()  # python-can's configuration, whole
            except (can.CanError, OSError, ValueError) as exc:
                raise BusError(f"cannot open the bus of python-can's configuration ({configured}): {exc}") from None
        if interface == CONFIG:
            raise BusError("--bus config: python-can's configuration names no interface (~/.canrc, CAN_INTERFACE)")
        interface = VIRTUAL
    if interface == VIRTUAL:
        return _virtual(ns.channel or VIRTUAL_GROUP, ns.port)
    if interface not in can.VALID_INTERFACES:
        raise BusError(f"--bus {interface!r} is not a python-can interface; allowed: virtual, "
                       + ", ".join(sorted(can.VALID_INTERFACES)))
    kwargs = {"interface": interface}
    if ns.channel is not None:
        kwargs["channel"] = ns.channel
    if interface == "udp_multicast":
        kwargs.update(hop_limit=0, port=ns.port, fd=False)  # host-local only, always
    elif bitrate and interface not in ("virtual",):
        kwargs["bitrate"] = bitrate
    try:
        return can.Bus(**kwargs)
    except (can.CanError, OSError, ValueError) as exc:
        raise BusError(f"cannot open --bus {interface} {ns.channel or ''}: {exc}") from None
