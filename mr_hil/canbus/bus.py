"""Opening the CAN bus for either process, the python-can way, never off this host by accident.

Which bus the options name:
- `--bus virtual`: the host-local cross-process bus, python-can's `udp_multicast` interface on
  an IPv4 multicast group (`--channel`, default 239.74.163.2) and UDP port (`--port`).
- `--bus config`: python-can's own configuration (~/.canrc, CAN_INTERFACE / CAN_CHANNEL, ...);
  refused with one line when it names no interface.
- no `--bus` (the controller, and the plant with `--lockstep`): python-can's configuration when
  it names an interface, else `virtual`.
- `--bus INTERFACE --channel CH`: any python-can interface (socketcan, pcan, vector, ...).
- `--bus unix`: the opt-in transport between this project's own processes (mr_hil.canbus.unixbus),
  Unix datagram sockets in the folder `--channel` (default: one per `--port`); not CAN, never a
  default, host-local by construction.

Whichever way a `udp_multicast` bus comes about (virtual, configuration or named), its multicast
hop limit (IPv4 TTL, IPv6 hop limit) is set to `--hop-limit`, default 0: the kernel then
delivers frames to the sockets of this host only. python-can's own default is 1 (the local
network), so a configuration file never decides this; reaching other hosts takes an explicit
`--hop-limit N`. The hop limit is read back from the socket after opening and a mismatch is
refused.

`free_port()` (or `python -m mr_hil.cli.bus --free-port`) names a UDP port no socket on this host uses,
so two benches on one host do not meet by accident.
"""

from __future__ import annotations

import ipaddress
import socket
import struct
from dataclasses import dataclass

VIRTUAL = "virtual"
CONFIG = "config"
UNIX = "unix"
MULTICAST = "udp_multicast"
VIRTUAL_GROUP = "239.74.163.2"  # python-can's own default IPv4 group
VIRTUAL_PORT = 43113  # python-can's own default port
HOST_LOCAL_HOP_LIMIT = 0
RECEIVE_BUFFER_BYTES = 4 * 1024 * 1024  # ride out bursts (about 256 frames fit by default)


class BusError(ValueError):
    """A bus that cannot be opened as asked (message names the argument and what is allowed)."""


@dataclass(frozen=True)
class BusOptions:
    """Which bus to open: --bus (None: python-can's configuration, else virtual), --channel, --port, --hop-limit."""

    interface: str | None = None
    channel: str | None = None
    port: int | None = None
    hop_limit: int = HOST_LOCAL_HOP_LIMIT


def free_port() -> int:
    """A UDP port that no socket on this host is bound to right now (the kernel's pick)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))  # no SO_REUSEADDR: the kernel skips ports a bench holds
        return probe.getsockname()[1]


def python_can_config() -> dict:
    """python-can's merged configuration (files and CAN_* variables); {} when it names no interface."""
    import can  # lazy: python-can costs 0.1 s; building a parser must stay cheap (--help)

    try:
        return dict(can.util.load_config())
    except can.CanInterfaceNotImplementedError:
        raw = {**can.util.load_file_config(), **can.util.load_environment_config()}
        named = raw.get("interface") or raw.get("bustype")
        if not named:
            return {}
        raise BusError(f"python-can's configuration (~/.canrc or CAN_INTERFACE) names interface {named!r}, "
                       f"which is not a python-can interface; allowed: {', '.join(sorted(can.VALID_INTERFACES))}") \
            from None
    except (ValueError, TypeError) as exc:
        raise BusError(f"python-can's configuration (~/.canrc or CAN_* variables) is invalid: {exc}") from None


def _multicast_group(group: str, option: str, ipv4_only: bool = False) -> str:
    """`group`, checked to be a multicast group (of IPv4 only: the virtual bus)."""
    needs, kind = (("the virtual bus needs an IPv4", "an IPv4 multicast group (224.0.0.0/4)") if ipv4_only else
                   ("a udp_multicast bus needs a", "a multicast group (IPv4 224.0.0.0/4 or IPv6 ff00::/8)"))
    try:
        address = ipaddress.ip_address(group)
    except ValueError:
        raise BusError(f"{option} {group!r} is not an IP address; {needs} multicast group such as {VIRTUAL_GROUP}") \
            from None
    if not address.is_multicast or (ipv4_only and address.version != 4):
        raise BusError(f"{option} {group} is not {kind}, e.g. {VIRTUAL_GROUP}")
    return group


def _check_port(port: int, option: str = "--port") -> int:
    if not 1 <= port <= 65535:
        raise BusError(f"{option} {port} is not a UDP port (1..65535)")
    return port


