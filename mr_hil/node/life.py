"""The life both bus processes share, from typed settings to an exit code (openpilot card.py style:
each process's body is its loop; opening, tuning and closing are here, once).

In order: the key (SecOC authenticator), the contract (its authenticated variant with a key), the
bus-load check, the parser and packer, the bus, the CAN log, the BusPort; then SIGTERM as Ctrl-C,
real-time tuning, start-up objects out of the collector; at the end the log stopped and the bus
shut down, whatever happened. A run ends in one verdict shape and one exit-code mapping.
"""

from __future__ import annotations

import gc
import signal
from dataclasses import dataclass

from mr_hil.canbus.bus import BusError, BusOptions, describe, open_bus
from mr_hil.canbus.busload import BusLoad, bus_load, check_bus_load
from mr_hil.canbus.codec import ContractError, Packer, Parser
from mr_hil.canbus.port import BusPort, open_can_log
from mr_hil.canbus.secoc import Authenticator, load_key
from mr_hil.dbc.contract import SECURED_DBC, Contract

from .loop import realtime_tuning

EXIT_CLEAN, EXIT_NO_PEER, EXIT_USAGE, EXIT_DEGRADED, EXIT_INVALID = 0, 1, 2, 3, 4


class SetupError(ValueError):
    """What stops a process before its run (a usage error, exit 2), in one line."""


def interrupt_on_sigterm():
    """SIGTERM from now on raises KeyboardInterrupt, as Ctrl-C does: one way to stop, one clean-up.
    Returns the previous handler (for signal.signal, to put it back)."""
    return signal.signal(signal.SIGTERM, _raise_interrupt)


def _raise_interrupt(signum, frame):
    raise KeyboardInterrupt


def say_unless(quiet: bool):
    """print, flushed (a script reads the lines as they come), or nothing with --quiet."""
    return (lambda *a: None) if quiet else (lambda *a: print(*a, flush=True))


def freeze_gc() -> None:
    """Start-up objects out of the collections: the loop allocates little, and scans nothing old."""
    gc.collect()
    gc.freeze()


@dataclass(frozen=True)
class NodeSettings:
    """One bus process's connection to the bench: contract, key, bus, log and how it runs."""

    node: str  # the contract's node name: "ECU" or "PLANT"
    bus: BusOptions
    dbc: str | None = None  # None: the shipped contract (its authenticated variant with a key)
    key_file: str | None = None
    can_log: str | None = None
    bus_load_limit_pct: float = 50.0
    rt_priority: int | None = None
    cpu: int | None = None


class NodeProcess:
    """The contract checked (constructor), then the bus opened (open) and closed in order (close).

    Every problem before the run is a SetupError with one line: key, contract, bus load, bus."""

    def __init__(self, settings: NodeSettings):
        self.settings = settings
        self.bench = describe(settings.bus)
        try:
            self.auth = None if settings.key_file is None else Authenticator(load_key(settings.key_file))
            self.contract = Contract(settings.dbc, secured=self.auth is not None)
        except (ContractError, ValueError) as exc:
            raise SetupError(str(exc)) from None
        self.load: BusLoad | None = None
        self.bus = self.can_log = self.port = None
        self.realtime: dict | None = None

    @property
    def command_rate_hz(self) -> float:
        """The contract's command cycle as a rate (500 Hz; 250 Hz authenticated)."""
        return 1.0 / self.contract.command_cycle_s

    def check_bus_load(self, controller_rate_hz: float | None = None) -> BusLoad:
        try:
            self.load = bus_load(self.contract, controller_rate_hz=controller_rate_hz)
            check_bus_load(self.load, self.settings.bus_load_limit_pct / 100)
        except ContractError as exc:
            raise SetupError(str(exc)) from None
        return self.load

    def codecs(self) -> tuple[Packer, Parser]:
        """This node's packer and parser, with the key; a key on a contract that authenticates
        nothing names the contract that does."""
        node, contract = self.settings.node, self.contract
        try:
            parser = Parser(contract, accept=contract.receives(node), authenticator=self.auth)
        except ContractError as exc:
            if self.auth is not None and not any(codec.secured for codec in contract.codecs.values()):
                raise SetupError(f"{exc}; the authenticated contract is {SECURED_DBC.name}") from None
            raise SetupError(str(exc)) from None
        return Packer(contract, authenticator=self.auth), parser

    def open(self) -> BusPort:
        """Codecs, bus, CAN log and port (SetupError before anything is left open)."""
        packer, parser = self.codecs()
        try:
            self.bus = open_bus(self.settings.bus, self.contract.bitrate)
        except BusError as exc:
            raise SetupError(str(exc)) from None
        if self.settings.can_log:
            self.can_log = open_can_log(self.settings.can_log)
        self.port = BusPort(self.bus, self.contract, self.settings.node, packer=packer, parser=parser,
                            can_log=self.can_log)
        return self.port

    def start(self) -> dict:
        """Just before the loop: SIGTERM as Ctrl-C, then real-time tuning where the OS allows (what was applied)."""
        interrupt_on_sigterm()
        self.realtime = realtime_tuning(self.settings.rt_priority, self.settings.cpu)
        return self.realtime

    def close(self) -> None:
        if self.can_log is not None:
            self.can_log.stop()
        if self.bus is not None:
            self.bus.shutdown()

    def __enter__(self) -> NodeProcess:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def verdict(reasons: list[str], invalid: str | None = None, hint: str = "") -> dict:
    """The run judged: clean, degraded with the reasons (hint appended), or invalid (stopped)."""
    if invalid is not None:
        return {"clean": False, "invalid": True, "reasons": [invalid],
                "line": f"run INVALID, stopped: {invalid}; give each bench its own port "
                        "(python -m mr_hil.canbus.bus --free-port)"}
    line = "run clean" if not reasons else "run DEGRADED: " + "; ".join(reasons) + hint
    return {"clean": not reasons, "invalid": False, "reasons": reasons, "line": line}


def exit_code(judged: dict, interrupted: bool) -> int:
    """0 clean (or stopped by Ctrl-C / SIGTERM: a clean stop), 3 degraded, 4 invalid."""
    if judged["invalid"]:
        return EXIT_INVALID
    return EXIT_CLEAN if judged["clean"] or interrupted else EXIT_DEGRADED
