"""Independent references for the compiled kernel (tests and benchmarks, never the product path).

The equations in their readable form: the matrices of model.FullCarModel (derived from the
energies), M qdd = -K_s q + E t - T' f, with K_s = T' Ks T the springs, t the tyre forces beyond
static on the wheels (E places them; kernel.tyre_force, the project's one tyre law) and the LuGre
damper of damper.py, evaluated with numpy. Two integrators of them:
- `rk3_reference`: the same scheme as the kernel (Kutta RK3, fixed step, the same substep
  rule), so the kernel must agree to round-off: this catches a sign or index error in the
  hand-written sparse kernel.
- `radau_reference`: scipy's solve_ivp with an implicit, error-controlled method at tight
  tolerances: this checks the scheme itself. The unilateral tyre's force has a kink where the
  contact force reaches zero, which an error-controlled method steps across only roughly; so
  there the reference integrates the piecewise system: each wheel on the road or in the air,
  each piece smooth (a flying wheel's tyre force is exactly -static; a wheel on the road has
  the linear law), ended by an event where a contact force crosses zero, and restarted there
  with that wheel's other law.
Slow by design: they are the yardstick, not the product.
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np


from . import kernel as pk
from .damper import lugre_force, lugre_zdot
from .model import N_CORNERS, N_DOF, FullCarModel
from .params import CarParameters
from .roads import Road

MAX_LUGRE_RATE_STEP = 1.0
ATOL = 1e-12  # radau_reference's absolute tolerance, every state


class MatrixCar:
    """The car's right-hand side from the model matrices."""

    def __init__(self, params: CarParameters, damper: str):
        self.model = FullCarModel.from_params(params)
        self.params, self.damper = params, damper
        m_inv = np.diag(1.0 / np.diag(self.model.M))
        springs = self.model.T.T @ np.diag(params.spring_stiffness_n_per_m) @ self.model.T
        self.qdd_from_q = -m_inv @ springs
        self.qdd_from_tyre = m_inv[:, :N_CORNERS]  # a tyre force acts on its wheel only
        self.qdd_from_force = -m_inv @ self.model.T.T
        self.static_n = params.static_tyre_load_n()
        self.flying = None  # None: the car's tyre law; else per corner True (in the air) / False (on the road)

    def tyre_force(self, xw, zr):
        """Tyre forces beyond static (B, 4) for wheel heights xw and road zr (B, 4), through
        kernel.tyre_force; with `flying` set, each corner's smooth piece of the unilateral law."""
        kt, out = self.params.tyre_stiffness_n_per_m, np.empty(np.shape(xw))
        unilateral = float(self.params.unilateral_tyre)
        for b, i in np.ndindex(out.shape):
            if self.flying is None:
                out[b, i] = pk.tyre_force(kt[i], self.static_n[i], unilateral, xw[b, i], zr[b, i])
            else:
                out[b, i] = -self.static_n[i] if self.flying[i] else pk.tyre_force(kt[i], self.static_n[i], 0.0,
                                                                                  xw[b, i], zr[b, i])
        return out

    def contact_force(self, xw, zr):
        """The contact force of each tyre while it touches (static + kt (zr - x): its zero is lift-off)."""
        return self.static_n + self.params.tyre_stiffness_n_per_m * (np.asarray(zr) - np.asarray(xw))

    def damper_force(self, sd, z, voltage_v):
        """Damper force and LuGre z-rate for deflection rate sd (voltage already clamped)."""
        if self.damper == "passive":
            return self.params.passive_damping_n_s_per_m * sd, np.zeros_like(z)
        lg = self.params.lugre
        return lugre_force(sd, z, voltage_v, lg), lugre_zdot(sd, z, lg.a0)

    def derivatives(self, q, qd, z, zr, voltage_v):
        """(qdot, qddot, zdot, damper force) for q, qd (B, 7), z and zr (B, 4)."""
        sd = qd @ self.model.T.T
        f, zd = self.damper_force(sd, z, voltage_v)
        tyre = self.tyre_force(q[:, :N_CORNERS], zr)
        qdd = q @ self.qdd_from_q.T + tyre @ self.qdd_from_tyre.T + f @ self.qdd_from_force.T
        return qd, qdd, zd, f

    def rate(self, y, zr, voltage_v):
        q, qd, z = y[:N_DOF][None], y[N_DOF : 2 * N_DOF][None], y[2 * N_DOF :][None]
        dq, dqd, dz, _ = self.derivatives(q, qd, z, zr[None], voltage_v[None])
        return np.concatenate([dq[0], dqd[0], dz[0]]), np.abs(qd @ self.model.T.T)[0]


