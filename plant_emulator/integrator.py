"""Fixed-step integration of the full car with passive or MR dampers, batched.

Explicit Runge-Kutta on the 18 states Y = (q, qdot, z) of each scenario, vectorized over a
batch. The LuGre z-equation has the rate a0·|sdot| (about 1300 1/s at 0.9 m/s): where
a0·|sdot|·h would leave the method's accurate region the step is split into equal substeps,
so it stays stable at any stroke speed, while a 1 ms step needs no split on the paper's bumps.
Time is an input: the caller passes the road heights at the start, middle and end of a step.

The stepping uses a fast but equivalent form of the equations: the right-hand side is linear
in Y except for the LuGre products |sdot|·z and v·(sigma_0 z + sigma_b sdot), so a stage is
one product Y·L, the road term, and those two products mapped by constant matrices: a few
numpy calls whatever the batch size. derivatives() is the readable form; a test checks that
both agree.
"""

from __future__ import annotations

import math

import numpy as np

from .damper import clamp_voltage, lugre_force, lugre_zdot
from .model import N_CORNERS, N_DOF, FullCarModel

DAMPERS = ("passive", "mr")
N_STATES = 2 * N_DOF + N_CORNERS
# Largest a0·|sdot|·h per substep; Kutta's RK3 is stable to 2.51 on the negative real axis.
MAX_LUGRE_RATE_STEP = 1.0


