"""The paper's linear tyre against the unilateral one, as Markdown tables (docs/guide/tyre.md).

    .venv/bin/python examples/tyre_comparison.py            # bump1 and bump2 at 10 km/h, every law
    .venv/bin/python examples/tyre_comparison.py --iso      # ISO 8608 class D at 60 km/h, seeds 0-4

The same cars, laws and calibrations as hil-report (the tuned gains are those of docs/report),
each run twice in one batch: the car with `tyre.model = "linear"` and with the default.
"""

from __future__ import annotations

import sys

import numpy as np

from mr_hil.controller.config import load_calibration
from mr_hil.dbc import CORNERS
from mr_hil.offline.closed_loop import run_law
from mr_hil.plant.params import load_parameters
from mr_hil.plant.roads import make_road
from mr_hil.plant.simulate import simulate

UNILATERAL = load_parameters()
LINEAR = load_parameters(overrides={"tyre.model": "linear"})
PAPER = load_calibration()
TUNED = load_calibration(overrides={"pid.p_v_per_m": 0.0, "pid.i_v_per_m_s": 80.0, "pid.d_v_s_per_m": 1.6,
                                    "fuzzy.ke_per_m": 0.0465, "fuzzy.kde_s_per_m": 0.15, "fuzzy.kf_v": 28.6217})
VARIANTS = [("passive", None, None), ("pid", "pid", PAPER), ("fuzzy", "fuzzy", PAPER), ("pid (tuned)", "pid", TUNED),
            ("fuzzy (tuned)", "fuzzy", TUNED)] + [
    (law, law, PAPER) for law in ("passive-mr", "skyhook", "skyhook-onoff", "groundhook", "sh-add")]
COLUMNS = [("heave", "peak heave mm", "{:.2f}"), ("pitch", "peak pitch mrad", "{:.2f}"),
           ("roll", "peak roll mrad", "{:.2f}"), ("accel", "RMS heave accel m/s²", "{:.3f}"),
           ("rms_tyre", "RMS dyn. tyre load / static, worst corner", "{:.3f}"),
           ("peak_tyre", "peak dyn. tyre load / static, worst corner", "{:.2f}"),
           ("lift", "lift-off ms, sum of corners", "{:.0f}")]


def both_tyres(cars: tuple, roads: list, law, cal):
    """One batch: every road with the linear car, then with the unilateral one."""
    params = [cars[0]] * len(roads) + [cars[1]] * len(roads)
    if law is None:
        return simulate(params, roads + roads, damper="passive")
    return run_law(params, roads + roads, law, cal)[0]


def figures(m: dict) -> dict:
    corners = [m["corners"][c] for c in CORNERS]
    return {"heave": m["peak_heave_m"] * 1e3, "pitch": m["peak_pitch_rad"] * 1e3, "roll": m["peak_roll_rad"] * 1e3,
            "accel": m["rms_heave_accel_m_s2"],
            "rms_tyre": max(c["rms_dynamic_tyre_load_ratio"] for c in corners),
            "peak_tyre": max(c["peak_dynamic_tyre_load_ratio"] for c in corners),
            "lift": 1e3 * sum(c["wheel_lift_off_s"] for c in corners)}


def cell(key: str, fmt: str, linear: dict, unilateral: dict) -> str:
    a, b = linear[key], unilateral[key]
    if a == b:
        return fmt.format(a) + " (same)"
    change = "" if key == "lift" or a == 0 else f" ({100 * (b - a) / a:+.1f} %)"
    return fmt.format(a) + " → " + fmt.format(b) + change


def paper_tables() -> None:
    names = ("bump1", "bump2")
    roads = [make_road(r, speed_kmh=UNILATERAL.speed_kmh, wheelbase_m=UNILATERAL.wheelbase_m) for r in names]
    rows = {road: [] for road in names}
    for label, law, cal in VARIANTS:
        run = both_tyres((LINEAR, UNILATERAL), roads, law, cal)
        for b, road in enumerate(names):
            linear, unilateral = figures(run.metrics(b)), figures(run.metrics(b + len(names)))
            rows[road].append(f"| {label} | " + " | ".join(cell(k, f, linear, unilateral) for k, _, f in COLUMNS) + " |")
    for road in names:
        print(f"\n{road}, 10 km/h (linear → unilateral):\n")
        print("| variant | " + " | ".join(title for _, title, _ in COLUMNS) + " |")
        print("|---|" + "---|" * len(COLUMNS))
        print("\n".join(rows[road]))


def iso_table(seeds=range(5), speed_kmh: float = 60.0, duration_s: float = 10.0) -> None:
    roads = [make_road("iso8608-D", speed_kmh=speed_kmh, seed=s, wheelbase_m=UNILATERAL.wheelbase_m) for s in seeds]
    n = len(roads)
    cars = (LINEAR.replace(speed_kmh=speed_kmh), UNILATERAL.replace(speed_kmh=speed_kmh))
    print(f"\nISO 8608 class D, {speed_kmh:g} km/h, {duration_s:g} s, seeds {seeds[0]}-{seeds[-1]}: worst-corner RMS "
          "dynamic tyre load / static, mean (range) over the seeds\n")
    print("| variant | linear | unilateral | time off the road, worst corner (unilateral) | longest lift-off ms |")
    print("|---|---|---|---|---|")
    for label, law, cal in VARIANTS:
        run = both_tyres(cars, roads, law, cal)
        ms = [run.metrics(b)["corners"] for b in range(2 * n)]
        worst = np.array([max(m[c]["rms_dynamic_tyre_load_ratio"] for c in CORNERS) for m in ms])
        share = np.array([max(m[c]["wheel_lift_off_s"] for c in CORNERS) for m in ms[n:]]) / duration_s
        longest = max(m[c]["longest_wheel_lift_off_s"] for m in ms[n:] for c in CORNERS)
        lin, uni = worst[:n], worst[n:]
        print(f"| {label} | {lin.mean():.2f} ({lin.min():.2f}-{lin.max():.2f}) | {uni.mean():.2f} "
              f"({uni.min():.2f}-{uni.max():.2f}) | {100 * share.mean():.0f} % ({100 * share.min():.0f}-"
              f"{100 * share.max():.0f} %) | {1e3 * longest:.0f} |")


if __name__ == "__main__":
    iso_table() if "--iso" in sys.argv[1:] else paper_tables()
