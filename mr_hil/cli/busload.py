"""`python -m mr_hil.cli.busload`: the bus load table of this car's contract, worst-case bit
stuffing (exit 1 above the 50 % limit); a CAN FD contract at its arbitration and data bit rates."""

from __future__ import annotations

import sys

from mr_hil.canbus.busload import BUS_LOAD_LIMIT
from mr_hil.canbus.codec import ContractError
from mr_hil.cli.options import Parser, positive_int
from mr_hil.dbc.contract import Contract


def build_parser() -> Parser:
    ap = Parser(prog="python -m mr_hil.cli.busload", description="Bus load of the contract, "
                "with worst-case bit stuffing.")
    ap.add_argument("--dbc", metavar="FILE", default=None, help="contract file (default: the shipped DBC; the CAN FD "
                    "one is mr_hil/dbc/suspension_fd.dbc)")
    ap.add_argument("--controller-rate", type=float, metavar="HZ", default=None,
                    help="controller rate: damper commands are sent at this rate (default: DBC cycle time)")
    ap.add_argument("--arbitration-bitrate", type=positive_int, metavar="BIT/S", default=None,
                    help="the (arbitration phase's) bit rate (default: the DBC's Baudrate: 1000000 classic, "
                         "500000 CAN FD)")
    ap.add_argument("--data-bitrate", type=positive_int, metavar="BIT/S", default=None,
                    help="CAN FD only: the data phase's bit rate (default: the DBC's BaudrateCANFD, else 2000000)")
    return ap


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    try:
        contract = Contract(args.dbc)
    except ContractError as exc:
        ap.error(str(exc))
    if args.data_bitrate is not None and not contract.is_fd:
        ap.error(f"--data-bitrate: {contract.path} is a classic CAN contract (no data phase); it applies to CAN FD")
    load = contract.bus_load(args.controller_rate, bitrate=args.arbitration_bitrate, data_bitrate=args.data_bitrate)
    if load.data_bitrate is not None and load.data_bitrate < load.bitrate:
        ap.error(f"--data-bitrate {load.data_bitrate} is below the arbitration bit rate {load.bitrate}: "
                 "CAN FD switches to an equal or faster data phase")
    print(load.table())
    return 0 if load.fraction <= BUS_LOAD_LIMIT else 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
