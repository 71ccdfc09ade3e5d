"""Runs of the plant: a batch of cars over their roads on the fixed step grid, through the kernel.

`Stepper` packs each scenario (car, dampers, speed, road) for mr_hil.plant.kernel, holds the
state and records the history; the offline loop, the batch runs, the lockstep plant and the
real-time plant all step through it, so they integrate the same numbers in the same order.
Time is an input: step k goes from t_k = k dt to t_k+1; the caller says which k.
"""

from __future__ import annotations

import copy
import hashlib
import math
import os
import queue
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from functools import cached_property
from typing import Callable

import numpy as np

from mr_hil.dbc import CORNERS, LAW_INPUTS

from . import kernel as pk
from . import metrics_kernel as mk
from .mdf4 import write_mf4
from .metrics import CHUNK_ROWS, MetricsPass, signals
from .params import CarParameters, load_parameters
from .roads import Road, make_road

DEFAULT_DT_S = 1e-3
DAMPERS = ("passive", "mr")
N_DOF, N_CORNERS, N_STATES = pk.N_DOF, pk.N_CORNERS, pk.N_STATES
SENSOR_KEYS = LAW_INPUTS + ("deflection_m",)  # the kernel's sensor rows by name: the law inputs, then the deflection
# A batch is split over threads (the kernels release the GIL) when it has at least this many scenarios.
THREADS_FROM = 8
# fingerprint copies on a thread of its own from this many chunks of rows, through this many buffers.
COPIER_FROM, HASH_BUFFERS = 8, 4


def control_every(rate_hz: float, dt_s: float = DEFAULT_DT_S) -> int:
    """Plant steps per controller period; the rate must divide the plant rate."""
    if not (math.isfinite(rate_hz) and rate_hz > 0):
        raise ValueError(f"controller rate must be a positive number of Hz, got {rate_hz!r}")
    ratio = 1.0 / (rate_hz * dt_s)
    n = int(round(ratio))
    if n < 1 or abs(ratio - n) > 1e-9:
        plant_hz = 1.0 / dt_s
        allowed = ", ".join(f"{plant_hz / k:g}" for k in (1, 2, 4, 5, 10, 20))
        raise ValueError(f"controller rate {rate_hz:g} Hz must divide the plant rate {plant_hz:g} Hz (e.g. {allowed})")
    return n


def worker_threads() -> int:
    """Threads for batch runs: MR_HIL_THREADS, else the CPUs this process may use."""
    env = os.environ.get("MR_HIL_THREADS")
    if env:
        return max(1, int(env))
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1


def in_threads(work: Callable[[int, int], None], batch: int, threads: int | None = None) -> None:
    """work(b0, b1) over contiguous shares of a batch, in parallel threads for large batches."""
    threads = min(threads or worker_threads(), batch)
    if batch < THREADS_FROM or threads <= 1:
        work(0, batch)
        return
    edges = np.linspace(0, batch, threads + 1).round().astype(int)
    with ThreadPoolExecutor(threads) as pool:
        for f in [pool.submit(work, int(a), int(b)) for a, b in zip(edges[:-1], edges[1:])]:
            f.result()


