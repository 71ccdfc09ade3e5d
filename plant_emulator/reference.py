"""A tight-tolerance scipy reference for the fixed-step integrator (tests and benchmarks).

Same equations (CarIntegrator.derivatives), integrated by scipy.integrate.solve_ivp with an
implicit, error-controlled method. Slow by design: it is the yardstick, not the product.
"""

from __future__ import annotations

import numpy as np
from scipy.integrate import solve_ivp

from .integrator import CarIntegrator
from .model import N_CORNERS, N_DOF, FullCarModel
from .params import CarParameters
from .roads import Road


def reference_run(
    params: CarParameters,
    road: Road,
    *,
    damper: str = "passive",
    voltage_v: float = 0.0,
    duration_s: float = 5.0,
    speed_kmh: float | None = None,
    method: str = "Radau",
    rtol: float = 1e-9,
    atol: float = 1e-12,
    t_eval=None,
):
    """solve_ivp over the road; returns the scipy result with y = (q, qd, z) stacked."""
    speed = (params.speed_kmh if speed_kmh is None else speed_kmh) / 3.6
    integ = CarIntegrator(FullCarModel.from_params(params), damper, batch=1)
    v = np.clip(np.full((1, N_CORNERS), voltage_v, dtype=float), 0.0, params.lugre.voltage_max_v)
    wheelbase = params.wheelbase_m

    def rhs(t, y):
        q, qd, z = y[:N_DOF][None], y[N_DOF : 2 * N_DOF][None], y[2 * N_DOF :][None]
        zr = road.corner_heights(t, speed, wheelbase)[None]
        dq, dqd, dz, _ = integ.derivatives(q, qd, z, zr, v)
        return np.concatenate([dq[0], dqd[0], dz[0]])

    y0 = np.zeros(2 * N_DOF + N_CORNERS)
    # max_step keeps the solver from stepping over the bump's start before it has seen it.
    return solve_ivp(rhs, (0.0, duration_s), y0, method=method, rtol=rtol, atol=atol, t_eval=t_eval, max_step=0.01)
