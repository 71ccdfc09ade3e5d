"""`python -m mr_hil.cli.bus`: a free UDP port for a bench (`--free-port`), or the bus that a set of
bus options opens, without opening it."""

from __future__ import annotations

import sys

from mr_hil.canbus.bus import BusError, bus_config, describe, free_port

from .options import Parser, add_bus_arguments, bus_options


def build_parser() -> Parser:
    ap = Parser(prog="python -m mr_hil.cli.bus",
                description="Name a free UDP port for a bench, or show the bus that bus options open.")
    ap.add_argument("--free-port", action="store_true", help="print a UDP port no socket on this host uses, and exit")
    add_bus_arguments(ap)
    return ap


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    if args.free_port:
        print(free_port())
        return 0
    options = bus_options(ap, args)
    try:
        cfg = bus_config(options)
    except BusError as exc:
        ap.error(str(exc))
    print(describe(options))
    print("can.Bus(" + ", ".join(f"{k}={v!r}" for k, v in cfg.items() if k != "source") + ", ignore_config=True)")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