class CarIntegrator:
    """State of a batch of cars and the fixed step that advances it."""

    def __init__(self, model: FullCarModel, damper: str = "passive", batch: int = 1):
        if damper not in DAMPERS:
            raise ValueError(f"unknown damper {damper!r}; allowed: {', '.join(DAMPERS)}")
        self.model = model
        self.damper = damper
        self.batch = batch
        self._lugre = model.params.lugre
        self._c_passive = model.params.passive_damping_n_s_per_m
        self._assemble()
        self.y = np.zeros((batch, N_STATES))  # (q, qd, z) per scenario, from equilibrium
        self.substeps_taken = 0
        self.voltage_v = None
        self.set_voltage(0.0)

    # -- the equations, readable form -----------------------------------------------------
    def damper_force(self, sd, z, voltage_v):
        """Damper force and LuGre z-rate for deflection rate sd (voltage already clamped)."""
        if self.damper == "passive":
            return self._c_passive * sd, np.zeros_like(z)
        return lugre_force(sd, z, voltage_v, self._lugre), lugre_zdot(sd, z, self._lugre.a0)

    def derivatives(self, q, qd, z, zr, voltage_v):
        """(qdot, qddot, zdot, damper force) for q, qd (B, 7), z and zr (B, 4).

        M qdd = -K q + B zr - T' f  (f resists extension: -f on the body, +f on the wheel).
        """
        sd = qd @ self.model.T.T
        f, zd = self.damper_force(sd, z, voltage_v)
        qdd = q @ self._qdd_from_q.T + zr @ self._qdd_from_road.T + f @ self._qdd_from_force.T
        return qd, qdd, zd, f

    # -- the equations, fast form ---------------------------------------------------------
    def _assemble(self) -> None:
        model = self.model
        m_inv = np.diag(1.0 / np.diag(model.M))
        T = model.T
        self._qdd_from_q = -m_inv @ model.K
        self._qdd_from_road = m_inv @ model.B_road
        self._qdd_from_force = -m_inv @ T.T  # (7, 4)
        v_ = slice(N_DOF, 2 * N_DOF)
        z_ = slice(2 * N_DOF, N_STATES)
        lin = np.zeros((N_STATES, N_STATES))  # column form: dY = lin @ Y (+ road, + w terms)
        lin[:N_DOF, v_] = np.eye(N_DOF)
        lin[v_, :N_DOF] = self._qdd_from_q
        self._Nw_T = np.zeros((N_CORNERS, N_STATES))
        if self.damper == "passive":
            lin[v_, v_] = self._qdd_from_force @ np.diag(self._c_passive) @ T
        else:
            lg = self._lugre
            lin[z_, v_] = T  # zdot = sd - a0·w
            lin[v_, z_] = self._qdd_from_force * lg.sigma_a
            lin[v_, v_] = self._qdd_from_force @ ((lg.sigma_1 + lg.sigma_2) * T)
            self._Nw_T[:, z_] = -lg.a0 * np.eye(N_CORNERS)
            self._Nw_T[:, v_] = (self._qdd_from_force * (-lg.sigma_1 * lg.a0)).T
        # Extra output columns give sd from the same product.
        sd_cols = np.zeros((N_STATES, N_CORNERS))
        sd_cols[v_, :] = T.T
        self._L0_T = np.ascontiguousarray(np.hstack([lin.T, sd_cols]))
        self._road_T = np.zeros((N_CORNERS, N_STATES))
        self._road_T[:, v_] = self._qdd_from_road.T
        self._force_T = np.zeros((N_CORNERS, N_STATES))  # damper force -> dY
        self._force_T[:, v_] = self._qdd_from_force.T

    def set_voltage(self, voltage_v) -> None:
        """Hold a damper voltage (scalar, (4,) or (B, 4)) until the next call: zero-order hold.

        The damper driver clamps it to [0, V_max].
        """
        v = np.broadcast_to(np.asarray(voltage_v, dtype=float), (self.batch, N_CORNERS))
        v = clamp_voltage(v, self._lugre) if self.damper == "mr" else v.copy()
        self.voltage_v = v
        if self.damper == "mr":
            self._s0v = self._lugre.sigma_0 * v
            self._sbv = self._lugre.sigma_b * v

    def _rate(self, y, zr):
        """dY/dt and |sd| for states Y of shape (B, 18)."""
        out = y @ self._L0_T
        dy = out[:, :N_STATES] + zr @ self._road_T
        sd = out[:, N_STATES:]
        abs_sd = np.abs(sd)
        if self.damper == "mr":
            z = y[:, 2 * N_DOF :]
            # LuGre terms that are not linear in Y: -sigma_1 a0 |sd| z (and -a0 |sd| z in zdot)
            # and the voltage terms (sigma_0 z + sigma_b sd) v.
            dy += (abs_sd * z) @ self._Nw_T + (self._s0v * z + self._sbv * sd) @ self._force_T
        return dy, abs_sd

    def sensors(self, zr) -> dict:
        """What the plant's sensors measure now (SPEC 4), per corner, each of shape (B, 4)."""
        dy, _ = self._rate(self.y, zr)
        bm = self.model.body_map.T
        return {
            "body_disp_m": self.q @ bm,
            "body_vel_m_s": self.qd @ bm,
            "body_accel_m_s2": dy[:, N_DOF : 2 * N_DOF] @ bm,
            "deflection_m": self.q @ self.model.T.T,
            "deflection_rate_m_s": self.qd @ self.model.T.T,
        }

    # -- stepping ---------------------------------------------------------------------------
    def step(self, dt_s: float, zr0, zr_half, zr1) -> None:
        """Advance by dt_s given the road heights (B, 4) at t, t + dt/2 and t + dt."""
        k1, abs_sd = self._rate(self.y, zr0)
        n = 1
        if self.damper == "mr":
            n = max(1, math.ceil(self._lugre.a0 * float(abs_sd.max()) * dt_s / MAX_LUGRE_RATE_STEP))
        self.substeps_taken += n
        if n == 1:
            self.y = self._rk3(self.y, k1, dt_s, zr_half, zr1)
            return
        h = dt_s / n
        zr0, zr_half, zr1 = (np.asarray(a, dtype=float) for a in (zr0, zr_half, zr1))

        def road(tau):  # quadratic through the three given heights, tau in [0, 1]
            return zr0 * (1 - tau) * (1 - 2 * tau) + zr_half * 4 * tau * (1 - tau) + zr1 * tau * (2 * tau - 1)

        y = self.y
        for k in range(n):
            if k:
                k1 = self._rate(y, road(k / n))[0]
            y = self._rk3(y, k1, h, road((k + 0.5) / n), road((k + 1) / n))
        self.y = y

    def _rk3(self, y, k1, h, zr_half, zr1):
        """Kutta's third-order method, stages at t, t + h/2, t + h."""
        k2 = self._rate(y + (0.5 * h) * k1, zr_half)[0]
        k3 = self._rate(y + h * (2.0 * k2 - k1), zr1)[0]
        return y + (h / 6.0) * (k1 + 4.0 * k2 + k3)

    # State views of shape (B, 7), (B, 7), (B, 4).
    @property
    def q(self):
        return self.y[:, :N_DOF]

    @property
    def qd(self):
        return self.y[:, N_DOF : 2 * N_DOF]

    @property
    def z(self):
        return self.y[:, 2 * N_DOF :]