def bus_config(options: BusOptions, bitrate: int | None = None, fd: bool = False) -> dict:
    """The keyword arguments for can.Bus that the options resolve to (opens nothing); `fd`: a CAN FD
    contract (python-can's fd=True: a udp_multicast bus then carries FD frames).

    Always complete (`ignore_config` is set): what this returns is exactly what is opened.
    The key "source" says where it came from (virtual, config, option) and is not for can.Bus.
    """
    import can  # lazy: python-can costs 0.1 s (see python_can_config)

    hop_limit = options.hop_limit
    if not 0 <= hop_limit <= 255:
        raise BusError(f"--hop-limit {hop_limit} is not a hop limit (0..255; 0 keeps every frame on this host)")
    interface = options.interface
    if interface in (None, CONFIG):
        cfg = python_can_config()
        if cfg.get("interface"):
            cfg.update({k: v for k, v in (("channel", options.channel), ("port", options.port)) if v is not None})
            cfg["source"] = CONFIG
            if cfg["interface"] == MULTICAST:
                cfg.update(hop_limit=hop_limit, fd=fd)
                if cfg.get("channel") is not None:
                    _multicast_group(str(cfg["channel"]), "python-can's configured channel")
            return cfg
        if interface == CONFIG:
            raise BusError("--bus config: python-can's configuration names no interface (set one in ~/.canrc or "
                           "CAN_INTERFACE, or use --bus virtual)")
        interface = VIRTUAL
    if interface == UNIX:
        from .unixbus import default_folder  # lazy: only for --bus unix

        folder = options.channel or str(default_folder(_check_port(options.port or VIRTUAL_PORT)))
        return {"interface": UNIX, "channel": folder, "source": "option"}
    if interface == VIRTUAL:
        group = _multicast_group(options.channel or VIRTUAL_GROUP, "--channel", ipv4_only=True)
        return {"interface": MULTICAST, "channel": group, "port": _check_port(options.port or VIRTUAL_PORT),
                "hop_limit": hop_limit, "fd": fd, "source": VIRTUAL}
    if interface not in can.VALID_INTERFACES:
        raise BusError(f"--bus {interface!r} is not a python-can interface; allowed: virtual, config, unix, "
                       + ", ".join(sorted(can.VALID_INTERFACES)))
    kwargs = {"interface": interface, "source": "option"}
    if options.channel is not None:
        kwargs["channel"] = options.channel
    if interface == MULTICAST:
        if options.channel is not None:
            _multicast_group(options.channel, "--channel")
        kwargs.update(hop_limit=hop_limit, port=_check_port(options.port or VIRTUAL_PORT), fd=fd)
    else:
        if bitrate and interface != "virtual":
            kwargs["bitrate"] = bitrate
        if fd:
            kwargs["fd"] = True
    return kwargs


def describe(options: BusOptions) -> str:
    """One phrase naming the bus the options resolve to (for the start-up line and the outputs)."""
    try:
        cfg = bus_config(options)
    except BusError as exc:
        return f"unusable bus ({exc})"
    where = {CONFIG: " (python-can configuration)", VIRTUAL: "", "option": ""}[cfg["source"]]
    if cfg["interface"] == MULTICAST:
        reach = "host-local" if cfg["hop_limit"] == 0 else "LEAVES THIS HOST"
        group = cfg.get("channel") or "python-can's default group"
        name = "virtual bus (udp_multicast " if cfg["source"] == VIRTUAL else "udp_multicast bus ("
        return f"{name}{group}:{cfg.get('port', VIRTUAL_PORT)}, hop limit {cfg['hop_limit']}, {reach}){where}"
    if cfg["interface"] == UNIX:
        return f"unix datagram bus {cfg['channel']} (this project's processes only, host-local)"
    return f"{cfg['interface']} {cfg.get('channel') or ''}".strip() + where


def multicast_socket(bus) -> socket.socket | None:
    """The UDP socket under a udp_multicast bus (None for any other interface)."""
    return getattr(getattr(bus, "_multicast", None), "_socket", None)


def socket_hop_limit(sock: socket.socket) -> int:
    """The multicast hop limit the kernel applies to what this socket sends."""
    if sock.family == socket.AF_INET6:
        raw = sock.getsockopt(socket.IPPROTO_IPV6, socket.IPV6_MULTICAST_HOPS, 4)
    else:
        raw = sock.getsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 4)
    return raw[0] if len(raw) == 1 else struct.unpack("@i", raw)[0]


def open_bus(options: BusOptions, bitrate: int | None = None, fd: bool = False):
    """Open the bus the options name (a can.BusABC); `fd`: for CAN FD frames."""
    import can  # lazy: python-can costs 0.1 s (see python_can_config)

    cfg = bus_config(options, bitrate, fd)
    source = cfg.pop("source")
    if cfg["interface"] == UNIX:
        from .unixbus import UnixBus  # lazy: only for --bus unix

        try:
            return UnixBus(cfg["channel"])
        except OSError as exc:
            raise BusError(f"cannot open --bus unix in {cfg['channel']}: {exc.strerror or exc}") from None
    what = "the bus of python-can's configuration" if source == CONFIG else f"--bus {options.interface or VIRTUAL}"
    try:
        bus = can.Bus(ignore_config=True, **cfg)
    except (can.CanError, OSError, ValueError, TypeError) as exc:
        raise BusError(f"cannot open {what} ({cfg['interface']} {cfg.get('channel') or ''}): {exc}") from None
    sock = multicast_socket(bus)
    if sock is not None:
        actual = socket_hop_limit(sock)
        if actual != cfg["hop_limit"]:  # defence in depth: python-can must have set what we asked
            bus.shutdown()
            raise BusError(f"{what}: the socket's multicast hop limit is {actual}, not {cfg['hop_limit']}; refusing")
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECEIVE_BUFFER_BYTES)
        except OSError:
            pass
    return bus
