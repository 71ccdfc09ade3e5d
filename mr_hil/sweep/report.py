"""What a sweep found: summary.md (per road and law, median and spread against the passive car) and
box plots of the same, from results.parquet.

Every law's row is set against the passive car's row of the same road, seed, speed and car
(the same plant_id): a ratio below 1 is better than passive. Seeds, speeds, cars and
calibrations of one road are pooled: the spread is how much the law's benefit varies over them.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pyarrow as pa

from mr_hil.dbc import CORNERS

from .file import PASSIVE, Sweep

# (label, unit, scale to the unit, the metric's columns: the worst corner where there are four)
MAIN_METRICS = {
    "peak_heave": ("peak heave", "mm", 1e3, ["peak_heave_m"]),
    "wk_rms_accel": ("Wk-RMS heave accel.", "m/s²", 1.0, ["wk_rms_heave_accel_m_s2"]),
    "peak_pitch": ("peak pitch", "deg", math.degrees(1.0), ["peak_pitch_rad"]),
    "peak_roll": ("peak roll", "deg", math.degrees(1.0), ["peak_roll_rad"]),
    "tyre_load": ("RMS dyn. tyre load / static, worst corner", "", 1.0,
                  [f"corners.{c}.rms_dynamic_tyre_load_ratio" for c in CORNERS]),
    "deflection": ("peak deflection, worst corner", "mm", 1e3, [f"corners.{c}.peak_deflection_m" for c in CORNERS]),
}
SPREAD = (10, 90)  # percentiles shown as the spread


def floats(table: pa.Table, name: str) -> np.ndarray:
    """A numeric column as a float64 array, null as NaN, from its buffers: to_numpy(zero_copy_only=False)
    goes through pyarrow's pandas conversion, importing pandas (1-2 s of a small sweep)."""
    column = table.column(name).combine_chunks()
    if column.type != pa.float64():  # a cast imports pyarrow.compute (0.05 s); the metrics are float64 already
        column = column.cast(pa.float64())
    validity, data = column.buffers()
    n, offset = len(column), column.offset
    values = np.frombuffer(data, dtype=np.float64, count=offset + n)[offset:].copy() if n else np.zeros(0)
    if column.null_count:
        valid = np.unpackbits(np.frombuffer(validity, dtype=np.uint8), bitorder="little")[offset : offset + n]
        values[valid == 0] = np.nan
    return values


def metric_values(table: pa.Table, key: str) -> np.ndarray:
    """One main metric per row (the worst of the four corners where it is per corner)."""
    values = np.column_stack([floats(table, c) for c in MAIN_METRICS[key][3]])
    return np.max(values, axis=1)


def against_passive(table: pa.Table, key: str) -> np.ndarray:
    """Each row's metric over its passive car's (NaN where that row is missing)."""
    values = metric_values(table, key)
    plant, law = table.column("plant_id").to_pylist(), table.column("law").to_pylist()
    passive = {p: v for p, l, v in zip(plant, law, values) if l == PASSIVE}
    ref = np.array([passive.get(p, np.nan) for p in plant])
    with np.errstate(divide="ignore", invalid="ignore"):
        return values / ref


def groups(table: pa.Table, roads: list[str], laws: list[str]):
    """(road, law, row mask) for every road and law present, in the sweep's order."""
    road, law = np.array(table.column("road").to_pylist()), np.array(table.column("law").to_pylist())
    for r in roads:
        for name in [PASSIVE, *[x for x in laws if x != PASSIVE]]:
            mask = (road == r) & (law == name)
            if mask.any():
                yield r, name, mask


def _spread(x: np.ndarray, fmt: str) -> str:
    x = x[np.isfinite(x)]
    if x.size == 0:
        return "n/a"
    lo, hi = np.percentile(x, SPREAD)
    med = np.median(x)
    return f"{med:{fmt}}" if x.size == 1 or lo == hi else f"{med:{fmt}} [{lo:{fmt}}, {hi:{fmt}}]"


def health_lines(table: pa.Table) -> list[str]:
    """How many rows are unhealthy (their law failed on some ticks: fail-safe then), by law."""
    failed = floats(table, "law_failed_ticks")
    bad = failed > 0
    if not bad.any():
        return [f"Health: all {table.num_rows} rows clean (no law failed on any tick).", ""]
    laws = np.array(table.column("law").to_pylist())
    by_law = ", ".join(f"{law} {int(np.sum(bad & (laws == law)))}" for law in dict.fromkeys(laws[bad]))
    return [f"**Unhealthy rows**: {int(bad.sum())} of {table.num_rows} ({by_law}): the law failed on some ticks "
            "and the dampers got the fail-safe voltage there; their figures are not the law's (columns "
            "`law_failed_ticks`, `failsafe_ticks.*`).", ""]