def scenario_vector(params: CarParameters, damper: str, speed_kmh: float, road: Road, span: tuple[int, int]) -> np.ndarray:
    """One scenario's constants as the kernel's vector S (mr_hil.plant.kernel layout)."""
    if damper not in DAMPERS:
        raise ValueError(f"unknown damper {damper!r}; allowed: {', '.join(DAMPERS)}")
    static = params.static_tyre_load_n()
    if params.unilateral_tyre and not np.all(static > 0):  # a unilateral tyre cannot hold it down
        raise ValueError(f"{params.source}: {params.tipping()}")
    s = np.zeros(pk.N_S)
    lg = params.lugre
    s[[pk.BODY_MASS, pk.PITCH_INERTIA, pk.ROLL_INERTIA]] = (params.body_mass_kg, params.pitch_inertia_kg_m2,
                                                          params.roll_inertia_kg_m2)
    for start, values in ((pk.WHEEL_MASS, params.wheel_mass_kg), (pk.TYRE_K, params.tyre_stiffness_n_per_m),
                          (pk.SPRING_K, params.spring_stiffness_n_per_m), (pk.PASSIVE_C, params.passive_damping_n_s_per_m),
                          (pk.PITCH_LEVER, params.pitch_lever_m), (pk.ROLL_LEVER, params.roll_lever_m)):
        s[start : start + N_CORNERS] = values
    s[[pk.SIGMA_A, pk.SIGMA_0, pk.SIGMA_1, pk.SIGMA_2, pk.SIGMA_B, pk.A0, pk.V_MAX]] = (
        lg.sigma_a, lg.sigma_0, lg.sigma_1, lg.sigma_2, lg.sigma_b, lg.a0, lg.voltage_max_v)
    s[pk.MR] = float(damper == "mr")
    s[pk.SPEED] = speed_kmh / 3.6
    s[pk.WHEELBASE] = params.wheelbase_m
    s[pk.IN_PHASE] = float(road.in_phase)
    s[pk.SPAN_START], s[pk.SPAN_LEN] = span
    masses = np.concatenate([params.wheel_mass_kg, [params.body_mass_kg, params.pitch_inertia_kg_m2,
                                                    params.roll_inertia_kg_m2]])
    s[pk.INV_MASS : pk.INV_MASS + N_DOF] = 1.0 / masses
    s[pk.STATIC_LOAD : pk.STATIC_LOAD + N_CORNERS] = static
    s[pk.UNILATERAL] = float(params.unilateral_tyre)
    return s


def road_table(roads: list[Road],
               memory: Callable[[int], np.ndarray] = np.empty) -> tuple[np.ndarray, list[tuple[int, int]]]:
    """The roads of a batch as one (3, L) table (distance, left, right) and each one's span.

    A road shared by several scenarios is stored once. memory(n): a flat float64 array of n
    elements to fill (Stepper's `memory`).
    """
    spans, stored, index, start = [], [], {}, 0
    for road in roads:
        if id(road) not in index:
            index[id(road)] = (start, len(road.distance_m))
            stored.append(road)
            start += len(road.distance_m)
        spans.append(index[id(road)])
    table = memory(3 * start).reshape(3, start)  # filled in place: one copy (stacking twice cost 4x)
    for road in stored:
        lo, n = index[id(road)]
        for row, column in enumerate((road.distance_m, road.left_m, road.right_m)):
            table[row, lo : lo + n] = column
    return table, spans


class RowFeed:
    """How many rows of a run are final while a loop on another thread writes the rest: the loop
    publishes, readers (the hash, the metrics) wait for the rows they read next. What they compute
    does not depend on when the rows came, only their progress does."""

    def __init__(self, rows: int):
        self.rows, self.ready, self.failed = rows, 0, False
        self._cond = threading.Condition()

    def publish(self, ready: int) -> None:
        """Rows 0..ready-1 are final (their writes happened before this call)."""
        with self._cond:
            self.ready = ready
            self._cond.notify_all()

    def fail(self) -> None:
        """The loop stopped early (an exception, Ctrl-C): readers give up."""
        with self._cond:
            self.failed = True
            self._cond.notify_all()

    def wait(self, rows: int) -> None:
        """Return once rows 0..rows-1 are final; RuntimeError if the loop stopped before."""
        if self.ready >= rows:  # the common case once the loop is ahead: no lock
            return
        with self._cond:
            self._cond.wait_for(lambda: self.ready >= rows or self.failed)
            if self.ready < rows:
                raise RuntimeError(f"the loop stopped at row {self.ready} of {self.rows}")


_SCRATCH = threading.local()


def _metrics_scratch() -> tuple:
    """This thread's buffers for RunResult.metrics: reused, since fresh ones cost their page faults
    again on every run of a sweep (a quarter of the metrics' time)."""
    if not hasattr(_SCRATCH, "buffers"):
        _SCRATCH.buffers = (np.empty(CHUNK_ROWS * mk.N_SIG), np.empty((CHUNK_ROWS, pk.N_DERIVED)), pk.work_space(),
                            np.zeros((pk.N_SENSORS, N_CORNERS)))
    return _SCRATCH.buffers


