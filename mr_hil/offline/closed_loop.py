"""The closed loop offline: plant and law in one process, the law at its own rate (zero-order hold).

A built-in law runs inside the compiled loop (mr_hil.offline.loop_kernel), a batch split over threads;
a law written in Python runs through the same Law interface, tick by tick, with the plant
kernel integrating between its updates. Both give the same numbers for the same law.
"""

from __future__ import annotations

import numpy as np

from mr_hil.controller import law_kernel as lkl
from mr_hil.controller.config import Calibration, load_calibration
from mr_hil.controller.laws import CompiledLaw, Law, make_law
from mr_hil.dbc import CORNERS, LAW_INPUTS, Q_COLUMNS, Q_COMMAND
from mr_hil.plant.params import CarParameters, load_parameters
from mr_hil.plant.roads import Road, make_road
from mr_hil.plant.simulate import DEFAULT_DT_S, RunResult, Stepper, control_every, in_threads

from . import loop_kernel as lk
from . import recycle
from .spans import run_in_spans

DEFAULT_RATE_HZ = 500.0


def run_law(
    params: CarParameters | list[CarParameters],
    roads: Road | list[Road],
    law: str | Law,
    cal: Calibration,
    *,
    rate_hz: float = DEFAULT_RATE_HZ,
    duration_s: float | None = None,
    dt_s: float = DEFAULT_DT_S,
    contract=None,
) -> tuple[RunResult, Law]:
    """Run MR dampers under a law over one road or a batch (one scenario per road), each scenario
    at its car's speed (CarParameters.speed_kmh).

    With a contract (dbc.contract.Contract), sensors and commands go through the DBC quantization
    (encode, decode) as they would on the bus, so the run equals a lockstep run over CAN.
    A calibration change at a tick (what an XCP write does in the ECU): law=CalibrationChanges(...).
    """
    run, law, every = law_run(params, roads, law, cal, rate_hz=rate_hz, duration_s=duration_s, dt_s=dt_s)
    return run_prepared(run, law, every, contract), law


def run_law_analysed(params: CarParameters, road: Road, law: str | Law, cal: Calibration, *,
                     rate_hz: float = DEFAULT_RATE_HZ, duration_s: float | None = None, dt_s: float = DEFAULT_DT_S,
                     contract=None) -> tuple[RunResult, Law]:
    """run_law over one road, its states hash and metrics taken while it runs: a built-in law's loop
    in spans, the hash and the metrics on other threads (offline/spans.py); the RunResult returns
    them at once (fingerprint(), metrics()). A law in Python runs as in run_law."""
    run, law, every = law_run(params, road, law, cal, rate_hz=rate_hz, duration_s=duration_s, dt_s=dt_s)
    return run_prepared(run, law, every, contract, analyse=True), law


def law_run(params, roads, law: str | Law, cal: Calibration, *, rate_hz: float, duration_s: float | None,
            dt_s: float) -> tuple[Stepper, Law, int]:
    """run_law's plant (at rest) and law (made from its name, reset), and the plant steps per law update."""
    roads = [roads] if isinstance(roads, Road) else list(roads)
    every = control_every(rate_hz, dt_s)
    if isinstance(law, str):
        law = make_law(law, cal, batch=len(roads))
    law.reset()
    law.clear_health()  # this run's health, per scenario (a compiled law cannot fail: it stays zero)
    speed_kmh = [p.speed_kmh for p in params] if isinstance(params, (list, tuple)) else params.speed_kmh
    duration_s = duration_s if duration_s is not None else max(r.default_duration_s for r in roads)
    compiled = isinstance(law, CompiledLaw)  # its loop writes every sample: memory a result let go will do
    run = Stepper(params, roads, damper="mr", duration_s=duration_s, dt_s=dt_s, speed_kmh=speed_kmh,
                  memory=recycle.memory if compiled else None)
    return run, law, every


def run_prepared(run: Stepper, law: Law, every: int, contract=None, analyse: bool = False) -> RunResult:
    """law_run's plant and law run: a built-in law in the compiled loop, a law in Python tick by tick."""
    if isinstance(law, CompiledLaw):
        return run_compiled(run, [law], every, contract, analyse)
    return _python_loop(run, law, every, contract.quantization() if contract is not None else None)


