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


def _override(text: str, example: str) -> tuple[str, object]:
    key, sep, value = text.partition("=")
    key = key.strip()
    if not sep or "." not in key:
        raise argparse.ArgumentTypeError(f"{text!r}: expected SECTION.KEY=VALUE, e.g. {example}")
    return key, parse_value(value)


def override(text: str) -> tuple[str, object]:
    """--set SECTION.KEY=VALUE of the car's parameters -> ("section.key", value); VALUE is read as
    TOML (1300, [30, 30, 30, 30], "abs"), else taken as text; checked where the file is loaded."""
    return _override(text, "body.mass_kg=1300")


def calibration_override(text: str) -> tuple[str, object]:
    """--set SECTION.KEY=VALUE of the ECU's calibration, as `override`."""
    return _override(text, "pid.p_v_per_m=50")
