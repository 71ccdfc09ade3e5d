"""Auto-tuning of the paper's controllers (the paper used Simulink's PID auto-tune).

Cost, averaged over the bump roads (bump1, bump2), each term relative to the passive car:

    J = 1/2 · peak heave / peak heave(passive) + 1/2 · Wk-RMS heave accel / Wk-RMS(passive)

so J = 1 is the passive car, J < 1 better. Half displacement (the paper's controlled
variable), half ISO 2631 comfort, so a tune cannot win by making the ride harsh.

Search: a coarse grid, then two rounds of a finer multiplicative grid around the best point,
every candidate of a round run in batches (one scenario per candidate and road).
Run `python -m mr_hil.cli.hil_tune --law pid` (or fuzzy) to tune and optionally write a
calibration file the controller can load with --calibration.

Robust tuning (`--sweep FILE`): the same search over the scenarios of a hil-sweep file (every
road, seed, speed, car and calibration of its grid; its laws are not used), each scenario's
terms relative to the passive car on that scenario, and J the mean over the scenarios, or with
`--quantile Q` their Q-quantile (0.9: the gains whose worst tenth of scenarios is best). It then
says how the robust gains differ from the two-bump gains: each set's cost under both criteria.
"""

from __future__ import annotations

import itertools
import re
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from mr_hil.controller.config import Calibration
from mr_hil.offline.closed_loop import DEFAULT_RATE_HZ, run_law
from mr_hil.plant.metrics import wk_filter
from mr_hil.plant.params import CarParameters
from mr_hil.plant.roads import make_road
from mr_hil.plant.simulate import simulate
from mr_hil.sweep.chunks import road_of, stacked_calibration
from mr_hil.sweep.engine import Engine
from mr_hil.sweep.file import PASSIVE, Sweep, SweepError

from . import COST_TEXT

TUNE_ROADS = ("bump1", "bump2")

# law -> (calibration field per gain, coarse grid per gain)
SEARCH = {
    "pid": {
        "pid_p": [0, 10, 25, 50, 75, 100, 150, 200, 300, 500],
        "pid_i": [0, 30, 100, 300],
        "pid_d": [0, 0.5, 1, 2, 4, 8, 16, 32],
    },
    "fuzzy": {
        "fuzzy_ke": [0.1, 0.25, 0.5, 1, 2, 5, 10, 20],
        "fuzzy_kde": [0.25, 0.5, 1, 2, 4, 8, 14],
        "fuzzy_kf": [2.5, 5, 10, 20, 40],
    },
}
GAIN_LABELS = {"pid_p": "P", "pid_i": "I", "pid_d": "D", "fuzzy_ke": "Ke", "fuzzy_kde": "Kde", "fuzzy_kf": "Kf"}
# a gain's key in its section of controller.toml
TOML_KEYS = {"P": "p_v_per_m", "I": "i_v_per_m_s", "D": "d_v_s_per_m", "Ke": "ke_per_m", "Kde": "kde_s_per_m", "Kf": "kf_v"}
REFINE_FACTORS = (0.6, 0.8, 1.0, 1.25, 1.6)
BATCH = 64  # scenarios (candidate x road) per batch run: bounds the memory of the recorded histories


@dataclass(frozen=True)
class TuneScenario:
    """One scenario the cost is taken over: a car on a road at a speed, under an ECU calibration
    (the tuned gains are written over it)."""

    params: CarParameters
    road: object  # mr_hil.plant.roads.Road
    speed_kmh: float
    cal: Calibration
    duration_s: float | None = None  # None: the road's default


@dataclass
class Batch:
    """One batch run of the search, as it travels to a Dask worker: the comfort terms of each scenario."""

    law: str
    scenarios: list[TuneScenario]
    rate_hz: float
    dt_s: float = 1e-3


def comfort_batch(batch: Batch) -> tuple[np.ndarray, np.ndarray]:
    """Peak heave and Wk-RMS heave acceleration of each scenario of a batch (one run_law call)."""
    s = batch.scenarios
    cal = stacked_calibration([x.cal for x in s])
    run, _ = run_law([x.params for x in s], [x.road for x in s], batch.law, cal, rate_hz=batch.rate_hz,
                     duration_s=s[0].duration_s, dt_s=batch.dt_s)
    return comfort_terms(run)


