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

Lanes. The equations are written once, as per-lane functions (rate_lane, road_lane, step_lane,
sense_corner, driver_voltage) that address every array as offset + row * stride + lane (`at`).
The one-scenario kernels (step, advance, sensors, derived) call them with stride 1 on their 1-D
arrays; a block of LANES scenarios (block_step, block_sense: the offline closed loop's batches)
calls them with stride LANES on one flat array, structure of arrays, inside loops over the lanes
that LLVM vectorizes. Same functions, same operations in the same order: a scenario in a block
gives, bit for bit, what it gives alone (docs/guide/batch.md).
"""

from __future__ import annotations

import math

import numpy as np

from mr_hil.jit import F1, F2, F3, I1, I2, LANES, Float, Int, kernel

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
def at(o, row, st, lane):
    """Index of element `row` of a lane in a flat array: o + row st + lane (see "Lanes" above).

    Unsigned, so numba adds no negative-index fix-up: with it LLVM cannot bound the addresses and
    vectorizes nothing across lanes."""
    return np.uint64(o + row * st + lane)


@kernel(inline="always")
def _locate(xp, lo, n, x, cur, c):
    """Segment j of xp[lo:lo+n] with xp[j] <= x < xp[j+1] (np.interp's choice), from the cursor
    cur[c] (O(1) for nondecreasing x). -1 before the first point, -2 at or after the last."""
    if x < xp[lo]:
        return -1
    if x >= xp[lo + n - 1]:
        return -2
    j = cur[c]
    if j < lo or j >= lo + n - 1:
        j = lo
    while j > lo and xp[j] > x:
        j -= 1
    while xp[j + 1] <= x:
        j += 1
    cur[c] = j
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
def road_lane(S, so, roads, t, cur, co, zr, zo, st, lane):
    """Road height under each corner of a lane at time t into zr; cur holds its two search
    cursors (front and rear axle). Flat before the road's first point, held after its last."""
    lo, n = int(S[at(so, SPAN_START, st, lane)]), int(S[at(so, SPAN_LEN, st, lane)])
    x, left, right = roads[0], roads[1], roads[2]
    front = S[at(so, SPEED, st, lane)] * t
    j = _locate(x, lo, n, front, cur, at(co, 0, st, lane))
    zr[at(zo, 0, st, lane)] = _lerp(x, left, lo, n, front, j)
    zr[at(zo, 1, st, lane)] = _lerp(x, right, lo, n, front, j)
    rear = front if S[at(so, IN_PHASE, st, lane)] != 0.0 else front - S[at(so, WHEELBASE, st, lane)]
    j = _locate(x, lo, n, rear, cur, at(co, 1, st, lane))
    zr[at(zo, 2, st, lane)] = _lerp(x, left, lo, n, rear, j)
    zr[at(zo, 3, st, lane)] = _lerp(x, right, lo, n, rear, j)


@kernel(inline="always")
def road_heights(S, roads, t, cur, zr):
    """road_lane for one scenario: S (N_S,), cur (2,), zr (4,)."""
    road_lane(S, 0, roads, t, cur, 0, zr, 0, 1, 0)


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
def rate_lane(S, so, y, yo, zr, zo, v, vo, dy, do, force, fo, st, lane):
    """dy = dY/dt of a lane for state y, road zr (4) and held voltage v (4); damper forces into
    force (4). Returns max |sd| over the corners (the substep rule needs it).

    Branch-free in effect: the MR flag selects one of two values (LLVM turns it into a select), so
    a block of lanes with passive and MR dampers still runs as one vector loop."""
    mr = S[at(so, MR, st, lane)] != 0.0
    heave_f = 0.0
    pitch_m = 0.0
    roll_m = 0.0
    max_abs_sd = 0.0
    yh, yp, yr = y[at(yo, HEAVE, st, lane)], y[at(yo, PITCH, st, lane)], y[at(yo, ROLL, st, lane)]
    vh = y[at(yo, N_DOF + HEAVE, st, lane)]
    vp = y[at(yo, N_DOF + PITCH, st, lane)]
    vr = y[at(yo, N_DOF + ROLL, st, lane)]
    for i in range(N_CORNERS):
        p = S[at(so, PITCH_LEVER + i, st, lane)]
        r = S[at(so, ROLL_LEVER + i, st, lane)]
        x, xd = y[at(yo, i, st, lane)], y[at(yo, N_DOF + i, st, lane)]
        s = yh + p * yp + r * yr - x
        sd = vh + p * vp + r * vr - xd
        abs_sd = abs(sd)
        if abs_sd > max_abs_sd:
            max_abs_sd = abs_sd
        if mr:
            z = y[at(yo, 2 * N_DOF + i, st, lane)]
            vi = v[at(vo, i, st, lane)]
            zd = sd - S[at(so, A0, st, lane)] * abs_sd * z
            f = ((S[at(so, SIGMA_A, st, lane)] + S[at(so, SIGMA_0, st, lane)] * vi) * z
                 + S[at(so, SIGMA_1, st, lane)] * zd + (S[at(so, SIGMA_2, st, lane)] + S[at(so, SIGMA_B, st, lane)] * vi) * sd)
        else:
            f = S[at(so, PASSIVE_C + i, st, lane)] * sd
            zd = 0.0
        dy[at(do, 2 * N_DOF + i, st, lane)] = zd
        force[at(fo, i, st, lane)] = f
        suspension = S[at(so, SPRING_K + i, st, lane)] * s + f
        dy[at(do, i, st, lane)] = xd
        tyre = tyre_force(S[at(so, TYRE_K + i, st, lane)], S[at(so, STATIC_LOAD + i, st, lane)],
                          S[at(so, UNILATERAL, st, lane)], x, zr[at(zo, i, st, lane)])
        dy[at(do, N_DOF + i, st, lane)] = (suspension + tyre) * S[at(so, INV_MASS + i, st, lane)]
        heave_f += suspension
        pitch_m += p * suspension
        roll_m += r * suspension
    for k in range(HEAVE, N_DOF):
        dy[at(do, k, st, lane)] = y[at(yo, N_DOF + k, st, lane)]
    dy[at(do, N_DOF + HEAVE, st, lane)] = -heave_f * S[at(so, INV_MASS + HEAVE, st, lane)]
    dy[at(do, N_DOF + PITCH, st, lane)] = -pitch_m * S[at(so, INV_MASS + PITCH, st, lane)]
    dy[at(do, N_DOF + ROLL, st, lane)] = -roll_m * S[at(so, INV_MASS + ROLL, st, lane)]
    return max_abs_sd


@kernel(inline="always")
def rate(S, y, zr, v, dy, force):
    """rate_lane for one scenario: S (N_S,), y and dy (18,), zr, v and force (4,)."""
    return rate_lane(S, 0, y, 0, zr, 0, v, 0, dy, 0, force, 0, 1, 0)


# Kutta's RK3, one state element at a time (the scalar step and the block's vector loops share them).
@kernel(inline="always")
def rk3_half(y, k1, h):
    """The state for the second stage: y + h/2 k1."""
    return y + (0.5 * h) * k1


@kernel(inline="always")
def rk3_second(y, k1, k2, h):
    """The state for the third stage: y + h (2 k2 - k1)."""
    return y + h * (2.0 * k2 - k1)


@kernel(inline="always")
def rk3_final(y, k1, k2, k3, h):
    """The state after the step: y + h/6 (k1 + 4 k2 + k3)."""
    return y + (h / 6.0) * (k1 + 4.0 * k2 + k3)


@kernel(inline="always")
def substeps_lane(S, so, st, lane, max_abs_sd, dt):
    """Substeps of a lane's step: 1, or more where its LuGre state is stiff (a0 |sd| dt beyond
    MAX_LUGRE_RATE_STEP), from this lane's own stroke rate only."""
    if S[at(so, MR, st, lane)] != 0.0:
        return max(1, int(math.ceil(S[at(so, A0, st, lane)] * max_abs_sd * dt / MAX_LUGRE_RATE_STEP)))
    return 1


@kernel(inline="always")
def _rk3(S, so, roads, y, yo, v, vo, k1, k1o, t0, h, t1, cur, co, k2, k2o, k3, k3o, yt, yto, zr, zro, force, fo, st,
         lane):
    """One Kutta RK3 step of a lane from t0 to t1 = t0 + h, given k1 = f(t0, y); leaves the road at t1 in zr."""
    for j in range(N_STATES):
        yt[at(yto, j, st, lane)] = rk3_half(y[at(yo, j, st, lane)], k1[at(k1o, j, st, lane)], h)
    road_lane(S, so, roads, t0 + 0.5 * h, cur, co, zr, zro, st, lane)
    rate_lane(S, so, yt, yto, zr, zro, v, vo, k2, k2o, force, fo, st, lane)
    for j in range(N_STATES):
        yt[at(yto, j, st, lane)] = rk3_second(y[at(yo, j, st, lane)], k1[at(k1o, j, st, lane)],
                                              k2[at(k2o, j, st, lane)], h)
    road_lane(S, so, roads, t1, cur, co, zr, zro, st, lane)
    rate_lane(S, so, yt, yto, zr, zro, v, vo, k3, k3o, force, fo, st, lane)
    for j in range(N_STATES):
        y[at(yo, j, st, lane)] = rk3_final(y[at(yo, j, st, lane)], k1[at(k1o, j, st, lane)], k2[at(k2o, j, st, lane)],
                                           k3[at(k3o, j, st, lane)], h)


@kernel(inline="always")
def step_lane(S, so, roads, y, yo, v, vo, k, dt, cur, co, zr0, z0o, zr1, z1o, k1, k1o, k2, k2o, k3, k3o, yt, yto,
              zr, zro, force, fo, st, lane):
    """Advance a lane from t_k = k dt to t_k+1 with its voltage held; returns the substeps taken.

    zr0 holds the road at t_k, zr1 receives the road at t_k+1; k1 .. force are scratch. Where the
    LuGre state is stiff the step is split into equal substeps (substeps_lane), so a lane
    integrates exactly as the same scenario does alone."""
    t0, t1 = k * dt, (k + 1) * dt
    n = substeps_lane(S, so, st, lane, rate_lane(S, so, y, yo, zr0, z0o, v, vo, k1, k1o, force, fo, st, lane), dt)
    if n == 1:
        _rk3(S, so, roads, y, yo, v, vo, k1, k1o, t0, dt, t1, cur, co, k2, k2o, k3, k3o, yt, yto, zr, zro, force, fo,
             st, lane)
    else:
        h = dt / n
        for j in range(n):
            if j:  # zr: the road at the end of the previous substep
                rate_lane(S, so, y, yo, zr, zro, v, vo, k1, k1o, force, fo, st, lane)
            _rk3(S, so, roads, y, yo, v, vo, k1, k1o, t0 + j * h, h, t1 if j == n - 1 else t0 + (j + 1) * h, cur, co,
                 k2, k2o, k3, k3o, yt, yto, zr, zro, force, fo, st, lane)
    for i in range(N_CORNERS):
        zr1[at(z1o, i, st, lane)] = zr[at(zro, i, st, lane)]
    return n


def work_space() -> np.ndarray:
    """Scratch rows for step(): k2, k3, a stage state, road heights, damper forces, k1."""
    return np.zeros((6, N_STATES))


@kernel
def step(S: F1, roads: F2, y: F1, v: F1, k: Int, dt: Float, cur: I1, zr0: F1, zr1: F1, w: F2) -> Int:
    """Advance y from t_k = k dt to t_k+1 with voltage v held. Returns the substeps taken.

    zr0 holds the road at t_k (the previous step's zr1); zr1 receives the road at t_k+1
    (step_lane, one scenario). w: work_space().
    """
    return step_lane(S, 0, roads, y, 0, v, 0, k, dt, cur, 0, zr0, 0, zr1, 0, w[5], 0, w[0], 0, w[1], 0, w[2], 0,
                     w[3], 0, w[4], 0, 1, 0)


# -- Blocks of lanes ------------------------------------------------------------------------------
# A block holds LANES scenarios side by side, structure of arrays: element `row` of lane l of a
# block region R is w[(R + row) LANES + l] (jit.LANES). One flat array per block, with constant
# strides, so LLVM proves the lanes independent and runs each lane loop as vector instructions.
R_S = 0  # the scenario vectors, N_S rows
R_Y = R_S + N_S  # the state
R_K1 = R_Y + N_STATES
R_K2 = R_K1 + N_STATES
R_K3 = R_K2 + N_STATES
R_YT = R_K3 + N_STATES  # the stage state
R_ZR0 = R_YT + N_STATES  # the road at t_k
R_ZRM = R_ZR0 + N_CORNERS  # at t_k + dt/2 (in a substepped step: the road at the substep's end)
R_ZR1 = R_ZRM + N_CORNERS  # at t_k+1
R_V = R_ZR1 + N_CORNERS  # the voltage held
R_F = R_V + N_CORNERS  # damper forces
R_SENS = R_F + N_CORNERS  # the sensors, N_SENSORS x N_CORNERS rows (row r, corner i: r N_CORNERS + i)
N_ROWS = R_SENS + N_SENSORS * N_CORNERS
# Rows of the block's integer array: road cursors (2), substeps taken, substeps of this step.
I_CUR, I_TAKEN, I_N, N_IROWS = 0, 2, 3, 4


def block_space() -> tuple[np.ndarray, np.ndarray]:
    """A block's arrays: the flat float array (N_ROWS x LANES) and the integer one (N_IROWS x LANES)."""
    return np.zeros(N_ROWS * LANES), np.zeros(N_IROWS * LANES, dtype=np.int64)


@kernel
def block_lane_step(roads: F2, w: F1, iw: I1, k: Int, dt: Float, lane: Int) -> None:
    """step_lane for one lane of a block (a step in which some lane needs substeps)."""
    L = LANES
    iw[at(I_TAKEN * L, 0, L, lane)] += step_lane(
        w, R_S * L, roads, w, R_Y * L, w, R_V * L, k, dt, iw, I_CUR * L, w, R_ZR0 * L, w, R_ZR1 * L,
        w, R_K1 * L, w, R_K2 * L, w, R_K3 * L, w, R_YT * L, w, R_ZRM * L, w, R_F * L, L, lane)


@kernel
def block_step(roads: F2, w: F1, iw: I1, k: Int, dt: Float, nl: Int) -> None:
    """Lanes 0..nl-1 of a block from t_k to t_k+1, each with its voltage held (R_V). The road at
    t_k is in R_ZR0; the road at t_k+1 lands in R_ZR1; iw's I_TAKEN row counts the substeps.

    The stages run as vector loops across lanes, the road's cursor search in a loop of its own.
    A lane that needs substeps then takes its step again from its own state through step_lane
    (the single run's function), so its numbers are those it has alone."""
    L = LANES
    stiff = 0
    for lane in range(nl):
        sd = rate_lane(w, R_S * L, w, R_Y * L, w, R_ZR0 * L, w, R_V * L, w, R_K1 * L, w, R_F * L, L, lane)
        n = substeps_lane(w, R_S * L, L, lane, sd, dt)
        iw[at(I_N * L, 0, L, lane)] = n
        stiff += n
    t0, t1 = k * dt, (k + 1) * dt  # as step_lane's, and t0 + 0.5 h as _rk3's with h = dt
    for j in range(N_STATES):
        for lane in range(nl):
            w[at(R_YT * L, j, L, lane)] = rk3_half(w[at(R_Y * L, j, L, lane)], w[at(R_K1 * L, j, L, lane)], dt)
    for lane in range(nl):
        road_lane(w, R_S * L, roads, t0 + 0.5 * dt, iw, I_CUR * L, w, R_ZRM * L, L, lane)
    for lane in range(nl):
        rate_lane(w, R_S * L, w, R_YT * L, w, R_ZRM * L, w, R_V * L, w, R_K2 * L, w, R_F * L, L, lane)
    for j in range(N_STATES):
        for lane in range(nl):
            w[at(R_YT * L, j, L, lane)] = rk3_second(w[at(R_Y * L, j, L, lane)], w[at(R_K1 * L, j, L, lane)],
                                                     w[at(R_K2 * L, j, L, lane)], dt)
    for lane in range(nl):
        road_lane(w, R_S * L, roads, t1, iw, I_CUR * L, w, R_ZR1 * L, L, lane)
    for lane in range(nl):
        rate_lane(w, R_S * L, w, R_YT * L, w, R_ZR1 * L, w, R_V * L, w, R_K3 * L, w, R_F * L, L, lane)
    if stiff == nl:  # no lane needs substeps (the common case)
        for j in range(N_STATES):
            for lane in range(nl):
                w[at(R_Y * L, j, L, lane)] = rk3_final(w[at(R_Y * L, j, L, lane)], w[at(R_K1 * L, j, L, lane)],
                                                       w[at(R_K2 * L, j, L, lane)], w[at(R_K3 * L, j, L, lane)], dt)
        for lane in range(nl):
            iw[at(I_TAKEN * L, 0, L, lane)] += 1
        return
    for lane in range(nl):
        if iw[at(I_N * L, 0, L, lane)] == 1:
            for j in range(N_STATES):
                w[at(R_Y * L, j, L, lane)] = rk3_final(w[at(R_Y * L, j, L, lane)], w[at(R_K1 * L, j, L, lane)],
                                                       w[at(R_K2 * L, j, L, lane)], w[at(R_K3 * L, j, L, lane)], dt)
            iw[at(I_TAKEN * L, 0, L, lane)] += 1
        else:
            block_lane_step(roads, w, iw, k, dt, lane)


@kernel(inline="always")
def driver_voltage(S, so, st, lane, c):
    """What the damper driver holds for command c: saturated to [0, V_max] (MR dampers; passive ones ignore it)."""
    if S[at(so, MR, st, lane)] != 0.0:
        return min(max(c, 0.0), S[at(so, V_MAX, st, lane)])
    return c


@kernel(inline="always")
def hold_voltage(S: F1, command: F1, v: F1) -> None:
    """driver_voltage for the four corners of one scenario."""
    for i in range(N_CORNERS):
        v[i] = driver_voltage(S, 0, 1, 0, command[i])


@kernel(inline="always")
def sense_corner(S, so, y, yo, dy, do, st, lane, i):
    """The sensor rows of corner i of a lane from its state y and rate dy: body displacement,
    velocity and acceleration at the body point above the wheel, stroke rate, deflection."""
    p = S[at(so, PITCH_LEVER + i, st, lane)]
    r = S[at(so, ROLL_LEVER + i, st, lane)]
    disp = y[at(yo, HEAVE, st, lane)] + p * y[at(yo, PITCH, st, lane)] + r * y[at(yo, ROLL, st, lane)]
    vel = y[at(yo, N_DOF + HEAVE, st, lane)] + p * y[at(yo, N_DOF + PITCH, st, lane)] + r * y[at(yo, N_DOF + ROLL, st, lane)]
    acc = (dy[at(do, N_DOF + HEAVE, st, lane)] + p * dy[at(do, N_DOF + PITCH, st, lane)]
           + r * dy[at(do, N_DOF + ROLL, st, lane)])
    return disp, vel, acc, vel - y[at(yo, N_DOF + i, st, lane)], disp - y[at(yo, i, st, lane)]


@kernel(inline="always")
def _sense(S, y, dy, out):
    """Sensor rows (5, 4) of one scenario from the state y and its rate dy."""
    for i in range(N_CORNERS):
        disp, vel, acc, sd, s = sense_corner(S, 0, y, 0, dy, 0, 1, 0, i)
        out[BODY_DISP, i] = disp
        out[BODY_VEL, i] = vel
        out[BODY_ACCEL, i] = acc
        out[DEFLECTION_RATE, i] = sd
        out[DEFLECTION, i] = s


@kernel
def block_sense(w: F1, nl: Int) -> None:
    """The sensors of lanes 0..nl-1 of a block (state R_Y, road R_ZR0, voltage R_V) into R_SENS;
    R_K1 and R_F serve as scratch."""
    L = LANES
    for lane in range(nl):
        rate_lane(w, R_S * L, w, R_Y * L, w, R_ZR0 * L, w, R_V * L, w, R_K1 * L, w, R_F * L, L, lane)
    for i in range(N_CORNERS):
        for lane in range(nl):
            disp, vel, acc, sd, s = sense_corner(w, R_S * L, w, R_Y * L, w, R_K1 * L, L, lane, i)
            w[at(R_SENS * L, BODY_DISP * N_CORNERS + i, L, lane)] = disp
            w[at(R_SENS * L, BODY_VEL * N_CORNERS + i, L, lane)] = vel
            w[at(R_SENS * L, BODY_ACCEL * N_CORNERS + i, L, lane)] = acc
            w[at(R_SENS * L, DEFLECTION_RATE * N_CORNERS + i, L, lane)] = sd
            w[at(R_SENS * L, DEFLECTION * N_CORNERS + i, L, lane)] = s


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
