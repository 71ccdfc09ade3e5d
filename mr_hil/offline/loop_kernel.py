"""The closed loop offline, compiled: plant steps and a built-in law in one loop, per scenario.

The law runs every `every` plant steps on the sensors of that instant and its voltages are held
until the next update (zero-order hold), as the ECU's commands are on the bus. With `quant`,
sensors and commands pass through the DBC's quantization (the codec's encode and decode: clamp
to the signal's range, round half to even, back to physical), so the run equals a lockstep run
over CAN bit for bit. It calls the same kernels as the plant (mr_hil.plant.kernel) and the
ECU (mr_hil.controller.law_kernel); nothing of either is written again here.
"""

from __future__ import annotations

import numpy as np

from mr_hil.controller import law_kernel as lk
from mr_hil.dbc import Q_COMMAND, Q_MAX, Q_MIN, Q_OFFSET, Q_RAW_HI, Q_RAW_LO, Q_SCALE
from mr_hil.jit import Bool, F1, F2, F3, Float, I1, Int, kernel
from mr_hil.plant import kernel as pk


@kernel(inline="always")
def quantize(q: F1, value: Float) -> Float:
    """What a value becomes after the DBC codec's encode and decode (mr_hil.canbus.codec), from
    its row q of dbc.contract.Contract.quantization()."""
    if value < q[Q_MIN]:
        value = q[Q_MIN]
    if value > q[Q_MAX]:
        value = q[Q_MAX]
    raw = np.rint((value - q[Q_OFFSET]) / q[Q_SCALE])
    raw = min(max(raw, q[Q_RAW_LO]), q[Q_RAW_HI])
    return raw * q[Q_SCALE] + q[Q_OFFSET]


def work_space() -> tuple:
    """Scratch for one thread of closed_loop (its last arguments, in order): a block's plant arrays
    and its law array."""
    return (*pk.block_space(), np.zeros(lk.N_ROWS * pk.LANES))


@kernel(inline="always")
def _load_block(S, roads, C, law_state, v0, states, zr, first, nl, w, iw, lw):
    """Scenarios first..first+nl-1 into a block's lanes: constants, calibrations, initial state,
    law state and voltage, the road at t_0."""
    L = pk.LANES
    for lane in range(L):
        b = first + min(lane, nl - 1)  # spare lanes repeat the last scenario (no NaN, no subnormal slow path)
        for j in range(pk.N_S):
            w[pk.at(pk.R_S * L, j, L, lane)] = S[b, j]
        for j in range(pk.N_STATES):
            w[pk.at(pk.R_Y * L, j, L, lane)] = states[b, 0, j]
        for i in range(pk.N_CORNERS):
            w[pk.at(pk.R_V * L, i, L, lane)] = pk.driver_voltage(S[b], 0, 1, 0, v0[b, i])
        for j in range(lk.N_C):
            lw[pk.at(lk.R_C * L, j, L, lane)] = C[b, j]
        for j in range(lk.N_STATE):
            lw[pk.at(lk.R_STATE * L, j, L, lane)] = law_state[b, j]
        for r in range(pk.N_IROWS):
            iw[pk.at(0, r, L, lane)] = 0
        pk.road_lane(w, pk.R_S * L, roads, 0.0, iw, pk.I_CUR * L, w, pk.R_ZR0 * L, L, lane)
    for lane in range(nl):
        for i in range(pk.N_CORNERS):
            zr[first + lane, 0, i] = w[pk.at(pk.R_ZR0 * L, i, L, lane)]


@kernel(inline="always")
def _control(laws, table, period, quant, use_quant, first, nl, w, lw):
    """The law of each lane on its sensors (block_sense first), its command held (R_V). Lanes with
    the same law (all of them, in run_law) are one call of the vectorised law."""
    L = pk.LANES
    for j in range(4):
        for i in range(pk.N_CORNERS):
            q = quant[i, j]
            for lane in range(nl):
                x = w[pk.at(pk.R_SENS * L, j * pk.N_CORNERS + i, L, lane)]
                lw[pk.at(lk.R_IN * L, j * pk.N_CORNERS + i, L, lane)] = quantize(q, x) if use_quant else x
    lane0 = 0
    while lane0 < nl:
        end = lane0 + 1
        while end < nl and laws[first + end] == laws[first + lane0]:
            end += 1
        lk.update_lanes(laws[first + lane0], lw, lane0, end, period, table)
        lane0 = end
    for i in range(pk.N_CORNERS):
        q = quant[i, Q_COMMAND]
        for lane in range(nl):
            c = lw[pk.at(lk.R_OUT * L, i, L, lane)]
            c = quantize(q, c) if use_quant else c
            w[pk.at(pk.R_V * L, i, L, lane)] = pk.driver_voltage(w, pk.R_S * L, L, lane, c)