def comfort_terms(run) -> tuple[np.ndarray, np.ndarray]:
    """Peak heave and Wk-RMS heave acceleration per scenario of a batch run."""
    peak = np.max(np.abs(run.q[:, :, 4]), axis=0)
    weighted = wk_filter(run.qdd[:, :, 4], 1.0 / run.dt_s, axis=0)
    return peak, np.sqrt(np.mean(weighted**2, axis=0))


@dataclass
class TuneResult:
    law: str
    gains: dict[str, float]
    cost: float
    paper_cost: float
    evaluations: int
    seconds: float

    def as_dict(self) -> dict:
        return {"law": self.law, "cost_definition": COST_TEXT, "gains": self.gains, "cost": self.cost,
                "paper_gains_cost": self.paper_cost, "evaluations": self.evaluations, "seconds": self.seconds}


@dataclass(frozen=True)
class SearchHooks:
    """Where the search says what it does, and how it runs a list of batches: map_batches(fn, batches)
    (default: here, one after the other, the batch kernels on MR_HIL_THREADS threads; a Dask
    client's map-and-gather distributes them)."""

    say: Callable[[str], None] = lambda message: None
    map_batches: Callable[[Callable, list], list] = lambda fn, batches: [fn(b) for b in batches]


class Tuner:
    """The search. By default over the two bumps at the parameter file's speed; with `scenarios`,
    over those, J aggregated by the mean or, with `quantile`, by that quantile over scenarios."""

    def __init__(self, params: CarParameters, cal: Calibration, rate_hz: float = DEFAULT_RATE_HZ,
                 scenarios: list[TuneScenario] | None = None, quantile: float | None = None, dt_s: float = 1e-3,
                 hooks: SearchHooks = SearchHooks()):
        self.params, self.cal, self.rate_hz, self.dt_s = params, cal, rate_hz, dt_s
        if scenarios is None:
            scenarios = [TuneScenario(params, make_road(r, speed_kmh=params.speed_kmh, wheelbase_m=params.wheelbase_m),
                                      params.speed_kmh, cal) for r in TUNE_ROADS]
        if quantile is not None and not 0.0 < quantile <= 1.0:
            raise ValueError(f"quantile must be in (0, 1], got {quantile!r}")
        self.scenarios, self.quantile = scenarios, quantile
        self.progress, self.map_batches = hooks.say, hooks.map_batches
        self.ref_peak, self.ref_wk = self._passive()
        self.evaluations = 0

    @property
    def criterion(self) -> str:
        return "mean" if self.quantile is None else f"q{self.quantile:g}"

    def _groups(self) -> dict:
        """Scenario indices by duration (a batch shares one duration)."""
        out: dict = {}
        for i in range(len(self.scenarios)):
            out.setdefault(self._duration(i), []).append(i)
        return out

    def _duration(self, i: int):
        s = self.scenarios[i]
        return s.duration_s if s.duration_s is not None else s.road.default_duration_s

    def _passive(self) -> tuple[np.ndarray, np.ndarray]:
        peak, wk = np.empty(len(self.scenarios)), np.empty(len(self.scenarios))
        for idx in self._groups().values():
            for lo in range(0, len(idx), BATCH):
                rows = idx[lo : lo + BATCH]
                part = [self.scenarios[i] for i in rows]
                run = simulate([s.params for s in part], [s.road for s in part], damper="passive",
                               duration_s=part[0].duration_s, dt_s=self.dt_s, speed_kmh=[s.speed_kmh for s in part])
                peak[rows], wk[rows] = comfort_terms(run)
        return peak, wk

    def scenario_costs(self, law: str, candidates: list[dict[str, float]]) -> np.ndarray:
        """J of each candidate on each scenario, (candidates, scenarios): batches of BATCH runs."""
        pairs = [(c, i) for c in range(len(candidates)) for idx in self._groups().values() for i in idx]
        batches, slots = [], []
        for lo in range(0, len(pairs), BATCH):
            # a batch never mixes durations: split where the group changes
            for _, same in itertools.groupby(pairs[lo : lo + BATCH], key=lambda pair: self._duration(pair[1])):
                chunk = list(same)
                batches.append(Batch(law, [replace(self.scenarios[i], cal=self.scenarios[i].cal.replace(**candidates[c]))
                                           for c, i in chunk], self.rate_hz, self.dt_s))
                slots.append(chunk)
        J = np.empty((len(candidates), len(self.scenarios)))
        for chunk, (peak, wk) in zip(slots, self.map_batches(comfort_batch, batches)):
            for (c, i), p, w in zip(chunk, peak, wk):
                J[c, i] = 0.5 * p / self.ref_peak[i] + 0.5 * w / self.ref_wk[i]
        self.evaluations += len(candidates)
        return J

    def costs(self, law: str, candidates: list[dict[str, float]]) -> np.ndarray:
        """J for each candidate (dict of calibration field -> value): the criterion over scenarios, the mean
        or the chosen quantile."""
        J = self.scenario_costs(law, candidates)
        return J.mean(axis=1) if self.quantile is None else np.quantile(J, self.quantile, axis=1)

    def tune(self, law: str) -> TuneResult:
        if law not in SEARCH:
            raise ValueError(f"auto-tune supports {', '.join(SEARCH)}, not {law!r}")
        started, evaluated = time.perf_counter(), self.evaluations
        grid = SEARCH[law]
        paper = paper_gains(self.cal, law)
        candidates = [dict(zip(grid, values)) for values in itertools.product(*grid.values())]
        self.progress(f"tuning {law}: coarse grid, {len(candidates)} candidates x {len(self.scenarios)} scenarios")
        costs = self.costs(law, candidates + [paper])
        paper_cost = float(costs[-1])
        best = int(np.argmin(costs[:-1]))
        best_gains, best_cost = candidates[best], float(costs[best])
        for round_no in (1, 2):
            axes = []
            for f, start in best_gains.items():
                if start == 0:  # refine a zero gain between 0 and the smallest nonzero grid value
                    nonzero = sorted(v for v in set(grid[f]) if v > 0)
                    axes.append([0.0] + ([nonzero[0] * k / 4 for k in (1, 2)] if nonzero else []))
                else:
                    axes.append([start * k ** (1 / round_no) for k in REFINE_FACTORS])
            candidates = [dict(zip(grid, values)) for values in itertools.product(*axes)]
            self.progress(f"tuning {law}: refinement {round_no}, {len(candidates)} candidates")
            costs = self.costs(law, candidates)
            i = int(np.argmin(costs))
            if costs[i] < best_cost:
                best_gains, best_cost = candidates[i], float(costs[i])
        gains = {GAIN_LABELS[f]: round(float(v), 4) for f, v in best_gains.items()}
        return TuneResult(law, gains, best_cost, paper_cost, self.evaluations - evaluated, time.perf_counter() - started)


