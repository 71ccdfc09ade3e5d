"""The health figures a campaign case can limit (`[[case.expect]] health = "controller.law_faults"`,
`max = 0`): where each is in the files the run's processes write, and what it counts.

A figure is `plant.PATH` (a dotted path in the plant's summary.json) or `controller.PATH` (in the
ECU's controller_stats.json); XX stands for a corner, REASON for a reason a frame is rejected,
MESSAGE for a frame of the contract. A counter by reason or message that a run never counted is 0.
"""

from __future__ import annotations

from mr_hil.canbus import REJECT_REASONS
from mr_hil.dbc import BODY, COMMANDS, CONTROLLER_STATUS, CORNERS, DEFLECTION_MESSAGE, RUN_INFO, STATUS, SYNC

FIGURES = {
    "controller.failsafe_ticks.XX": "ticks the ECU commanded corner XX's fail-safe voltage (stale or invalid sensors)",
    "controller.stale_episodes.XX": "times corner XX's sensor frames went stale",
    "controller.law_faults": "ticks the law raised or gave a non-finite voltage (fail-safe for that tick)",
    "controller.frames_rejected.REASON": "frames the ECU rejected, by reason",
    "controller.frames_lost.MESSAGE": "frames of MESSAGE the ECU missed (alive-counter gaps)",
    "controller.frames_foreign": "frames of ids outside the contract the ECU saw",
    "controller.loops.fixed_rate.overruns_while_running": "fixed-rate ticks of the run that overran (real time)",
    "plant.loop.unanswered_ticks.XX": "lockstep ticks corner XX went without a command (lockstep)",
    "plant.loop.late_steps": "plant steps that started late (real time)",
    "plant.loop.failsafe_s.XX": "seconds the plant applied its fail-safe voltage to damper XX (real time)",
    "plant.bus_statistics.frames_rejected.REASON": "frames the plant rejected, by reason",
    "plant.controller_report.law_faults": "ControllerStatus frames in which the ECU reported a law fault",
}
COUNTERS = ("frames_rejected", "frames_lost")  # by reason or message: absent means none counted
FILES = {"plant": "summary.json", "controller": "controller_stats.json"}
_WORDS = {"XX": CORNERS, "REASON": REJECT_REASONS,
          "MESSAGE": (*BODY, *COMMANDS, STATUS, RUN_INFO, CONTROLLER_STATUS, DEFLECTION_MESSAGE, SYNC)}


def paths() -> dict[str, str]:
    """Every figure a case may name, each with what it counts."""
    out = {}
    for pattern, what in FIGURES.items():
        names = [pattern]
        for word, values in _WORDS.items():
            names = [n.replace(word, v) for n in names for v in values] if any(word in n for n in names) else names
        out.update(dict.fromkeys(names, what))
    return out


def value(path: str, files: dict) -> tuple[float | None, str]:
    """The figure from the processes' files (`files`: plant/controller -> the file's dict or None);
    (None, why) when the run has no such figure."""
    process, _, rest = path.partition(".")
    data = files.get(process)
    if data is None:
        return None, f"no {FILES[process]}: the {process} process did not run in this case"
    keys = rest.split(".")
    node = data
    for i, key in enumerate(keys):
        if isinstance(node, dict) and key in node:
            node = node[key]
        elif isinstance(node, dict) and i == len(keys) - 1 and keys[i - 1] in COUNTERS:
            node = 0
        else:
            return None, f"not in the {process}'s {FILES[process]}: {paths()[path]}"
    if isinstance(node, bool) or not isinstance(node, (int, float)):
        return None, f"not a number in the {process}'s {FILES[process]}"
    return float(node), ""
