"""The run metrics in one compiled pass over a run's signals, fed in chunks (mr_hil.plant.metrics).

A chunk is a (N_SIG, rows) array of signals, one row per signal (layout below), columns in time
order (each signal contiguous: every loop below reads one after the other); `accumulate`
adds it to an accumulator vector (N_ACC) that carries everything across chunks: peaks, sums,
the Wk filter's section states, the tyre lift-off runs, the settling search. So a run of any
length costs one small buffer, never a temporary array per metric.

Sums are taken in the order numpy takes them in the reference (the test's numpy version), so the
values are today's: down a column one row after the other (numpy's reduction along axis 0 of a
(time, corner) array) for the per-corner sums; compensated (Neumaier) for the one-dimensional sums,
where numpy sums pairwise, both within a few units in the last place of the exact sum.
"""

from __future__ import annotations

from mr_hil.jit import F1, F2, Float, Int, kernel
from mr_hil.plant import kernel as pk

N_CORNERS = 4
# Signal rows of a chunk.
SIG_T, SIG_HEAVE, SIG_PITCH, SIG_ROLL, SIG_HEAVE_ACC = 0, 1, 2, 3, 4
SIG_DEFLECTION = 5  # +i for corner i: suspension deflection (m)
SIG_LOAD_RATIO = 9  # +i: dynamic tyre load over static (-1: no contact force)
SIG_VOLTAGE = 13  # +i: applied damper voltage (V)
SIG_WK = 17  # scratch: the Wk-weighted heave acceleration (accumulate writes it)
N_SIG = 18

# Accumulator: body entries, then the Wk section states, then per-corner blocks.
A_ROWS = 0  # samples seen
A_PEAK_HEAVE, A_PEAK_PITCH, A_PEAK_ROLL = 1, 2, 3
A_HEAVE2, A_HEAVE_ACC2, A_WK2, A_WK4 = 4, 6, 8, 10  # compensated sums: value at +0, compensation at +1
A_OUTSIDE_PENDING = 12  # 1.0 while the last sample after t_ref was outside the settling band
A_SETTLED_T = 13  # t of the first sample after the last one outside the band (NaN: none yet)
A_ANY_OUTSIDE = 14  # 1.0 once a sample after t_ref was outside the band
A_WK_STATE = 15  # +2 s, +2 s + 1: section s's two states (up to MAX_SECTIONS)
MAX_SECTIONS = 8
A_CORNER = A_WK_STATE + 2 * MAX_SECTIONS  # +CORNER_STRIDE i: corner i's block
C_PEAK_DEFLECTION, C_DEFLECTION2, C_RATIO2, C_PEAK_RATIO = 0, 1, 2, 3
C_AIRBORNE, C_LONGEST, C_RUN, C_VOLTAGE_SUM, C_PEAK_VOLTAGE = 4, 5, 6, 7, 8
CORNER_STRIDE = 9
N_ACC = A_CORNER + N_CORNERS * CORNER_STRIDE


@kernel(inline="always")
def _neumaier(s, c, x):
    """(s, c) + x: Neumaier's compensated sum, s the sum, c its rounding error so far."""
    t = s + x
    if abs(s) >= abs(x):
        c += (s - t) + x
    else:
        c += (x - t) + s
    return t, c


@kernel(inline="always")
def _peak(p, x):
    """The larger of p and x, NaN once either was NaN (as numpy's max)."""
    return x if (x > p or x != x) else p