def fields_of(gains: dict[str, float]) -> dict[str, float]:
    """A result's gains ({"P": ...}) as calibration fields ({"pid_p": ...})."""
    fields = {label: f for f, label in GAIN_LABELS.items()}
    return {fields[k]: v for k, v in gains.items()}


def sweep_scenarios(sweep, law: str) -> list[TuneScenario]:
    """Every road, seed, speed and car of a sweep under each of its calibrations (its laws unused)."""
    tuned = {f"{law}.{key}" for key in TOML_KEYS.values()}
    clash = sorted(k for k in sweep.calibration if k in tuned)
    if clash:
        raise SweepError(f"{sweep.path}: [sweep.calibration] {', '.join(clash)}: the tuner chooses these gains; "
                         f"leave them out of the sweep")
    plants = [s for s in sweep.scenarios if s.law == PASSIVE]
    return [TuneScenario(s.params, road_of(s, sweep.road_settings), s.speed_kmh, cal, sweep.duration_s)
            for s in plants for _, cal in sweep.calibrations]


def calibration_with(cal: Calibration, result: TuneResult) -> Calibration:
    return cal.replace(**fields_of(result.gains))


def write_calibration(source: Path, result: TuneResult, out: Path) -> None:
    """Copy a calibration file with the tuned gains written in (comments kept)."""
    text = Path(source).read_text(encoding="utf-8")
    section = f"[{result.law}]"
    head, sep, rest = text.partition(section)
    if not sep:
        raise ValueError(f"{source}: no {section} section")
    body, nxt, tail = rest.partition("\n[")
    for label, value in result.gains.items():
        key = TOML_KEYS[label]
        body, n = re.subn(rf"^{key}\s*=\s*[^#\n]*", f"{key} = {value:<14g}", body, flags=re.M)
        if n != 1:
            raise ValueError(f"{source}: {section} has no {key}")
    out.write_text(head + sep + body + nxt + tail, encoding="utf-8")


