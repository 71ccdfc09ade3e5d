"""`python -m mr_hil.cli.key --new-key FILE`: a new key file for authenticated damper commands
(AES-128, mode 600), to give to both processes with --key FILE."""

from __future__ import annotations

import sys

from mr_hil.canbus.secoc import KeyFileError, new_key_file
from mr_hil.cli.options import Parser


def build_parser() -> Parser:
    ap = Parser(prog="python -m mr_hil.cli.key",
                description="Make a key file for authenticated commands (give it to both processes).")
    ap.add_argument("--new-key", metavar="FILE", required=True, help="write a new random AES-128 key, mode 600")
    return ap


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    try:
        path = new_key_file(args.new_key)
    except KeyFileError as exc:
        ap.error(str(exc))
    print(f"wrote a new key to {path} (mode 600); pass it to both processes")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