@kernel
def accumulate(sig: F2, sos: F2, t_ref: Float, band: Float, acc: F1) -> Int:
    """Add the samples of sig (N_SIG, samples) to acc; t_ref NaN: no settling reference. sos (k, 6): the Wk
    weighting as sosfilt rows [b0 b1 b2 1 a1 a2], run as wk_kernel.sos_filter runs it (section by
    section, the same operations: the same values). Row SIG_WK is overwritten. The samples taken,
    -1 if sos has more than MAX_SECTIONS sections."""
    n, n_sections = sig.shape[1], sos.shape[0]
    if n_sections > MAX_SECTIONS:
        return -1
    for s in range(n_sections):
        b0, b1, b2, a1, a2 = sos[s, 0], sos[s, 1], sos[s, 2], sos[s, 4], sos[s, 5]
        zi0, zi1 = acc[A_WK_STATE + 2 * s], acc[A_WK_STATE + 2 * s + 1]
        source = SIG_HEAVE_ACC if s == 0 else SIG_WK
        for k in range(n):
            x = sig[source, k]
            y = b0 * x + zi0
            zi0 = b1 * x - a1 * y + zi1
            zi1 = b2 * x - a2 * y
            sig[SIG_WK, k] = y
        acc[A_WK_STATE + 2 * s], acc[A_WK_STATE + 2 * s + 1] = zi0, zi1
    _body(sig, t_ref, band, acc)
    for i in range(N_CORNERS):
        _corner(sig, i, acc, A_CORNER + CORNER_STRIDE * i)
    acc[A_ROWS] += n
    return n


@kernel(inline="always")
def _body(sig, t_ref, band, acc):
    """The body's peaks and sums, the Wk-weighted sums and the settling search over the rows of sig."""
    peak_h, peak_p, peak_r = acc[A_PEAK_HEAVE], acc[A_PEAK_PITCH], acc[A_PEAK_ROLL]
    h2, h2c, a2, a2c = acc[A_HEAVE2], acc[A_HEAVE2 + 1], acc[A_HEAVE_ACC2], acc[A_HEAVE_ACC2 + 1]
    w2, w2c, w4, w4c = acc[A_WK2], acc[A_WK2 + 1], acc[A_WK4], acc[A_WK4 + 1]
    pending, settled_t, any_outside = acc[A_OUTSIDE_PENDING], acc[A_SETTLED_T], acc[A_ANY_OUTSIDE]
    for k in range(sig.shape[1]):
        heave, a, wk = sig[SIG_HEAVE, k], sig[SIG_HEAVE_ACC, k], sig[SIG_WK, k]
        peak_h = _peak(peak_h, abs(heave))
        peak_p = _peak(peak_p, abs(sig[SIG_PITCH, k]))
        peak_r = _peak(peak_r, abs(sig[SIG_ROLL, k]))
        h2, h2c = _neumaier(h2, h2c, heave * heave)
        a2, a2c = _neumaier(a2, a2c, a * a)
        wk2 = wk * wk
        w2, w2c = _neumaier(w2, w2c, wk2)
        w4, w4c = _neumaier(w4, w4c, wk2 * wk2)  # numpy's weighted**4 is pow(): within an ulp of this
        t = sig[SIG_T, k]
        if pending == 1.0:  # the sample after one outside the band
            settled_t, pending = t, 0.0
        if t >= t_ref and abs(heave) > band:
            pending, any_outside = 1.0, 1.0
    acc[A_PEAK_HEAVE], acc[A_PEAK_PITCH], acc[A_PEAK_ROLL] = peak_h, peak_p, peak_r
    acc[A_HEAVE2], acc[A_HEAVE2 + 1], acc[A_HEAVE_ACC2], acc[A_HEAVE_ACC2 + 1] = h2, h2c, a2, a2c
    acc[A_WK2], acc[A_WK2 + 1], acc[A_WK4], acc[A_WK4 + 1] = w2, w2c, w4, w4c
    acc[A_OUTSIDE_PENDING], acc[A_SETTLED_T], acc[A_ANY_OUTSIDE] = pending, settled_t, any_outside


