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
from mr_hil.jit import F1, F2, F3, LANES, Float, Int, kernel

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
def at(o, row, st, lane):
    """Index of element `row` of a lane in a flat array: o + row st + lane, unsigned (as
    mr_hil.plant.kernel.at, which a controller module may not import: numba's negative-index
    fix-up of a signed index keeps LLVM from vectorizing across lanes)."""
    return np.uint64(o + row * st + lane)


@kernel(inline="always")
def observe_z_lane(C, co, st, lane, z, sd, dt):
    """The ECU's LuGre state after dt with the stroke rate sd held: the exact solution of
    zd = sd - a0 |sd| z (stable at any a0 |sd| dt). C: a lane's calibration (see "Lanes")."""
    a0 = C[at(co, A0, st, lane)]
    z_ss = (1.0 if sd > 0 else (-1.0 if sd < 0 else 0.0)) / a0
    return z_ss + (z - z_ss) * math.exp(-a0 * abs(sd) * dt)


@kernel(inline="always")
def observe_z(C: F1, z: Float, sd: Float, dt: Float) -> Float:
    """observe_z_lane for one calibration vector C."""
    return observe_z_lane(C, 0, 1, 0, z, sd, dt)


@kernel(inline="always")
def inverse_voltage_lane(C, co, st, lane, force, sd, z):
    """Voltage for a demanded damper force (inverse LuGre): v = (f* - sa z - s1 zd - s2 sd) /
    (s0 z + sb sd), clamped to [0, V_max]; 0 where f* sd <= 0 (the damper cannot give it)."""
    vmax = C[at(co, V_MAX, st, lane)]
    if not force * sd > 0:
        return 0.0
    zdot = sd - C[at(co, A0, st, lane)] * abs(sd) * z
    num = force - C[at(co, SIGMA_A, st, lane)] * z - C[at(co, SIGMA_1, st, lane)] * zdot - C[at(co, SIGMA_2, st, lane)] * sd
    den = C[at(co, SIGMA_0, st, lane)] * z + C[at(co, SIGMA_B, st, lane)] * sd
    if not abs(den) > 1e-9:
        return 0.0
    v = num / den
    if v != v:
        return 0.0
    return min(max(v, 0.0), vmax)


@kernel(inline="always")
def inverse_voltage(C: F1, force: Float, sd: Float, z: Float) -> Float:
    """inverse_voltage_lane for one calibration vector C."""
    return inverse_voltage_lane(C, 0, 1, 0, force, sd, z)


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
def _corner(law, C, co, state, so, st, lane, i, disp, vel, acc, sd, dt, table):
    """One corner's voltage (before the clamp), updating the law's state for that corner."""
    if law == PASSIVE_MR:
        return C[at(co, PASSIVE_V, st, lane)]
    if law == PID:
        e, de = -disp, -vel
        u_pd = C[at(co, PID_P, st, lane)] * e + C[at(co, PID_D, st, lane)] * de
        gain_i = C[at(co, PID_I, st, lane)]
        one_sided = C[at(co, PID_ONE_SIDED, st, lane)]
        if gain_i != 0.0:
            # Conditional integration (anti-windup): integrate only while the output is not
            # saturated, or when the error would drive it back out of saturation.
            u_now = u_pd + gain_i * state[at(so, ST_INTEGRAL + i, st, lane)]
            sign_e = 1.0 if e > 0 else (-1.0 if e < 0 else 0.0)
            sign_u = 1.0 if u_now > 0 else (-1.0 if u_now < 0 else 0.0)
            if _signed(u_now, one_sided) < C[at(co, V_MAX, st, lane)] or sign_e != sign_u:
                state[at(so, ST_INTEGRAL + i, st, lane)] += e * dt
        return _signed(u_pd + gain_i * state[at(so, ST_INTEGRAL + i, st, lane)], one_sided)
    if law == FUZZY:
        u = C[at(co, FZ_KF, st, lane)] * fuzzy_surface(table, -disp * C[at(co, FZ_KE, st, lane)],
                                                       -vel * C[at(co, FZ_KDE, st, lane)])
        return _signed(u, C[at(co, FZ_ONE_SIDED, st, lane)])
    if law == SKYHOOK_ONOFF:
        return C[at(co, V_MAX, st, lane)] if vel * sd > 0 else 0.0
    if law == SH_ADD:
        # Savaresi & Spelta 2007: high damping when (acc^2 <= alpha^2 vel^2 and vel sd > 0)
        # or (acc^2 > alpha^2 vel^2 and acc sd > 0).
        alpha = C[at(co, SH_ADD_ALPHA, st, lane)]
        if acc * acc <= (alpha * vel) * (alpha * vel):
            return C[at(co, V_MAX, st, lane)] if vel * sd > 0 else 0.0
        return C[at(co, V_MAX, st, lane)] if acc * sd > 0 else 0.0
    # Force-demand laws, through the ECU's damper model.
    z = observe_z_lane(C, co, st, lane, state[at(so, ST_Z + i, st, lane)], sd, dt)
    state[at(so, ST_Z + i, st, lane)] = z
    if law == SKYHOOK:
        demand = C[at(co, C_SKY, st, lane)] * vel
    else:  # GROUNDHOOK: the wheel's velocity is body velocity - stroke rate
        demand = -C[at(co, C_GROUND, st, lane)] * (vel - sd)
    return inverse_voltage_lane(C, co, st, lane, demand, sd, z)


