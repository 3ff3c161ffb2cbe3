"""P1 and P2 Lagrange bases on tetrahedra and triangles, in barycentric coordinates (vectorised).

Local P2 node order: the vertices, then the edges; on a tetrahedron (0,1), (0,2), (0,3), (1,2),
(1,3), (2,3), on a triangle (0,1), (1,2), (2,0). Vertex basis lambda_i (2 lambda_i - 1), edge
basis 4 lambda_i lambda_j. Gradients with respect
to the 4 barycentric coordinates are mapped to physical space by the constant (per affine
element) barycentric gradients grad lambda (M, 4, 3): grad phi = (d phi / d lambda) @ grad lambda.
"""
from __future__ import annotations

import numpy as np

LOCAL_EDGES = np.array([[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]], dtype=np.int64)
"""(6, 2) local vertex pairs of the P2 edge nodes, in local order 4..9."""

TRIANGLE_EDGES = np.array([[0, 1], [1, 2], [2, 0]], dtype=np.int64)
"""(3, 2) local vertex pairs of the P2 edge nodes of a triangle, in local order 3..5."""

P2_NODES_BARY = np.vstack([np.eye(4), 0.5 * (np.eye(4)[LOCAL_EDGES[:, 0]] + np.eye(4)[LOCAL_EDGES[:, 1]])])
"""(10, 4) barycentric coordinates of the P2 nodes."""


def p1_basis(bary: np.ndarray) -> np.ndarray:
    """(Q, 4) P1 basis values at barycentric points (Q, 4): the coordinates themselves."""
    return np.asarray(bary, dtype=np.float64).copy()


def p1_grad_bary(bary: np.ndarray) -> np.ndarray:
    """(Q, 4, 4) derivatives of the P1 basis with respect to the barycentric coordinates."""
    return np.broadcast_to(np.eye(4), (len(bary), 4, 4)).copy()


def _p2_values(lam: np.ndarray, edges: np.ndarray) -> np.ndarray:
    vertex = lam * (2.0 * lam - 1.0)
    edge = 4.0 * lam[:, edges[:, 0]] * lam[:, edges[:, 1]]
    return np.hstack([vertex, edge])


def _p2_grad_values(lam: np.ndarray, edges: np.ndarray) -> np.ndarray:
    q, n = lam.shape
    g = np.zeros((q, n + len(edges), n))
    idx = np.arange(n)
    g[:, idx, idx] = 4.0 * lam - 1.0
    e = n + np.arange(len(edges))
    i, j = edges[:, 0], edges[:, 1]
    g[:, e, i] = 4.0 * lam[:, j]
    g[:, e, j] = 4.0 * lam[:, i]
    return g


def p2_basis(bary: np.ndarray) -> np.ndarray:
    """(Q, 10) P2 basis values at barycentric points (Q, 4) of a tetrahedron."""
    return _p2_values(np.asarray(bary, dtype=np.float64), LOCAL_EDGES)


def p2_grad_bary(bary: np.ndarray) -> np.ndarray:
    """(Q, 10, 4) derivatives of the P2 basis with respect to the 4 barycentric coordinates."""
    return _p2_grad_values(np.asarray(bary, dtype=np.float64), LOCAL_EDGES)


def p2_triangle_basis(bary: np.ndarray) -> np.ndarray:
    """(Q, 6) P2 basis values at barycentric points (Q, 3) of a triangle (edges TRIANGLE_EDGES)."""
    return _p2_values(np.asarray(bary, dtype=np.float64), TRIANGLE_EDGES)


def p2_triangle_grad_bary(bary: np.ndarray) -> np.ndarray:
    """(Q, 6, 3) derivatives of the triangle P2 basis with respect to the 3 barycentric coordinates."""
    return _p2_grad_values(np.asarray(bary, dtype=np.float64), TRIANGLE_EDGES)


def barycentric_gradients(points: np.ndarray, tets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-element barycentric gradients and volumes of affine tetrahedra.

    points (N, 3), tets (M, 4). Returns grad_lambda (M, 4, 3) in 1/length and unsigned
    volumes (M,) in length^3. Raises ValueError on degenerate (zero-volume) elements.
    """
    x = points[tets]                                   # (M, 4, 3)
    jac = (x[:, 1:, :] - x[:, :1, :]).transpose(0, 2, 1)   # columns x_k - x_0, (M, 3, 3)
    det = np.linalg.det(jac)
    scale = np.abs(jac).max(axis=(1, 2)) ** 3
    bad = ~(np.abs(det) > 1e-12 * scale)
    if np.any(bad):
        raise ValueError(f"{int(bad.sum())} degenerate tetrahedra (zero volume), first index "
                         f"{int(np.flatnonzero(bad)[0])}")
    inv = np.linalg.inv(jac)                           # rows: grad lambda_1..3
    grad = np.empty((len(tets), 4, 3))
    grad[:, 1:, :] = inv
    grad[:, 0, :] = -inv.sum(axis=1)
    return grad, np.abs(det) / 6.0


def physical_gradients(grad_ref: np.ndarray, grad_lambda: np.ndarray) -> np.ndarray:
    """(M, Q, nb, 3) physical gradients from reference ones (Q, nb, 4) and grad_lambda (M, 4, 3)."""
    return np.einsum("qbl,mlx->mqbx", grad_ref, grad_lambda, optimize=True)
