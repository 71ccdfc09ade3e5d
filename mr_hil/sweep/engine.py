"""A grid of scenarios through the compiled batch kernels, in this process or on Dask (`hil-sweep
SWEEP.toml --out DIR`, whose command line is mr_hil.cli.hil_sweep).

Where it runs (choose_engine): a small sweep (at most LOCAL_LIMIT_S of simulated time, no
--scheduler, --workers or --dashboard) runs in this process, its chunks on threads, one per CPU
(the batch kernels release the GIL): a cluster's start and its workers' kernel loads would cost
more than the work. Otherwise a local Dask cluster on this machine (one single-threaded worker
process per core, everything bound to 127.0.0.1); `--scheduler ADDRESS` sends the same work to an
existing Dask cluster; `--in-process` keeps a large sweep here. The rows are the same either way. Work goes out in chunks of scenarios (one batch each); each finished chunk is written
at once as a Parquet part, so an interrupted sweep keeps what finished and `--resume` runs only
what is missing. At the end: DIR/results.parquet (one row per scenario: inputs and every metric
of plant-emulator's summary.json), DIR/summary.md, DIR/figures/*.png, DIR/sweep.json (how it ran).
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import shutil
import signal
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from .chunks import chunk_size, plan_chunks, run_chunk, warm_kernels
from .figures import FigureHelper
from .file import PASSIVE, Scenario, Sweep, SweepError

# A local cluster without a dashboard needs no statistical profile of its tasks and no fine-grained
# system monitor: what they cost is CPU taken from the sweep (idle 2-worker cluster, measured:
# 0.074 CPU-s per s with dask's defaults, 0.041 with these).
QUIET_CLUSTER = {"distributed.worker.profile.enabled": False, "distributed.admin.system-monitor.interval": "5s",
                 "distributed.worker.memory.monitor-interval": "1s"}

@dataclass(frozen=True)
class SweepOptions:
    """How a sweep runs, from hil-sweep's command line."""

    out: Path
    resume: bool = False  # finish the sweep already in `out`
    workers: int | None = None  # of the local cluster (None: the CPU count)
    scheduler: str | None = None  # an existing Dask cluster instead of a local one
    chunk: int | None = None  # scenarios per task (None: chunks.chunk_size's choice)
    dashboard: int | None = None  # the local cluster's dashboard port (None: no dashboard)
    quiet: bool = False
    in_process: bool = False  # run here on threads whatever the sweep's size (--in-process)


@dataclass
class Job:
    """A loaded sweep, its results folder and what is left to run."""

    sweep: Sweep
    store: object  # mr_hil.sweep.store.Store
    todo: list[Scenario]
    started: float  # time.perf_counter() when the command started
    load_s: float  # reading the sweep file

    @property
    def kept(self) -> int:
        """Scenarios already in the folder (--resume)."""
        return len(self.sweep.scenarios) - len(self.todo)


Say = Callable[[str], None]


class ClusterUnavailable(RuntimeError):
    """--scheduler names no reachable Dask scheduler."""


class ChunkFailed(RuntimeError):
    """A task raised: the sweep stops, what finished is kept."""


class ClusterLost(RuntimeError):
    """The scheduler went away mid-sweep (its tasks are gone with it): what finished is kept."""


LOST = 3  # hil-sweep's exit status when the scheduler went away


