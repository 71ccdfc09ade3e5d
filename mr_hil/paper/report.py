"""`hil-report`: the paper's comparison as one command, plus the reference laws.

Passive vs PID vs fuzzy (paper gains and auto-tuned) and skyhook, groundhook, SH-ADD on
bump1 and bump2: response and control-signal figures like the paper's Figures 6-9, a
metrics table with the change against passive (Markdown and CSV), and the sine-dwell
frequency response (Figure 10) as a figure and a table. Everything is batched; about half
a minute on a 2-core machine.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from pathlib import Path

import numpy as np

from mr_hil.controller.config import CalibrationError, load_calibration
from mr_hil.plant.params import CORNERS, ParameterError, load_parameters
from mr_hil.plant.roads import make_road
from mr_hil.plant.simulate import simulate

from mr_hil.offline.closed_loop import DEFAULT_RATE_HZ, run_law
from .frequency import DEFAULT_AMPLITUDE_M, sine_dwell
from .tuning import COST_TEXT, Tuner, calibration_with

ROADS = ("bump1", "bump2")
REFERENCE_LAWS = ("passive-mr", "skyhook", "skyhook-onoff", "groundhook", "sh-add")
TABLE_METRICS = [
    ("peak_heave_m", "peak heave [mm]", 1e3),
    ("rms_heave_m", "RMS heave [mm]", 1e3),
    ("peak_pitch_rad", "peak pitch [mrad]", 1e3),
    ("peak_roll_rad", "peak roll [mrad]", 1e3),
    ("wk_rms_heave_accel_m_s2", "Wk RMS accel [m/s²]", 1.0),
    ("wk_vdv_heave_m_s1_75", "VDV [m/s^1.75]", 1.0),
    ("settling_time_s", "settling [s]", 1.0),
]
STYLE = {"passive": ("k", "-"), "pid": ("tab:blue", "-"), "fuzzy": ("tab:red", "-"),
         "pid (tuned)": ("tab:blue", "--"), "fuzzy (tuned)": ("tab:red", "--")}


class Steps:
    """The report's phases on the project's progress display (one step per phase)."""

    def __init__(self, total: int, quiet: bool = False):
        from mr_hil.cli.progress import Progress

        self.progress = Progress(total, "steps", quiet=quiet, every_s=0.0)

    def __call__(self, message: str) -> None:
        self.progress.advance(1, message)


def pct(value, base):
    if value is None or base in (None, 0):
        return None
    return 100.0 * (value - base) / base


def run_variants(params, cal, tuned_cal, rate_hz, progress, extra_laws=()):
    """Runs per variant label: (RunResult over ROADS, description); extra_laws: plug-in law specs."""
    roads = [make_road(r, speed_kmh=params.speed_kmh, wheelbase_m=params.wheelbase_m) for r in ROADS]
    runs = {}
    progress("passive car on " + ", ".join(ROADS))
    runs["passive"] = (simulate(params, roads, damper="passive"), {"name": "passive", "damping_n_s_per_m": 1250})
    plan = [("pid", "pid", cal), ("fuzzy", "fuzzy", cal), ("pid (tuned)", "pid", tuned_cal),
            ("fuzzy (tuned)", "fuzzy", tuned_cal)] + [(name, name, cal) for name in REFERENCE_LAWS]
    plan += [(spec, spec, cal) for spec in extra_laws]
    for label, law, c in plan:
        progress(f"{label} on " + ", ".join(ROADS))
        run, law_obj = run_law(params, roads, law, c, rate_hz=rate_hz)
        runs[label] = (run, law_obj.describe())
    return runs


def metrics_rows(runs):
    rows = []
    for b, road in enumerate(ROADS):
        base = runs["passive"][0].metrics(b)
        for label, (run, desc) in runs.items():
            m = run.metrics(b)
            row = {"road": road, "variant": label}
            for key, _, _ in TABLE_METRICS:
                row[key] = m[key]
                row[key + "_vs_passive_pct"] = pct(m[key], base[key])
            row["mean_voltage_v"] = float(np.mean([m["corners"][c]["mean_voltage_v"] for c in CORNERS]))
            rows.append(row)
    return rows


def write_metrics(rows, out: Path) -> None:
    with open(out / "metrics.csv", "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    lines = []
    for road in ROADS:
        lines += [f"### {road}", "", "| variant | " + " | ".join(t for _, t, _ in TABLE_METRICS) + " | mean V |",
                  "|---|" + "---|" * (len(TABLE_METRICS) + 1)]
        for r in (r for r in rows if r["road"] == road):
            cells = []
            for key, _, scale in TABLE_METRICS:
                v, p = r[key], r[key + "_vs_passive_pct"]
                text = "n/a" if v is None else f"{v * scale:.3g}"
                if p is not None and r["variant"] != "passive":
                    text += f" ({p:+.0f} %)"
                cells.append(text)
            lines.append(f"| {r['variant']} | " + " | ".join(cells) + f" | {r['mean_voltage_v']:.2f} |")
        lines.append("")
    (out / "metrics.md").write_text("\n".join(lines), encoding="utf-8")


def figure(rows: int, cols: int, *, figsize, margins, **subplot_kw):
    """A figure and its axes without pyplot (no GUI backend, nothing global) and with fixed margins
    (left, right, bottom, top): tight_layout measured every text of every figure, half the report's time."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize)
    FigureCanvasAgg(fig)
    axes = fig.subplots(rows, cols, **subplot_kw)
    left, right, bottom, top = margins
    fig.subplots_adjust(left=left, right=right, bottom=bottom, top=top, hspace=0.25, wspace=0.12)
    return fig, axes


