"""`hil-sweep SWEEP.toml --out DIR`: a grid of scenarios through the compiled batch kernels, on Dask.

By default a local Dask cluster on this machine (one single-threaded worker process per core,
everything bound to 127.0.0.1); `--scheduler ADDRESS` sends the same work to an existing Dask
cluster. Work goes out in chunks of scenarios (one batch each); each finished chunk is written
at once as a Parquet part, so an interrupted sweep keeps what finished and `--resume` runs only
what is missing. At the end: DIR/results.parquet (one row per scenario: inputs and every metric
of plant-emulator's summary.json), DIR/summary.md, DIR/figures/*.png, DIR/sweep.json (how it ran).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import signal
import sys
import threading
import time
from pathlib import Path

from mr_hil.cli.options import positive_int
from mr_hil.cli.progress import Progress
from .file import PASSIVE, SweepError, load_sweep

EXIT_INTERRUPTED = {signal.SIGINT: 130, signal.SIGTERM: 143}
# A local cluster without a dashboard needs no statistical profile of its tasks and no fine-grained
# system monitor: what they cost is CPU taken from the sweep (idle 2-worker cluster, measured:
# 0.074 CPU-s per s with dask's defaults, 0.041 with these).
QUIET_CLUSTER = {"distributed.worker.profile.enabled": False, "distributed.admin.system-monitor.interval": "5s",
                 "distributed.worker.memory.monitor-interval": "1s"}

EPILOG = """\
the sweep file (TOML; every list is one axis of the grid):
  [sweep]
  name = "robustness"                        # required
  laws = ["passive-mr", "pid", "fuzzy"]      # required: built-in laws, "passive", or plug-in laws
  roads = ["bump1", "iso8608-C"]             # required: any --road value; CSV paths relative to the file
  seeds = [1, 2, 3]                          # optional, default [0]; only ISO 8608 roads use them
  speeds_kmh = [10, 30]                      # optional, default the parameter file's
  duration_s = 5                             # optional, default each road's
  rate_hz = 500                              # optional, controller rate
  params_file = "car.toml"                   # optional base files, as --params and --calibration
  calibration_file = "ecu.toml"
  [sweep.params]                             # optional: parameters.toml keys, each a list
  "body.mass_kg" = [1000.0, 1100.0, 1300.0]
  [sweep.calibration]                        # optional: controller.toml keys, each a list
  "pid.p_v_per_m" = [50.0, 75.0, 100.0]
  "damper_model.sigma_b_n_s_per_m_v" = [1000.0, 1250.0, 1500.0]   # the ECU's damper model off by 20 %

A plug-in law is named as on plant-emulator: MODULE:CLASS, path/to/file.py:CLASS (relative to the
sweep file) or an entry-point name; its own calibration keys can be swept ("hybrid.alpha").
The passive car (law "passive") is always run once per road, seed, speed and car: summary.md
and the figures compare every law with it. A road that is not random runs once, whatever the
seeds. Each row equals the single run `plant-emulator --road R --law L --seed S --speed V
--duration D --rate H` with the row's parameters and calibration, to the last bit.

