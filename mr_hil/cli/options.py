"""What the command lines share: argparse types for numbers and overrides, one definition each."""

from __future__ import annotations

import argparse
import math

from mr_hil.settings import parse_value


def positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"{text!r} must be a positive finite number")
    return value


def nonnegative_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not (math.isfinite(value) and value >= 0):
        raise argparse.ArgumentTypeError(f"{text!r} must be a finite number >= 0")
    return value


def positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"{text!r} must be at least 1")
    return value


def override(example: str):
    """An argparse type for --set SECTION.KEY=VALUE -> ("section.key", value); VALUE is read as TOML,
    else taken as text; the key and the value are checked where the file is loaded."""

    def parse(text: str) -> tuple[str, object]:
        key, sep, value = text.partition("=")
        key = key.strip()
        if not sep or "." not in key:
            raise argparse.ArgumentTypeError(f"{text!r}: expected SECTION.KEY=VALUE, e.g. {example}")
        return key, parse_value(value)

    parse.__name__ = "SECTION.KEY=VALUE"  # what argparse names in its error message
    return parse