def plot_time(runs, out: Path) -> list[str]:
    files = []
    shown = [k for k in STYLE if k in runs]
    for b, road in enumerate(ROADS):
        fig, axes = figure(3, 1, figsize=(9, 8), sharex=True, margins=(0.09, 0.97, 0.07, 0.95))
        for label in shown:
            run = runs[label][0]
            color, ls = STYLE[label]
            for ax, dof, scale in zip(axes, (4, 5, 6), (1e3, 1e3, 1e3)):
                ax.plot(run.t, run.q[:, b, dof] * scale, color=color, ls=ls, lw=1.2, label=label)
        for ax, name in zip(axes, ("heave x5 [mm]", "pitch x6 [mrad]", "roll x7 [mrad]")):
            ax.set_ylabel(name)
            ax.grid(alpha=0.3)
        axes[0].legend(ncol=5, fontsize=8, loc="upper right")
        axes[0].set_title(f"System response, {road} (cf. the paper's Figure {6 if b == 0 else 8})")
        axes[-1].set_xlabel("time [s]")
        name = f"{road}_response.png"
        fig.savefig(out / name, dpi=110)
        files.append(name)

        fig, axes = figure(2, 2, figsize=(10, 6), sharex=True, sharey=True, margins=(0.08, 0.98, 0.09, 0.9))
        for i, ax in enumerate(axes.flat):
            for label in ("pid", "fuzzy", "pid (tuned)", "fuzzy (tuned)"):
                run = runs[label][0]
                color, ls = STYLE[label]
                ax.plot(run.t, run.voltage_v[:, b, i], color=color, ls=ls, lw=1, label=label)
            ax.set_title(f"corner {i + 1} ({CORNERS[i]})", fontsize=9)
            ax.grid(alpha=0.3)
        axes[0, 0].legend(fontsize=8)
        for ax in axes[:, 0]:
            ax.set_ylabel("damper voltage [V]")
        for ax in axes[-1]:
            ax.set_xlabel("time [s]")
        fig.suptitle(f"Control signals, {road} (cf. the paper's Figure {7 if b == 0 else 9})")
        name = f"{road}_control.png"
        fig.savefig(out / name, dpi=110)
        files.append(name)
    return files


