"""The paper's PID-type fuzzy controller: defined with scikit-fuzzy, compiled for the loop.

Inputs E = sat(Ke·e) and DE = sat(Kde·ė) on [-1, 1]; five triangular sets for E (NB NS Z PS
PB), three for DE (N Z P), five for the output, all with 50 % overlap; 15 rules (docs/design.md §5);
min for AND, max aggregation, centroid defuzzification.

scikit-fuzzy's ControlSystemSimulation takes about a millisecond per evaluation, so the loop
uses a compiled form: the same Mamdani inference evaluated once on a grid aligned with every
membership breakpoint (surface_table, kept on disk), then bilinear interpolation in the law
kernel (mr_hil.controller.law_kernel.fuzzy_surface). A test compares it with scikit-fuzzy.
"""

from __future__ import annotations

import hashlib
import os
from functools import lru_cache
from pathlib import Path

import numpy as np

E_SETS = {"NB": -1.0, "NS": -0.5, "Z": 0.0, "PS": 0.5, "PB": 1.0}
DE_SETS = {"N": -1.0, "Z": 0.0, "P": 1.0}
U_SETS = E_SETS
# RULES[de][e] -> output set (the table of docs/design.md §5: DE row, E column).
RULES = {
    "N": {"NB": "NB", "NS": "NB", "Z": "NS", "PS": "Z", "PB": "PS"},
    "Z": {"NB": "NB", "NS": "NS", "Z": "Z", "PS": "PS", "PB": "PB"},
    "P": {"NB": "NS", "NS": "Z", "Z": "PS", "PS": "PB", "PB": "PB"},
}
UNIVERSE_POINTS = 401  # scikit-fuzzy universes (breakpoints at multiples of 0.5 are on it)
TABLE_STEP_E = 0.0125  # compiled grid; 0.5 and 1.0 breakpoints fall on grid lines
TABLE_STEP_DE = 0.0125
TABLE_UNIVERSE_POINTS = 801  # centroid within 3e-6 of a 4001-point universe


def _triangles(peaks: dict[str, float]) -> dict[str, tuple[float, float, float]]:
    """Triangular sets with 50 % overlap: each foot at the neighbouring peak."""
    values = list(peaks.values())
    width = values[1] - values[0]
    return {name: (p - width, p, p + width) for name, p in peaks.items()}


def _tri(x, abc):
    a, b, c = abc
    return np.clip(np.minimum((x - a) / (b - a), (c - x) / (c - b)), 0.0, 1.0)


def build_skfuzzy_system():
    """The controller as scikit-fuzzy objects: (ControlSystem, antecedents, consequent)."""
    import skfuzzy as fuzz  # lazy: scikit-fuzzy costs 0.3 s to import; only building the table needs it
    from skfuzzy import control as ctrl

    universe = np.linspace(-1.0, 1.0, UNIVERSE_POINTS)
    e = ctrl.Antecedent(universe, "e")
    de = ctrl.Antecedent(universe, "de")
    u = ctrl.Consequent(universe, "u", defuzzify_method="centroid")
    for var, sets in ((e, E_SETS), (de, DE_SETS), (u, U_SETS)):
        for name, abc in _triangles(sets).items():
            var[name] = fuzz.trimf(universe, list(abc))
    rules = [ctrl.Rule(de[d] & e[x], u[out]) for d, row in RULES.items() for x, out in row.items()]
    return ctrl.ControlSystem(rules), e, de, u


def mamdani(e_in, de_in, universe_points: int = 4001) -> np.ndarray:
    """Reference Mamdani inference in numpy (min, max, exact piecewise-linear centroid)."""
    e_in, de_in = np.broadcast_arrays(np.asarray(e_in, float), np.asarray(de_in, float))
    shape = e_in.shape
    e_in, de_in = e_in.reshape(-1), de_in.reshape(-1)
    e_mf = {k: _tri(e_in, abc) for k, abc in _triangles(E_SETS).items()}
    de_mf = {k: _tri(de_in, abc) for k, abc in _triangles(DE_SETS).items()}
    strength = {k: np.zeros_like(e_in) for k in U_SETS}
    for d, row in RULES.items():
        for x, out in row.items():
            strength[out] = np.maximum(strength[out], np.minimum(de_mf[d], e_mf[x]))
    u = np.linspace(-1.0, 1.0, universe_points)
    agg = np.zeros((e_in.size, u.size))
    for name, abc in _triangles(U_SETS).items():
        agg = np.maximum(agg, np.minimum(strength[name][:, None], _tri(u, abc)[None, :]))
    # exact centroid of the piecewise-linear aggregate
    x1, x2, y1, y2 = u[:-1], u[1:], agg[:, :-1], agg[:, 1:]
    w = x2 - x1
    area = 0.5 * w * (y1 + y2)
    moment = w * (0.5 * x1 * (y1 + y2) + w * (y1 + 2 * y2) / 6.0)
    total = area.sum(axis=1)
    return (moment.sum(axis=1) / np.maximum(total, 1e-300)).reshape(shape)


def _table_cache_path():
    """Where the built table is kept between processes (it takes a few seconds to build)."""
    key = hashlib.sha256(repr((E_SETS, DE_SETS, U_SETS, RULES, TABLE_STEP_E, TABLE_STEP_DE,
                               TABLE_UNIVERSE_POINTS)).encode()).hexdigest()[:16]
    root = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "mr-suspension-hil"
    return root / f"fuzzy-surface-{key}.npy"


@lru_cache(maxsize=None)
def surface_table() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(e grid, de grid, output table) of the compiled controller, built once and cached on disk."""
    e = np.linspace(-1.0, 1.0, int(round(2 / TABLE_STEP_E)) + 1)
    de = np.linspace(-1.0, 1.0, int(round(2 / TABLE_STEP_DE)) + 1)
    path = _table_cache_path()
    try:
        table = np.load(path)
        if table.shape == (e.size, de.size) and np.all(np.isfinite(table)):
            return e, de, table
    except (OSError, ValueError):
        pass
    ee, dd = np.meshgrid(e, de, indexing="ij")
    table = np.vstack([mamdani(ee[i : i + 16], dd[i : i + 16], TABLE_UNIVERSE_POINTS) for i in range(0, e.size, 16)])
    try:  # best effort: a read-only home just means building it again next time
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".{os.getpid()}.tmp.npy")
        np.save(tmp, table)
        os.replace(tmp, path)
    except OSError:
        pass
    return e, de, table
