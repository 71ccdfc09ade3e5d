"""Benchmark of hil-sweep (`python -m bench.sweep`): issue targets, measured as ratios in one run.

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
On a shared machine wall time says as much about the neighbours as about the sweep, so each
figure is also given in CPU time (all processes of the run: driver, scheduler, nannies,
workers), which the neighbours do not change. Prints a table and writes JSON (--out).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

import pyarrow.parquet as pq

from mr_hil.offline.closed_loop import run_law
from mr_hil.plant.metrics import flat_metrics
from mr_hil.plant.simulate import simulate
from mr_hil.sweep.chunks import chunk_size, forget_roads, plan_chunks, road_of, run_chunk, warm_kernels
from mr_hil.sweep.file import PASSIVE, load_sweep
from mr_hil.sweep.store import Store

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


def whole_command(path: Path, out: Path, workers: int | None, figures: bool = True) -> dict:
    """The command as a user types it; workers None: default options (in this process for this size)."""
    argv = [sys.executable, "-m", "mr_hil.cli.hil_sweep", str(path), "--out", str(out), "--quiet",
            *(["--workers", str(workers)] if workers else [])]
    t0 = time.perf_counter()
    subprocess.run(argv + ([] if figures else ["--no-figures"]), check=True, env=dict(os.environ, CI="true"),
                   stdout=subprocess.DEVNULL)
    wall = time.perf_counter() - t0
    record = json.loads((out / "sweep.json").read_text())
    return {**record, "command_wall_s": wall}


def direct(path: Path, out: Path, threads: int = 1, pool: int = 1) -> dict:
    """The same chunks, called here (no Dask), rows written as hil-sweep does; threads: the batch
    kernels' threads (run_law's own parallelism); pool: chunks side by side on that many threads
    (hil-sweep's in-process way: pool 2, threads 1 on 2 CPUs), else one after the other."""
    from concurrent.futures import ThreadPoolExecutor  # lazy: only the pooled floor uses it

    sweep = load_sweep(path)
    warm_kernels()
    forget_roads()  # build the roads as a fresh worker does
    store = Store(sweep, out)
    chunks = plan_chunks(sweep, sweep.scenarios, chunk_size(sweep))
    t0, cpu0 = time.perf_counter(), time.process_time()
    simulated = 0.0
    profile: Counter = Counter()  # seconds by phase, summed over the chunks
    with ThreadPoolExecutor(pool) as executor:
        for result in executor.map(lambda c: run_chunk(c, threads=threads), chunks):
            store.write_part(result.ids, result.rows)
            simulated += sum(r["duration_s"] for r in result.rows)
            profile.update(result.seconds)
    seconds, cpu = time.perf_counter() - t0, time.process_time() - cpu0
    store.merge()
    return {"compute_s": seconds, "cpu_s": cpu, "simulated_s": simulated, "profile": profile}


def worst_row_difference(path: Path, results: Path) -> tuple[float, int]:
    """Max relative difference, over every metric of every row, against the scenario run alone."""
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


def measure(scenarios: int, repeat: int) -> tuple[dict, dict]:
    """The alternating runs (each kind `repeat` times) and the rows' check; the runs by kind and the
    facts of the machine."""
    with tempfile.TemporaryDirectory(prefix="sweep-bench-") as tmp:
        tmp = Path(tmp)
        path = write_sweep(tmp, scenarios)
        machine = {"load_before": load()}
        runs: dict[str, list[dict]] = {"direct": [], "direct2": [], "dask1": [], "dask2": []}
        for i in range(repeat):
            runs["dask2"].append(whole_command(path, tmp / f"d2-{i}", 2))
            runs["dask1"].append(whole_command(path, tmp / f"d1-{i}", 1, figures=False))
            runs["direct"].append(direct(path, tmp / f"direct-{i}"))
            runs["direct2"].append(direct(path, tmp / f"direct2-{i}", threads=2))
        machine["worst"], machine["checked"] = worst_row_difference(path, tmp / "d2-0" / "results.parquet")
        machine["load_after"] = load()
    return runs, machine


def figures_of(runs: dict, machine: dict) -> dict:
    """The benchmark's figures: the best run of each kind (wall and CPU), ratios, the targets met."""
    best = {k: min(v, key=lambda r: r["compute_s"]) for k, v in runs.items()}
    least = {k: min(v, key=lambda r: r["cpu_s"]) for k, v in runs.items()}
    whole = min(runs["dask2"], key=lambda r: r["command_wall_s"])
    simulated, n, worst = whole["simulated_s"], whole["scenarios"], machine["worst"]
    cpu_profiles = {name: {k.removesuffix("_cpu_s"): v for k, v in r["profile"].items() if k.endswith("_cpu_s")}
                    for name, r in least.items()}
    figures = {
        "scenarios": n, "simulated_s": simulated, "load_before": machine["load_before"],
        "load_after": machine["load_after"],
        "whole_command_s": whole["command_wall_s"], "whole_real_time": simulated / whole["command_wall_s"],
        "whole_phases_s": {k: whole.get(k) for k in ("load_s", "engine_start_s", "warm_s", "compute_s", "finish_s")},
        "compile_s": max(w["compile_s"] for r in runs["dask2"] + runs["dask1"] for w in r.get("warm", [])),
        "compute_s": {k: r["compute_s"] for k, r in best.items()},
        "compute_real_time_2_workers": simulated / best["dask2"]["compute_s"],
        "scaling_1_to_2_workers": best["dask1"]["compute_s"] / best["dask2"]["compute_s"],
        "dask_overhead_1_worker": best["dask1"]["compute_s"] / best["direct"]["compute_s"] - 1.0,
        "cpu_s": {k: r["cpu_s"] for k, r in least.items()},
        "cpu_ms_per_scenario": {k: 1e3 * r["cpu_s"] / n for k, r in least.items()},
        "dask_overhead_cpu_1_worker": least["dask1"]["cpu_s"] / least["direct"]["cpu_s"] - 1.0,
        "dask_overhead_cpu_2_workers": least["dask2"]["cpu_s"] / least["direct"]["cpu_s"] - 1.0,
        # what 2 free cores would give: the 1-worker CPU time over half the 2-worker CPU time
        "scaling_cpu_bound": least["dask1"]["cpu_s"] / (least["dask2"]["cpu_s"] / 2),
        "real_time_per_core_cpu": simulated / least["direct"]["cpu_s"],
        "chunk_cpu_profile_s": cpu_profiles,
        "profile_2_workers_s": best["dask2"]["profile"],
        "worst_row_difference": worst, "rows_checked": machine["checked"],
    }
    figures["met"] = {"whole": figures["whole_real_time"] >= TARGETS["whole"],
                      "scaling": figures["scaling_1_to_2_workers"] >= TARGETS["scaling"],
                      "overhead": figures["dask_overhead_1_worker"] <= TARGETS["overhead"],
                      "rows": worst <= TARGETS["rows"]}
    return figures


def print_figures(figures: dict, out: str) -> None:
    met, n, simulated = figures["met"], figures["scenarios"], figures["simulated_s"]
    compute, worst = figures["compute_s"], figures["worst_row_difference"]
    verdict = lambda ok: "met" if ok else "missed"  # noqa: E731
    phases = ", ".join(f"{k.removesuffix('_s')} {v:.1f} s" for k, v in figures["whole_phases_s"].items() if v is not None)
    prof = "; ".join(f"{name} " + ", ".join(f"{k} {1e3 * v / n:.2f}" for k, v in p.items())
                     for name, p in figures["chunk_cpu_profile_s"].items())
    ms = figures["cpu_ms_per_scenario"]
    print(f"hil-sweep benchmark: {n} scenarios of 5 s ({simulated:,.0f} s simulated); load average "
          f"{figures['load_before']} -> {figures['load_after']} on {os.cpu_count()} CPUs")
    print(f"  whole command, 2 workers: {figures['whole_command_s']:.1f} s, {figures['whole_real_time']:,.0f}x real time "
          f"(target >= {TARGETS['whole']:,.0f}x: {verdict(met['whole'])}); phases: {phases}")
    print(f"  compute phase, wall: direct {compute['direct']:.2f} s (batch kernels on 2 threads: "
          f"{compute['direct2']:.2f} s), 1 worker {compute['dask1']:.2f} s, "
          f"2 workers {compute['dask2']:.2f} s ({figures['compute_real_time_2_workers']:,.0f}x real time)")
    print(f"  1 -> 2 workers, wall: {figures['scaling_1_to_2_workers']:.2f}x (target >= {TARGETS['scaling']}: "
          f"{verdict(met['scaling'])}); CPU-bound estimate {figures['scaling_cpu_bound']:.2f}x")
    print(f"  Dask overhead, wall (1 worker vs direct): {100 * figures['dask_overhead_1_worker']:+.1f} % (target <= 10 %: "
          f"{verdict(met['overhead'])}); CPU: {100 * figures['dask_overhead_cpu_1_worker']:+.1f} % (1 worker), "
          f"{100 * figures['dask_overhead_cpu_2_workers']:+.1f} % (2 workers)")
    print(f"  CPU per scenario: direct {ms['direct']:.2f} ms (2 threads {ms['direct2']:.2f} ms), 1 worker {ms['dask1']:.2f} ms, 2 workers {ms['dask2']:.2f} ms "
          f"({figures['real_time_per_core_cpu']:,.0f}x real time per core)")
    print(f"  CPU per scenario inside the chunks, ms: {prof}")
    print(f"  kernels compiled in {figures['compile_s']:.1f} s at most (0: loaded from the cache); rows vs single runs: "
          f"worst relative difference {worst:.1e} over every metric of {figures['rows_checked']} rows (target <= 1e-12: "
          f"{verdict(met['rows'])})")
    print(f"  wrote {out}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.sweep", description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenarios", type=int, default=1024, help="sweep size (a multiple of 64; default 1024)")
    ap.add_argument("--repeat", type=int, default=2, help="rounds of the alternating runs (default 2)")
    ap.add_argument("--out", default="results/sweep-bench.json", help="JSON results (default results/sweep-bench.json)")
    args = ap.parse_args(argv)
    os.environ["CI"] = "true"
    figures = figures_of(*measure(args.scenarios, args.repeat))
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(figures, indent=2) + "\n", encoding="utf-8")
    print_figures(figures, args.out)
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
