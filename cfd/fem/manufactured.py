"""Manufactured solutions and structured meshes for verifying the Stokes / Navier-Stokes solver.

`box_mesh` cuts a box into n_x * n_y * n_z cubes of 6 Kuhn tetrahedra each (positively
oriented, no slivers). `TrigFlow` is a smooth exact solution on any domain:

    phi(x) = sin(k1 x + a1) sin(k2 y + a2) sin(k3 z + a3)
    u      = curl (phi, phi, phi) = (d_y phi - d_z phi, d_z phi - d_x phi, d_x phi - d_y phi)
    p      = P0 cos(pi x) cos(pi y) cos(pi z)      (zero mean on the unit cube)

u is divergence-free and an eigenfunction of the Laplacian (Delta u = -|k|^2 u), so the body
forces f = -mu Delta u + grad p (Stokes) and f + rho (u . grad) u (Navier-Stokes, convective
form) are exact closed forms. Units: whatever x, mu, rho carry (SI in the tests).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .quadrature import tet_rule
from .space import P2P1Space

_KUHN = np.array([[0, 4, 6, 7], [0, 4, 5, 7], [0, 2, 6, 7], [0, 2, 3, 7], [0, 1, 5, 7], [0, 1, 3, 7]])
_CORNERS = np.array([[(i >> 2) & 1, (i >> 1) & 1, i & 1] for i in range(8)])


def box_mesh(n: int | tuple[int, int, int], lengths: tuple[float, float, float] = (1.0, 1.0, 1.0),
             origin: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """Structured Kuhn tetrahedral mesh of a box: (points (N, 3), tets (6 n_x n_y n_z, 4))."""
    nx, ny, nz = (n, n, n) if np.isscalar(n) else n
    axes = [np.linspace(o, o + l, k + 1) for o, l, k in zip(origin, lengths, (nx, ny, nz))]
    pts = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    idx = np.arange(len(pts)).reshape(nx + 1, ny + 1, nz + 1)
    i, j, k = (a.ravel() for a in np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij"))
    corner = idx[i[:, None] + _CORNERS[:, 0], j[:, None] + _CORNERS[:, 1], k[:, None] + _CORNERS[:, 2]]  # (C, 8)
    tets = corner[:, _KUHN].reshape(-1, 4).astype(np.int64)
    x = pts[tets]
    vol = np.einsum("ij,ij->i", np.cross(x[:, 1] - x[:, 0], x[:, 2] - x[:, 0]), x[:, 3] - x[:, 0])
    neg = vol < 0
    tets[neg] = tets[neg][:, [0, 2, 1, 3]]
    return pts, tets


@dataclass(frozen=True)
class TrigFlow:
    """The exact solution of the module docstring; k (3,) wave numbers, a (3,) phases (radians)."""

    k: tuple[float, float, float] = (np.pi, 0.8 * np.pi, 0.6 * np.pi)
    a: tuple[float, float, float] = (0.3, 0.7, 0.2)
    velocity_scale: float = 1.0
    pressure_scale: float = 1.0

    def _trig(self, x: np.ndarray):
        k, a = np.asarray(self.k), np.asarray(self.a)
        arg = x * k + a
        return np.sin(arg), np.cos(arg), k

    def _phi_derivatives(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """First (n, 3) and second (n, 3, 3) derivatives of phi."""
        s, c, k = self._trig(x)
        d1 = np.stack([k[0] * c[:, 0] * s[:, 1] * s[:, 2], k[1] * s[:, 0] * c[:, 1] * s[:, 2],
                       k[2] * s[:, 0] * s[:, 1] * c[:, 2]], axis=1)
        d2 = np.empty((len(x), 3, 3))
        for i in range(3):
            for j in range(3):
                fac = [s[:, 0], s[:, 1], s[:, 2]]
                if i == j:
                    fac[i] = -k[i] ** 2 * s[:, i]
                else:
                    fac[i] = k[i] * c[:, i]
                    fac[j] = k[j] * c[:, j]
                d2[:, i, j] = fac[0] * fac[1] * fac[2]
        return d1, d2

    def velocity(self, x: np.ndarray) -> np.ndarray:
        """(n, 3) exact velocity at points (n, 3)."""
        d1, _ = self._phi_derivatives(np.asarray(x, dtype=np.float64).reshape(-1, 3))
        u = np.stack([d1[:, 1] - d1[:, 2], d1[:, 2] - d1[:, 0], d1[:, 0] - d1[:, 1]], axis=1)
        return self.velocity_scale * u

    def velocity_gradient(self, x: np.ndarray) -> np.ndarray:
        """(n, 3, 3) exact grad[i, a, b] = d u_a / d x_b."""
        _, d2 = self._phi_derivatives(np.asarray(x, dtype=np.float64).reshape(-1, 3))
        g = np.stack([d2[:, 1, :] - d2[:, 2, :], d2[:, 2, :] - d2[:, 0, :], d2[:, 0, :] - d2[:, 1, :]], axis=1)
        return self.velocity_scale * g

    def pressure(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64).reshape(-1, 3)
        return self.pressure_scale * np.prod(np.cos(np.pi * x), axis=1)

    def pressure_gradient(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64).reshape(-1, 3)
        c, s = np.cos(np.pi * x), np.sin(np.pi * x)
        g = np.stack([-np.pi * s[:, 0] * c[:, 1] * c[:, 2], -np.pi * c[:, 0] * s[:, 1] * c[:, 2],
                      -np.pi * c[:, 0] * c[:, 1] * s[:, 2]], axis=1)
        return self.pressure_scale * g

    def stokes_force(self, mu: float):
        """Callable x (n, 3) -> f (n, 3) = -mu Delta u + grad p."""
        ksq = float(np.sum(np.square(self.k)))
        return lambda x: mu * ksq * self.velocity(x) + self.pressure_gradient(x)

    def navier_stokes_force(self, mu: float, rho: float):
        """Callable x -> f = -mu Delta u + rho (u . grad) u + grad p."""
        stokes = self.stokes_force(mu)

        def force(x):
            u, g = self.velocity(x), self.velocity_gradient(x)
            return stokes(x) + rho * np.einsum("nab,nb->na", g, u)
        return force


def error_norms(space: P2P1Space, velocity: np.ndarray, pressure: np.ndarray, exact: TrigFlow,
                degree: int = 6) -> dict[str, float]:
    """L2 velocity, H1-seminorm velocity and L2 pressure errors (pressure means removed).

    velocity (n_p2, 3), pressure (n_vertices,); integrals with a tetrahedron rule of `degree`.
    """
    bary, w = tet_rule(degree)
    m, q = space.n_tets, len(w)
    tet_ids = np.repeat(np.arange(m), q)
    b = np.tile(bary, (m, 1))
    x = np.einsum("nl,nlx->nx", b, space.points[space.tets[tet_ids]])
    dv = (w[None, :] * space.volumes[:, None]).ravel()
    vol = dv.sum()
    eu = space.interpolate_p2(velocity, tet_ids, b) - exact.velocity(x)
    eg = space.velocity_gradient(velocity, tet_ids, b) - exact.velocity_gradient(x)
    ph, pe = space.interpolate_p1(pressure, tet_ids, b), exact.pressure(x)
    ep = (ph - dv @ ph / vol) - (pe - dv @ pe / vol)
    return {"velocity_l2": float(np.sqrt(dv @ np.sum(eu ** 2, axis=1))),
            "velocity_h1": float(np.sqrt(dv @ np.sum(eg ** 2, axis=(1, 2)))),
            "pressure_l2": float(np.sqrt(dv @ ep ** 2)),
            "velocity_l2_norm": float(np.sqrt(dv @ np.sum(exact.velocity(x) ** 2, axis=1)))}
