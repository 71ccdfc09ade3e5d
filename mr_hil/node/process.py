"""A node's connection to the bench, opened in order and closed whatever happens: the key (SecOC
authenticator), the contract (its authenticated variant with a key), the bus-load check, the
parser and packer, the CAN log, the bus, the BusPort; then SIGTERM as Ctrl-C and real-time tuning.
Every problem before the run is a SetupError with one line.
"""

from __future__ import annotations

from mr_hil.canbus.bus import BusError, describe, open_bus
from mr_hil.canbus.busload import BusLoad, check_bus_load
from mr_hil.canbus.codec import ContractError, Packer, Parser
from mr_hil.canbus.port import BusPort, open_can_log
from mr_hil.canbus.secoc import Authenticator, load_key
from mr_hil.dbc.contract import Contract, secured_variant

from .life import NodeSettings, SetupError, interrupt_on_sigterm
from .loop import realtime_tuning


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
        self.bus = self.can_log = self.port = None

    @property
    def command_rate_hz(self) -> float:
        """The contract's command cycle as a rate (500 Hz; 250 Hz authenticated)."""
        return 1.0 / self.contract.command_cycle_s

    def check_bus_load(self, controller_rate_hz: float | None = None) -> BusLoad:
        try:
            load = self.contract.bus_load(controller_rate_hz)
            check_bus_load(load, self.settings.bus_load_limit_pct / 100)
        except ContractError as exc:
            raise SetupError(str(exc)) from None
        return load

    def codecs(self) -> tuple[Packer, Parser]:
        """This node's packer and parser, with the key; a key on a contract that authenticates
        nothing names the contract that does."""
        node, contract = self.settings.node, self.contract
        try:
            parser = Parser(contract, accept=contract.receives(node), authenticator=self.auth)
        except ContractError as exc:
            if self.auth is not None and not any(codec.secured for codec in contract.codecs.values()):
                raise SetupError(f"{exc}; the authenticated contract is {secured_variant(contract)}") from None
            raise SetupError(str(exc)) from None
        return Packer(contract, authenticator=self.auth), parser

    def open(self) -> BusPort:
        """Codecs, CAN log, bus and port (SetupError before anything is left open)."""
        packer, parser = self.codecs()
        try:
            self.can_log = open_can_log(self.settings.can_log, self.contract.path) if self.settings.can_log else None
        except ValueError as exc:
            raise SetupError(f"--can-log {exc}") from None
        try:
            self.bus = open_bus(self.settings.bus, self.contract.bitrate, fd=self.contract.is_fd)
        except BusError as exc:
            raise SetupError(str(exc)) from None
        self.port = BusPort(self.bus, self.contract, self.settings.node, packer=packer, parser=parser,
                            can_log=self.can_log)
        return self.port

    def start(self) -> dict:
        """Just before the loop: SIGTERM as Ctrl-C, then real-time tuning where the OS allows (what was applied)."""
        interrupt_on_sigterm()
        return realtime_tuning(self.settings.rt_priority, self.settings.cpu)

    def close(self) -> None:
        if self.can_log is not None:
            self.can_log.stop()
        if self.bus is not None:
            self.bus.shutdown()

    def __enter__(self) -> NodeProcess:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
