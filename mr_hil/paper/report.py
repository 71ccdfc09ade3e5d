"""The paper's comparison as one command (`hil-report`, whose command line is mr_hil.cli.hil_report),
plus the reference laws.

Passive vs PID vs fuzzy (paper gains and auto-tuned) and skyhook, groundhook, SH-ADD on
bump1 and bump2: response and control-signal figures like the paper's Figures 6-9, a
metrics table with the change against passive (Markdown and CSV), and the sine-dwell
frequency response (Figure 10) as a figure and a table. Everything is batched; about half
a minute on a 2-core machine.

The car is the paper's, linear tyre included (ReportOptions.tyre_model, `hil-report --tyre`):
on bump1 at 10 km/h that tyre pulls the right wheels down for some laws where a real one would
leave the road; docs/guide/tyre.md gives the differences.
"""

from __future__ import annotations

import csv
import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mr_hil.controller.config import load_calibration
from mr_hil.controller.laws import calibration_sections
from mr_hil.dbc import CORNERS
from mr_hil.offline.closed_loop import DEFAULT_RATE_HZ, run_law
from mr_hil.plant.params import load_parameters
from mr_hil.plant.roads import make_road
from mr_hil.plant.simulate import simulate

from .frequency import DEFAULT_AMPLITUDE_M, MEASURES, OUTPUTS, sine_dwell
from .tuning import SearchHooks, Tuner, calibration_with

ROADS = ("bump1", "bump2")
REFERENCE_LAWS = ("passive-mr", "skyhook", "skyhook-onoff", "groundhook", "sh-add")
FREQUENCY_LAWS = ("skyhook", "groundhook", "sh-add")  # the reference laws in the frequency response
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


@dataclass(frozen=True)
class ReportOptions:
    """What hil-report writes, from its command line."""

    out: Path
    rate_hz: float = DEFAULT_RATE_HZ
    params_file: str | None = None  # None: the shipped files
    calibration_file: str | None = None
    laws: tuple[str, ...] = ()  # plug-in laws compared as well
    frequency: bool = True  # the sine-dwell frequency response
    tyre_model: str = "linear"  # the paper's tyre, whatever the parameter file says

    @property
    def steps(self) -> int:
        """Phases the report announces: tuning rounds, runs, sine dwells, report.json."""
        extra = len(self.laws)
        return 2 * 3 + 1 + 4 + len(REFERENCE_LAWS) + extra + (8 + extra if self.frequency else 0) + 1


def pct(value, base):
    return None if value is None or base in (None, 0) else 100.0 * (value - base) / base


def variants(cal, tuned_cal, references, extra_laws) -> list[tuple]:
    """(label, law, calibration): PID and fuzzy with the paper's and the tuned gains, then `references` and
    the plug-in laws `extra_laws`."""
    return [("pid", "pid", cal), ("fuzzy", "fuzzy", cal), ("pid (tuned)", "pid", tuned_cal),
            ("fuzzy (tuned)", "fuzzy", tuned_cal)] + [(law, law, cal) for law in (*references, *extra_laws)]


def run_variants(params, cal, tuned_cal, rate_hz, progress, extra_laws=()):
    """Runs per variant label: (RunResult over ROADS, description); extra_laws: plug-in law specs."""
    roads = [make_road(r, speed_kmh=params.speed_kmh, wheelbase_m=params.wheelbase_m) for r in ROADS]
    progress("passive car on " + ", ".join(ROADS))
    runs = {"passive": (simulate(params, roads, damper="passive"), {"name": "passive", "damping_n_s_per_m": 1250})}
    for label, law, c in variants(cal, tuned_cal, REFERENCE_LAWS, extra_laws):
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
                row.update({key: m[key], key + "_vs_passive_pct": pct(m[key], base[key])})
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
        lines += [f"| {r['variant']} | " + " | ".join(_cell(r, key, scale) for key, _, scale in TABLE_METRICS)
                  + f" | {r['mean_voltage_v']:.2f} |" for r in rows if r["road"] == road]
        lines.append("")
    (out / "metrics.md").write_text("\n".join(lines), encoding="utf-8")


def _cell(row: dict, key: str, scale: float) -> str:
    """A metric of the table in its unit, with its change against the passive car."""
    value, change = row[key], row[key + "_vs_passive_pct"]
    text = "n/a" if value is None else f"{value * scale:.3g}"
    return text if change is None or row["variant"] == "passive" else f"{text} ({change:+.0f} %)"