class Stopped(BaseException):
    """Ctrl-C or SIGTERM: stop cleanly, keep what finished (a BaseException, as KeyboardInterrupt)."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.code = 128 + signum  # as a shell reports a death by that signal: 130 for SIGINT, 143 for SIGTERM


# A sweep of at most this much simulated time runs in this process (about 7 s of compute on 2 cores
# at 5,000x): the local cluster's start and its workers' kernel loads (2-3 s) would be a third of it.
LOCAL_LIMIT_S = 36_000.0
UNKNOWN_DURATION_S = 10.0  # a built-in road's default duration at most (bumps 5 s, sine and ISO 8608 10 s)


def simulated_estimate(sweep: Sweep, todo: list[Scenario]) -> float:
    """The simulated seconds of what is left: duration_s, else each road's default (a CSV road's own,
    UNKNOWN_DURATION_S for a built-in road)."""
    if sweep.duration_s is not None:
        return sweep.duration_s * len(todo)
    return sum(getattr(s.road_object, "default_duration_s", None) or UNKNOWN_DURATION_S for s in todo)


def choose_engine(sweep: Sweep, todo: list[Scenario], options: SweepOptions) -> tuple[str, str]:
    """("threads" or "dask", why): the rule of the module's docstring."""
    if options.scheduler:
        return "dask", "--scheduler: that cluster"
    if options.workers or options.dashboard:
        return "dask", "--workers or --dashboard: the local Dask cluster"
    if options.in_process:
        return "threads", "--in-process"
    work = simulated_estimate(sweep, todo)
    if work <= LOCAL_LIMIT_S:
        return "threads", f"{work:,.0f} s simulated <= {LOCAL_LIMIT_S:,.0f} s: in this process, on threads"
    return "dask", f"{work:,.0f} s simulated > {LOCAL_LIMIT_S:,.0f} s: the local Dask cluster"


def default_workers() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1


def _lost(exc: BaseException) -> bool:
    """A task's error that says the client lost its scheduler: distributed cancels every future
    then, or the gather of a result meets the closed connection first (no task raises CommClosedError)."""
    from distributed.comm.core import CommClosedError  # lazy: as run_sweep's distributed import

    return getattr(exc, "reason", None) == "scheduler-connection-lost" or isinstance(exc, CommClosedError)


def _silence_distributed_logs() -> None:
    """Stopping on purpose: the scheduler and workers need not report, at any level, the comms that
    the stop closes under them."""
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
        from distributed import Client, LocalCluster  # lazy: dask and distributed cost a second at start-up

        if self.scheduler:  # the connect timeout is dask's (distributed.comm.timeouts.connect)
            try:
                self.client = Client(self.scheduler)
            except (OSError, ValueError) as exc:  # unreachable, or not an address
                raise ClusterUnavailable(f"cannot reach the Dask scheduler at {self.scheduler}: {exc}") from None
        else:
            import dask  # lazy: as distributed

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
                with contextlib.suppress(Exception):  # closing what is already half gone (a stop) is no error here
                    closing.close()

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
        from mr_hil import jit  # lazy: numba costs 0.3 s at start-up; --help must not wait

        addresses = self.worker_addresses()
        if not addresses:
            raise RuntimeError("the Dask cluster has no workers")
        # Loose restrictions: a worker that dies while warming (the nanny starts another, at another
        # address) must not leave its task waiting for it for ever; it then warms a worker still there.
        submit = lambda a: self.client.submit(warm_kernels, workers=[a], allow_other_workers=True,  # noqa: E731
                                              pure=False, key=f"hil-sweep-warm-{a}")
        cached = self.cluster is not None and any(jit.CACHE_DIR.glob("*.nbi"))
        first = [] if cached else [submit(addresses[0]).result()]
        return first + self.client.gather([submit(a) for a in addresses[len(first):]])


class Results:
    """The finished chunks as they come: each written at once, its seconds and simulated time summed."""

    def __init__(self, job: Job, progress):
        self.job, self.progress = job, progress
        self.busy: Counter[str] = Counter()  # the chunks' seconds by phase, summed
        self.simulated = self.store_s = 0.0

    def take(self, result) -> None:
        t = time.perf_counter()
        self.job.store.write_part(result.ids, result.rows)
        self.store_s += time.perf_counter() - t
        self.busy.update(result.seconds)
        self.simulated += sum(r["duration_s"] for r in result.rows)
        elapsed = max(1e-9, self.progress.clock() - self.progress.started)
        self.progress.advance(len(result.ids), f"{self.simulated / elapsed:,.0f}x real time")

    def facts(self, started: float, cpu0: float) -> dict:
        return dict(compute_s=time.perf_counter() - started, computed_now=int(self.progress.done),
                    simulated_s=self.simulated, profile={**self.busy, "store_s": self.store_s},
                    cpu_s=cpu_seconds() - cpu0)


def _failed(chunk, exc: BaseException) -> ChunkFailed:
    return ChunkFailed(f"a chunk failed (law {chunk.law}, {len(chunk.scenarios)} scenarios from "
                       f"{chunk.scenarios[0].road}): {type(exc).__name__}: {exc}")