results.parquet columns: scenario_id, plant_id (shared with the row's passive reference), law,
road, seed, speed_kmh, duration_s, rate_hz, params.KEY and calibration.KEY for every swept key,
then the metrics: peak_heave_m, ..., corners.FL.peak_deflection_m, ... (as in summary.json).

exit status: 0 done; 2 a bad sweep file or option (the message names the key); 1 a run failed;
130 (Ctrl-C) or 143 (SIGTERM): stopped, the finished rows are kept, --resume finishes the sweep.

examples:
  hil-sweep sweeps/robustness.toml --out results/robustness
  hil-sweep sweeps/robustness.toml --out results/robustness --resume     after Ctrl-C
  hil-sweep sweeps/robustness.toml --out results/r --scheduler tcp://127.0.0.1:8786
"""


class ClusterUnavailable(RuntimeError):
    """--scheduler names no reachable Dask scheduler."""


class ChunkFailed(RuntimeError):
    """A task raised: the sweep stops, what finished is kept."""


class Stopped(BaseException):
    """Ctrl-C or SIGTERM: stop cleanly, keep what finished (a BaseException, as KeyboardInterrupt)."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.code = EXIT_INTERRUPTED.get(signum, 130)


def default_workers() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="hil-sweep", description="Run a grid of scenarios (laws x roads x seeds x speeds x parameters x "
                                             "calibrations) through the compiled batch kernels, on Dask.",
                                 epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("sweep", metavar="SWEEP.toml", help="the sweep file (format below)")
    ap.add_argument("--out", metavar="DIR", required=True, help="results folder (created)")
    ap.add_argument("--resume", action="store_true",
                    help="finish the sweep already in DIR: run only the scenarios whose rows are missing")
    engine = ap.add_mutually_exclusive_group()
    engine.add_argument("--workers", type=positive_int, metavar="N", default=None,
                        help=f"worker processes of the local Dask cluster (default: the CPU count, {default_workers()})")
    engine.add_argument("--scheduler", metavar="ADDRESS", default=None,
                        help="use an existing Dask cluster (e.g. tcp://127.0.0.1:8786) instead of a local one; its "
                             "workers need this package installed")
    ap.add_argument("--chunk", type=positive_int, metavar="N", default=None,
                    help="scenarios per task, one batch each (default 32, fewer for long runs to bound memory)")
    ap.add_argument("--dashboard", type=positive_int, metavar="PORT", default=None,
                    help="serve the local cluster's Dask dashboard on 127.0.0.1:PORT (needs bokeh); default: none")
    ap.add_argument("--no-figures", action="store_true", help="skip the box plots (no matplotlib needed)")
    ap.add_argument("--quiet", action="store_true", help="no progress, only the final lines and errors")
    return ap


def _silence_distributed_logs() -> None:
    """Stopping on purpose: the scheduler and workers need not report, at any level, the comms that
    the stop closes under them."""
    import logging

    for name in ["distributed", *(n for n in logging.root.manager.loggerDict if n.startswith("distributed."))]:
        logging.getLogger(name).setLevel(logging.CRITICAL + 1)


@contextlib.contextmanager
def _workers_ignore_ctrl_c():
    """Worker processes started in here ignore SIGINT (an ignored signal stays ignored across exec,
    and asyncio then installs no handler of its own): Ctrl-C in a terminal reaches the whole
    process group, and it is this process that stops the sweep and closes the cluster in order.
    A Ctrl-C while the cluster starts (a second or two) is not seen."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


class Engine:
    """A Dask client: on a local cluster of single-threaded worker processes bound to 127.0.0.1,
    or on an existing scheduler."""

    def __init__(self, workers: int | None, scheduler: str | None, dashboard_port: int | None = None):
        self.workers, self.scheduler, self.dashboard_port = workers or default_workers(), scheduler, dashboard_port
        self.cluster = self.client = None

    def __enter__(self) -> "Engine":
        import logging

        from distributed import Client, LocalCluster

        if self.scheduler:  # the connect timeout is dask's (distributed.comm.timeouts.connect)
            try:
                self.client = Client(self.scheduler)
            except (OSError, ValueError) as exc:  # unreachable, or not an address
                raise ClusterUnavailable(f"cannot reach the Dask scheduler at {self.scheduler}: {exc}") from None
        else:
            import dask

            dashboard = None if self.dashboard_port is None else f"127.0.0.1:{self.dashboard_port}"
            # Dask fixes glibc's trim threshold in its workers, which also stops glibc adapting its mmap
            # threshold: every temporary array of the metrics is then mapped and faulted in afresh
            # (measured: 17 % more CPU per scenario). Our workers hold no long-lived heap to trim.
            environ = {k: v for k, v in dask.config.get("distributed.nanny.pre-spawn-environ").items()
                       if k != "MALLOC_TRIM_THRESHOLD_"}
            quiet = {} if dashboard else QUIET_CLUSTER
            with dask.config.set({"distributed.nanny.pre-spawn-environ": environ, **quiet}), _workers_ignore_ctrl_c():
                self.cluster = LocalCluster(n_workers=self.workers, processes=True, threads_per_worker=1,
                                            host="127.0.0.1", dashboard_address=dashboard,
                                            silence_logs=logging.ERROR, env={"MR_HIL_THREADS": "1"})
            self.client = Client(self.cluster)
        return self

    def __exit__(self, kind, value, traceback) -> None:
        if kind is not None:
            self.quiet()
        for closing in (self.client, self.cluster):
            if closing is not None:
                try:
                    closing.close()
                except Exception:  # noqa: BLE001 - closing what is already half gone (a stop) is no error here
                    pass

    def quiet(self) -> None:
        """Before stopping a local cluster early (Ctrl-C, a failed chunk): no log of the shutdown."""
        if self.cluster is None or self.client is None:
            return
        with contextlib.suppress(Exception):
            self.client.run(_silence_distributed_logs)
            self.client.run_on_scheduler(_silence_distributed_logs)

    def worker_addresses(self) -> list[str]:
        return sorted(self.client.scheduler_info(n_workers=-1)["workers"])

    def warm(self) -> list[dict]:
        """Every worker compiles or loads the kernels before any timed work. Where the kernels may not
        be cached yet (a remote cluster, or no cache here), the first worker warms alone, so that they
        are compiled once and the others load them (on one machine, or a shared home)."""
        from mr_hil import jit

        from .chunks import warm_kernels

        addresses = self.worker_addresses()
        if not addresses:
            raise RuntimeError("the Dask cluster has no workers")
        submit = lambda a: self.client.submit(warm_kernels, workers=[a], allow_other_workers=False,  # noqa: E731
                                              pure=False, key=f"hil-sweep-warm-{a}")
        cached = self.cluster is not None and any(jit.CACHE_DIR.glob("*.nbi"))
        first = [] if cached else [submit(addresses[0]).result()]
        return first + self.client.gather([submit(a) for a in addresses[len(first):]])


def run_sweep(args, sweep, store, todo, progress: Progress, facts: dict) -> dict:
    """Run the missing scenarios on Dask, writing each finished chunk; `facts` gets how it went
    (also when stopped half-way)."""
    from distributed import as_completed

    from .chunks import chunk_size, plan_chunks, run_chunk

    size = chunk_size(sweep, args.chunk)
    chunks = plan_chunks(sweep, todo, size)
    facts.update(chunks=len(chunks), chunk_size=size)
    t0 = time.perf_counter()
    with Engine(args.workers, args.scheduler, args.dashboard) as engine:
        facts["engine_start_s"] = time.perf_counter() - t0
        facts["workers"] = len(engine.worker_addresses())
        facts["scheduler"] = args.scheduler or "local cluster (127.0.0.1)"
        t1 = time.perf_counter()
        facts["warm"] = engine.warm()
        facts["warm_s"] = time.perf_counter() - t1
        progress.started = progress.clock()  # the rate and time left of the work itself
        t2 = time.perf_counter()
        futures = [engine.client.submit(run_chunk, c, pure=False) for c in chunks]
        busy: dict[str, float] = {}
        simulated = 0.0
        store_s = 0.0
        cpu0 = cpu_seconds()
        try:
            chunk_of = {f.key: c for f, c in zip(futures, chunks)}
            for future in as_completed(futures):
                try:
                    result = future.result()
                except Exception as exc:  # noqa: BLE001 - the task's own error, raised here
                    c = chunk_of[future.key]
                    raise ChunkFailed(f"a chunk failed (law {c.law}, {len(c.scenarios)} scenarios from "
                                      f"{c.scenarios[0].road}): {type(exc).__name__}: {exc}") from exc
                t = time.perf_counter()
                store.write_part(result.ids, result.rows)
                store_s += time.perf_counter() - t
                for k, v in result.seconds.items():
                    busy[k] = busy.get(k, 0.0) + v
                simulated += sum(r["duration_s"] for r in result.rows)
                elapsed = max(1e-9, progress.clock() - progress.started)
                progress.advance(len(result.ids), f"{simulated / elapsed:,.0f}x real time")
        finally:
            facts["compute_s"] = time.perf_counter() - t2
            facts["computed_now"] = int(progress.done)
            facts["simulated_s"] = simulated
            facts["profile"] = {**busy, "store_s": store_s}
            facts["cpu_s"] = cpu_seconds() - cpu0  # this process and its children: the scheduler, nannies, workers
            pending = [f for f in futures if not f.done()]
            if pending:
                engine.quiet()
                engine.client.cancel(pending)
            t3 = time.perf_counter()
    facts["close_s"] = time.perf_counter() - t3
    return facts


def cpu_seconds() -> float:
    """CPU time of this process and of its live children (a local cluster's nannies and workers)."""
    import psutil

    me = psutil.Process()
    total = sum(me.cpu_times()[:2])
    for child in me.children(recursive=True):
        try:
            total += sum(child.cpu_times()[:2])
        except psutil.Error:  # gone meanwhile
            pass
    return total


def _stop_on_sigterm() -> None:
    def handler(signum, frame):
        raise Stopped(signum)

    signal.signal(signal.SIGTERM, handler)


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    started = time.perf_counter()
    try:
        sweep = load_sweep(args.sweep)
    except SweepError as exc:
        ap.error(str(exc))
    load_s = time.perf_counter() - started
    from .store import Store

    out = Path(args.out)
    store = Store(sweep, out)
    if store.has_results() and not args.resume:
        ap.error(f"{out} already holds sweep results: --resume finishes that sweep, or choose another --out")
    done = store.done_ids() if args.resume else set()
    todo = [s for s in sweep.scenarios if s.id not in done]
    kept = len(sweep.scenarios) - len(todo)
    say = (lambda m: None) if args.quiet else (lambda m: print(f"hil-sweep: {m}", file=sys.stderr, flush=True))
    say(f"{sweep.name}: {len(sweep.scenarios)} scenarios ({', '.join(f'{n} {law}' for law, n in sweep.counts().items())})"
        + (f"; {kept} already in {out}" if args.resume else ""))
    out.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(sweep.path, out / "sweep.toml")  # what produced these results
    progress = Progress(len(todo), "scenarios", quiet=args.quiet)
    facts: dict = {"load_s": load_s, "computed_now": 0}
    code, error = 0, None
    _stop_on_sigterm()
    try:
        if todo:
            facts.update(run_sweep(args, sweep, store, todo, progress, facts))
    except (KeyboardInterrupt, Stopped) as exc:
        code = exc.code if isinstance(exc, Stopped) else 130
    except ClusterUnavailable as exc:
        code, error = 2, str(exc)
    except ChunkFailed as exc:
        code, error = 1, str(exc)
    finally:
        if todo:
            progress.finish("" if code == 0 else "stopped")
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
    return finish(sweep, store, args, facts, kept, started, code, error, say)


def finish(sweep, store, args, facts: dict, kept: int, started: float, code: int, error, say) -> int:
    """Merge what is on disk into results.parquet, write summary.md, figures and sweep.json."""
    from .report import box_plots, summary_markdown

    t_finish = time.perf_counter()
    table, dropped = store.merge()
    rows = 0 if table is None else table.num_rows
    complete = rows == len(sweep.scenarios)
    if dropped:
        say(f"{dropped} rows in {store.dir} were computed for other inputs or by other code: left out")
    figures = []
    if table is not None:
        grid = [f"{len(sweep.scenarios)} scenarios: laws {', '.join([PASSIVE] + [x for x in sweep.laws if x != PASSIVE])}; "
                f"roads {', '.join(sweep.roads)}; seeds {sweep.seeds} (random roads); speeds "
                f"{sweep.speeds_kmh or 'of the parameter file'} km/h; duration "
                f"{f'{sweep.duration_s:g} s' if sweep.duration_s else 'the default of each road'}; "
                f"controller at {sweep.rate_hz:g} Hz."]
        grid += [f"Swept parameters: {', '.join(f'`{k}` {v}' for k, v in sweep.params.items())}."] if sweep.params else []
        grid += [f"Swept calibration: {', '.join(f'`{k}` {v}' for k, v in sweep.calibration.items())}."] \
            if sweep.calibration else []
        (store.dir / "summary.md").write_text(summary_markdown(sweep, table, complete, grid, store.dir), encoding="utf-8")
        if not args.no_figures:
            try:
                figures = box_plots(sweep, table, store.dir / "figures")
            except ImportError:
                say("figures skipped: matplotlib is not installed (pip install 'mr-suspension-hil[report]')")
    wall = time.perf_counter() - started
    facts["finish_s"] = time.perf_counter() - t_finish  # merge, summary, figures
    simulated = facts.get("simulated_s", 0.0)
    record = {"name": sweep.name, "sweep_file": str(sweep.path), "scenarios": len(sweep.scenarios), "rows": rows,
              "complete": complete, "from_earlier_runs": kept, "dropped_rows": dropped, **facts,
              "wall_s": wall, "real_time_factor_compute": simulated / facts["compute_s"] if facts.get("compute_s") else None,
              "real_time_factor_whole": simulated / wall if simulated else None, "error": error}
    (store.dir / "sweep.json").write_text(json.dumps(record, indent=2, default=str) + "\n", encoding="utf-8")
    if error:
        print(f"hil-sweep: error: {error}", file=sys.stderr)
    if code in (130, 143):
        say(f"stopped: {rows} of {len(sweep.scenarios)} scenarios kept in {store.results}; "
            f"run again with --resume to finish")
    if not args.quiet or code == 0:
        ran = facts.get("computed_now", 0)
        speed = (f"; {simulated:,.0f} s simulated in {wall:.1f} s, {simulated / wall:,.0f}x real time "
                 f"({facts.get('workers', 0)} workers)") if ran else ""
        print(f"{sweep.name}: {rows}/{len(sweep.scenarios)} scenarios ({ran} run now){speed}")
        written = ([store.results.name, "summary.md"] if table is not None else []) + \
            [f"figures/{p.name}" for p in figures] + ["sweep.json"]
        print(f"  wrote {store.dir}/: {', '.join(written)}")
    return code


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
