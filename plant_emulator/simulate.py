"""Offline runs: the plant over a road, batched over scenarios, as fast as the CPU allows.

The loop is the only place that knows time: it hands the integrator the road heights for
each step and, when a control law is attached, samples the sensors every `control_every`
steps and holds the law's voltages until the next update (zero-order hold).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from typing import Callable

import numpy as np

from .integrator import CarIntegrator
from .metrics import compute_metrics
from .model import N_CORNERS, N_DOF, FullCarModel
from .params import CarParameters
from .roads import Road

DEFAULT_DT_S = 1e-3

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


# A control law as the offline loop sees it: (t_s, sensors) -> voltages of shape (B, 4).
VoltageLaw = Callable[[float, dict], np.ndarray]


@dataclass
class RunResult:
    """States and derived signals of a batch of runs, time on axis 0, scenario on axis 1."""

    params: CarParameters
    roads: list[Road]
    damper: str
    speed_kmh: float
    dt_s: float
    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    z: np.ndarray
    zr: np.ndarray
    voltage_v: np.ndarray
    interrupted: bool = False
    substeps: int = 0
    extra_columns: dict | None = None  # scenario 0 only: per-step columns of a HIL run

    @cached_property
    def _accel_and_force(self):
        integ = CarIntegrator(FullCarModel.from_params(self.params), self.damper, batch=1)
        n, b = self.q.shape[:2]
        flat = lambda a: a.reshape(n * b, a.shape[-1])  # noqa: E731
        _, qdd, _, force = integ.derivatives(flat(self.q), flat(self.qd), flat(self.z), flat(self.zr), flat(self.voltage_v))
        return qdd.reshape(n, b, N_DOF), force.reshape(n, b, N_CORNERS)

    @property
    def qdd(self) -> np.ndarray:
        return self._accel_and_force[0]

    @cached_property
    def derived(self) -> dict:
        """Damper forces, body-point signals, deflections and tyre loads, (time, scenario, corner)."""
        model = FullCarModel.from_params(self.params)
        return {
            "f": self._accel_and_force[1],
            "zb": self.q @ model.body_map.T,
            "zbd": self.qd @ model.body_map.T,
            "zbdd": self.qdd @ model.body_map.T,
            "s": self.q @ model.T.T,
            "sd": self.qd @ model.T.T,
            "tyre_dyn": self.params.tyre_stiffness_n_per_m * (self.zr - self.q[..., :N_CORNERS]),
        }

    def metrics(self, b: int = 0) -> dict:
        d = self.derived
        settle = self.roads[b].rear_exit_time_s(self.speed_kmh / 3.6, self.params.wheelbase_m)
        return compute_metrics(
            self.t, self.q[:, b], self.qdd[:, b], d["s"][:, b], self.voltage_v[:, b],
            d["tyre_dyn"][:, b], self.params.static_tyre_load_n(), settle_ref_s=settle,
        )

    def columns(self, b: int = 0) -> dict[str, np.ndarray]:
        """The timeseries.csv columns of scenario b, in order."""
        cols = {"t_s": self.t}
        groups = [("x", self.q), ("xd", self.qd), ("xdd", self.qdd), ("zr", self.zr), ("v", self.voltage_v)]
        groups += [(k, self.derived[k]) for k in ("f", "zb", "zbd", "zbdd", "s", "sd", "tyre_dyn")]
        groups.append(("z", self.z))
        for prefix, arr in groups:
            for i in range(arr.shape[-1]):
                cols[f"{prefix}{i + 1}"] = arr[:, b, i]
        if b == 0 and self.extra_columns:
            cols.update(self.extra_columns)
        return cols

    def signals(self, b: int = 0, failsafe=None) -> dict:
        """Scenario b's signals by rerun entity path (recording.rerun_log.PLANT_LAYOUT)."""
        d = self.derived
        out = {"/body/heave": self.q[:, b, 4], "/body/pitch": self.q[:, b, 5], "/body/roll": self.q[:, b, 6],
               "/road": self.zr[:, b], "/corners/body_displacement": d["zb"][:, b],
               "/corners/body_velocity": d["zbd"][:, b], "/corners/body_acceleration": d["zbdd"][:, b],
               "/corners/deflection": d["s"][:, b], "/corners/deflection_rate": d["sd"][:, b],
               "/corners/damper_force": d["f"][:, b], "/_wheels": self.q[:, b, :4],
               "/failsafe/plant": np.zeros((len(self.t), 4)) if failsafe is None else failsafe}
        for i, c in enumerate(("FL", "FR", "RL", "RR")):
            out[f"/corners/{c}/voltage/applied"] = self.voltage_v[:, b, i]
        return out

    def fingerprint(self, b: int = 0) -> str:
        """SHA-256 of scenario b's states and voltages at full precision (bit-for-bit checks)."""
        import hashlib

        h = hashlib.sha256()
        for arr in (self.t, self.q[:, b], self.qd[:, b], self.z[:, b], self.voltage_v[:, b]):
            h.update(np.ascontiguousarray(arr, dtype=np.float64).tobytes())
        return h.hexdigest()

    def write_timeseries_csv(self, path, b: int = 0) -> None:
        cols = self.columns(b)
        data = np.column_stack(list(cols.values()))
        np.savetxt(path, data, delimiter=",", header=",".join(cols), comments="", fmt="%.9g")