@dataclass
class RunResult:
    """States and derived signals of a batch of runs; arrays are (time, scenario, ...) views."""

    params: list[CarParameters]
    roads: list[Road]
    damper: str
    speed_kmh: np.ndarray  # per scenario
    dt_s: float
    S: np.ndarray = field(repr=False)  # (B, N_S) kernel vectors
    states: np.ndarray = field(repr=False)  # (B, N, 18)
    volts: np.ndarray = field(repr=False)  # (B, N, 4)
    road_z: np.ndarray = field(repr=False)  # (B, N, 4)
    interrupted: bool = False
    substeps: int = 0
    extra_columns: dict | None = None  # scenario 0 only: per-step columns of a HIL run
    first_step: int = 0  # the step of the first sample (a window of a running plant starts later)
    # scenario 0's fingerprint and metrics when they were taken while the loop ran (offline/spans.py)
    known: dict = field(default_factory=dict, repr=False)

    @property
    def t(self) -> np.ndarray:
        return (self.first_step + np.arange(self.states.shape[1])) * self.dt_s

    @property
    def samples(self) -> int:
        return self.states.shape[1]

    @property
    def end_s(self) -> float:
        """t of the last sample (self.t[-1], without building t)."""
        return (self.first_step + self.states.shape[1] - 1) * self.dt_s

    def _view(self, a, lo, hi):
        return a[:, :, lo:hi].transpose(1, 0, 2)

    # (time, scenario, ...) views: displacements, rates, LuGre states, road heights, voltages
    q = property(lambda self: self._view(self.states, 0, N_DOF))
    qd = property(lambda self: self._view(self.states, N_DOF, 2 * N_DOF))
    z = property(lambda self: self._view(self.states, 2 * N_DOF, N_STATES))
    zr = property(lambda self: self.road_z.transpose(1, 0, 2))
    voltage_v = property(lambda self: self.volts.transpose(1, 0, 2))

    @cached_property
    def _derived(self) -> np.ndarray:
        out = np.empty(self.states.shape[:2] + (pk.N_DERIVED,))
        w, sens = pk.work_space(), np.zeros((pk.N_SENSORS, N_CORNERS))
        for b in range(self.states.shape[0]):
            pk.derived(self.S[b], self.states[b], self.volts[b], self.road_z[b], out[b], w, sens)
        return out

    @cached_property
    def qdd(self):
        if "_derived" in self.__dict__:  # already computed with everything else
            return self._view(self._derived, pk.D_QDD, pk.D_QDD + N_DOF)
        out, w = np.empty(self.states.shape[:2] + (N_DOF,)), pk.work_space()
        for b in range(self.states.shape[0]):
            pk.accelerations(self.S[b], self.states[b], self.volts[b], self.road_z[b], out[b], w)
        return out.transpose(1, 0, 2)

    @cached_property
    def derived(self) -> dict:
        """Damper forces, body-point signals, deflections and tyre loads, (time, scenario, corner)."""
        d = lambda start: self._view(self._derived, start, start + N_CORNERS)  # noqa: E731
        sensor = lambda row: d(pk.D_SENSORS + N_CORNERS * row)  # noqa: E731
        return {"f": d(pk.D_FORCE), "zb": sensor(pk.BODY_DISP), "zbd": sensor(pk.BODY_VEL),
                "zbdd": sensor(pk.BODY_ACCEL), "s": sensor(pk.DEFLECTION), "sd": sensor(pk.DEFLECTION_RATE),
                "tyre_dyn": d(pk.D_TYRE)}

    def metrics(self, b: int = 0, feed: RowFeed | None = None) -> dict:
        """Scenario b's metrics (summary.json's), in one compiled pass over chunks of its samples: the
        derived signals it needs are computed chunk by chunk, unless the time series computed them all.
        With a feed, each chunk once the loop has written it (the loop runs on another thread)."""
        if b == 0 and "metrics" in self.known:
            return copy.deepcopy(self.known["metrics"])
        p, speed = self.params[b], self.speed_kmh[b] / 3.6
        settle = self.roads[b].rear_exit_time_s(speed, p.wheelbase_m)
        static = np.ascontiguousarray(self.S[b, pk.STATIC_LOAD : pk.STATIC_LOAD + N_CORNERS])  # the kernel's loads
        states, volts, zr, n = self.states[b], self.volts[b], self.road_z[b], self.states.shape[1]
        metrics = MetricsPass(1.0 / self.dt_s, settle)
        rows = CHUNK_ROWS
        sig, buffer, w, sens = _metrics_scratch()
        whole = self.__dict__.get("_derived")
        for r0 in range(0, n, rows):
            r1 = min(r0 + rows, n)
            if feed is not None:
                feed.wait(r1)
            if whole is None:
                d = buffer[: r1 - r0]
                pk.derived(self.S[b], states[r0:r1], volts[r0:r1], zr[r0:r1], d, w, sens)
            else:
                d = whole[b, r0:r1]
            chunk = signals(sig, r1 - r0)
            mk.run_signals(states[r0:r1], d, volts[r0:r1], static, self.first_step, self.dt_s, r0, chunk)
            metrics.add(chunk)
        return metrics.result(speed)

    def columns(self, b: int = 0) -> dict[str, np.ndarray]:
        """The time-series columns of scenario b, in order (timeseries.csv / .parquet)."""
        derived = self.derived  # first: the accelerations come with it
        cols = {"t_s": self.t}
        groups = [("x", self.q), ("xd", self.qd), ("xdd", self.qdd), ("zr", self.zr), ("v", self.voltage_v)]
        groups += [(k, derived[k]) for k in ("f", "zb", "zbd", "zbdd", "s", "sd", "tyre_dyn")]
        groups.append(("z", self.z))
        for prefix, arr in groups:
            for i in range(arr.shape[-1]):
                cols[f"{prefix}{i + 1}"] = arr[:, b, i]
        if b == 0 and self.extra_columns:
            cols.update(self.extra_columns)
        return cols

    def signals(self, b: int = 0, failsafe=None) -> dict:
        """Scenario b's signals by rerun entity path (mr_hil.recording.rerun_log.PLANT_LAYOUT)."""
        d = self.derived
        out = {"/body/heave": self.q[:, b, 4], "/body/pitch": self.q[:, b, 5], "/body/roll": self.q[:, b, 6],
               "/road": self.zr[:, b], "/corners/body_displacement": d["zb"][:, b],
               "/corners/body_velocity": d["zbd"][:, b], "/corners/body_acceleration": d["zbdd"][:, b],
               "/corners/deflection": d["s"][:, b], "/corners/deflection_rate": d["sd"][:, b],
               "/corners/damper_force": d["f"][:, b], "/_wheels": self.q[:, b, :4],
               "/failsafe/plant": np.zeros((len(self.t), 4)) if failsafe is None else failsafe}
        for i, c in enumerate(CORNERS):
            out[f"/corners/{c}/voltage/applied"] = self.voltage_v[:, b, i]
        return out

    def fingerprint(self, b: int = 0, feed: RowFeed | None = None) -> str:
        """SHA-256 of scenario b's states and voltages at full precision (bit-for-bit checks): the bytes
        of t, then q, qd, z and the voltages, each as a C-contiguous float64 (time, column) array.

        Hashed in chunks of rows (a small copy each, the voltages in place): the same hash as of the
        whole arrays' bytes, without a copy of the run. hashlib releases the GIL meanwhile; in a long
        run the copies are made on another thread, ahead of the hashing. With a feed, each chunk once
        the loop has written it (the loop runs on another thread)."""
        if b == 0 and "fingerprint" in self.known:
            return self.known["fingerprint"]
        h, n = hashlib.sha256(), self.states.shape[1]
        rows = min(CHUNK_ROWS * 8, n)
        if n < COPIER_FROM * rows:  # one buffer, filled again once hashed
            buffer = np.empty(rows * N_DOF)
            for part, _ in self._hash_parts(b, feed, lambda: buffer):
                h.update(part)
            return h.hexdigest()
        free, full = queue.Queue(), queue.Queue()
        for _ in range(HASH_BUFFERS):
            free.put(np.empty(rows * N_DOF))
        copier = threading.Thread(target=self._copy_parts, args=(b, feed, free.get, full.put), daemon=True)
        copier.start()
        while (item := full.get()) is not None:
            if isinstance(item, BaseException):
                copier.join()
                raise item
            part, buffer = item
            h.update(part)
            if buffer is not None:
                free.put(buffer)  # hashed: the copier may fill it again
        copier.join()
        return h.hexdigest()

    def _copy_parts(self, b, feed, take, put) -> None:
        """fingerprint's copier thread: the parts in order through put, then None (or the error)."""
        try:
            for item in self._hash_parts(b, feed, take):
                put(item)
            put(None)
        except BaseException as exc:  # raised again by the hashing thread
            put(exc)

    def _hash_parts(self, b, feed, take):
        """fingerprint's bytes in order, as (array, the buffer it is in): chunks of rows copied into
        a buffer from take(), then the voltages in place (buffer None)."""
        n = self.states.shape[1]
        rows = min(CHUNK_ROWS * 8, n)
        for lo, hi in ((0, 0), (0, N_DOF), (N_DOF, 2 * N_DOF), (2 * N_DOF, N_STATES)):
            for r0 in range(0, n, rows):
                r1 = min(r0 + rows, n)
                buffer = take()
                if hi == 0:  # t, as self.t
                    yield np.multiply(self.first_step + np.arange(r0, r1), self.dt_s, out=buffer[: r1 - r0]), buffer
                    continue
                if feed is not None:
                    feed.wait(r1)
                part = buffer[: (r1 - r0) * (hi - lo)].reshape(r1 - r0, hi - lo)
                np.copyto(part, self.states[b, r0:r1, lo:hi])
                yield part, buffer
        if feed is not None:
            feed.wait(n)
        volts = self.volts[b]
        yield (volts if volts.flags.c_contiguous else np.ascontiguousarray(volts)), None

    def write_timeseries(self, path, kind: str = "csv", b: int = 0) -> None:
        """Scenario b's time series as CSV or Parquet (same columns and units), with pyarrow, or MDF4."""
        if kind == "mf4":
            write_mf4(path, self.columns(b))
            return
        import pyarrow as pa  # lazy: pyarrow costs 0.1 s to import; runs that write no file do not need it

        cols = {name: np.ascontiguousarray(col, dtype=float) for name, col in self.columns(b).items()}
        # From buffers: pa.table and pa.array first ask if a column is pandas's, importing pandas (0.3 s)
        table = pa.Table.from_arrays([pa.Array.from_buffers(pa.float64(), len(c), [None, pa.py_buffer(c)])
                                      for c in cols.values()], names=list(cols))
        if kind == "parquet":
            import pyarrow.parquet as pq

            pq.write_table(table, path, compression="snappy", use_dictionary=False)  # dictionaries of floats cost 4x the time
        elif kind == "csv":
            import pyarrow.csv as pacsv

            with open(path, "wb") as fh:  # the header unquoted, as before (pyarrow quotes names)
                fh.write((",".join(table.column_names) + "\n").encode())
                pacsv.write_csv(table, fh, pacsv.WriteOptions(include_header=False))
        else:
            raise ValueError(f"unknown time-series format {kind!r}; allowed: csv, parquet, mf4")


