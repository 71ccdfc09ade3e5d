"""What each column of a plant run's time series is: its unit and what it measures.

The one description of the columns: the MDF4 time series gives each channel its unit and comment
from here, and plant-emulator --help lists the columns from here. Light to import (no numpy):
the command line's help text is built from it.
"""

from __future__ import annotations

import re
import textwrap

from mr_hil.dbc import CORNERS

# The generalized coordinates x1..x7 (docs/design.md §2), measured from static equilibrium: (what, sign, unit)
STATES = tuple((f"{c} wheel vertical displacement", "up positive", "m") for c in CORNERS) + (
    ("body heave at the centre of gravity", "up positive", "m"),
    ("body pitch angle", "positive lifts the front", "rad"),
    ("body roll angle", "positive lifts the right side", "rad"),
)
# prefix -> (in the list of --help, one column's description, unit suffix)
STATE_GROUPS = {"x": ("states (wheels FL FR RL RR, heave, pitch, roll)", "{what} from static equilibrium, {sign}", ""),
                "xd": ("their rates", "rate of x{n}, the {what}", "/s"),
                "xdd": ("their accelerations", "acceleration of x{n}, the {what}", "/s^2")}
# Per-corner columns, 1 FL 2 FR 3 RL 4 RR: prefix -> (unit, in the list of --help, one column's description)
CORNER_GROUPS = {
    "zr": ("m", "road heights under the wheels", "road height under the {corner} wheel"),
    "v": ("V", "applied damper voltages", "voltage applied to the {corner} MR damper (after the driver's clamp to "
                                          "[0, V_max])"),
    "f": ("N", "damper forces", "{corner} damper force (acts on the body as -f, on the wheel as +f)"),
    "zb": ("m", "body point heights", "{corner} body point vertical displacement, from static equilibrium"),
    "zbd": ("m/s", "their velocities", "{corner} body point vertical velocity"),
    "zbdd": ("m/s^2", "their accelerations", "{corner} body point vertical acceleration"),
    "s": ("m", "suspension deflections", "{corner} suspension deflection z_b - x (extension positive)"),
    "sd": ("m/s", "their rates", "{corner} suspension deflection rate, the damper's stroke rate (extension positive)"),
    "tyre_dyn": ("N", "dynamic tyre loads", "{corner} dynamic tyre load, the tyre force beyond the static load"),
    "z": ("m", "LuGre damper states", "{corner} MR damper's LuGre internal state z"),
    "failsafe": ("", "on a bus: fail-safe flags", "1 while the {corner} damper is held at the fail-safe voltage"),
    "cmd_age_ms": ("ms", "in real time: command ages", "age of the {corner} damper command in use"),
}
TIME = ("t_s", "s", "simulated time")
_INDEXED = re.compile(r"(.+?)([1-9])$")


def describe(name: str) -> tuple[str, str]:
    """(unit, what it is) of a time-series column; KeyError for a column this table does not know."""
    if name == TIME[0]:
        return TIME[1], TIME[2]
    match = _INDEXED.match(name)
    prefix, i = (match.group(1), int(match.group(2)) - 1) if match else (name, -1)
    if prefix in STATE_GROUPS and i < len(STATES):
        what, sign, unit = STATES[i]
        _, text, suffix = STATE_GROUPS[prefix]
        return unit + suffix, text.format(what=what, sign=sign, n=i + 1)
    if prefix in CORNER_GROUPS and 0 <= i < len(CORNERS):
        unit, _, text = CORNER_GROUPS[prefix]
        return unit, text.format(corner=CORNERS[i])
    raise KeyError(f"time-series column {name!r} has no description in mr_hil.plant.columns")


def help_text(width: int = 100) -> str:
    """The columns in one paragraph, for --help."""
    units = lambda suffix: ", ".join(dict.fromkeys(u + suffix for *_, u in STATES))  # noqa: E731
    parts = [f"{TIME[0]} {TIME[2]} [{TIME[1]}]"]
    parts += [f"{p}1..7 {what} [{units(suffix)}]" for p, (what, _, suffix) in STATE_GROUPS.items()]
    parts += [f"{p}1..4 {what}" + (f" [{unit}]" if unit else "") for p, (unit, what, _) in CORNER_GROUPS.items()]
    return textwrap.fill(", ".join(parts) + ". Corners are 1 FL, 2 FR, 3 RL, 4 RR.", width)