@kernel
def closed_loop(S: F2, roads: F2, laws: I1, C: F2, law_state: F2, table: F2, every: Int, n_steps: Int, dt: Float,
                v0: F2, quant: F3, use_quant: Bool, b0: Int, b1: Int, states: F3, volts: F3, zr: F3, substeps: I1,
                w: F1, iw: I1, lw: F1) -> None:
    """Scenarios b0..b1-1, in blocks of pk.LANES: n_steps plant steps each, the law every `every`
    steps (see module doc). One scenario alone is a block of one lane: the same code.

    states[b, 0] holds each scenario's initial state; laws (B,) each one's law id; v0 (B, 4) the
    voltage before the first update; the last three arguments are this thread's work_space().
    """
    for first in range(b0, b1, pk.LANES):
        _block_span(S, roads, laws, C, law_state, table, every, 0, n_steps, n_steps, dt, v0, quant, use_quant, first,
                    min(pk.LANES, b1 - first), states, volts, zr, substeps, w, iw, lw)


@kernel
def closed_loop_span(S: F2, roads: F2, laws: I1, C: F2, law_state: F2, table: F2, every: Int, k0: Int, k1: Int,
                     n_steps: Int, dt: Float, v0: F2, quant: F3, use_quant: Bool, first: Int, nl: Int, states: F3,
                     volts: F3, zr: F3, substeps: I1, w: F1, iw: I1, lw: F1) -> None:
    """Steps k0..k1-1 of closed_loop's block of scenarios first..first+nl-1 (nl <= pk.LANES), the block
    kept in the work space (its last three arguments) between calls. Called for spans one after the
    other from k0 = 0 (which loads the block) to k1 = n_steps (which stores its law state, last voltage
    and substeps back), it gives closed_loop's numbers: the same operations in the same order. Between
    calls another thread may read the rows the spans have finished: states and zr up to k1, volts up
    to k1 - 1 (the long run hashes and measures them while the loop goes on)."""
    _block_span(S, roads, laws, C, law_state, table, every, k0, k1, n_steps, dt, v0, quant, use_quant, first, nl,
                states, volts, zr, substeps, w, iw, lw)


@kernel(inline="always")
def _block_span(S, roads, laws, C, law_state, table, every, k0, k1, n_steps, dt, v0, quant, use_quant, first, nl,
                states, volts, zr, substeps, w, iw, lw):
    """Steps k0..k1-1 of the block first..first+nl-1: loaded at k0 = 0, its law state, last voltage
    and substeps stored back at k1 = n_steps (closed_loop runs a block as one span, closed_loop_span
    as several)."""
    period = every * dt
    L = pk.LANES
    if k0 == 0:
        _load_block(S, roads, C, law_state, v0, states, zr, first, nl, w, iw, lw)
    countdown = (every - k0 % every) % every  # closed_loop's: the law runs at the multiples of `every`
    for k in range(k0, k1):
        if countdown == 0:
            countdown = every
            pk.block_sense(w, nl)
            _control(laws, table, period, quant, use_quant, first, nl, w, lw)
        countdown -= 1
        for lane in range(nl):
            for i in range(pk.N_CORNERS):
                volts[first + lane, k, i] = w[pk.at(pk.R_V * L, i, L, lane)]
        pk.block_step(roads, w, iw, k, dt, nl)
        for lane in range(nl):
            for j in range(pk.N_STATES):
                states[first + lane, k + 1, j] = w[pk.at(pk.R_Y * L, j, L, lane)]
            for i in range(pk.N_CORNERS):
                zr[first + lane, k + 1, i] = w[pk.at(pk.R_ZR1 * L, i, L, lane)]
        for i in range(pk.N_CORNERS):
            for lane in range(L):
                w[pk.at(pk.R_ZR0 * L, i, L, lane)] = w[pk.at(pk.R_ZR1 * L, i, L, lane)]
    if k1 == n_steps:
        for lane in range(nl):
            for i in range(pk.N_CORNERS):
                volts[first + lane, n_steps, i] = w[pk.at(pk.R_V * L, i, L, lane)]
            substeps[first + lane] += iw[pk.at(pk.I_TAKEN * L, 0, L, lane)]
            for j in range(lk.N_STATE):
                law_state[first + lane, j] = lw[pk.at(lk.R_STATE * L, j, L, lane)]