@kernel(inline="always")
def _corner(sig, i, acc, c):
    """Corner i's per-corner metrics over the rows of sig, into acc's block at c (plain running sums:
    numpy's order down a column)."""
    peak_s, s2, r2, peak_r = acc[c + C_PEAK_DEFLECTION], acc[c + C_DEFLECTION2], acc[c + C_RATIO2], acc[c + C_PEAK_RATIO]
    airborne, longest, run = acc[c + C_AIRBORNE], acc[c + C_LONGEST], acc[c + C_RUN]
    v_sum, peak_v = acc[c + C_VOLTAGE_SUM], acc[c + C_PEAK_VOLTAGE]
    for k in range(sig.shape[1]):
        s = sig[SIG_DEFLECTION + i, k]
        r = sig[SIG_LOAD_RATIO + i, k]
        v = sig[SIG_VOLTAGE + i, k]
        peak_s = _peak(peak_s, abs(s))
        s2 += s * s
        r2 += r * r
        peak_r = _peak(peak_r, abs(r))
        if r <= -1.0:  # no contact force: the wheel flies
            airborne += 1.0
            run += 1.0
            longest = max(longest, run)
        else:
            run = 0.0
        v_sum += v
        peak_v = _peak(peak_v, v)
    acc[c + C_PEAK_DEFLECTION], acc[c + C_DEFLECTION2], acc[c + C_RATIO2], acc[c + C_PEAK_RATIO] = peak_s, s2, r2, peak_r
    acc[c + C_AIRBORNE], acc[c + C_LONGEST], acc[c + C_RUN] = airborne, longest, run
    acc[c + C_VOLTAGE_SUM], acc[c + C_PEAK_VOLTAGE] = v_sum, peak_v


@kernel
def run_signals(states: F2, derived: F2, volts: F2, static: F1, first_step: Int, dt: Float, r0: Int,
                sig: F2) -> None:
    """A plant run's samples r0.. as signals (sig (N_SIG, samples)): states (samples, 18) and derived
    (samples, 35) in mr_hil.plant.kernel's layout, volts (samples, 4); static the static tyre loads;
    t = (first_step + r) dt."""
    for k in range(sig.shape[1]):
        sig[SIG_T, k] = (first_step + r0 + k) * dt
        sig[SIG_HEAVE, k] = states[k, pk.HEAVE]
        sig[SIG_PITCH, k] = states[k, pk.PITCH]
        sig[SIG_ROLL, k] = states[k, pk.ROLL]
        sig[SIG_HEAVE_ACC, k] = derived[k, pk.D_QDD + pk.HEAVE]
        for i in range(N_CORNERS):
            sig[SIG_DEFLECTION + i, k] = derived[k, pk.D_SENSORS + N_CORNERS * pk.DEFLECTION + i]
            sig[SIG_LOAD_RATIO + i, k] = derived[k, pk.D_TYRE + i] / static[i]
            sig[SIG_VOLTAGE + i, k] = volts[k, i]


@kernel
def plant_signals(S: F1, states: F2, volts: F2, zr: F2, first_step: Int, dt: Float, r0: Int, sig: F2,
                  w: F2) -> None:
    """run_signals' chunk (samples r0.. of a plant run into sig (N_SIG, samples)) from the run's
    states (N, 18), voltages and road heights (N, 4) alone: the derived signals the metrics read
    (heave acceleration, deflections, tyre loads) computed here by the operations of
    mr_hil.plant.kernel.derived (the same values), without derived's 35 columns a sample written and
    read back (a third of the metrics' time). S: the scenario's kernel vector; w: pk.work_space()."""
    dy, force = w[0], w[4]
    for k in range(sig.shape[1]):
        j = r0 + k
        y, z, v = states[j], zr[j], volts[j]
        pk.rate(S, y, z, v, dy, force)
        sig[SIG_T, k] = (first_step + j) * dt
        sig[SIG_HEAVE, k] = y[pk.HEAVE]
        sig[SIG_PITCH, k] = y[pk.PITCH]
        sig[SIG_ROLL, k] = y[pk.ROLL]
        sig[SIG_HEAVE_ACC, k] = dy[pk.N_DOF + pk.HEAVE]
        for i in range(N_CORNERS):
            sig[SIG_DEFLECTION + i, k] = pk.sense_corner(S, 0, y, 0, dy, 0, 1, 0, i)[4]
            tyre = pk.tyre_force(S[pk.TYRE_K + i], S[pk.STATIC_LOAD + i], S[pk.UNILATERAL], y[i], z[i])
            sig[SIG_LOAD_RATIO + i, k] = tyre / S[pk.STATIC_LOAD + i]
            sig[SIG_VOLTAGE + i, k] = v[i]
