"""The control laws, compiled: one source for the ECU's update and for the offline closed loop.

Per corner, a law reads four measured signals (INPUTS) and its own state, and returns one voltage
in [0, V_max]. A corner whose used inputs are not finite gets the fail-safe voltage and its state
is left untouched, so NaN never reaches a damper; a non-finite result (an overflow) does too.
Plain Python compiled by numba (jit.kernel); with NUMBA_DISABLE_JIT=1 it runs as Python.

Law ids are the DBC's ControllerStatus.Law values. Calibration vector C and state vector layouts
are below (mr_hil.controller.laws builds them from the calibration file).
"""

from __future__ import annotations

import math

import numpy as np

from mr_hil.dbc import LAW_INPUTS
from mr_hil.jit import F1, F2, F3, Float, Int, kernel

N_CORNERS = 4
# Law inputs, rows of the (4, 4) input block: [input, corner], in dbc.LAW_INPUTS order (the plant
# kernel's sensor rows and the BodySensor signals share it; tests/dbc/test_dbc.py checks).
BODY_DISP, BODY_VEL, BODY_ACCEL, DEFLECTION_RATE = 0, 1, 2, 3
INPUTS = LAW_INPUTS

PASSIVE_MR, PID, FUZZY, SKYHOOK, SKYHOOK_ONOFF, GROUNDHOOK, SH_ADD = 0, 1, 2, 3, 4, 5, 6
# Inputs each law reads (bit j = INPUTS[j]); only these are checked for finiteness.
USES = np.array([0b0000, 0b0011, 0b0011, 0b1010, 0b1010, 0b1010, 0b1110], dtype=np.int64)

# Calibration vector C.
V_MAX, FAILSAFE_V, PASSIVE_V = 0, 1, 2
PID_P, PID_I, PID_D, PID_ONE_SIDED = 3, 4, 5, 6
FZ_KE, FZ_KDE, FZ_KF, FZ_ONE_SIDED = 7, 8, 9, 10
C_SKY, C_GROUND, SH_ADD_ALPHA = 11, 12, 13
SIGMA_A, SIGMA_0, SIGMA_1, SIGMA_2, SIGMA_B, A0 = 14, 15, 16, 17, 18, 19  # the ECU's damper model
N_C = 20

# State vector: PID integral per corner, then the damper observer's LuGre z per corner.
ST_INTEGRAL, ST_Z = 0, 4
N_STATE = 8


@kernel(inline="always")
def fuzzy_surface(table, e, de):
    """The compiled Mamdani controller: u in [-1, 1] by bilinear interpolation of its table.

    table[i, j] is the output at E = -1 + 2 i / (n_e - 1), DE = -1 + 2 j / (n_de - 1); inputs are
    saturated to [-1, 1]. NaN in, NaN out.
    """
    if e != e or de != de:
        return math.nan
    ne, nd = table.shape[0], table.shape[1]
    fe = (min(max(e, -1.0), 1.0) + 1.0) * (0.5 * (ne - 1))
    fd = (min(max(de, -1.0), 1.0) + 1.0) * (0.5 * (nd - 1))
    i = min(int(fe), ne - 2)
    j = min(int(fd), nd - 2)
    a = fe - i
    b = fd - j
    top = table[i, j] + a * (table[i + 1, j] - table[i, j])
    bottom = table[i, j + 1] + a * (table[i + 1, j + 1] - table[i, j + 1])
    return top + b * (bottom - top)


@kernel(inline="always")
def observe_z(C: F1, z: Float, sd: Float, dt: Float) -> Float:
    """The ECU's LuGre state after dt with the stroke rate sd held: the exact solution of
    zd = sd - a0 |sd| z (stable at any a0 |sd| dt)."""
    a0 = C[A0]
    z_ss = (1.0 if sd > 0 else (-1.0 if sd < 0 else 0.0)) / a0
    return z_ss + (z - z_ss) * math.exp(-a0 * abs(sd) * dt)


@kernel(inline="always")
def inverse_voltage(C: F1, force: Float, sd: Float, z: Float) -> Float:
    """Voltage for a demanded damper force (inverse LuGre): v = (f* - sa z - s1 zd - s2 sd) /
    (s0 z + sb sd), clamped to [0, V_max]; 0 where f* sd <= 0 (the damper cannot give it)."""
    vmax = C[V_MAX]
    if not force * sd > 0:
        return 0.0
    zdot = sd - C[A0] * abs(sd) * z
    num = force - C[SIGMA_A] * z - C[SIGMA_1] * zdot - C[SIGMA_2] * sd
    den = C[SIGMA_0] * z + C[SIGMA_B] * sd
    if not abs(den) > 1e-9:
        return 0.0
    v = num / den
    if v != v:
        return 0.0
    return min(max(v, 0.0), vmax)


