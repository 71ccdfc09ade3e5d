"""Benchmark of hil-sweep (`python -m analysis.sweep_bench`): issue targets, measured as ratios in one run.

The sweep: SCENARIOS scenarios of 5 s (ISO 8608 class C, 16 seeds x 2 speeds x 8 body masses =
256 cars on roads; each the passive car, PID, fuzzy and skyhook). Measured, alternating the
runs and keeping the best of each (the machine is shared):
  - the whole command (`hil-sweep`, default options, from process start to exit): aggregate
    simulated time over wall time; with its phases from sweep.json;
  - 1 worker against 2 workers: the compute phase (from the first task submitted to the last
    row written; cluster start and kernel loading excluded, and reported);
  - Dask against calling the same chunk function directly in this process, one chunk after the
    other, rows written alike: the overhead of the 1-worker compute phase;
  - every row against its single run (max relative difference over every metric).
Prints a table and writes JSON (--out).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

SWEEP = """\
[sweep]
name = "bench"
laws = ["pid", "fuzzy", "skyhook"]
roads = ["iso8608-C"]
seeds = {seeds}
speeds_kmh = [30, 60]
duration_s = 5

[sweep.params]
"body.mass_kg" = {masses}
"""
TARGETS = {"whole": 5000.0, "scaling": 1.7, "overhead": 0.10, "rows": 1e-12}


def load() -> str:
    return Path("/proc/loadavg").read_text().split(" ")[0] if Path("/proc/loadavg").exists() else "n/a"


def write_sweep(folder: Path, scenarios: int) -> Path:
    cars = scenarios // 4  # 4 scenarios per car on a road: passive + 3 laws
    seeds = max(1, cars // 16)
    masses = [round(1000.0 + 50.0 * i, 1) for i in range(max(1, cars // (2 * seeds)))]
    path = folder / "bench.toml"
    path.write_text(SWEEP.format(seeds=list(range(1, seeds + 1)), masses=masses))
    return path


def whole_command(path: Path, out: Path, workers: int, figures: bool = True) -> dict:
    argv = [sys.executable, "-m", "analysis.sweep", str(path), "--out", str(out), "--workers", str(workers), "--quiet"]
    t0 = time.perf_counter()
    subprocess.run(argv + ([] if figures else ["--no-figures"]), check=True, env=dict(os.environ, CI="true"),
                   stdout=subprocess.DEVNULL)
    wall = time.perf_counter() - t0
    record = json.loads((out / "sweep.json").read_text())
    return {**record, "command_wall_s": wall}


def direct(path: Path, out: Path) -> dict:
    """The same chunks, called here one after the other (no Dask), rows written as hil-sweep does."""
    from .sweep_file import load_sweep
    from .sweep_run import chunk_size, plan_chunks, run_chunk, warm_kernels
    from .sweep_store import Store

    sweep = load_sweep(path)
    warm_kernels()
    store = Store(sweep, out)
    chunks = plan_chunks(sweep, sweep.scenarios, chunk_size(sweep))
    t0 = time.perf_counter()
    simulated = 0.0
    for c in chunks:
        result = run_chunk(c, threads=1)
        store.write_part(result.ids, result.rows)
        simulated += sum(r["duration_s"] for r in result.rows)
    seconds = time.perf_counter() - t0
    store.merge()
    return {"compute_s": seconds, "simulated_s": simulated}


def worst_row_difference(path: Path, results: Path) -> tuple[float, int]:
    """Max relative difference, over every metric of every row, against the scenario run alone."""
    import pyarrow.parquet as pq

    from analysis.closed_loop import run_law
    from plant_emulator.simulate import simulate

    from .sweep_file import PASSIVE, load_sweep
    from .sweep_run import flat_metrics, road_of

    sweep = load_sweep(path)
    rows = {r["scenario_id"]: r for r in pq.read_table(results).to_pylist()}
    worst = 0.0
    for s in sweep.scenarios:
        road = road_of(s, sweep.road_settings)
        if s.law == PASSIVE:
            run = simulate(s.params, road, damper="passive", duration_s=sweep.duration_s)
        else:
            run = run_law(s.params, road, s.law, s.calibration, rate_hz=sweep.rate_hz, duration_s=sweep.duration_s)[0]
        row = rows[s.id]
        for key, value in flat_metrics(run.metrics()).items():
            if value is None or row[key] is None:
                worst = worst if value is row[key] else float("inf")
            elif value != row[key]:
                worst = max(worst, abs(row[key] - value) / abs(value))
    return worst, len(sweep.scenarios)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m analysis.sweep_bench", description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenarios", type=int, default=1024, help="sweep size (a multiple of 64; default 1024)")
    ap.add_argument("--repeat", type=int, default=2, help="rounds of the alternating runs (default 2)")
    ap.add_argument("--out", default="sweep-bench.json", help="JSON results (default sweep-bench.json)")
    args = ap.parse_args(argv)
    os.environ["CI"] = "true"
    with tempfile.TemporaryDirectory(prefix="sweep-bench-") as tmp:
        tmp = Path(tmp)
        path = write_sweep(tmp, args.scenarios)
        load_before = load()
        runs: dict[str, list[dict]] = {"direct": [], "dask1": [], "dask2": []}
        for i in range(args.repeat):
            runs["dask2"].append(whole_command(path, tmp / f"d2-{i}", 2))
            runs["dask1"].append(whole_command(path, tmp / f"d1-{i}", 1, figures=False))
            runs["direct"].append(direct(path, tmp / f"direct-{i}"))
        worst, checked = worst_row_difference(path, tmp / "d2-0" / "results.parquet")
        load_after = load()
    best = {k: min(v, key=lambda r: r["compute_s"]) for k, v in runs.items()}
    whole = min(runs["dask2"], key=lambda r: r["command_wall_s"])
    simulated = whole["simulated_s"]
    figures = {
        "scenarios": whole["scenarios"], "simulated_s": simulated, "load_before": load_before, "load_after": load_after,
        "whole_command_s": whole["command_wall_s"], "whole_real_time": simulated / whole["command_wall_s"],
        "whole_phases_s": {k: whole.get(k) for k in ("load_s", "engine_start_s", "warm_s", "compute_s", "finish_s")},
        "compile_s": max(w["compile_s"] for r in runs["dask2"] + runs["dask1"] for w in r.get("warm", [])),
        "compute_real_time_2_workers": simulated / best["dask2"]["compute_s"],
        "scaling_1_to_2_workers": best["dask1"]["compute_s"] / best["dask2"]["compute_s"],
        "dask_overhead_1_worker": best["dask1"]["compute_s"] / best["direct"]["compute_s"] - 1.0,
        "compute_s": {k: r["compute_s"] for k, r in best.items()},
        "profile_2_workers_s": best["dask2"]["profile"],
        "worst_row_difference": worst, "rows_checked": checked,
    }
    met = {"whole": figures["whole_real_time"] >= TARGETS["whole"],
           "scaling": figures["scaling_1_to_2_workers"] >= TARGETS["scaling"],
           "overhead": figures["dask_overhead_1_worker"] <= TARGETS["overhead"],
           "rows": worst <= TARGETS["rows"]}
    figures["met"] = met
    Path(args.out).write_text(json.dumps(figures, indent=2) + "\n", encoding="utf-8")
    phases = ", ".join(f"{k.removesuffix('_s')} {v:.1f} s" for k, v in figures["whole_phases_s"].items() if v is not None)
    prof = ", ".join(f"{k.removesuffix('_s')} {v:.1f} s" for k, v in figures["profile_2_workers_s"].items())
    print(f"hil-sweep benchmark: {figures['scenarios']} scenarios of 5 s; load average {load_before} -> {load_after}")
    print(f"  whole command, 2 workers: {figures['whole_command_s']:.1f} s, {figures['whole_real_time']:,.0f}x real time "
          f"(target >= {TARGETS['whole']:,.0f}x: {'met' if met['whole'] else 'missed'}); phases: {phases}")
    print(f"  compute phase: direct {best['direct']['compute_s']:.2f} s, 1 worker {best['dask1']['compute_s']:.2f} s, "
          f"2 workers {best['dask2']['compute_s']:.2f} s ({figures['compute_real_time_2_workers']:,.0f}x real time)")
    print(f"  1 -> 2 workers: {figures['scaling_1_to_2_workers']:.2f}x (target >= {TARGETS['scaling']}: "
          f"{'met' if met['scaling'] else 'missed'}); Dask overhead (1 worker vs direct): "
          f"{100 * figures['dask_overhead_1_worker']:+.1f} % (target <= 10 %: {'met' if met['overhead'] else 'missed'})")
    print(f"  where the workers' time went (2 workers, summed): {prof}; kernels compiled in "
          f"{figures['compile_s']:.1f} s at most (0 = loaded from the cache)")
    print(f"  rows vs single runs: worst relative difference {worst:.1e} over every metric of {checked} rows "
          f"(target <= 1e-12: {'met' if met['rows'] else 'missed'})")
    print(f"  wrote {args.out}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