class Stepper:
    """A batch of cars over their roads on the fixed step grid, recording as it goes.

    params and speed_kmh may be one value for the batch or one per road (scenario). memory(n), if
    given, supplies the road table and the records (states, volts, road_z: views of one flat
    buffer) as flat float64 arrays whatever they hold: only for a run that writes every sample
    before it is read or returned, as the compiled closed loop does (mr_hil.offline.recycle lends
    the memory of a result let go).
    """

    def __init__(self, params: CarParameters | list[CarParameters], roads: list[Road], *, damper: str,
                 duration_s: float, dt_s: float, speed_kmh: float | list[float],
                 memory: Callable[[int], np.ndarray] | None = None):
        b = len(roads)
        params = list(params) if isinstance(params, (list, tuple)) else [params] * b
        speeds = np.broadcast_to(np.asarray(speed_kmh, dtype=float), (b,)).copy()
        for label, value in (("duration", duration_s), ("time step", dt_s), *(("speed", s) for s in speeds)):
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{label} must be a positive finite number, got {value!r}")
        if len(params) != b:
            raise ValueError(f"{len(params)} parameter sets for {b} roads")
        self.params, self.roads, self.damper = params, roads, damper
        self.dt_s, self.speed_kmh = dt_s, speeds
        self.n_steps = int(round(duration_s / dt_s))
        self.table, spans = road_table(roads, memory or np.empty)
        self.S = np.array([scenario_vector(p, damper, s, r, span) for p, s, r, span in zip(params, speeds, roads, spans)])
        n = self.n_steps + 1
        if memory is None:
            self.states = np.zeros((b, n, N_STATES))
            self.volts = np.zeros((b, n, N_CORNERS))
            self.road_z = np.zeros((b, n, N_CORNERS))
        else:
            flat = memory(b * n * (N_STATES + 2 * N_CORNERS))
            self.states = flat[: b * n * N_STATES].reshape(b, n, N_STATES)
            self.volts = flat[b * n * N_STATES : b * n * (N_STATES + N_CORNERS)].reshape(b, n, N_CORNERS)
            self.road_z = flat[b * n * (N_STATES + N_CORNERS) :].reshape(b, n, N_CORNERS)
            self.states[:, 0] = 0.0  # the initial state (the rest is written as the run goes)
        self.y = np.zeros((b, N_STATES))  # the current state (from static equilibrium: zero)
        self.v = np.zeros((b, N_CORNERS))  # the voltage held now
        self.cursor = np.zeros((b, 2), dtype=np.int64)
        self.substeps = np.zeros(b, dtype=np.int64)
        self.completed = 0  # steps integrated so far
        self.failsafe: np.ndarray | None = None  # per-step fail-safe flags a HIL runtime records
        self.extra_columns: dict[str, np.ndarray] = {}  # per-step columns a runtime adds (HIL)
        self._w = pk.work_space()
        self._sensors = np.zeros((b, pk.N_SENSORS, N_CORNERS))
        for i in range(b):
            pk.start(self.S[i], self.table, 0.0, self.cursor[i], self.road_z[i, 0])

    @property
    def batch(self) -> int:
        return len(self.roads)

    def time(self, k: int) -> float:
        return k * self.dt_s

    def set_voltage(self, voltage_v) -> None:
        """Hold a damper voltage (scalar, (4,) or (B, 4)) until the next call: zero-order hold.

        The damper driver clamps it to [0, V_max].
        """
        v = voltage_v  # a lockstep tick's four commands as they come: straight to the kernel (10 us less a tick)
        if self.batch == 1 and type(v) is np.ndarray and v.shape == (N_CORNERS,) and v.dtype == np.float64 \
                and v.flags.c_contiguous and v.flags.writeable:
            pk.hold_voltage(self.S[0], voltage_v, self.v[0])
            return
        # A writable copy: a read-only view (broadcast_to) is another type to numba, a second kernel to load
        command = np.array(np.broadcast_to(np.asarray(voltage_v, dtype=float), (self.batch, N_CORNERS)))
        for b in range(self.batch):
            pk.hold_voltage(self.S[b], np.ascontiguousarray(command[b]), self.v[b])

    def sensor_rows(self, k: int, b: int = 0) -> np.ndarray:
        """Scenario b's sensors at t_k (state after k steps) as rows (5, 4) (kernel order)."""
        out = self._sensors[b]
        pk.sensors(self.S[b], self.y[b], self.road_z[b, k], self.v[b], out, self._w)
        return out

    def sensors(self, k: int) -> dict:
        """Sensors at t_k for every scenario, by name, each (B, 4)."""
        for b in range(self.batch):
            self.sensor_rows(k, b)
        return {key: self._sensors[:, row].copy() for row, key in enumerate(SENSOR_KEYS)}

    def step(self, k: int, n: int = 1) -> None:
        """Integrate from t_k to t_k+n with the voltage currently held."""
        if k == 0:
            self.states[:, 0] = self.y
        n = min(n, self.n_steps - k)
        if self.batch == 1:
            self.substeps[0] += pk.advance(self.S[0], self.table, self.y[0], self.v[0], k, n, self.dt_s,
                                           self.cursor[0], self.states[0], self.volts[0], self.road_z[0], self._w)
        else:
            in_threads(lambda b0, b1: pk.advance_batch(self.S, self.table, self.y, self.v, self.cursor, k, n, self.dt_s,
                                                       b0, b1, self.states, self.volts, self.road_z, self.substeps,
                                                       pk.work_space()), self.batch)
        self.completed = k + n

    def window(self, start: int, stop: int, **run_fields) -> RunResult:
        """Samples start..stop-1 as a RunResult (also used to stream a running HIL plant)."""
        sl = slice(start, stop)
        return RunResult(self.params, self.roads, self.damper, self.speed_kmh, self.dt_s, self.S,
                         self.states[:, sl], self.volts[:, sl], self.road_z[:, sl], first_step=start, **run_fields)

    def result(self, done: int) -> RunResult:
        """The run up to t_done (done == n_steps for a complete run)."""
        self.volts[:, done] = self.v
        return self.window(0, done + 1, interrupted=done < self.n_steps, substeps=int(self.substeps.sum()),
                           extra_columns={k: v[: done + 1] for k, v in self.extra_columns.items()})


