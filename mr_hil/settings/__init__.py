"""Settings files: one way to read a TOML file, check it against a declared schema and name what
is wrong in it.

Every settings file of the bench (the car's parameters, the ECU's calibration, campaigns,
sweeps) is read by `read_toml` and checked against a schema declared once
(`mr_hil.settings.schema`: `Sections` for files of [section] tables, `Table` for one flat table;
`mr_hil.settings.kinds` for what a value must be). Every unknown
name is answered with the closest valid one (`did_you_mean`). Dotted names ("body.mass_kg") and
nested tables ({body = {mass_kg = ...}}) are one thing (`flatten`); `--set SECTION.KEY=VALUE`
values are TOML (`parse_value`).
"""

from __future__ import annotations

import difflib
import sys
from pathlib import Path

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib


class Invalid(ValueError):
    """A value or name a schema refuses; the message names where and what is allowed."""


def read_text(path, where: str, error: type[Exception], what: str = "settings file") -> str:
    """The text of the file at `path`; `error(message)` naming `where` when it is missing or not text."""
    try:
        return (path if hasattr(path, "read_text") else Path(str(path))).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise error(f"{where}: no such {what}") from None
    except IsADirectoryError:
        raise error(f"{where}: is a folder, not a {what}") from None
    except UnicodeDecodeError:
        raise error(f"{where}: not a text file (a {what} is TOML text)") from None
    except OSError as exc:
        raise error(f"{where}: cannot read it ({exc.strerror})") from None


def read_toml(path, where: str, error: type[Exception], what: str = "settings file") -> dict:
    """The TOML file at `path` as a dict; `error(message)` naming `where` when it is missing, not
    text or not TOML."""
    return parse_toml(read_text(path, where, error, what), where, error)


def parse_toml(text: str, where: str, error: type[Exception]) -> dict:
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise error(f"{where}: not valid TOML: {exc}") from None


def closest(name, candidates) -> str | None:
    """The candidate closest to `name` (difflib, cutoff 0.6), or None."""
    match = difflib.get_close_matches(str(name), [str(c) for c in candidates], n=1, cutoff=0.6)
    return match[0] if match else None


def did_you_mean(name, candidates, quote=repr) -> str:
    """'did you mean X?' for the closest candidate, else 'allowed: A, B, ...'."""
    near = closest(name, candidates)
    return f"did you mean {quote(near)}?" if near else "allowed: " + ", ".join(map(str, candidates))


def flatten(table: dict, prefix: str = "") -> dict:
    """{"body": {"mass_kg": 1}} and {"body.mass_kg": 1} alike -> {"body.mass_kg": 1}."""
    out = {}
    for key, value in table.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            out.update(flatten(value, name + "."))
        else:
            out[name] = value
    return out


def parse_value(text: str):
    """A `--set` value read as TOML (1300, [30, 30, 30, 30], "abs"), else the text itself."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text.strip()