class Stepper:
    """One batch of cars over their roads on the fixed step grid, recording as it goes.

    The offline loop, the lockstep plant and the real-time plant all step through this, so
    they integrate the same numbers in the same order.
    """

    def __init__(self, params: CarParameters, roads: list[Road], *, damper: str, duration_s: float,
                 dt_s: float, speed_kmh: float):
        for label, value in (("duration", duration_s), ("time step", dt_s), ("speed", speed_kmh)):
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{label} must be a positive finite number, got {value!r}")
        self.params, self.roads, self.damper = params, roads, damper
        self.dt_s, self.speed_kmh = dt_s, speed_kmh
        self.n_steps = int(round(duration_s / dt_s))
        b = len(roads)
        self.integ = CarIntegrator(FullCarModel.from_params(params), damper, batch=b)
        # Road heights on the half-step grid: index 2k is t_k, 2k+1 is t_k + dt/2.
        self.t_half = np.arange(2 * self.n_steps + 1) * (0.5 * dt_s)
        self.zr_half = np.stack([r.corner_heights(self.t_half, speed_kmh / 3.6, params.wheelbase_m) for r in roads], axis=1)
        self.states = np.zeros((self.n_steps + 1, b, self.integ.y.shape[1]))
        self.volts = np.zeros((self.n_steps + 1, b, N_CORNERS))
        self.completed = 0  # steps integrated so far
        self.extra_columns: dict[str, np.ndarray] = {}  # per-step columns a runtime adds (HIL)

    def time(self, k: int) -> float:
        return float(self.t_half[2 * k])

    def sensors(self, k: int) -> dict:
        """Sensor values at t_k (state after k steps)."""
        return self.integ.sensors(self.zr_half[2 * k])

    def step(self, k: int) -> None:
        """Integrate from t_k to t_k+1 with the voltage currently held."""
        z = self.zr_half
        self.volts[k] = self.integ.voltage_v
        self.integ.step(self.dt_s, z[2 * k], z[2 * k + 1], z[2 * k + 2])
        self.states[k + 1] = self.integ.y
        self.completed = k + 1

    def window(self, start: int, stop: int, **run_fields) -> RunResult:
        """Samples start..stop-1 as a RunResult (also used to stream a running HIL plant)."""
        st = self.states[start:stop]
        return RunResult(self.params, self.roads, self.damper, self.speed_kmh, self.dt_s, self.t_half[2 * start : 2 * stop : 2],
                         st[..., :N_DOF], st[..., N_DOF : 2 * N_DOF], st[..., 2 * N_DOF :],
                         self.zr_half[2 * start : 2 * stop : 2], self.volts[start:stop].copy(), **run_fields)

    def result(self, done: int) -> RunResult:
        """The run up to t_done (done == n_steps for a complete run)."""
        self.volts[done] = self.integ.voltage_v
        return self.window(0, done + 1, interrupted=done < self.n_steps, substeps=self.integ.substeps_taken,
                           extra_columns={k: v[: done + 1] for k, v in self.extra_columns.items()})


def simulate(
    params: CarParameters,
    roads: Road | list[Road],
    *,
    damper: str = "passive",
    voltage_v=0.0,
    duration_s: float | None = None,
    dt_s: float = DEFAULT_DT_S,
    speed_kmh: float | None = None,
    law: VoltageLaw | None = None,
    control_every: int = 1,
    progress: Callable[[float], None] | None = None,
) -> RunResult:
    """Run the plant over one road or a batch of roads (one scenario each).

    Without a law the dampers hold `voltage_v` (scalar, (4,) or (B, 4)); with one, the law
    is called every `control_every` steps with the sensors and its voltages are held.
    Ctrl-C stops the loop early and returns what was computed (marked interrupted).
    """
    roads = [roads] if isinstance(roads, Road) else list(roads)
    speed_kmh = params.speed_kmh if speed_kmh is None else speed_kmh
    duration_s = duration_s if duration_s is not None else max(r.default_duration_s for r in roads)
    run = Stepper(params, roads, damper=damper, duration_s=duration_s, dt_s=dt_s, speed_kmh=speed_kmh)
    run.integ.set_voltage(voltage_v)
    done = run.n_steps
    k = 0
    try:
        for k in range(run.n_steps):
            if law is not None and k % control_every == 0:
                run.integ.set_voltage(law(run.time(k), run.sensors(k)))
            run.step(k)
            if progress is not None and k % 500 == 0:
                progress(k / run.n_steps)
    except KeyboardInterrupt:
        done = k
    return run.result(done)
