"""The plant's compiled kernel: road heights, the 7-DOF car with its dampers, Kutta's RK3 step.

The only plant step in the project: offline runs, batches, the tuning, and the HIL plant in real
time and in lockstep all call `advance` (or `closed_loop` in mr_hil.offline, which calls `step`).
Plain Python compiled by numba (jit.kernel); with NUMBA_DISABLE_JIT=1 it runs as Python.

The equations are those of model.FullCarModel (derived from the paper's energies, eqs. 2-4),
written out per corner instead of as matrix products, because the matrices are mostly zeros:
with the deflection s_i = z_b,i - x_i (z_b,i = x5 + p_i x6 + r_i x7) and its rate sd_i,

    suspension force  F_i = ks_i s_i + f_i        (f_i the damper force, resisting extension)
    wheel i           m_i xdd_i = F_i + T_i
    body              M x5dd = -sum F_i,  I_p x6dd = -sum p_i F_i,  I_r x7dd = -sum r_i F_i

with T_i = tyre_force(...) the tyre's force beyond its static load: kt_i (zr_i - x_i) for the
paper's linear tyre; for the unilateral tyre (the default) the contact force N_i + kt_i (zr_i - x_i)
(N_i the static load) cannot fall below zero, so T_i stops at -N_i while the wheel flies.

and the damper is viscous (f = c_i sd_i) or the LuGre MR model, eqs. (12)-(13):
f = (sa + s0 v) z + s1 zd + (s2 + sb v) sd, zd = sd - a0 |sd| z. About 120 flops per evaluation,
690 per 1 ms step. tests/plant/test_model.py checks the kernel against the matrix form.

State y (18) = (x1..x7, xd1..xd7, z1..z4). A scenario's constants live in one vector S (layout
below: car, dampers, speed, road span); roads of a batch are one (3, L) table of distance,
left and right track heights, each scenario using the span S[SPAN_START], S[SPAN_LEN].
Time is an input: step k integrates from t_k = k dt; nothing here reads a clock.
"""

from __future__ import annotations

import math

import numpy as np

from mr_hil.jit import F1, F2, F3, Float, I1, I2, Int, kernel

N_DOF, N_CORNERS = 7, 4
N_STATES = 2 * N_DOF + N_CORNERS
HEAVE, PITCH, ROLL = 4, 5, 6
# Largest a0·|sd|·h per substep; Kutta's RK3 is stable to 2.51 on the negative real axis.
MAX_LUGRE_RATE_STEP = 1.0

# Scenario vector S.
BODY_MASS, PITCH_INERTIA, ROLL_INERTIA = 0, 1, 2
WHEEL_MASS = 3  # +i for corner i (FL, FR, RL, RR)
TYRE_K = 7
SPRING_K = 11
PASSIVE_C = 15
PITCH_LEVER = 19  # p_i: + ahead of the centre of gravity
ROLL_LEVER = 23  # r_i: + right of the centre of gravity
SIGMA_A, SIGMA_0, SIGMA_1, SIGMA_2, SIGMA_B, A0, V_MAX = 27, 28, 29, 30, 31, 32, 33
MR = 34  # 1.0: MR (LuGre) dampers, 0.0: passive viscous dampers
SPEED = 35  # m/s
WHEELBASE = 36  # m
IN_PHASE = 37  # 1.0: the rear wheels see the front track at once (sine-dwell rigs)
SPAN_START, SPAN_LEN = 38, 39  # the scenario's rows of the road table
INV_MASS = 40  # +j: 1 / (mass or inertia) of dof j (a product is cheaper than a division)
STATIC_LOAD = 47  # +i: corner i's static tyre load (N), params.static_tyre_load_n
UNILATERAL = 51  # 1.0: the tyre cannot pull (it leaves the road), 0.0: the paper's linear tyre
N_S = 52

# Sensor rows (sensors()): the first four are what a control law reads.
BODY_DISP, BODY_VEL, BODY_ACCEL, DEFLECTION_RATE, DEFLECTION = 0, 1, 2, 3, 4
N_SENSORS = 5

