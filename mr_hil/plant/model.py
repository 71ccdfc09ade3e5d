"""The 7-DOF full car, derived from the paper's energies (eqs. 2-4).

Coordinates q = (x1..x4 wheel heights, x5 heave, x6 pitch, x7 roll), from static equilibrium,
up positive. The body point above corner i is z_b,i = x5 + p_i x6 + r_i x7 with pitch levers
p = (a, a, -b, -b) and roll levers r = (-c, d, -c, d) (docs/design.md §2). Suspension deflection
s = T q with T = [-I4 | 1, p, r], so the energies are

    E_k = 1/2 qdot' M qdot,   E_p = 1/2 s' Ks s + 1/2 (xw - zr)' Kt (xw - zr),
    E_D = 1/2 sdot' Cs sdot,

and Lagrange's equations give M qddot + C qdot + K q = B zr with K = T' Ks T + Kt (wheels),
C = T' Cs T and B the tyre input: the paper's linear tyre. The unilateral tyre (the default) is
this while every wheel touches the road; a wheel in the air gets -N_i (its static load) in place
of its tyre term kt_i (zr_i - x_i) (kernel.tyre_force). This avoids the printed eq. (7), which has typos (it uses
displacements for damping terms and a·x6 for b·x6 at corner 4). A damper force f_i (positive
resisting extension) enters as the generalized force -T' f: -f on the body, +f on the wheel.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .params import CarParameters

N_DOF = 7
N_CORNERS = 4
HEAVE, PITCH, ROLL = 4, 5, 6


@dataclass(frozen=True)
class FullCarModel:
    """Mass, stiffness, damping and input matrices of the linear part of the car."""

    params: CarParameters
    T: np.ndarray  # (4, 7) deflection map s = T q
    body_map: np.ndarray  # (4, 7) body point heights z_b = body_map q
    M: np.ndarray
    K: np.ndarray
    C_passive: np.ndarray
    B_road: np.ndarray  # (7, 4) generalized force per metre of road input

    @classmethod
    def from_params(cls, p: CarParameters) -> "FullCarModel":
        body_map = np.zeros((N_CORNERS, N_DOF))
        body_map[:, HEAVE] = 1.0
        body_map[:, PITCH] = p.pitch_lever_m
        body_map[:, ROLL] = p.roll_lever_m
        T = body_map.copy()
        T[:, :N_CORNERS] = -np.eye(N_CORNERS)
        M = np.diag(np.concatenate([p.wheel_mass_kg, [p.body_mass_kg, p.pitch_inertia_kg_m2, p.roll_inertia_kg_m2]]))
        Kt = np.zeros((N_DOF, N_DOF))
        Kt[:N_CORNERS, :N_CORNERS] = np.diag(p.tyre_stiffness_n_per_m)
        K = T.T @ np.diag(p.spring_stiffness_n_per_m) @ T + Kt
        C = T.T @ np.diag(p.passive_damping_n_s_per_m) @ T
        B = np.zeros((N_DOF, N_CORNERS))
        B[:N_CORNERS, :] = np.diag(p.tyre_stiffness_n_per_m)
        return cls(p, T, body_map, M, K, C, B)

    def undamped_frequencies_hz(self) -> np.ndarray:
        """Undamped natural frequencies, ascending (generalized eigenproblem K v = w^2 M v)."""
        m_isqrt = np.diag(1.0 / np.sqrt(np.diag(self.M)))
        w2 = np.linalg.eigvalsh(m_isqrt @ self.K @ m_isqrt)
        return np.sqrt(w2) / (2 * np.pi)

    def stored_energy_j(self, q, qd, zr) -> np.ndarray:
        """Kinetic + spring + tyre energy (per scenario), from the equilibrium, for the energy checks.

        With u = x - zr the wheel's height over its static place, the tyre's energy is 1/2 kt u²
        while it touches (kt u <= N, the static load); a unilateral tyre in the air (kt u > N) holds
        N u - N²/(2 kt): the work of its weight, which the deviation coordinates leave to the tyre
        term (continuous with its slope at lift-off).
        """
        q, qd, zr = np.atleast_2d(q), np.atleast_2d(qd), np.atleast_2d(zr)
        kinetic = 0.5 * np.einsum("bi,ij,bj->b", qd, self.M, qd)
        s = q @ self.T.T
        spring = 0.5 * np.sum(self.params.spring_stiffness_n_per_m * s**2, axis=1)
        kt, u = self.params.tyre_stiffness_n_per_m, q[:, :N_CORNERS] - zr
        tyre = 0.5 * kt * u**2
        if self.params.unilateral_tyre:
            static = self.params.static_tyre_load_n()
            tyre = np.where(kt * u > static, static * u - static**2 / (2 * kt), tyre)
        return kinetic + spring + np.sum(tyre, axis=1)