def _voltage(params: CarParameters, damper: str, voltage_v) -> np.ndarray:
    v = np.broadcast_to(np.asarray(voltage_v, dtype=float), (N_CORNERS,))
    return np.clip(v, 0.0, params.lugre.voltage_max_v) if damper == "mr" else v


def rk3_reference(params: CarParameters, road: Road, *, damper: str = "passive", voltage_v=0.0,
                  duration_s: float = 5.0, dt_s: float = 1e-3) -> np.ndarray:
    """States (n + 1, 18) by Kutta's RK3 on the matrix form, the kernel's scheme and substep rule
    (at the car's speed, params.speed_kmh)."""
    car = MatrixCar(params, damper)
    speed = params.speed_kmh / 3.6
    v = _voltage(params, damper, voltage_v)
    n = int(round(duration_s / dt_s))
    zr = lambda t: road.corner_heights(t, speed, params.wheelbase_m)  # noqa: E731
    y = np.zeros(2 * N_DOF + N_CORNERS)
    out = [y]
    for k in range(n):
        t0 = k * dt_s
        k1, abs_sd = car.rate(y, zr(t0), v)
        sub = max(1, math.ceil(params.lugre.a0 * abs_sd.max() * dt_s / MAX_LUGRE_RATE_STEP)) if damper == "mr" else 1
        h = dt_s / sub
        for j in range(sub):
            tj = t0 + j * h
            if j:
                k1 = car.rate(y, zr(tj), v)[0]
            k2 = car.rate(y + (0.5 * h) * k1, zr(tj + 0.5 * h), v)[0]
            k3 = car.rate(y + h * (2.0 * k2 - k1), zr(tj + h), v)[0]
            y = y + (h / 6.0) * (k1 + 4.0 * k2 + k3)
        out.append(y)
    return np.array(out)


def radau_reference(params: CarParameters, road: Road, *, damper: str = "passive", voltage_v: float = 0.0,
                    duration_s: float = 5.0, method: str = "Radau", rtol: float = 1e-9, t_eval=None):
    """solve_ivp over the road at the car's speed (params.speed_kmh) from the static equilibrium,
    absolute tolerance ATOL; the unilateral tyre piece by piece (module doc).

    Returns t, y = (q, qd, z) stacked (18, n), `switches` [(time, corner, "off" | "on")], nfev.
    """
    from scipy.integrate import solve_ivp  # lazy: scipy.integrate costs 0.4 s to import; only this yardstick needs it

    car = MatrixCar(params, damper)
    speed = params.speed_kmh / 3.6
    v = _voltage(params, damper, voltage_v)
    zr = lambda t: road.corner_heights(t, speed, params.wheelbase_m)  # noqa: E731

    def rhs(t, y):
        return car.rate(y, zr(t), v)[0]

    def crossing(i, flying):
        def event(t, y):  # the contact force of corner i (its linear law): zero at lift-off and touch-down
            return car.contact_force(y[:N_CORNERS], zr(t))[i]
        event.terminal, event.direction = True, (1.0 if flying else -1.0)
        return event

    y = np.zeros(2 * N_DOF + N_CORNERS)
    t0, ts, ys, switches, nfev = 0.0, [], [], [], 0
    car.flying = (car.contact_force(y[:N_CORNERS], zr(0.0)) <= 0.0) if params.unilateral_tyre else None
    while True:
        todo = None if t_eval is None else np.asarray(t_eval)[(np.asarray(t_eval) >= t0) if t0 == 0.0 else
                                                                (np.asarray(t_eval) > t0)]
        events = None if car.flying is None else [crossing(i, car.flying[i]) for i in range(N_CORNERS)]
        # max_step keeps the solver from stepping over the bump's start before it has seen it.
        sol = solve_ivp(rhs, (t0, duration_s), y, method=method, rtol=rtol, atol=ATOL, t_eval=todo, max_step=0.01,
                        events=events)
        if not sol.success:
            raise RuntimeError(f"radau_reference: {sol.message}")
        nfev += sol.nfev
        if len(sol.t):  # a piece between two events may hold no sample of t_eval
            ts.append(np.asarray(sol.t))
            ys.append(np.asarray(sol.y))
        if sol.status != 1:  # the end of the run
            break
        t0 = min(float(te[0]) for te in sol.t_events if len(te))
        y = next(ye[0] for te, ye in zip(sol.t_events, sol.y_events) if len(te) and te[0] == t0)
        for i, te in enumerate(sol.t_events):
            if len(te) and te[0] == t0:
                car.flying[i] = not car.flying[i]
                switches.append((t0, i, "off" if car.flying[i] else "on"))
    return SimpleNamespace(t=np.concatenate(ts), y=np.concatenate(ys, axis=1), switches=switches, nfev=nfev,
                           success=True)