# Columns of derived(): accelerations, damper forces, the sensor signals, dynamic tyre loads
# (tyre_force: the contact force minus the static load; -static load while the wheel flies).
D_QDD, D_FORCE, D_SENSORS, D_TYRE = 0, 7, 11, 31
N_DERIVED = 35


@kernel(inline="always")
def copy(src, dst):
    """dst[:] = src[:len(dst)] for 1-D arrays (a slice assignment would need numba's allocator)."""
    for j in range(dst.shape[0]):
        dst[j] = src[j]


@kernel(inline="always")
def _locate(xp, lo, n, x, cur, which):
    """Segment j of xp[lo:lo+n] with xp[j] <= x < xp[j+1] (np.interp's choice), from a cursor
    (O(1) for nondecreasing x). -1 before the first point, -2 at or after the last."""
    if x < xp[lo]:
        return -1
    if x >= xp[lo + n - 1]:
        return -2
    j = cur[which]
    if j < lo or j >= lo + n - 1:
        j = lo
    while j > lo and xp[j] > x:
        j -= 1
    while xp[j + 1] <= x:
        j += 1
    cur[which] = j
    return j


@kernel(inline="always")
def _lerp(xp, fp, lo, n, x, j):
    """np.interp(x, xp[lo:lo+n], fp[lo:lo+n]) in segment j from _locate (same arithmetic)."""
    if j == -1:
        return fp[lo]
    if j == -2:
        return fp[lo + n - 1]
    if xp[j] == x:
        return fp[j]
    slope = (fp[j + 1] - fp[j]) / (xp[j + 1] - xp[j])
    return slope * (x - xp[j]) + fp[j]


@kernel(inline="always")
def road_heights(S, roads, t, cur, zr):
    """Road height under each corner at time t into zr (4,); cur (2,) holds the search cursors
    (front and rear axle). Flat before the road's first point, held after its last."""
    lo, n = int(S[SPAN_START]), int(S[SPAN_LEN])
    x, left, right = roads[0], roads[1], roads[2]
    front = S[SPEED] * t
    j = _locate(x, lo, n, front, cur, 0)
    zr[0] = _lerp(x, left, lo, n, front, j)
    zr[1] = _lerp(x, right, lo, n, front, j)
    rear = front if S[IN_PHASE] != 0.0 else front - S[WHEELBASE]
    j = _locate(x, lo, n, rear, cur, 1)
    zr[2] = _lerp(x, left, lo, n, rear, j)
    zr[3] = _lerp(x, right, lo, n, rear, j)


@kernel(inline="always")
def tyre_force(kt, static, unilateral, x, zr):
    """The tyre's force on its wheel beyond the static load (N, up +): kt (zr - x).

    The one tyre law of the project (the kernels, the references, the metrics' tyre loads). With
    `unilateral` (non-zero) the contact force static + kt (zr - x) is never below zero: the wheel
    leaves the road and only its weight and the suspension act on it, so the force beyond static
    stops at -static. While the wheel is on the road both laws are the same, bit for bit.
    """
    f = kt * (zr - x)
    if f < -static and unilateral != 0.0:
        return -static
    return f


@kernel(inline="always")
def rate(S, y, zr, v, dy, force):
    """dy = dY/dt for state y, road zr (4,) and held voltage v (4,); damper forces into force (4,).

    Returns max |sd| over the corners (the substep rule needs it).
    """
    mr = S[MR] != 0.0
    heave_f = 0.0
    pitch_m = 0.0
    roll_m = 0.0
    max_abs_sd = 0.0
    for i in range(N_CORNERS):
        p = S[PITCH_LEVER + i]
        r = S[ROLL_LEVER + i]
        s = y[HEAVE] + p * y[PITCH] + r * y[ROLL] - y[i]
        sd = y[N_DOF + HEAVE] + p * y[N_DOF + PITCH] + r * y[N_DOF + ROLL] - y[N_DOF + i]
        abs_sd = abs(sd)
        if abs_sd > max_abs_sd:
            max_abs_sd = abs_sd
        if mr:
            z = y[2 * N_DOF + i]
            zd = sd - S[A0] * abs_sd * z
            f = (S[SIGMA_A] + S[SIGMA_0] * v[i]) * z + S[SIGMA_1] * zd + (S[SIGMA_2] + S[SIGMA_B] * v[i]) * sd
            dy[2 * N_DOF + i] = zd
        else:
            f = S[PASSIVE_C + i] * sd
            dy[2 * N_DOF + i] = 0.0
        force[i] = f
        suspension = S[SPRING_K + i] * s + f
        dy[i] = y[N_DOF + i]
        tyre = tyre_force(S[TYRE_K + i], S[STATIC_LOAD + i], S[UNILATERAL], y[i], zr[i])
        dy[N_DOF + i] = (suspension + tyre) * S[INV_MASS + i]
        heave_f += suspension
        pitch_m += p * suspension
        roll_m += r * suspension
    for k in range(HEAVE, N_DOF):
        dy[k] = y[N_DOF + k]
    dy[N_DOF + HEAVE] = -heave_f * S[INV_MASS + HEAVE]
    dy[N_DOF + PITCH] = -pitch_m * S[INV_MASS + PITCH]
    dy[N_DOF + ROLL] = -roll_m * S[INV_MASS + ROLL]
    return max_abs_sd


