"""`python -m mr_hil.cli.busload`: the bus load table of this car's contract, worst-case bit
stuffing (exit 1 above the 50 % limit)."""

from __future__ import annotations

import sys

from mr_hil.canbus.busload import BUS_LOAD_LIMIT
from mr_hil.canbus.codec import ContractError
from mr_hil.cli.options import Parser
from mr_hil.dbc.contract import Contract


def build_parser() -> Parser:
    ap = Parser(prog="python -m mr_hil.cli.busload", description="Bus load of the contract, "
                "with worst-case bit stuffing.")
    ap.add_argument("--dbc", metavar="FILE", default=None, help="contract file (default: the shipped DBC)")
    ap.add_argument("--controller-rate", type=float, metavar="HZ", default=None,
                    help="controller rate: damper commands are sent at this rate (default: DBC cycle time)")
    return ap


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    try:
        load = Contract(args.dbc).bus_load(args.controller_rate)
    except ContractError as exc:
        ap.error(str(exc))
    print(load.table())
    return 0 if load.fraction <= BUS_LOAD_LIMIT else 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