def run_sweep(job: Job, options: SweepOptions, progress, facts: dict) -> None:
    """Run the missing scenarios where choose_engine says, writing each finished chunk; `facts` gets how
    it went (also when stopped half-way). progress: advance(n, note), started, clock, done (mr_hil.cli.progress)."""
    size = chunk_size(job.sweep, options.chunk)
    chunks = plan_chunks(job.sweep, job.todo, size)
    engine, why = choose_engine(job.sweep, job.todo, options)
    facts.update(chunks=len(chunks), chunk_size=size, engine=engine, engine_rule=why)
    (run_in_threads if engine == "threads" else run_on_dask)(job, chunks, options, progress, facts)


def _plug_in(chunk) -> bool:
    """A chunk of a plug-in law (Python or FMU), not a built-in compiled law nor the passive car."""
    from mr_hil.controller.laws import LAWS  # lazy: as run_chunk's imports

    return chunk.law != PASSIVE and chunk.law not in LAWS


def _run_here(chunk, threads: int, one_at_a_time: threading.Lock | None):
    if one_at_a_time is None:
        return run_chunk(chunk, threads)
    with one_at_a_time:
        return run_chunk(chunk, threads)


def run_in_threads(job: Job, chunks: list, options: SweepOptions, progress, facts: dict) -> None:
    """The chunks in this process on a pool of threads, one per CPU (each chunk's batch kernels on
    one thread, or more when there are fewer chunks than CPUs). Chunks of plug-in laws run one at a
    time: a Python law holds the GIL anyway, and an FMU's instances need not be safe side by side
    (some FMUs allow one per process)."""
    from concurrent.futures import ThreadPoolExecutor, as_completed  # lazy: only this engine uses it

    cpus = default_workers()
    pool_size = max(1, min(cpus, len(chunks)))
    threads = max(1, cpus // pool_size)  # the batch kernels' threads per chunk
    facts.update(workers=pool_size, scheduler="this process (threads)", engine_start_s=0.0)
    t1 = time.perf_counter()
    facts.update(warm=[warm_kernels()], warm_s=time.perf_counter() - t1)
    progress.started = progress.clock()
    results, t2, cpu0 = Results(job, progress), time.perf_counter(), cpu_seconds()
    pool = ThreadPoolExecutor(pool_size, thread_name_prefix="hil-sweep")
    try:
        plug_in = threading.Lock()
        futures = {pool.submit(_run_here, c, threads, plug_in if _plug_in(c) else None): c for c in chunks}
        for future in as_completed(futures):
            try:
                result = future.result()
            except Exception as exc:  # noqa: BLE001 - the chunk's own error, raised here
                raise _failed(futures[future], exc) from exc
            results.take(result)
        _defer_stops()  # every row is written: a stop now changes nothing
    finally:
        facts.update(results.facts(t2, cpu0))
        t3 = time.perf_counter()
        pool.shutdown(wait=True, cancel_futures=True)  # a stop: the chunks running finish (a fraction of a second)
        facts["close_s"] = time.perf_counter() - t3


def run_on_dask(job: Job, chunks: list, options: SweepOptions, progress, facts: dict) -> None:
    """The chunks on the local Dask cluster or the one at --scheduler."""
    from distributed import as_completed  # lazy: distributed costs a second at start-up; --help must not wait

    t0 = time.perf_counter()
    with Engine(options.workers, options.scheduler, options.dashboard) as engine:
        facts["engine_start_s"] = time.perf_counter() - t0
        facts.update(workers=len(engine.worker_addresses()), scheduler=options.scheduler or "local cluster (127.0.0.1)")
        t1 = time.perf_counter()
        facts.update(warm=engine.warm(), warm_s=time.perf_counter() - t1)  # in this order: warm_s after the warming
        progress.started = progress.clock()  # the rate and time left of the work itself
        t2 = time.perf_counter()
        futures = [engine.client.submit(run_chunk, c, pure=False) for c in chunks]
        results, cpu0 = Results(job, progress), cpu_seconds()
        try:
            chunk_of = {f.key: c for f, c in zip(futures, chunks)}
            for future in as_completed(futures):
                try:
                    result = future.result()
                except Exception as exc:  # noqa: BLE001 - the task's own error, raised here
                    if _lost(exc) or engine.client.status != "running":  # the client is reconnecting, or gave up
                        _silence_distributed_logs()  # the client's own attempts to reconnect: not the user's news
                        where = f"at {options.scheduler}" if options.scheduler else "of the local cluster"
                        raise ClusterLost(f"the Dask scheduler {where} went away: the finished rows are kept; "
                                          "--resume finishes the sweep") from None
                    raise _failed(chunk_of[future.key], exc) from exc
                results.take(result)
            _defer_stops()  # every row is written: a stop while the cluster closes changes nothing
        finally:
            facts.update(results.facts(t2, cpu0))  # cpu_s: this process and its children (scheduler, nannies, workers)
            pending = [f for f in futures if not f.done()]
            if pending and engine.client.status == "running":  # a lost scheduler took its tasks with it
                engine.quiet()
                engine.client.cancel(pending)
            t3 = time.perf_counter()
    facts["close_s"] = time.perf_counter() - t3


def cpu_seconds() -> float:
    """CPU time of this process and of its live children (a local cluster's nannies and workers)."""
    import psutil  # lazy: 20 ms at start-up, wanted only once a sweep runs

    me = psutil.Process()
    total = sum(me.cpu_times()[:2])
    for child in me.children(recursive=True):
        with contextlib.suppress(psutil.Error):  # gone meanwhile
            total += sum(child.cpu_times()[:2])
    return total


def _raise_stopped(signum, frame):
    # Not node.life's SIGTERM -> KeyboardInterrupt: hil-sweep documents its own exit status for SIGTERM (143).
    raise Stopped(signum)


def _stop_deferred(signum, frame):
    print(f"hil-sweep: {signal.Signals(signum).name} while the results are written: they are written first",
          file=sys.stderr, flush=True)


def _defer_stops() -> None:
    """From here on Ctrl-C and SIGTERM wait for the results to be written (seconds): they can only
    lose work now, not save any."""
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, _stop_deferred)