@kernel(inline="always")
def _rk3(S, roads, y, v, k1, t0, h, t1, cur, w):
    """One Kutta RK3 step from t0 to t1 = t0 + h, given k1 = f(t0, y); leaves the road at t1 in w[3]."""
    k2, k3, ytmp, zr, force = w[0], w[1], w[2], w[3], w[4]
    for j in range(N_STATES):
        ytmp[j] = y[j] + (0.5 * h) * k1[j]
    road_heights(S, roads, t0 + 0.5 * h, cur, zr)
    rate(S, ytmp, zr, v, k2, force)
    for j in range(N_STATES):
        ytmp[j] = y[j] + h * (2.0 * k2[j] - k1[j])
    road_heights(S, roads, t1, cur, zr)
    rate(S, ytmp, zr, v, k3, force)
    for j in range(N_STATES):
        y[j] = y[j] + (h / 6.0) * (k1[j] + 4.0 * k2[j] + k3[j])


def work_space() -> np.ndarray:
    """Scratch rows for step(): k2, k3, a stage state, road heights, damper forces, k1."""
    return np.zeros((6, N_STATES))


@kernel
def step(S: F1, roads: F2, y: F1, v: F1, k: Int, dt: Float, cur: I1, zr0: F1, zr1: F1, w: F2) -> Int:
    """Advance y from t_k = k dt to t_k+1 with voltage v held. Returns the substeps taken.

    zr0 holds the road at t_k (the previous step's zr1); zr1 receives the road at t_k+1. Where
    the LuGre state is stiff (a0 |sd| dt beyond MAX_LUGRE_RATE_STEP) the step is split into
    equal substeps, chosen from this scenario's own stroke rate only, so a scenario in a batch
    integrates exactly as it does alone. w: work_space().
    """
    k1, zr, force = w[5], w[3], w[4]
    t0, t1 = k * dt, (k + 1) * dt
    max_abs_sd = rate(S, y, zr0, v, k1, force)
    n = 1
    if S[MR] != 0.0:
        n = max(1, int(math.ceil(S[A0] * max_abs_sd * dt / MAX_LUGRE_RATE_STEP)))
    if n == 1:
        _rk3(S, roads, y, v, k1, t0, dt, t1, cur, w)
    else:
        h = dt / n
        for j in range(n):
            if j:
                rate(S, y, zr, v, k1, force)  # zr: the road at the end of the previous substep
            _rk3(S, roads, y, v, k1, t0 + j * h, h, t1 if j == n - 1 else t0 + (j + 1) * h, cur, w)
    copy(zr, zr1)
    return n


@kernel(inline="always")
def hold_voltage(S: F1, command: F1, v: F1) -> None:
    """The damper driver saturates its input to [0, V_max] (MR dampers; passive ones ignore it)."""
    for i in range(N_CORNERS):
        c = command[i]
        if S[MR] != 0.0:
            c = min(max(c, 0.0), S[V_MAX])
        v[i] = c