def run_compiled(run: Stepper, laws: list[CompiledLaw], every: int, contract=None, analyse: bool = False) -> RunResult:
    """Built-in laws over the Stepper's batch in the compiled loop, blocks of lanes over threads.

    `laws`: one law for the whole batch (its state and calibration rows per scenario), or one
    one-scenario law per scenario (a mixed batch). Each scenario starts at its law's fail-safe
    voltage. Every scenario gives, bit for bit, what it gives alone (docs/guide/batch.md). analyse, for
    one scenario: the loop in spans, its hash and metrics taken meanwhile (offline/spans.py)."""
    if len(laws) == 1 and laws[0].batch == run.batch:
        law = laws[0]
        ids, C, state, table = np.full(run.batch, law.kernel_id), law.cal_vector, law.state, law.table
    else:
        if len(laws) != run.batch or any(law.batch != 1 for law in laws):
            raise ValueError(f"{len(laws)} laws for {run.batch} scenarios: give one law for the batch or one each")
        ids = np.array([law.kernel_id for law in laws])
        C, state = np.vstack([law.cal_vector for law in laws]), np.vstack([law.state for law in laws])
        table = next((law.table for law in laws if law.kernel_id == lkl.FUZZY), laws[0].table)
    v0 = np.repeat(C[:, lkl.FAILSAFE_V : lkl.FAILSAFE_V + 1], 4, axis=1)
    # without a contract the kernel reads no table (use_quant False)
    quant = contract.quantization() if contract is not None else np.zeros((len(CORNERS), Q_COMMAND + 1, Q_COLUMNS))
    if analyse and run.batch == 1:  # the loop in spans, the hash and the metrics following it
        return run_in_spans(run, (ids, C, state, table, every, v0, quant, contract is not None))
    lanes, batch = lk.pk.LANES, run.batch

    def edge(s):  # a thread's share ends on a whole block
        return batch if s >= batch else min(batch, lanes * round(s / lanes))

    def work(s0, s1):
        b0, b1 = edge(s0), edge(s1)
        if b1 > b0:
            lk.closed_loop(run.S, run.table, ids, C, state, table, every, run.n_steps, run.dt_s, v0, quant,
                           contract is not None, b0, b1, run.states, run.volts, run.road_z, run.substeps,
                           *lk.work_space())

    in_threads(work, batch)
    if len(laws) > 1:  # the laws' own state rows: where each scenario left it
        for b, law in enumerate(laws):
            law.state[0] = state[b]
    run.completed = run.n_steps
    return run.window(0, run.n_steps + 1, substeps=int(run.substeps.sum()))


class CalibrationChanges(Law):
    """A built-in law whose calibration keys change from a law update on, as an XCP write in the ECU
    does: {tick: {"pid.p_v_per_m": 150.0}} (tick 0: the first update). run_law runs it tick by tick,
    through the same kernels (CompiledLaw.update, CompiledLaw.set_calibration): the same numbers."""

    def __init__(self, law: CompiledLaw, changes: dict[int, dict]):
        self.law, self.changes = law, changes
        self.name, self.uses = law.name, law.uses
        super().__init__(law.cal, law.batch)

    def reset(self) -> None:
        self.tick = 0
        self.law.reset()

    def update(self, dt_s: float, m: dict) -> np.ndarray:
        for key, value in self.changes.get(self.tick, {}).items():
            self.law.set_calibration(key, value)
        self.tick += 1
        return self.law.update(dt_s, m)


def law_health(law: Law, b: int = 0) -> dict:
    """Scenario b's health after run_law: the ticks its law failed, and per corner the ticks it was in
    fail-safe for that (a compiled law cannot fail: zeros)."""
    return {"failed_ticks": int(law.failed_ticks[b]),
            "failsafe_ticks": dict(zip(CORNERS, map(int, law.failsafe_ticks[b])))}


def _python_loop(run: Stepper, law: Law, every: int, quant) -> RunResult:
    """A law in Python: sensors -> law.update -> hold, then the kernel for `every` steps."""
    period = every * run.dt_s
    run.set_voltage(law.cal.failsafe_voltage_v)
    k = 0
    try:
        for k in range(0, run.n_steps, every):
            m = run.sensors(k)
            if quant is not None:
                m = {key: _quantize(quant, j, m[key]) for j, key in enumerate(LAW_INPUTS)}
            try:
                v = law.update(period, m)
            except Exception:  # a plug-in law must not end the run: fail-safe for this tick, as in the ECU
                law.count_failure(np.ones((run.batch, 4), dtype=bool))
                v = np.full((run.batch, 4), law.cal.failsafe_voltage_v)
            if quant is not None:
                v = _quantize(quant, Q_COMMAND, v)
            run.set_voltage(v)
            run.step(k, every)
        k = run.n_steps
    except KeyboardInterrupt:
        k = run.completed
    return run.result(k)


def _quantize(quant, row: int, values) -> np.ndarray:
    """The kernel's quantize() over a (B, 4) array (row: a law input or Q_COMMAND)."""
    values = np.asarray(values, dtype=float)
    out = np.empty_like(values)
    for b in range(values.shape[0]):
        for i in range(values.shape[1]):
            out[b, i] = lk.quantize(quant[i, row], values[b, i])
    return out


def warm() -> None:
    """Compile (or load from the cache) the closed loop, for jit.warm()."""
    p, road = load_parameters(), make_road("bump1", duration_s=0.01)
    run_law(p, road, "pid", load_calibration(), duration_s=0.004)
