"""The Taylor-Hood P2-P1 function space on an affine tetrahedral mesh.

P2 (velocity) dofs: the N mesh vertices first (dof = vertex id), then one per unique edge,
dof = N + edge index, edges numbered in lexicographic order of their sorted vertex pairs.
P1 (pressure) dofs are the vertices. Coordinates are in whatever length unit `points_m` has;
the solver uses metres.
"""
from __future__ import annotations

from functools import cached_property

import numpy as np

from .elements import LOCAL_EDGES, TRIANGLE_EDGES, barycentric_gradients, p2_basis, p2_grad_bary
from .sparsity import ElementPattern


class P2P1Space:
    """P2 velocity / P1 pressure dof maps and element geometry.

    points_m: (N, 3) float64 vertex coordinates (m). tets: (M, 4) int64 vertex ids.
    Attributes: n_vertices, n_edges, n_p2 (= N + E), edges (E, 2) sorted vertex pairs,
    tet_p2 (M, 10) P2 dofs per element (4 vertices, then edges (0,1),(0,2),(0,3),(1,2),(1,3),(2,3)),
    p2_coords (n_p2, 3) node coordinates, volumes (M,) m^3, grad_lambda (M, 4, 3) 1/m.
    """

    def __init__(self, points_m: np.ndarray, tets: np.ndarray) -> None:
        points = np.ascontiguousarray(points_m, dtype=np.float64)
        tets = np.ascontiguousarray(tets, dtype=np.int64)
        if points.ndim != 2 or points.shape[1] != 3 or not np.all(np.isfinite(points)):
            raise ValueError(f"points must be a finite (N, 3) array, got shape {points.shape}")
        if tets.ndim != 2 or tets.shape[1] != 4 or len(tets) == 0:
            raise ValueError(f"tets must be a non-empty (M, 4) array, got shape {tets.shape}")
        if tets.min() < 0 or tets.max() >= len(points):
            raise ValueError(f"tet vertex ids out of range [0, {len(points)})")
        self.points = points
        self.tets = tets
        self.n_vertices = len(points)
        self.grad_lambda, self.volumes = barycentric_gradients(points, tets)

        pairs = np.sort(tets[:, LOCAL_EDGES].reshape(-1, 2), axis=1)
        keys = pairs[:, 0] * self.n_vertices + pairs[:, 1]
        self._edge_keys, inverse = np.unique(keys, return_inverse=True)
        self.edges = np.stack([self._edge_keys // self.n_vertices,
                               self._edge_keys % self.n_vertices], axis=1)
        self.n_edges = len(self.edges)
        self.n_p2 = self.n_vertices + self.n_edges
        self.tet_p2 = np.hstack([tets, self.n_vertices + inverse.reshape(-1, 6)])
        self.p2_coords = np.vstack([points, 0.5 * (points[self.edges[:, 0]] + points[self.edges[:, 1]])])

    @cached_property
    def p2_pattern(self) -> ElementPattern:
        """The CSR pattern of the P2 element matrices (n_p2 square), for the assemblies repeated
        at every Navier-Stokes step."""
        return ElementPattern(self.tet_p2, self.n_p2)

    @property
    def n_tets(self) -> int:
        return len(self.tets)

    @property
    def n_dofs(self) -> int:
        """Total unknowns: 3 velocity components per P2 node plus one pressure per vertex."""
        return 3 * self.n_p2 + self.n_vertices

    def edge_dof(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """P2 dofs of the edges (a[i], b[i]) (vectorised; order of a, b irrelevant).

        Raises KeyError when a pair is not an edge of the mesh.
        """
        a, b = np.asarray(a, dtype=np.int64), np.asarray(b, dtype=np.int64)
        lo, hi = np.minimum(a, b), np.maximum(a, b)
        keys = lo * self.n_vertices + hi
        pos = np.searchsorted(self._edge_keys, keys)
        pos_c = np.minimum(pos, self.n_edges - 1)
        missing = self._edge_keys[pos_c] != keys
        if np.any(missing):
            k = np.flatnonzero(np.ravel(missing))[0]
            raise KeyError(f"({int(np.ravel(lo)[k])}, {int(np.ravel(hi)[k])}) is not an edge of the mesh "
                           f"({int(missing.sum())} such pairs)")
        return self.n_vertices + pos_c

    def face_p2(self, triangles: np.ndarray) -> np.ndarray:
        """(K, 6) P2 dofs of triangles (K, 3): 3 vertices then edges (0,1), (1,2), (2,0)."""
        tri = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
        edges = self.edge_dof(tri[:, TRIANGLE_EDGES[:, 0]], tri[:, TRIANGLE_EDGES[:, 1]])
        return np.hstack([tri, edges])

    @cached_property
    def boundary_triangles(self) -> np.ndarray:
        """(K, 3) triangles that belong to exactly one tetrahedron, wound as local faces
        (1,2,3), (0,3,2), (0,1,3), (0,2,1) of their tetrahedron (outward for positive tets)."""
        keys, _ = self._face_table
        order = self._face_order
        once = np.ones(len(keys), dtype=bool)
        same = keys[1:] == keys[:-1]
        once[1:] &= ~same
        once[:-1] &= ~same
        local = np.array([[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]])
        faces = self.tets[:, local].reshape(-1, 3)
        return faces[np.sort(order[once])]

    @cached_property
    def boundary_p2_dofs(self) -> np.ndarray:
        """Sorted unique P2 dofs on the boundary (vertices and edge midpoints)."""
        return np.unique(self.face_p2(self.boundary_triangles))

    @cached_property
    def _face_table(self) -> tuple[np.ndarray, np.ndarray]:
        """Sorted keys of every (tet, local face) and the vertex opposite each face."""
        n = self.n_vertices
        if n >= 2 ** 21:
            raise ValueError("face lookup supports meshes below 2**21 vertices")
        local = np.array([[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]])
        faces = np.sort(self.tets[:, local].reshape(-1, 3), axis=1)
        keys = (faces[:, 0] * n + faces[:, 1]) * n + faces[:, 2]
        opposite = self.tets.reshape(-1)
        order = np.argsort(keys, kind="stable")
        self._face_order = order
        return keys[order], opposite[order]

    def opposite_vertex(self, triangles: np.ndarray) -> np.ndarray:
        """(K,) vertex of the (first) tetrahedron owning each triangle (K, 3) opposite to it.

        Raises KeyError when a triangle is not a face of the mesh.
        """
        tri = np.sort(np.asarray(triangles, dtype=np.int64).reshape(-1, 3), axis=1)
        n = self.n_vertices
        keys = (tri[:, 0] * n + tri[:, 1]) * n + tri[:, 2]
        table, opposite = self._face_table
        pos = np.minimum(np.searchsorted(table, keys), len(table) - 1)
        missing = table[pos] != keys
        if np.any(missing):
            raise KeyError(f"{int(missing.sum())} triangles are not faces of the mesh, first "
                           f"{tri[np.flatnonzero(missing)[0]].tolist()}")
        return opposite[pos]

    def _check_points(self, tet_ids: np.ndarray, bary: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        tet_ids = np.asarray(tet_ids, dtype=np.int64).ravel()
        bary = np.asarray(bary, dtype=np.float64).reshape(-1, 4)
        if len(tet_ids) != len(bary):
            raise ValueError(f"tet_ids ({len(tet_ids)}) and bary ({len(bary)}) differ in length")
        return tet_ids, bary

    def interpolate_p2(self, u: np.ndarray, tet_ids: np.ndarray, bary: np.ndarray) -> np.ndarray:
        """(n, 3) values of the P2 field u (n_p2, 3) at barycentric points bary (n, 4) of tet_ids (n,)."""
        tet_ids, bary = self._check_points(tet_ids, bary)
        phi = p2_basis(bary)                                  # (n, 10)
        return np.einsum("nk,nka->na", phi, u[self.tet_p2[tet_ids]])

    def velocity_gradient(self, u: np.ndarray, tet_ids: np.ndarray, bary: np.ndarray) -> np.ndarray:
        """(n, 3, 3) gradients grad[i, a, b] = d u_a / d x_b of the P2 field u (n_p2, 3) (1/s for m/s, m)."""
        tet_ids, bary = self._check_points(tet_ids, bary)
        dphi = np.einsum("nkl,nlx->nkx", p2_grad_bary(bary), self.grad_lambda[tet_ids])   # (n, 10, 3)
        return np.einsum("nka,nkb->nab", u[self.tet_p2[tet_ids]], dphi)

    def interpolate_p1(self, p: np.ndarray, tet_ids: np.ndarray, bary: np.ndarray) -> np.ndarray:
        """(n,) values of the P1 field p (n_vertices,) at barycentric points of tet_ids."""
        tet_ids, bary = self._check_points(tet_ids, bary)
        return np.einsum("nk,nk->n", bary, p[self.tets[tet_ids]])
