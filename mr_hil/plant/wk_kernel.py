"""A cascade of second-order IIR sections (direct form II transposed, as scipy.signal.sosfilt),
compiled, for the ISO 2631-1 Wk weighting without importing scipy.signal at run time."""

from __future__ import annotations

from mr_hil.jit import F2, kernel


@kernel
def sos_filter(sos: F2, x: F2, out: F2) -> None:
    """Filter every column of x (n, m) along axis 0 with sections sos (k, 6) [b0 b1 b2 1 a1 a2]."""
    n_sections = sos.shape[0]
    for col in range(x.shape[1]):
        for s in range(n_sections):
            zi0 = 0.0
            zi1 = 0.0
            b0, b1, b2, a1, a2 = sos[s, 0], sos[s, 1], sos[s, 2], sos[s, 4], sos[s, 5]
            for k in range(x.shape[0]):
                xin = x[k, col] if s == 0 else out[k, col]
                y = b0 * xin + zi0
                zi0 = b1 * xin - a1 * y + zi1
                zi1 = b2 * xin - a2 * y
                out[k, col] = y
