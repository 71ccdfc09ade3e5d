"""Running sweep scenarios: chunks of one batch each through the compiled kernels, one row per scenario.

A chunk holds scenarios that can share a batch: the same law, the same duration and the same
voltage maps (the only calibration values that are not numbers); everything else (car, speed,
road, seed, gains, the ECU's damper model) differs freely per scenario, since each scenario of
a batch gives exactly its single run. The functions here run on Dask workers as well as in the
calling process; they import the numerical code only when called (hil-sweep imports this module:
its --help and a refused sweep file must not wait for numpy and numba).
"""

from __future__ import annotations

import os
import threading
import time
from dataclasses import dataclass, fields, replace
from functools import lru_cache

from mr_hil.dbc import CORNERS

from .file import PASSIVE, Scenario, Sweep

CHUNK = 32  # scenarios per task: task overhead stays small, memory stays bounded
CHUNK_SAMPLES = CHUNK * 5001  # at most this many recorded samples per chunk (a 5 s run has 5001)


@dataclass
class Chunk:
    law: str  # what mr_hil.controller.laws.make_law takes (a plug-in file as an absolute path), or "passive"
    rate_hz: float
    duration_s: float | None  # None: the roads' default (the same for every road of a chunk)
    dt_s: float
    road_settings: dict
    scenarios: list[Scenario]


@dataclass
class ChunkResult:
    ids: list[str]
    rows: list[dict]  # per scenario: duration_s and the flattened metrics
    seconds: dict  # {roads,kernel,metrics}_s and _cpu_s: where the worker's time went, wall and CPU