def figure(rows: int, cols: int, *, figsize, margins, **subplot_kw):
    """A figure and its axes without pyplot (no GUI backend, nothing global) and with fixed margins
    (left, right, bottom, top): tight_layout measured every text of every figure, half the report's time."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg  # lazy: an optional extra, 0.2 s at start-up
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize)
    FigureCanvasAgg(fig)
    axes = fig.subplots(rows, cols, **subplot_kw)
    fig.subplots_adjust(**dict(zip(("left", "right", "bottom", "top"), margins)), hspace=0.25, wspace=0.12)
    return fig, axes


def plot_time(runs, out: Path) -> list[str]:
    files = []
    shown = [k for k in STYLE if k in runs]
    for b, road in enumerate(ROADS):
        fig, axes = figure(3, 1, figsize=(9, 8), sharex=True, margins=(0.09, 0.97, 0.07, 0.95))
        for label in shown:
            run = runs[label][0]
            color, ls = STYLE[label]
            for ax, dof in zip(axes, OUTPUTS.values()):
                ax.plot(run.t, run.q[:, b, dof] * 1e3, color=color, ls=ls, lw=1.2, label=label)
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
    results = {}
    for label, law, c in [("passive", None, None), *variants(cal, tuned_cal, FREQUENCY_LAWS, extra_laws)]:
        progress(f"sine dwell, {label}")
        results[label] = sine_dwell(params, law, c, rate_hz=rate_hz)
    return results


FREQUENCY_NOTE = (
    "## The fundamental and the distortion\n\n"
    "Each cell: the fundamental's gain (the projection of the output on sin and cos at the dwell frequency, over "
    "the same whole periods, against the road's) and, in brackets, the distortion: the RMS of what is not the "
    "fundamental (offset, harmonics, slow wander) over the RMS of the output. Where the distortion is large the "
    "RMS ratio above is not a gain of the loop: see [fidelity](../guide/fidelity.md). The phase, the offset, the "
    "largest other component and the change from one period to the next are in `frequency_response.csv`.\n")
OUTPUT_NAMES = {"heave_m_per_m": "heave [m/m]", "pitch_rad_per_m": "pitch [rad/m]", "roll_rad_per_m": "roll [rad/m]"}


def write_frequency(results, out: Path) -> str:
    """frequency_response.csv, .md and .png from sine_dwell's results per label; the figure's name."""
    labels = list(results)
    freqs = results[labels[0]]["frequency_hz"]
    with open(out / "frequency_response.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        # the RMS ratios first, as before; then the analysis of each point
        w.writerow(["frequency_hz"] + [f"{lab} {k}" for lab in labels for k in OUTPUTS]
                   + [f"{lab} {k} {m}" for lab in labels for k in OUTPUTS for m in MEASURES])
        for i, f in enumerate(freqs):
            w.writerow([f] + [f"{results[lab][k][i]:.5g}" for lab in labels for k in OUTPUTS]
                       + [f"{results[lab]['analysis'][k][m][i]:.5g}" for lab in labels for k in OUTPUTS for m in MEASURES])
    head = ["| f [Hz] | " + " | ".join(labels) + " |", "|---|" + "---|" * len(labels)]
    rms = head + [f"| {f:g} | " + " | ".join(f"{results[lab]['heave_m_per_m'][i]:.3f}" for lab in labels) + " |"
                  for i, f in enumerate(freqs)]
    fundamental = []
    for key, name in OUTPUT_NAMES.items():
        fundamental += ["", f"### {name}: fundamental gain (distortion)", "", *head]
        fundamental += [f"| {f:g} | " + " | ".join(_fundamental_cell(results[lab]["analysis"][key], i)
                                                   for lab in labels) + " |" for i, f in enumerate(freqs)]
    (out / "frequency_response.md").write_text(
        f"Heave gain RMS(x5)/RMS(z_r) [m/m], all four wheels in phase, amplitude {DEFAULT_AMPLITUDE_M} m.\n\n"
        + "\n".join(rms) + "\n\n" + FREQUENCY_NOTE + "\n".join(fundamental) + "\n", encoding="utf-8")
    return plot_frequency(results, out)


def _fundamental_cell(analysis: dict, i: int) -> str:
    return f"{analysis['gain'][i]:.3g} ({100 * analysis['distortion'][i]:.0f} %)"


def plot_frequency(results, out: Path) -> str:
    """The RMS ratio (left, as the paper's Figure 10) and the fundamental's gain (right) of every label."""
    import matplotlib  # lazy: an optional extra, 0.2 s at start-up

    labels = list(results)
    freqs = results[labels[0]]["frequency_hz"]
    fig, axes = figure(3, 2, figsize=(12, 9), sharex=True, sharey="row", margins=(0.08, 0.98, 0.06, 0.93))
    colors = matplotlib.rcParams["axes.prop_cycle"].by_key()["color"]
    for j, lab in enumerate(labels):
        color, ls = STYLE.get(lab, (colors[j % len(colors)], ":"))
        for row, key in zip(axes, OUTPUTS):
            row[0].loglog(freqs, results[lab][key], color=color, ls=ls, marker=".", label=lab)
            row[1].loglog(freqs, results[lab]["analysis"][key]["gain"], color=color, ls=ls, marker=".", label=lab)
    for row, name in zip(axes, OUTPUT_NAMES.values()):
        row[0].set_ylabel(name)
        for ax in row:
            ax.grid(alpha=0.3, which="both")
    axes[0, 0].legend(fontsize=8, ncol=2)
    axes[0, 0].set_title("RMS(output) / RMS(road)")
    axes[0, 1].set_title("fundamental's gain")
    fig.suptitle(f"Sine-dwell frequency response, {DEFAULT_AMPLITUDE_M} m in phase (cf. the paper's Figure 10)")
    for ax in axes[-1]:
        ax.set_xlabel("frequency [Hz]")
    fig.savefig(out / "frequency_response.png", dpi=110)
    return "frequency_response.png"


def headline(rows) -> dict:
    """Peak heave of PID and fuzzy against passive, and fuzzy against PID, per road."""
    out = {}
    for road in ROADS:
        peak = {r["variant"]: r["peak_heave_m"] for r in rows if r["road"] == road}
        out[road] = {"peak_heave_mm": {k: round(v * 1e3, 3) for k, v in peak.items()}}
        for which, pid, fuzzy in (("paper_gains", "pid", "fuzzy"), ("tuned_gains", "pid (tuned)", "fuzzy (tuned)")):
            out[road][which] = {"pid_vs_passive_pct": pct(peak[pid], peak["passive"]),
                                "fuzzy_vs_passive_pct": pct(peak[fuzzy], peak["passive"]),
                                "fuzzy_vs_pid_pct": pct(peak[fuzzy], peak[pid])}
    return out


def load_inputs(options: ReportOptions):
    """The car and the calibration (with the plug-in laws' sections); ParameterError, CalibrationError
    or LawError where a file or a law is wrong."""
    sections = {k: v for spec in options.laws for k, v in calibration_sections(spec).items()}
    params = load_parameters(options.params_file, overrides={"tyre.model": options.tyre_model})
    return params, load_calibration(options.calibration_file, extra=sections)


def make_report(options: ReportOptions, params, cal, progress: Callable[[str], None]) -> dict:
    """Tune, run every law, write metrics, figures and report.json into options.out; the report."""
    out, rate = options.out, options.rate_hz
    out.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    tuner = Tuner(params, cal, rate, hooks=SearchHooks(progress))
    pid_tune, fuzzy_tune = tuner.tune("pid"), tuner.tune("fuzzy")
    tuned_cal = calibration_with(calibration_with(cal, pid_tune), fuzzy_tune)
    runs = run_variants(params, cal, tuned_cal, rate, progress, options.laws)
    rows = metrics_rows(runs)
    write_metrics(rows, out)
    figures = plot_time(runs, out)
    if options.frequency:
        figures.append(write_frequency(frequency_response(params, cal, tuned_cal, rate, progress, options.laws), out))
    progress("writing report.json")
    report = {
        "rate_hz": rate,
        "tuning": {"pid": pid_tune.as_dict(), "fuzzy": fuzzy_tune.as_dict()},
        "laws": {label: desc for label, (_, desc) in runs.items()},
        "headline": headline(rows),
        "figures": figures,
        "seconds": time.perf_counter() - started,
    }
    (out / "report.json").write_text(json.dumps(report, indent=2, default=float) + "\n", encoding="utf-8")
    return report


def print_report(report: dict, out: Path) -> None:
    """The metrics table, the headline and what was written, on stdout."""
    print((out / "metrics.md").read_text(encoding="utf-8"))
    for road, h in report["headline"].items():
        for which in ("paper_gains", "tuned_gains"):
            g = h[which]
            print(f"{road}, {which.replace('_', ' ')}: PID {g['pid_vs_passive_pct']:+.1f} % vs passive, "
                  f"fuzzy {g['fuzzy_vs_passive_pct']:+.1f} % vs passive, fuzzy {g['fuzzy_vs_pid_pct']:+.1f} % vs PID")
    pid_tune, fuzzy_tune = report["tuning"]["pid"], report["tuning"]["fuzzy"]
    print(f"tuned PID {pid_tune['gains']} (J {pid_tune['cost']:.3f}, paper {pid_tune['paper_gains_cost']:.3f}); "
          f"tuned fuzzy {fuzzy_tune['gains']} (J {fuzzy_tune['cost']:.3f}, paper {fuzzy_tune['paper_gains_cost']:.3f})")
    print(f"wrote {out}/ in {report['seconds']:.1f} s: metrics.md, metrics.csv, "
          + ", ".join(report["figures"]) + ", report.json")