def robust_comparison(law: str, paper: dict, bumps: Tuner, robust: Tuner, bump_result: TuneResult,
                      robust_result: TuneResult) -> str:
    """The three gain sets (paper, two-bump tuned, robust tuned), each under both criteria."""
    sets = {"paper gains": paper, "tuned on the two bumps": fields_of(bump_result.gains),
            f"tuned on the sweep ({robust.criterion})": fields_of(robust_result.gains)}
    on_bumps = bumps.costs(law, list(sets.values()))
    on_sweep = robust.costs(law, list(sets.values()))
    width = max(len(k) for k in sets) + 2
    lines = [f"{law}: J (1 = passive, lower is better) of each gain set under both criteria",
             f"  {'':{width}}{'gains':<28}{'two bumps (mean)':>18}{f'sweep ({robust.criterion})':>18}"]
    for (name, gains), jb, js in zip(sets.items(), on_bumps, on_sweep):
        text = " ".join(f"{GAIN_LABELS[f]} {gains[f]:g}" for f in SEARCH[law])
        lines.append(f"  {name:{width}}{text:<28}{jb:>18.4f}{js:>18.4f}")
    change = ", ".join(f"{GAIN_LABELS[f]} {sets['tuned on the two bumps'][f]:g} -> {v:g}"
                       for f, v in fields_of(robust_result.gains).items())
    lines.append(f"  robust against two-bump gains: {change}; on the sweep J {on_sweep[1]:.4f} -> {on_sweep[2]:.4f} "
                 f"({100 * (on_sweep[2] / on_sweep[1] - 1):+.1f} %), on the two bumps J {on_bumps[1]:.4f} -> "
                 f"{on_bumps[2]:.4f} ({100 * (on_bumps[2] / on_bumps[1] - 1):+.1f} %)")
    return "\n".join(lines)


def paper_gains(cal: Calibration, law: str) -> dict[str, float]:
    """The gains of `law` that a calibration holds (the paper's, in the shipped one)."""
    return {f: float(getattr(cal, f)) for f in SEARCH[law]}


@dataclass(frozen=True)
class RobustTuning:
    """A robust tune: `law` over the scenarios of a sweep (sweep_scenarios), J their mean or their `quantile`."""

    law: str
    sweep: Sweep
    scenarios: list[TuneScenario]
    params: CarParameters
    cal: Calibration
    rate_hz: float | None = None  # None: the sweep's
    quantile: float | None = None


def tune_on_sweep(job: RobustTuning, engine: Engine, say: Callable[[str], None]) -> TuneResult:
    """Robust tune over the sweep on `engine` (entered), the two-bump tune, and both gain sets under
    both criteria (printed); the robust result."""
    scenarios = job.scenarios
    rate = job.rate_hz or job.sweep.rate_hz
    engine.warm()
    client = engine.client
    spread = SearchHooks(say, lambda fn, batches: client.gather(client.map(fn, batches, pure=False)))
    say(f"robust tuning of {job.law} over {len(scenarios)} scenarios of {job.sweep.path} "
        f"({'mean' if job.quantile is None else f'{job.quantile:g}-quantile'} of J), on "
        f"{len(engine.worker_addresses())} Dask workers")
    robust = Tuner(job.params, job.cal, rate, scenarios=scenarios, quantile=job.quantile, dt_s=job.sweep.dt_s,
                   hooks=spread)
    robust_result = robust.tune(job.law)
    bumps = Tuner(job.params, job.cal, rate, hooks=spread)
    bump_result = bumps.tune(job.law)
    print(f"{job.law}: robust gains {' '.join(f'{k} {v:g}' for k, v in robust_result.gains.items())}, J ({robust.criterion} over "
          f"{len(scenarios)} scenarios) = {robust_result.cost:.4f} (paper gains {robust_result.paper_cost:.4f}; "
          f"{robust_result.evaluations} candidates in {robust_result.seconds:.1f} s)")
    print(robust_comparison(job.law, paper_gains(job.cal, job.law), bumps, robust, bump_result, robust_result))
    return robust_result
