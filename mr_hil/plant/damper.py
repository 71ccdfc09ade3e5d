"""The MR damper's LuGre model (paper eqs. 12-13) in readable numpy form, for the references
(mr_hil.plant.reference) and tests; the plant itself runs mr_hil.plant.kernel.

All functions are vectorized over corners and scenarios. Sign convention: the relative
velocity xdot is the suspension deflection rate (positive in extension) and the returned
force resists it; the car applies -f to the body and +f to the wheel.
"""

from __future__ import annotations

import numpy as np

from .params import LuGre


def lugre_zdot(xdot, z, a0: float):
    """Internal state rate, eq. (13): zdot = xdot - a0 |xdot| z."""
    return xdot - a0 * np.abs(xdot) * z


def lugre_force(xdot, z, voltage_v, lugre: LuGre):
    """Damper force, eq. (12), for an already clamped voltage."""
    zdot = lugre_zdot(xdot, z, lugre.a0)
    return (
        (lugre.sigma_a + lugre.sigma_0 * voltage_v) * z
        + lugre.sigma_1 * zdot
        + (lugre.sigma_2 + lugre.sigma_b * voltage_v) * xdot
    )


def lugre_steady_force(xdot, voltage_v, lugre: LuGre):
    """Force at steady sliding (z = sign(xdot)/a0): yield force plus viscous slope."""
    return lugre.yield_force_n(voltage_v) * np.sign(xdot) + lugre.viscous_n_s_per_m(voltage_v) * xdot