def plan(sweep: Sweep, options: SweepOptions, started: float, load_s: float) -> Job:
    """The sweep's results folder and what is left to run; SweepError where `out` holds another run's
    results and --resume is not given."""
    from .store import Store  # lazy: pyarrow costs 0.15 s at start-up; --help must not wait

    store = Store(sweep, options.out)
    if store.has_results() and not options.resume:
        raise SweepError(f"{options.out} already holds sweep results: --resume finishes that sweep, or choose "
                         "another --out")
    done = store.done_ids() if options.resume else set()
    todo = [s for s in sweep.scenarios if s.id not in done]
    return Job(sweep, store, todo, started, load_s)


def run(job: Job, options: SweepOptions, progress, say: Say, helper: FigureHelper | None = None) -> int:
    """Run what is left of the job and write the results; the exit status (0 complete, 1 a chunk failed,
    2 no cluster, 3 the scheduler went away, 130/143 stopped). helper: draws the figures (None: no
    figures); its caller closes it."""
    sweep, out = job.sweep, options.out
    say(f"{sweep.name}: {len(sweep.scenarios)} scenarios ({', '.join(f'{n} {law}' for law, n in sweep.counts().items())})"
        + (f"; {job.kept} already in {out}" if options.resume else ""))
    out.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(sweep.path, out / "sweep.toml")  # what produced these results
    facts: dict = {"load_s": job.load_s, "computed_now": 0}
    code, error = 0, None
    previous = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    signal.signal(signal.SIGTERM, _raise_stopped)
    try:
        if job.todo:
            run_sweep(job, options, progress, facts)
    except (KeyboardInterrupt, Stopped) as exc:
        if progress.done < len(job.todo):  # a stop after the last row was written stops nothing
            code = exc.code if isinstance(exc, Stopped) else 130
    except ClusterUnavailable as exc:
        code, error = 2, str(exc)
    except ChunkFailed as exc:
        code, error = 1, str(exc)
    except ClusterLost as exc:
        code, error = LOST, str(exc)
    finally:
        _defer_stops()
        if job.todo:
            progress.finish("" if code == 0 else "stopped")
    try:
        return finish(job, options, facts, code, error, say, helper)
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)