@kernel(inline="always")
def corner_voltage(law, C, co, state, so, st, lane, i, disp, vel, acc, sd, dt, table):
    """A lane's voltage at corner i for one controller period dt: the law where the inputs it uses
    are finite, clamped to [0, V_max]; the fail-safe voltage otherwise (state left untouched)."""
    uses = USES[law]
    if ((uses & 1 and not math.isfinite(disp)) or (uses >> 1 & 1 and not math.isfinite(vel))
            or (uses >> 2 & 1 and not math.isfinite(acc)) or (uses >> 3 & 1 and not math.isfinite(sd))):
        return C[at(co, FAILSAFE_V, st, lane)]
    v = _corner(law, C, co, state, so, st, lane, i, disp, vel, acc, sd, dt, table)
    return min(max(v, 0.0), C[at(co, V_MAX, st, lane)]) if math.isfinite(v) else C[at(co, FAILSAFE_V, st, lane)]


@kernel
def update(law: Int, C: F1, state: F1, inputs: F2, dt: Float, table: F2, out: F1) -> None:
    """Voltages of the four corners (out) for one controller period dt; inputs (4, 4)."""
    for i in range(N_CORNERS):
        out[i] = corner_voltage(law, C, 0, state, 0, 1, 0, i, inputs[BODY_DISP, i], inputs[BODY_VEL, i],
                                inputs[BODY_ACCEL, i], inputs[DEFLECTION_RATE, i], dt, table)


@kernel(inline="always")
def _lanes(law, w, lane0, nl, dt, table):
    """corner_voltage over lanes lane0..nl-1 of a block, law fixed (a constant where inlined)."""
    st = LANES
    for i in range(N_CORNERS):
        for lane in range(lane0, nl):
            w[at(R_OUT * st, i, st, lane)] = corner_voltage(
                law, w, R_C * st, w, R_STATE * st, st, lane, i, w[at(R_IN * st, BODY_DISP * N_CORNERS + i, st, lane)],
                w[at(R_IN * st, BODY_VEL * N_CORNERS + i, st, lane)], w[at(R_IN * st, BODY_ACCEL * N_CORNERS + i, st, lane)],
                w[at(R_IN * st, DEFLECTION_RATE * N_CORNERS + i, st, lane)], dt, table)


# A block of lanes (the offline loop's): one flat array, element `row` of lane l of region R at
# (R + row) lanes + l: calibrations, law states, inputs (input j, corner i: row j N_CORNERS + i),
# the voltages out.
R_C = 0
R_STATE = R_C + N_C
R_IN = R_STATE + N_STATE
R_OUT = R_IN + 4 * N_CORNERS
N_ROWS = R_OUT + N_CORNERS


@kernel
def update_lanes(law: Int, w: F1, lane0: Int, nl: Int, dt: Float, table: F2) -> None:
    """update() for lanes lane0..nl-1 of a block (w: N_ROWS x jit.LANES), one law for them all, as vector loops where the law's arithmetic allows (the branches on the law are
    taken once, outside the loops)."""
    if law == PASSIVE_MR:
        _lanes(PASSIVE_MR, w, lane0, nl, dt, table)
    elif law == PID:
        _lanes(PID, w, lane0, nl, dt, table)
    elif law == FUZZY:
        _lanes(FUZZY, w, lane0, nl, dt, table)
    elif law == SKYHOOK:
        _lanes(SKYHOOK, w, lane0, nl, dt, table)
    elif law == SKYHOOK_ONOFF:
        _lanes(SKYHOOK_ONOFF, w, lane0, nl, dt, table)
    elif law == GROUNDHOOK:
        _lanes(GROUNDHOOK, w, lane0, nl, dt, table)
    else:
        _lanes(SH_ADD, w, lane0, nl, dt, table)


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
