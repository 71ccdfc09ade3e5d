"""What a settings value must be: each kind checks a value and says what is wrong with it.

`kind.check(value, label)` returns the value to keep (numbers as floats, strings stripped) or
raises Invalid with a message from the kind's templates, formatted with the value's `label`
(file + [section] key, or the override's dotted name), the `value` and the kind's `what`. The
templates differ between files only in their wording, so each file keeps the messages its users
know.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from . import Invalid, flatten


def _fail(template: str, label: str, value=None, what: str = "") -> None:
    raise Invalid(template.format(label=label, value=value, what=what))


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


@dataclass(frozen=True)
class Number:
    """A finite number (a float), above `minimum` (strict) or at least it; None: any."""

    minimum: float | None = None
    strict: bool = False
    what: str = "positive"
    out_of_range: str = "{label} = {value!r} must be {what}"
    not_number: str = "{label} = {value!r} is not a number"
    not_finite: str = "{label} = {value!r} is not finite"

    def check(self, value, label: str) -> float:
        if not _is_number(value):
            _fail(self.not_number, label, value, self.what)
        if not math.isfinite(value):
            _fail(self.not_finite, label, value, self.what)
        if self.minimum is not None and (value < self.minimum or (self.strict and value == self.minimum)):
            _fail(self.out_of_range, label, value, self.what)
        return float(value)


@dataclass(frozen=True)
class Whole:
    """A whole number >= 0 (an int: a seed)."""

    what: str = "a whole number >= 0"
    wrong: str = "{label} = {value!r}: must be {what}"

    def check(self, value, label: str) -> int:
        if not isinstance(value, int) or isinstance(value, bool) or value < 0:
            _fail(self.wrong, label, value, self.what)
        return value


@dataclass(frozen=True)
class Text:
    """A non-empty string (stripped)."""

    what: str = "a non-empty string"
    wrong: str = "{label} = {value!r}: must be {what}"

    def check(self, value, label: str) -> str:
        if not isinstance(value, str) or not value.strip():
            _fail(self.wrong, label, value, self.what)
        return value.strip()


@dataclass(frozen=True)
class Choice:
    """One of a few names (a voltage map, a mode)."""

    options: tuple[str, ...]

    @property
    def what(self) -> str:
        return ", ".join(self.options)

    def check(self, value, label: str) -> str:
        if value not in self.options:
            _fail("{label} = {value!r}; allowed: {what}", label, value, self.what)
        return value


@dataclass(frozen=True)
class PerCorner:
    """Four values, FL FR RL RR, each of kind `item` (a list of floats)."""

    item: Number

    def check(self, value, label: str) -> list:
        if not isinstance(value, (list, tuple)) or len(value) != 4:
            _fail("{label} must be a list of 4 numbers (FL, FR, RL, RR)", label)
        return [self.item.check(v, f"{label}[{i}]") for i, v in enumerate(value)]


@dataclass(frozen=True)
class ListOf:
    """A non-empty list without repeats, each item of kind `item` (None: any value)."""

    what: str
    item: object = None

    def check(self, value, label: str) -> list:
        if not isinstance(value, list):
            _fail("{label} = {value!r}: must be {what}", label, value, self.what)
        if not value:
            _fail("{label} is empty: must be {what}", label, value, self.what)
        for i, item in enumerate(value):
            if item in value[:i]:
                _fail("{label}: {value!r} is listed twice", label, item)
        return value if self.item is None else [self.item.check(v, label) for v in value]


@dataclass(frozen=True)
class DottedTable:
    """A table of dotted keys ({"body.mass_kg" = 1300}; nested tables {body = {mass_kg = 1300}}
    too), flattened: overrides of another settings file, checked by that file's schema."""

    what: str

    def check(self, value, label: str) -> dict:
        if not isinstance(value, dict):
            _fail("{label} = {value!r}: must be {what}", label, value, self.what)
        return flatten(value)
