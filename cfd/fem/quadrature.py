"""Quadrature rules on the tetrahedron and the triangle, in barycentric coordinates.

A rule is `(bary (Q, d+1), weights (Q,))` with weights summing to 1: the integral of f over a
simplex of measure |T| is |T| * sum_q w_q f(x_q). Fixed symmetric rules with positive weights
are used where known (tetrahedron degree 1, 2, 3/4/5 via the 14-point rule; triangle degree
1, 2, 3/4 via 6 points, 5 via 7 points); any other degree falls back to a collapsed
Gauss-Jacobi (Stroud conical product) rule, exact by construction. Every rule is exact for all
polynomials of total degree <= `degree` (tested on monomials).

Degrees the Taylor-Hood forms need (P2 velocity, P1 pressure, affine elements):
viscous grad P2 : grad P2 -> 2; divergence P1 * div P2 -> 2; P1 mass -> 2; P2 mass -> 4;
convection and Newton terms P2 * P1 * P2 -> 5 (exact with the 14-point rule).
"""
from __future__ import annotations

from functools import lru_cache
from itertools import permutations

import numpy as np
from scipy.special import roots_jacobi


def _orbit(values: tuple[float, ...]) -> np.ndarray:
    """All distinct permutations of one barycentric point, (k, len(values))."""
    return np.unique(np.array(list(permutations(values))), axis=0)


def _symmetric_rule(orbits: list[tuple[tuple[float, ...], float]]) -> tuple[np.ndarray, np.ndarray]:
    pts, wts = [], []
    for values, weight in orbits:
        p = _orbit(values)
        pts.append(p)
        wts.append(np.full(len(p), weight))
    return np.vstack(pts), np.concatenate(wts)


def _tet_fixed(degree: int) -> tuple[np.ndarray, np.ndarray] | None:
    if degree <= 1:
        return np.full((1, 4), 0.25), np.ones(1)
    if degree == 2:
        a = (5.0 - np.sqrt(5.0)) / 20.0
        return _symmetric_rule([((a, a, a, 1 - 3 * a), 0.25)])
    if degree <= 5:
        # 14-point degree-5 rule with positive weights (Walkington / Keast family); the weights
        # below are per unit volume (they sum to 1).
        a1, w1 = 0.0927352503108912264, 0.0734930431163619495
        a2, w2 = 0.310885919263300610, 0.112687925718015850
        b, w3 = 0.0455037041256496494, 0.0425460207770814664
        return _symmetric_rule([((a1, a1, a1, 1 - 3 * a1), w1), ((a2, a2, a2, 1 - 3 * a2), w2),
                                ((b, b, 0.5 - b, 0.5 - b), w3)])
    return None


def _tri_fixed(degree: int) -> tuple[np.ndarray, np.ndarray] | None:
    if degree <= 1:
        return np.full((1, 3), 1.0 / 3.0), np.ones(1)
    if degree == 2:
        return _symmetric_rule([((2 / 3, 1 / 6, 1 / 6), 1 / 3)])
    if degree <= 4:
        a, wa = 0.445948490915965, 0.223381589678011
        b, wb = 0.091576213509771, 0.109951743655322
        return _symmetric_rule([((a, a, 1 - 2 * a), wa), ((b, b, 1 - 2 * b), wb)])
    if degree == 5:
        a, wa = 0.470142064105115, 0.132394152788506
        b, wb = 0.101286507323456, 0.125939180544827
        return _symmetric_rule([((1 / 3, 1 / 3, 1 / 3), 0.225), ((a, a, 1 - 2 * a), wa),
                                ((b, b, 1 - 2 * b), wb)])
    return None


def _gauss_jacobi01(n: int, alpha: float) -> tuple[np.ndarray, np.ndarray]:
    """n-point Gauss-Jacobi rule on [0, 1] for the weight (1 - t)^alpha."""
    x, w = roots_jacobi(n, alpha, 0.0)
    return (x + 1.0) / 2.0, w / 2.0 ** (alpha + 1.0)


def conical_rule(dim: int, degree: int) -> tuple[np.ndarray, np.ndarray]:
    """Collapsed Gauss-Jacobi rule on the `dim`-simplex (dim 2 or 3), exact to `degree`."""
    n = max(1, (degree + 2) // 2)
    axes = [_gauss_jacobi01(n, float(dim - 1 - k)) for k in range(dim)]
    grids = np.meshgrid(*[a[0] for a in axes], indexing="ij")
    wgrid = np.meshgrid(*[a[1] for a in axes], indexing="ij")
    t = [g.ravel() for g in grids]
    w = np.prod([g.ravel() for g in wgrid], axis=0)
    # x1 = t1, x2 = (1 - t1) t2, x3 = (1 - t1)(1 - t2) t3
    coords, remaining = [], np.ones_like(t[0])
    for tk in t:
        coords.append(remaining * tk)
        remaining = remaining * (1.0 - tk)
    x = np.stack(coords, axis=1)
    bary = np.hstack([1.0 - x.sum(axis=1, keepdims=True), x])
    # the reference simplex has measure 1/dim!; normalise so the weights sum to 1
    return bary, w / w.sum()


@lru_cache(maxsize=None)
def _cached(dim: int, degree: int) -> tuple[np.ndarray, np.ndarray]:
    rule = (_tet_fixed if dim == 3 else _tri_fixed)(degree)
    if rule is None:
        rule = conical_rule(dim, degree)
    bary, w = rule
    bary.setflags(write=False)
    w.setflags(write=False)
    return bary, w


def tet_rule(degree: int) -> tuple[np.ndarray, np.ndarray]:
    """Tetrahedron rule exact to total degree `degree`: (bary (Q, 4), weights (Q,), sum 1)."""
    if degree < 0:
        raise ValueError(f"quadrature degree must be >= 0, got {degree}")
    return _cached(3, int(degree))


def triangle_rule(degree: int) -> tuple[np.ndarray, np.ndarray]:
    """Triangle rule exact to total degree `degree`: (bary (Q, 3), weights (Q,), sum 1)."""
    if degree < 0:
        raise ValueError(f"quadrature degree must be >= 0, got {degree}")
    return _cached(2, int(degree))