def grid_text(sweep: Sweep) -> list[str]:
    """The grid in words, for summary.md."""
    return [f"{len(sweep.scenarios)} scenarios: laws {', '.join([PASSIVE] + [x for x in sweep.laws if x != PASSIVE])}; "
            f"roads {', '.join(sweep.roads)}; seeds {sweep.seeds} (random roads); speeds "
            f"{sweep.speeds_kmh or 'of the parameter file'} km/h; duration "
            f"{f'{sweep.duration_s:g} s' if sweep.duration_s else 'the default of each road'}; "
            f"controller at {sweep.rate_hz:g} Hz."] + \
        [f"Swept {what}: {', '.join(f'`{k}` {v}' for k, v in swept.items())}."
         for what, swept in (("parameters", sweep.params), ("calibration", sweep.calibration)) if swept]


def write_summary(job: Job, table, helper: FigureHelper | None, say: Say) -> list[Path]:
    """summary.md and (with a helper: figures asked for) the box plots, drawn by the helper meanwhile;
    the figures written."""
    from .report import box_plots, summary_markdown  # lazy: numpy and pyarrow; --help must not wait

    sweep, folder = job.sweep, job.store.dir
    if helper is not None:
        helper.ask(sweep, job.store.results, folder / "figures")
    complete = table.num_rows == len(sweep.scenarios)
    (folder / "summary.md").write_text(summary_markdown(sweep, table, complete, grid_text(sweep), folder),
                                       encoding="utf-8")
    if helper is None:
        return []
    try:
        figures = helper.figures()
    except RuntimeError as exc:
        say(f"{exc}: drawing them here")
        try:
            figures = box_plots(sweep, table, folder / "figures")
        except ImportError:
            figures = None
    if figures is None:
        say("figures skipped: matplotlib is not installed (pip install 'mr-suspension-hil[report]')")
        return []
    return figures


def finish(job: Job, options: SweepOptions, facts: dict, code: int, error: str | None, say: Say,
           helper: FigureHelper | None = None) -> int:
    """Merge what is on disk into results.parquet, write summary.md, figures and sweep.json."""
    sweep, store = job.sweep, job.store
    t_finish = time.perf_counter()
    table, dropped = store.merge()
    rows = 0 if table is None else table.num_rows
    if code in (130, 143) and rows == len(sweep.scenarios):
        code = 0  # stopped once every row was written: a completed sweep
    if dropped:
        say(f"{dropped} rows in {store.dir} were computed for other inputs or by other code: left out")
    figures = [] if table is None else write_summary(job, table, helper, say)
    wall = time.perf_counter() - job.started
    facts["finish_s"] = time.perf_counter() - t_finish  # merge, summary, figures
    simulated = facts.get("simulated_s", 0.0)
    record = {"name": sweep.name, "sweep_file": str(sweep.path), "scenarios": len(sweep.scenarios), "rows": rows,
              "complete": rows == len(sweep.scenarios), "from_earlier_runs": job.kept, "dropped_rows": dropped,
              **facts, "wall_s": wall,
              "real_time_factor_compute": simulated / facts["compute_s"] if facts.get("compute_s") else None,
              "real_time_factor_whole": simulated / wall if simulated else None, "error": error}
    (store.dir / "sweep.json").write_text(json.dumps(record, indent=2, default=str) + "\n", encoding="utf-8")
    if error:
        print(f"hil-sweep: error: {error}", file=sys.stderr)
    if code in (130, 143):
        say(f"stopped: {rows} of {len(sweep.scenarios)} scenarios kept in {store.results}; "
            f"run again with --resume to finish")
    if not options.quiet or code == 0:
        ran = facts.get("computed_now", 0)
        where = (f"{facts.get('workers', 0)} threads in this process" if facts.get("engine") == "threads"
                 else f"{facts.get('workers', 0)} Dask workers")
        speed = f"; {simulated:,.0f} s simulated in {wall:.1f} s, {simulated / wall:,.0f}x real time ({where})" if ran else ""
        print(f"{sweep.name}: {rows}/{len(sweep.scenarios)} scenarios ({ran} run now){speed}")
        written = ([store.results.name, "summary.md"] if table is not None else []) + \
            [f"figures/{p.name}" for p in figures] + ["sweep.json"]
        print(f"  wrote {store.dir}/: {', '.join(written)}")
    return code
