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
    """Scratch for one thread of closed_loop (its last arguments, in order)."""
    return (pk.work_space(), np.zeros(pk.N_STATES), np.zeros((pk.N_SENSORS, pk.N_CORNERS)), np.zeros((4, pk.N_CORNERS)),
            np.zeros(pk.N_CORNERS), np.zeros(pk.N_CORNERS), np.zeros(2, dtype=np.int64))


@kernel
def closed_loop(S: F2, roads: F2, law: Int, C: F2, law_state: F2, table: F2, every: Int, n_steps: Int, dt: Float,
                v0: F2, quant: F3, use_quant: Bool, b0: Int, b1: Int, states: F3, volts: F3, zr: F3, substeps: I1,
                step_w: F2, y: F1, sens: F2, inputs: F2, command: F1, v: F1, cur: I1) -> None:
    """Scenarios b0..b1-1: n_steps plant steps each, the law every `every` steps (see module doc).

    states[b, 0] holds each scenario's initial state; v0 (B, 4) the voltage before the first
    update; the last seven arguments are this thread's work_space().
    """
    period = every * dt
    for b in range(b0, b1):
        s = S[b]
        pk.copy(states[b, 0], y)
        cur[0] = cur[1] = 0
        pk.hold_voltage(s, v0[b], v)
        pk.start(s, roads, 0.0, cur, zr[b, 0])
        taken = 0
        countdown = 0
        for k in range(n_steps):
            if countdown == 0:
                countdown = every
                pk.sensors(s, y, zr[b, k], v, sens, step_w)
                for j in range(4):
                    for i in range(pk.N_CORNERS):
                        inputs[j, i] = quantize(quant[i, j], sens[j, i]) if use_quant else sens[j, i]
                lk.update(law, C[b], law_state[b], inputs, period, table, command)
                if use_quant:
                    for i in range(pk.N_CORNERS):
                        command[i] = quantize(quant[i, Q_COMMAND], command[i])
                pk.hold_voltage(s, command, v)
            countdown -= 1
            pk.copy(v, volts[b, k])
            taken += pk.step(s, roads, y, v, k, dt, cur, zr[b, k], zr[b, k + 1], step_w)
            pk.copy(y, states[b, k + 1])
        pk.copy(v, volts[b, n_steps])
        substeps[b] += taken
