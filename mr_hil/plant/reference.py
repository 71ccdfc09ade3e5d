"""Independent references for the compiled kernel (tests and benchmarks, never the product path).

The equations in their readable form: the matrices of model.FullCarModel (derived from the
energies), M qdd = -K q + B zr - T' f, with the LuGre damper of damper.py, evaluated with numpy.
Two integrators of them:
- `rk3_reference`: the same scheme as the kernel (Kutta RK3, fixed step, the same substep
  rule), so the kernel must agree to round-off: this catches a sign or index error in the
  hand-written sparse kernel.
- `radau_reference`: scipy's solve_ivp with an implicit, error-controlled method at tight
  tolerances: this checks the scheme itself.
Slow by design: they are the yardstick, not the product.
"""

from __future__ import annotations

import math

import numpy as np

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
        self.qdd_from_q = -m_inv @ self.model.K
        self.qdd_from_road = m_inv @ self.model.B_road
        self.qdd_from_force = -m_inv @ self.model.T.T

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
        qdd = q @ self.qdd_from_q.T + zr @ self.qdd_from_road.T + f @ self.qdd_from_force.T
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
    """solve_ivp over the road at the car's speed (params.speed_kmh), absolute tolerance ATOL;
    returns the scipy result with y = (q, qd, z) stacked."""
    from scipy.integrate import solve_ivp  # lazy: scipy.integrate costs 0.4 s to import; only this yardstick needs it

    car = MatrixCar(params, damper)
    speed = params.speed_kmh / 3.6
    v = _voltage(params, damper, voltage_v)

    def rhs(t, y):
        return car.rate(y, road.corner_heights(t, speed, params.wheelbase_m), v)[0]

    y0 = np.zeros(2 * N_DOF + N_CORNERS)
    # max_step keeps the solver from stepping over the bump's start before it has seen it.
    return solve_ivp(rhs, (0.0, duration_s), y0, method=method, rtol=rtol, atol=ATOL, t_eval=t_eval, max_step=0.01)