def chunk_size(sweep: Sweep, requested: int | None = None) -> int:
    """Scenarios per chunk: `requested`, else CHUNK, fewer for long runs (memory: the batch records
    about 26 doubles per step per scenario, and the metrics 35 more)."""
    if requested:
        return requested
    duration = sweep.duration_s or 10.0
    samples = int(round(duration / sweep.dt_s)) + 1
    return max(1, min(CHUNK, CHUNK_SAMPLES // samples))


def _batch_key(sweep: Sweep, s: Scenario) -> tuple:
    maps = () if s.calibration is None else (s.calibration.pid_voltage_map, s.calibration.fuzzy_voltage_map)
    if sweep.duration_s is not None:
        duration = sweep.duration_s
    elif s.road_object is not None:  # a CSV road: its default depends on the car's speed and wheelbase
        duration = s.road_object.default_duration_s
    else:  # a built-in road: its default depends on the name only
        duration = s.road.strip().lower()
    return s.law, maps, duration


def plan_chunks(sweep: Sweep, scenarios: list[Scenario], size: int) -> list[Chunk]:
    """The scenarios in chunks of at most `size` that can share a batch, in grid order within each."""
    groups: dict[tuple, list[Scenario]] = {}
    for s in scenarios:
        groups.setdefault(_batch_key(sweep, s), []).append(s)
    return [Chunk(sweep.law_specs.get(members[0].law, members[0].law), sweep.rate_hz, sweep.duration_s, sweep.dt_s,
                  sweep.road_settings, members[i : i + size])
            for members in groups.values() for i in range(0, len(members), size)]


@lru_cache(maxsize=64)
def _road(name: str, speed_kmh: float, seed, wheelbase_m: float, duration_s, sine_amplitude_m, sine_frequency_hz):
    """A built-in road as plant-emulator builds it (same arguments); shared by the scenarios that
    drive it (a worker keeps the last few: the laws of a sweep drive the same roads)."""
    from mr_hil.plant.roads import make_road  # lazy (numpy): see the module's docstring

    return make_road(name, speed_kmh=speed_kmh, duration_s=duration_s, seed=seed, sine_amplitude_m=sine_amplitude_m,
                     sine_frequency_hz=sine_frequency_hz, wheelbase_m=wheelbase_m)


def forget_roads() -> None:
    """Build every road afresh from here on, as a new worker does (the benchmark's direct runs)."""
    _road.cache_clear()


def road_of(s: Scenario, road_settings: dict):
    if s.road_object is not None:
        return s.road_object
    return _road(s.road, s.speed_kmh, s.seed, s.params.wheelbase_m, road_settings["duration_s"],
                 road_settings["sine_amplitude_m"], road_settings["sine_frequency_hz"])


def stacked_calibration(cals: list):
    """One Calibration for a batch: every number a (B, 1) array, one row per scenario."""
    import numpy as np  # lazy: see the module's docstring

    first = cals[0]
    changes = {}
    for f in fields(first):
        if f.name == "source":  # where each came from: the first names the batch
            continue
        values = [getattr(c, f.name) for c in cals]
        if f.name == "extra":  # plug-in laws' sections: section -> key -> value
            changes["extra"] = {sec: {key: np.array([float(v[sec][key]) for v in values])[:, None] for key in keys}
                                for sec, keys in first.extra.items()}
        elif f.name == "damper":
            changes["damper"] = replace(first.damper, **{g.name: np.array([getattr(d, g.name) for d in values])[:, None]
                                                        for g in fields(first.damper)})
        elif all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values):
            changes[f.name] = np.array(values, dtype=float)[:, None]
        elif any(v != values[0] for v in values):
            raise ValueError(f"calibration {f.name} differs within one batch: {sorted(set(values))}")
    return first.replace(**changes)


def run_batch(chunk: Chunk, roads: list):
    """The chunk's scenarios as one batch run (RunResult), exactly as their single runs, and its law
    (None for the passive car), which holds the scenarios' health."""
    # lazy: the kernels load numba (0.3 s); hil-sweep --help must not wait
    from mr_hil.controller.laws import make_law
    from mr_hil.offline.closed_loop import run_law
    from mr_hil.plant.simulate import simulate

    params = [s.params for s in chunk.scenarios]
    speeds = [s.speed_kmh for s in chunk.scenarios]
    if chunk.law == PASSIVE:  # plant-emulator without --law: viscous dampers
        return simulate(params, roads, damper="passive", duration_s=chunk.duration_s, dt_s=chunk.dt_s,
                        speed_kmh=speeds), None
    cal = stacked_calibration([s.calibration for s in chunk.scenarios])
    return run_law(params, roads, make_law(chunk.law, cal, len(roads)), cal, rate_hz=chunk.rate_hz,
                   duration_s=chunk.duration_s, dt_s=chunk.dt_s)


_SCRATCH = threading.local()


def scenario_metrics(run, b: int) -> dict:
    """run.metrics(b) (plant-emulator's summary.json metrics of scenario b, the same values: a test
    compares them), with the signals of each chunk of samples computed in one compiled call from the
    run's states (metrics_kernel.plant_signals) rather than through the 35 derived columns of
    every sample: 0.1 ms less a 5 s scenario, a sixth of a sweep's work."""
    # lazy: numpy and the kernels, as run_batch's imports
    from mr_hil.plant import kernel as pk
    from mr_hil.plant import metrics_kernel as mk
    from mr_hil.plant.metrics import CHUNK_ROWS, MetricsPass, signals

    if not hasattr(_SCRATCH, "buffers"):  # this thread's, reused: fresh ones cost their page faults every run
        import numpy as np  # lazy: as above

        _SCRATCH.buffers = np.empty(mk.N_SIG * CHUNK_ROWS), pk.work_space()
    flat, w = _SCRATCH.buffers
    p, speed = run.params[b], run.speed_kmh[b] / 3.6
    metrics = MetricsPass(1.0 / run.dt_s, run.roads[b].rear_exit_time_s(speed, p.wheelbase_m))
    S, states, volts, zr, n = run.S[b], run.states[b], run.volts[b], run.road_z[b], run.states.shape[1]
    for r0 in range(0, n, CHUNK_ROWS):
        chunk = signals(flat, min(CHUNK_ROWS, n - r0))
        mk.plant_signals(S, states, volts, zr, run.first_step, run.dt_s, r0, chunk, w)
        metrics.add(chunk)
    return metrics.result(speed)


HEALTH_COLUMNS = ("law_failed_ticks", *(f"failsafe_ticks.{c}" for c in CORNERS))


def health_columns(law, b: int) -> dict:
    """Scenario b's health as row columns: the ticks its law failed and, per corner, the ticks in
    fail-safe for that (zeros for the passive car and the compiled laws, which cannot fail)."""
    if law is None:
        return dict.fromkeys(HEALTH_COLUMNS, 0.0)
    failsafe = law.failsafe_ticks[b]
    return dict(zip(HEALTH_COLUMNS, map(float, (law.failed_ticks[b], *failsafe))))


def run_chunk(chunk: Chunk, threads: int = 1) -> ChunkResult:
    """Rows of a chunk. threads: how many threads the batch kernels may use here (1 on a Dask
    worker: the workers are the parallelism)."""
    os.environ["MR_HIL_THREADS"] = str(threads)  # read by mr_hil.plant.simulate.worker_threads at each run
    from mr_hil.plant.metrics import flat_metrics  # lazy, as run_batch's imports

    mark = lambda: (time.perf_counter(), time.thread_time())  # wall time, this thread's CPU time
    marks = [mark()]
    roads = [road_of(s, chunk.road_settings) for s in chunk.scenarios]
    marks.append(mark())
    run, law = run_batch(chunk, roads)
    marks.append(mark())
    rows = [{"duration_s": run.end_s, **health_columns(law, b), **flat_metrics(scenario_metrics(run, b))}
            for b in range(len(roads))]
    marks.append(mark())
    seconds = {}
    for phase, (start, end) in zip(("roads", "kernel", "metrics"), zip(marks, marks[1:])):
        seconds[f"{phase}_s"] = end[0] - start[0]
        seconds[f"{phase}_cpu_s"] = end[1] - start[1]  # what a busy machine leaves to this thread
    return ChunkResult([s.id for s in chunk.scenarios], rows, seconds)


def warm_kernels() -> dict:
    """Compile (first use on a machine) or load every kernel a chunk calls; how long that took."""
    # lazy: the kernels load numba (0.3 s); hil-sweep --help must not wait
    from mr_hil import jit
    from mr_hil.controller.config import load_calibration
    from mr_hil.offline import closed_loop
    from mr_hil.plant import simulate
    from mr_hil.plant.params import load_parameters
    from mr_hil.plant.roads import make_road

    def calls():
        closed_loop.warm()
        simulate.warm()
        p = load_parameters()
        road = make_road("bump1", duration_s=0.01, wheelbase_m=p.wheelbase_m)
        closed_loop.run_law(p, road, "pid", load_calibration(), duration_s=0.004)[0].metrics()  # metrics' kernels

    before = jit.compile_seconds()
    seconds = jit.warm(calls, "hil-sweep worker")
    return {"pid": os.getpid(), "seconds": seconds, "compile_s": jit.compile_seconds() - before}