def simulate(
    params: CarParameters | list[CarParameters],
    roads: Road | list[Road],
    *,
    damper: str = "passive",
    voltage_v=0.0,
    duration_s: float | None = None,
    dt_s: float = DEFAULT_DT_S,
    speed_kmh: float | list[float] | None = None,
) -> RunResult:
    """Run the plant over one road or a batch of roads (one scenario each), dampers held at voltage_v.

    voltage_v: scalar, (4,) or (B, 4). For a control law, see mr_hil.offline.closed_loop.run_law.
    """
    roads = [roads] if isinstance(roads, Road) else list(roads)
    first = params[0] if isinstance(params, (list, tuple)) else params
    speed_kmh = first.speed_kmh if speed_kmh is None else speed_kmh
    duration_s = duration_s if duration_s is not None else max(r.default_duration_s for r in roads)
    run = Stepper(params, roads, damper=damper, duration_s=duration_s, dt_s=dt_s, speed_kmh=speed_kmh)
    run.set_voltage(voltage_v)
    run.step(0, run.n_steps)
    return run.result(run.n_steps)


def simulate_voltages(params: CarParameters, road: Road, volts, *, dt_s: float = DEFAULT_DT_S,
                      speed_kmh: float | None = None) -> RunResult:
    """The MR car over one road driven by a given voltage history: volts (N, 4), row k held from
    t_k to t_k+1 (zero-order hold, clamped to [0, V_max] by the driver); N steps.

    The offline run an external master (an FMU's importer) is compared with.
    """
    volts = np.asarray(volts, dtype=float)
    if volts.ndim != 2 or volts.shape[1] != N_CORNERS or len(volts) == 0:
        raise ValueError(f"voltage history must be (steps, {N_CORNERS}), got shape {volts.shape}")
    speed_kmh = params.speed_kmh if speed_kmh is None else speed_kmh
    run = Stepper(params, [road], damper="mr", duration_s=len(volts) * dt_s, dt_s=dt_s, speed_kmh=speed_kmh)
    changes = np.flatnonzero(np.any(np.diff(volts, axis=0) != 0, axis=1)) + 1  # where a new voltage starts
    for k0, k1 in zip([0, *changes], [*changes, len(volts)]):
        run.set_voltage(volts[k0])
        run.step(int(k0), int(k1 - k0))
    return run.result(run.n_steps)


def warm() -> None:
    """Compile (or load from the cache) the plant kernels, for jit.warm()."""
    p, road = load_parameters(), make_road("bump1", duration_s=0.01)
    for batch in (1, 2):
        st = Stepper(p, [road] * batch, damper="mr", duration_s=0.002, dt_s=DEFAULT_DT_S, speed_kmh=10.0)
        st.set_voltage(0.5)
        st.sensors(0)
        st.step(0, st.n_steps)
        st.result(st.n_steps).qdd
        st.window(0, 1).signals()  # a HIL plant's rerun stream: the derived signals of strided views
    st.result(st.n_steps).metrics()  # the summary's pass: compiled here, not after a run on a bus