def summary_markdown(sweep: Sweep, table: pa.Table, complete: bool, facts: list[str], out_dir: Path) -> str:
    lines = [f"# Sweep `{sweep.name}`", ""]
    if not complete:
        lines += [f"**Incomplete**: {table.num_rows} of {len(sweep.scenarios)} scenarios "
                  f"(`hil-sweep {sweep.path} --out {out_dir} --resume` finishes it).", ""]
    lines += facts + [""] + health_lines(table)
    lines += ["Each cell: median [p10, p90] over the road's seeds, speeds, cars and calibrations. "
              "\"vs passive\" is each scenario's value over the passive car's on the same road, seed, speed "
              "and car (below 1 is better than passive).", ""]
    keys = list(MAIN_METRICS)
    ratios = {k: against_passive(table, k) for k in keys}
    values = {k: metric_values(table, k) for k in keys}
    header = "| law | n | " + " | ".join(f"{label}{f' ({unit})' if unit else ''} | vs passive"
                                       for label, unit, _, _ in MAIN_METRICS.values()) + " |"
    for road in sweep.roads:
        body = []
        for _, law, mask in groups(table, [road], sweep.laws):
            cells = [cell for k in keys for cell in (_spread(values[k][mask] * MAIN_METRICS[k][2], ".3g"),
                                                     "1" if law == PASSIVE else _spread(ratios[k][mask], ".3f"))]
            body.append(f"| {law} | {int(mask.sum())} | " + " | ".join(cells) + " |")
        if body:
            lines += [f"## {road}", "", header, "|" + "---|" * (2 + 2 * len(keys)), *body, ""]
    return "\n".join(lines) + "\n"


# Margins of the box plots, in inches, set by hand: tight_layout measures every text by drawing the
# figure once more (a third of the figures' time). The bottom one grows with the longest law name.
MARGIN_IN = {"left": 0.85, "right": 0.15, "top": 0.65, "bottom": 0.3, "between": 0.12}
CHAR_IN = 0.085  # a tick label's character at 10 pt (DejaVu Sans, average width)
LABEL_ANGLE_DEG = 30


def _margins(width_in: float, height_in: float, labels: list[str]) -> dict:
    """subplots_adjust's fractions for a figure of that size whose x tick labels are `labels`
    (rotated by LABEL_ANGLE_DEG)."""
    angle = math.radians(LABEL_ANGLE_DEG)
    longest = max((len(x) for x in labels), default=0) * CHAR_IN
    bottom = MARGIN_IN["bottom"] + longest * math.sin(angle) + 0.14 * math.cos(angle)
    return {"left": MARGIN_IN["left"] / width_in, "right": 1 - MARGIN_IN["right"] / width_in,
            "top": 1 - MARGIN_IN["top"] / height_in, "bottom": min(0.6, bottom / height_in),
            "wspace": MARGIN_IN["between"]}


def box_plots(sweep: Sweep, table: pa.Table, out_dir: Path, keys: list[str] | None = None) -> list[Path]:
    """figures/<metric>.png: one panel per road, one box per law of its ratio to passive, for the
    MAIN_METRICS `keys` (default all). sweep: what names the grid (name, laws, roads; a Sweep or
    mr_hil.sweep.figures' copy of one)."""
    # The Figure alone, without pyplot (its import and backend set-up cost a quarter of a small
    # sweep's figures), drawn by Agg on savefig.
    from matplotlib.figure import Figure  # lazy: an optional extra (ImportError: no figures), 0.3 s at start-up

    out_dir.mkdir(parents=True, exist_ok=True)
    laws = [law for law in sweep.laws if law != PASSIVE]
    written = []
    for key in MAIN_METRICS if keys is None else keys:
        label = MAIN_METRICS[key][0]
        ratio = against_passive(table, key)
        panels = [(road, [(law, ratio[mask]) for r, law, mask in groups(table, [road], laws) if law != PASSIVE])
                  for road in sweep.roads]
        panels = [(road, boxes) for road, boxes in panels if boxes]
        if not panels:
            continue
        size = (2.2 + 1.1 * max(len(b) for _, b in panels) * len(panels), 3.6)
        fig = Figure(figsize=size)
        fig.subplots_adjust(**_margins(*size, [law for _, boxes in panels for law, _ in boxes]))
        axes = fig.subplots(1, len(panels), squeeze=False, sharey=True)
        for ax, (road, boxes) in zip(axes[0], panels):
            data = [b[np.isfinite(b)] for _, b in boxes]
            ax.boxplot(data, tick_labels=[law for law, _ in boxes], whis=(SPREAD[0], SPREAD[1]), showfliers=True)
            ax.axhline(1.0, color="0.4", linestyle="--", linewidth=1)
            ax.set_title(road, y=1.0)  # a fixed place: finding one above the ticks measures them (a fifth of the time)
            ax.tick_params(axis="x", labelrotation=LABEL_ANGLE_DEG)
        axes[0][0].set_ylabel(f"{label}\nover passive")
        fig.suptitle(f"{sweep.name}: {label} against the passive car (whiskers p{SPREAD[0]}-p{SPREAD[1]})",
                     fontsize=10)
        path = out_dir / f"{key}.png"
        fig.savefig(path, dpi=100)
        written.append(path)
    return written