def frequency_response(params, cal, tuned_cal, rate_hz, progress, extra_laws=()):
    variants = [("passive", None, None), ("pid", "pid", cal), ("fuzzy", "fuzzy", cal), ("pid (tuned)", "pid", tuned_cal),
                ("fuzzy (tuned)", "fuzzy", tuned_cal), ("skyhook", "skyhook", cal), ("groundhook", "groundhook", cal),
                ("sh-add", "sh-add", cal)] + [(spec, spec, cal) for spec in extra_laws]
    results = {}
    for label, law, c in variants:
        progress(f"sine dwell, {label}")
        results[label] = sine_dwell(params, law, c, rate_hz=rate_hz)
    return results


def write_frequency(results, out: Path) -> str:
    import matplotlib

    labels = list(results)
    freqs = results[labels[0]]["frequency_hz"]
    with open(out / "frequency_response.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["frequency_hz"] + [f"{lab} {k}" for lab in labels for k in ("heave_m_per_m", "pitch_rad_per_m", "roll_rad_per_m")])
        for i, f in enumerate(freqs):
            w.writerow([f] + [f"{results[lab][k][i]:.5g}" for lab in labels for k in ("heave_m_per_m", "pitch_rad_per_m", "roll_rad_per_m")])
    md = ["| f [Hz] | " + " | ".join(labels) + " |", "|---|" + "---|" * len(labels)]
    for i, f in enumerate(freqs):
        md.append(f"| {f:g} | " + " | ".join(f"{results[lab]['heave_m_per_m'][i]:.3f}" for lab in labels) + " |")
    (out / "frequency_response.md").write_text(
        f"Heave gain RMS(x5)/RMS(z_r) [m/m], all four wheels in phase, amplitude {DEFAULT_AMPLITUDE_M} m.\n\n"
        + "\n".join(md) + "\n", encoding="utf-8")
    fig, axes = figure(3, 1, figsize=(8, 9), sharex=True, margins=(0.11, 0.97, 0.06, 0.95))
    colors = matplotlib.rcParams["axes.prop_cycle"].by_key()["color"]
    for j, lab in enumerate(labels):
        color, ls = STYLE.get(lab, (colors[j % len(colors)], ":"))
        for ax, key in zip(axes, ("heave_m_per_m", "pitch_rad_per_m", "roll_rad_per_m")):
            ax.loglog(freqs, results[lab][key], color=color, ls=ls, marker=".", label=lab)
    for ax, name in zip(axes, ("heave [m/m]", "pitch [rad/m]", "roll [rad/m]")):
        ax.set_ylabel(name)
        ax.grid(alpha=0.3, which="both")
    axes[0].legend(fontsize=8, ncol=2)
    axes[0].set_title(f"Sine-dwell frequency response, {DEFAULT_AMPLITUDE_M} m in phase (cf. the paper's Figure 10)")
    axes[-1].set_xlabel("frequency [Hz]")
    fig.savefig(out / "frequency_response.png", dpi=110)
    return "frequency_response.png"


def headline(rows) -> dict:
    """Peak heave of PID and fuzzy against passive, and fuzzy against PID, per road."""
    out = {}
    for road in ROADS:
        peak = {r["variant"]: r["peak_heave_m"] for r in rows if r["road"] == road}
        out[road] = {
            "peak_heave_mm": {k: round(v * 1e3, 3) for k, v in peak.items()},
            "paper_gains": {"pid_vs_passive_pct": pct(peak["pid"], peak["passive"]),
                            "fuzzy_vs_passive_pct": pct(peak["fuzzy"], peak["passive"]),
                            "fuzzy_vs_pid_pct": pct(peak["fuzzy"], peak["pid"])},
            "tuned_gains": {"pid_vs_passive_pct": pct(peak["pid (tuned)"], peak["passive"]),
                            "fuzzy_vs_passive_pct": pct(peak["fuzzy (tuned)"], peak["passive"]),
                            "fuzzy_vs_pid_pct": pct(peak["fuzzy (tuned)"], peak["pid (tuned)"])},
        }
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="hil-report", description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog="tuning cost: " + COST_TEXT)
    ap.add_argument("--out", metavar="DIR", default="report", help="output folder (default report/)")
    ap.add_argument("--rate", type=float, default=DEFAULT_RATE_HZ, help="controller rate in Hz (default 500)")
    ap.add_argument("--params", metavar="FILE", default=None, help="plant parameter file (default: shipped)")
    ap.add_argument("--calibration", metavar="FILE", default=None, help="ECU calibration (default: shipped)")
    ap.add_argument("--law", metavar="SPEC", action="append", default=[],
                    help="also compare this law (repeatable): a plug-in, MODULE:CLASS or path/to/file.py:CLASS, "
                         "or a registered name")
    ap.add_argument("--no-frequency", action="store_true", help="skip the sine-dwell frequency response")
    ap.add_argument("--quiet", action="store_true", help="no progress display")
    args = ap.parse_args(argv)
    from mr_hil.controller.laws import LawError, calibration_sections

    try:
        sections = {}
        for spec in args.law:
            sections.update(calibration_sections(spec))
        params, cal = load_parameters(args.params), load_calibration(args.calibration, extra=sections)
    except (ParameterError, CalibrationError, LawError) as exc:
        ap.error(str(exc))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    extra = len(args.law)
    steps = 2 * 3 + 1 + 4 + len(REFERENCE_LAWS) + extra + (0 if args.no_frequency else 8 + extra) + 1
    progress = Steps(steps, args.quiet)  # tuning rounds, runs, sine dwells, json
    started = time.perf_counter()

    tuner = Tuner(params, cal, args.rate, progress=progress)
    pid_tune, fuzzy_tune = tuner.tune("pid"), tuner.tune("fuzzy")
    tuned_cal = calibration_with(calibration_with(cal, pid_tune), fuzzy_tune)
    runs = run_variants(params, cal, tuned_cal, args.rate, progress, args.law)
    rows = metrics_rows(runs)
    write_metrics(rows, out)
    figures = plot_time(runs, out)
    if not args.no_frequency:
        figures.append(write_frequency(frequency_response(params, cal, tuned_cal, args.rate, progress, args.law), out))
    progress("writing report.json")
    report = {
        "rate_hz": args.rate,
        "tuning": {"pid": pid_tune.as_dict(), "fuzzy": fuzzy_tune.as_dict()},
        "laws": {label: desc for label, (_, desc) in runs.items()},
        "headline": headline(rows),
        "figures": figures,
        "seconds": time.perf_counter() - started,
    }
    (out / "report.json").write_text(json.dumps(report, indent=2, default=float) + "\n", encoding="utf-8")
    if not args.quiet:
        print((out / "metrics.md").read_text(encoding="utf-8"))
        for road, h in report["headline"].items():
            for which in ("paper_gains", "tuned_gains"):
                g = h[which]
                print(f"{road}, {which.replace('_', ' ')}: PID {g['pid_vs_passive_pct']:+.1f} % vs passive, "
                      f"fuzzy {g['fuzzy_vs_passive_pct']:+.1f} % vs passive, fuzzy {g['fuzzy_vs_pid_pct']:+.1f} % vs PID")
        print(f"tuned PID {pid_tune.gains} (J {pid_tune.cost:.3f}, paper {pid_tune.paper_cost:.3f}); "
              f"tuned fuzzy {fuzzy_tune.gains} (J {fuzzy_tune.cost:.3f}, paper {fuzzy_tune.paper_cost:.3f})")
        print(f"wrote {out}/ in {report['seconds']:.1f} s: metrics.md, metrics.csv, "
              + ", ".join(figures) + ", report.json")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
