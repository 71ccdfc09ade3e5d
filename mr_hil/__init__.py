"""mr-suspension-hil: a hardware-in-the-loop bench for semi-active (MR damper) car suspensions.

docs/design.md has the map of the packages: what each owns and what it may import."""

__version__ = "0.1.0"