@kernel(inline="always")
def _sense(S, y, dy, out):
    """Sensor rows (5, 4) from the state y and its rate dy."""
    for i in range(N_CORNERS):
        p = S[PITCH_LEVER + i]
        r = S[ROLL_LEVER + i]
        out[BODY_DISP, i] = y[HEAVE] + p * y[PITCH] + r * y[ROLL]
        out[BODY_VEL, i] = y[N_DOF + HEAVE] + p * y[N_DOF + PITCH] + r * y[N_DOF + ROLL]
        out[BODY_ACCEL, i] = dy[N_DOF + HEAVE] + p * dy[N_DOF + PITCH] + r * dy[N_DOF + ROLL]
        out[DEFLECTION, i] = out[BODY_DISP, i] - y[i]
        out[DEFLECTION_RATE, i] = out[BODY_VEL, i] - y[N_DOF + i]


@kernel
def sensors(S: F1, y: F1, zr: F1, v: F1, out: F2, w: F2) -> None:
    """What the plant's sensors measure for state y, road zr and held voltage v, into out (5, 4).

    Rows: body displacement, velocity and acceleration at the body point above each wheel,
    damper stroke rate, suspension deflection.
    """
    dy, force = w[0], w[4]
    rate(S, y, zr, v, dy, force)
    _sense(S, y, dy, out)


@kernel
def start(S: F1, roads: F2, t: Float, cur: I1, zr0: F1) -> None:
    """The road at a run's first sample t (later samples come from step())."""
    road_heights(S, roads, t, cur, zr0)


@kernel
def advance(S: F1, roads: F2, y: F1, v: F1, k0: Int, n_steps: Int, dt: Float, cur: I1, states: F2, volts: F2,
            zr_out: F2, w: F2) -> Int:
    """n_steps steps of one scenario from step k0 with v held, recording as it goes.

    states[k] is the state at t_k, volts[k] the voltage held from t_k, zr_out[k] the road at
    t_k; the caller has written states[k0] and zr_out[k0]. Returns the substeps taken.
    """
    taken = 0
    for k in range(k0, k0 + n_steps):
        copy(v, volts[k])
        taken += step(S, roads, y, v, k, dt, cur, zr_out[k], zr_out[k + 1], w)
        copy(y, states[k + 1])
    copy(v, volts[k0 + n_steps])
    return taken


@kernel
def advance_batch(S: F2, roads: F2, y: F2, v: F2, cur: I2, k0: Int, n_steps: Int, dt: Float, b0: Int, b1: Int,
                  states: F3, volts: F3, zr_out: F3, substeps: I1, w: F2) -> None:
    """advance() for scenarios b0..b1-1 of a batch (one thread's share, with its own work space w)."""
    for b in range(b0, b1):
        substeps[b] += advance(S[b], roads, y[b], v[b], k0, n_steps, dt, cur[b], states[b], volts[b], zr_out[b], w)


@kernel
def accelerations(S: F1, states: F2, volts: F2, zr: F2, out: F2, w: F2) -> None:
    """Per sample of one scenario: the accelerations (7) alone, into out (N, 7) (what tuning needs)."""
    dy, force = w[0], w[4]
    for k in range(states.shape[0]):
        rate(S, states[k], zr[k], volts[k], dy, force)
        for j in range(N_DOF):
            out[k, j] = dy[N_DOF + j]


@kernel
def derived(S: F1, states: F2, volts: F2, zr: F2, out: F2, w: F2, sens: F2) -> None:
    """Per sample of one scenario: accelerations (7), damper forces (4), the five sensor rows
    (4 each) and the dynamic tyre loads tyre_force (4), into out (N, 35).

    w: work_space(); sens: (5, 4) scratch.
    """
    dy, force = w[0], w[4]
    for k in range(states.shape[0]):
        y = states[k]
        rate(S, y, zr[k], volts[k], dy, force)
        _sense(S, y, dy, sens)
        for j in range(N_DOF):
            out[k, D_QDD + j] = dy[N_DOF + j]
        for i in range(N_CORNERS):
            out[k, D_FORCE + i] = force[i]
            out[k, D_TYRE + i] = tyre_force(S[TYRE_K + i], S[STATIC_LOAD + i], S[UNILATERAL], y[i], zr[k, i])
            for r in range(N_SENSORS):
                out[k, D_SENSORS + 4 * r + i] = sens[r, i]