@kernel(inline="always")
def forward_force(C: F1, v: Float, sd: Float, z: Float) -> Float:
    """The ECU model's LuGre force (eq. 12) for voltage v: the inverse map's own check."""
    zdot = sd - C[A0] * abs(sd) * z
    return (C[SIGMA_A] + C[SIGMA_0] * v) * z + C[SIGMA_1] * zdot + (C[SIGMA_2] + C[SIGMA_B] * v) * sd


@kernel(inline="always")
def _signed(u, one_sided):
    """Signed command -> voltage before the clamp: |u| (default) or u (the one-sided map)."""
    return u if one_sided != 0.0 else abs(u)


@kernel(inline="always")
def _corner(law, C, state, i, disp, vel, acc, sd, dt, table):
    """One corner's voltage (before the clamp), updating the law's state for that corner."""
    if law == PASSIVE_MR:
        return C[PASSIVE_V]
    if law == PID:
        e, de = -disp, -vel
        u_pd = C[PID_P] * e + C[PID_D] * de
        if C[PID_I] != 0.0:
            # Conditional integration (anti-windup): integrate only while the output is not
            # saturated, or when the error would drive it back out of saturation.
            u_now = u_pd + C[PID_I] * state[ST_INTEGRAL + i]
            sign_e = 1.0 if e > 0 else (-1.0 if e < 0 else 0.0)
            sign_u = 1.0 if u_now > 0 else (-1.0 if u_now < 0 else 0.0)
            if _signed(u_now, C[PID_ONE_SIDED]) < C[V_MAX] or sign_e != sign_u:
                state[ST_INTEGRAL + i] += e * dt
        return _signed(u_pd + C[PID_I] * state[ST_INTEGRAL + i], C[PID_ONE_SIDED])
    if law == FUZZY:
        u = C[FZ_KF] * fuzzy_surface(table, -disp * C[FZ_KE], -vel * C[FZ_KDE])
        return _signed(u, C[FZ_ONE_SIDED])
    if law == SKYHOOK_ONOFF:
        return C[V_MAX] if vel * sd > 0 else 0.0
    if law == SH_ADD:
        # Savaresi & Spelta 2007: high damping when (acc^2 <= alpha^2 vel^2 and vel sd > 0)
        # or (acc^2 > alpha^2 vel^2 and acc sd > 0).
        alpha = C[SH_ADD_ALPHA]
        if acc * acc <= (alpha * vel) * (alpha * vel):
            return C[V_MAX] if vel * sd > 0 else 0.0
        return C[V_MAX] if acc * sd > 0 else 0.0
    # Force-demand laws, through the ECU's damper model.
    z = observe_z(C, state[ST_Z + i], sd, dt)
    state[ST_Z + i] = z
    if law == SKYHOOK:
        demand = C[C_SKY] * vel
    else:  # GROUNDHOOK: the wheel's velocity is body velocity - stroke rate
        demand = -C[C_GROUND] * (vel - sd)
    return inverse_voltage(C, demand, sd, z)


@kernel
def update(law: Int, C: F1, state: F1, inputs: F2, dt: Float, table: F2, out: F1) -> None:
    """Voltages of the four corners (out) for one controller period dt; inputs (4, 4)."""
    uses = USES[law]
    for i in range(N_CORNERS):
        ok = True
        for j in range(4):
            if (uses >> j) & 1 and not math.isfinite(inputs[j, i]):
                ok = False
        if not ok:
            out[i] = C[FAILSAFE_V]
            continue
        v = _corner(law, C, state, i, inputs[BODY_DISP, i], inputs[BODY_VEL, i], inputs[BODY_ACCEL, i],
                    inputs[DEFLECTION_RATE, i], dt, table)
        out[i] = min(max(v, 0.0), C[V_MAX]) if math.isfinite(v) else C[FAILSAFE_V]


@kernel
def update_batch(law: Int, C: F2, state: F2, inputs: F3, dt: Float, table: F2, out: F2) -> None:
    """update() for every scenario of a batch: C (B, N_C), state (B, N_STATE), inputs (B, 4, 4)."""
    for b in range(C.shape[0]):
        update(law, C[b], state[b], inputs[b], dt, table, out[b])


@kernel
def fuzzy_surface_many(table: F2, e: F1, de: F1, out: F1) -> None:
    """fuzzy_surface over 1-D arrays (tests, tools)."""
    for k in range(e.shape[0]):
        out[k] = fuzzy_surface(table, e[k], de[k])
