"""A sample's surface carried onto the base volume mesh: the same tetrahedra and caps, moved.

A sample differs from the surface by a smooth displacement of its vertices (`ensemble.Sample`).
Instead of capping and tetrahedralising every sample again, the base mesh follows it:
1. every wall node takes the displacement of its closest point on the surface (barycentric
   interpolation of the vertex displacements on the nearest triangle);
2. every cap's inner nodes take the harmonic extension over the cap (P1 on its triangles) of its
   rim's displacement: a linear displacement keeps the cap planar, a smooth one nearly so (the
   solver's inflow profile is computed on the cap's own triangles and refuses an inlet whose
   vertices leave its mean plane by 0.2 of its radius; a sample that bends a cap by 0.9 of that
   is redrawn);
3. the interior follows by a harmonic extension of the boundary's displacement (one P1 Laplace
   problem per coordinate) whose element weights are the inverse of the base tetrahedron
   volumes, so that small tetrahedra, where the mesh is fine near caps and narrow tubes, move
   nearly rigidly (Jacobian stiffening).
Steps 1 and 2 carry a linear displacement (a translation, a scaling) exactly to the boundary,
which alone defines the lumen; the interior nodes only need to stay well shaped.
A moved tetrahedron collapses when its mean-ratio quality (12 (3V)^(2/3) / sum of squared edges:
1 for the regular tetrahedron, <= 0 when turned over) falls below `MIN_QUALITY` and below half its
base quality. fTetWild leaves flat tetrahedra whose four nodes all lie on the wall (slivers
within its envelope); the wall's own displacement can turn one over, and no interior node can
help it. Such a sliver is peeled: it is removed, and the faces it hid become wall (the lumen
loses a volume of the order of the envelope's width times its area). Any other collapse, or a
collapsing sliver on a cap, means the base mesh cannot follow that sample (`MorphFailed`; the
ensemble then draws again).

Compared with remeshing, nothing but the geometry changes between samples: no fTetWild run, the
caps are the base mesh's own, and the mesher's run-to-run spread (benchmarks/results_determinism.md)
does not enter the band. Lengths in mm.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import scipy.sparse as sp
import trimesh
from scipy.sparse.linalg import splu

from cfd.boundary_conditions import MAX_CAP_NONPLANARITY, cap_frame
from cfd.fem.assembly import scatter
from cfd.fem.elements import barycentric_gradients
from cfd.meshdir import TaggedMesh, boundary_faces_of_tets
from cfd.surface_faces import triangle_areas
from foundation.errors import ComputationError
from foundation.geometry import tet_signed_volumes

MIN_QUALITY = 0.05     # mean ratio of a tetrahedron with a dihedral angle of a few degrees


class MorphFailed(ComputationError):
    """The base mesh cannot follow this sample without collapsing a tetrahedron."""


def surface_displacement_at(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray,
                            displacement: np.ndarray) -> np.ndarray:
    """(n, 3) mm: the displacement (V, 3) of the surface (vertices (V, 3) mm, faces (F, 3))
    interpolated at its closest point to each of `points` (n, 3) mm."""
    surface = trimesh.Trimesh(vertices, faces, process=False)
    closest, _, triangle = trimesh.proximity.closest_point(surface, points)
    corners = faces[triangle]
    bary = trimesh.triangles.points_to_barycentric(vertices[corners], closest)
    return np.einsum("nk,nkd->nd", np.clip(bary, 0.0, 1.0) / np.clip(bary, 0.0, 1.0).sum(axis=1, keepdims=True),
                     displacement[corners])


def _triangle_laplacian(points: np.ndarray, triangles: np.ndarray) -> sp.csr_matrix:
    """(N, N) P1 Laplacian of a triangle surface (cotangent weights) on `points` (N, 3)."""
    p = points[triangles]                                       # (m, 3 corners, 3)
    rows, cols, weights = [], [], []
    for k in range(3):                                          # the edge opposite corner k
        i, j = (k + 1) % 3, (k + 2) % 3
        a, b = p[:, i] - p[:, k], p[:, j] - p[:, k]
        cot = np.einsum("md,md->m", a, b) / np.maximum(np.linalg.norm(np.cross(a, b), axis=1), 1e-300)
        rows += [triangles[:, i], triangles[:, j]]
        cols += [triangles[:, j], triangles[:, i]]
        weights += [-0.5 * cot, -0.5 * cot]
    off = sp.coo_matrix((np.concatenate(weights), (np.concatenate(rows), np.concatenate(cols))),
                        shape=(len(points),) * 2).tocsr()
    return off - sp.diags(np.asarray(off.sum(axis=1)).ravel())


def mean_ratio(points: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """(M,) mean-ratio quality 12 (3 V)^(2/3) / sum of the squared edge lengths of each
    tetrahedron (points (N, 3) mm, tets (M, 4)), signed by its volume V: 1 regular, 0 flat."""
    p = points[tets]
    volume = tet_signed_volumes(points, tets)
    squares = sum(((p[:, i] - p[:, j]) ** 2).sum(axis=1) for i in range(4) for j in range(i + 1, 4))
    return 12.0 * np.cbrt(3.0 * volume) ** 2 / squares * np.sign(volume)


def _stiffened_laplacian(points: np.ndarray, tets: np.ndarray) -> sp.csr_matrix:
    """(N, N) P1 Laplacian with element weights 1 / |T| (the integrand grad . grad x |T| / |T|)."""
    grads, _ = barycentric_gradients(points, tets)
    local = np.einsum("mkx,mlx->mkl", grads, grads)
    return scatter(local, tets, tets, (len(points), len(points)))


def _extend(laplacian: sp.csr_matrix, fixed: np.ndarray, values: np.ndarray) -> np.ndarray:
    """(N, 3) harmonic extension of `values` (N, 3) given at the `fixed` nodes (N,) bool."""
    free = ~fixed
    out = values.copy()
    if free.any():
        solve = splu(laplacian[free][:, free].tocsc())
        out[free] = solve.solve(-(laplacian[free][:, fixed] @ values[fixed]))
    return out


def morphed_mesh(mesh: TaggedMesh, vertices: np.ndarray, faces: np.ndarray, moved_vertices: np.ndarray) -> TaggedMesh:
    """The base `mesh` (world mm) moved to follow the surface (vertices (V, 3), faces (F, 3) mm)
    displaced to `moved_vertices` (V, 3) (module docstring), with its faces' areas, centroids and
    radii recomputed. MorphFailed when a tetrahedron would collapse."""
    points = mesh.points_mm
    caps = [f for f in mesh.faces if f.role != "wall"]
    wall_ids = [f.id for f in mesh.faces if f.role == "wall"]
    boundary = np.zeros(len(points), dtype=bool)
    boundary[mesh.boundary_faces.ravel()] = True
    wall = np.zeros(len(points), dtype=bool)
    wall[mesh.boundary_faces[np.isin(mesh.boundary_face_ids, wall_ids)].ravel()] = True
    u = np.zeros_like(points)
    u[wall] = surface_displacement_at(points[wall], vertices, faces, moved_vertices - vertices)
    for cap in caps:        # the rim moves with the wall; projecting it onto a plane would shear the cells beside it
        triangles = mesh.triangles_of(cap.id)
        nodes = np.unique(triangles)
        rim = wall[nodes]
        if not rim.any():
            raise MorphFailed(f"cap {cap.name} does not meet the wall")
        u[nodes] = _extend(_triangle_laplacian(points, triangles)[nodes][:, nodes], rim, u[nodes])
    u = _extend(_stiffened_laplacian(points, mesh.tets), boundary, u)
    moved = points + u
    quality = mean_ratio(moved, mesh.tets)
    collapsed = quality < np.minimum(MIN_QUALITY, 0.5 * mean_ratio(points, mesh.tets))
    peeled = 0
    if collapsed.any():
        mesh, peeled = _peeled(mesh, collapsed, boundary, wall_ids, quality)
    for cap in caps:        # the solver refuses an inlet off its plane; a sample that bends one is redrawn
        _, _, off_plane = cap_frame(moved, mesh.triangles_of(cap.id))
        if not off_plane <= 0.9 * MAX_CAP_NONPLANARITY:
            raise MorphFailed(f"the base mesh cannot follow this offset: cap {cap.name} would bend off its plane "
                              f"({off_plane:.2f} x its equivalent radius; limit {0.9 * MAX_CAP_NONPLANARITY:.2g})")
    infos = []
    for info in mesh.faces:
        tris = mesh.triangles_of(info.id)
        area = float(triangle_areas(moved, tris).sum())
        centroid = moved[tris].mean(axis=(0, 1)) if info.role == "wall" else \
            (triangle_areas(moved, tris)[:, None] * moved[tris].mean(axis=1)).sum(axis=0) / area
        infos.append(replace(info, area_mm2=area, centroid=[float(c) for c in centroid],
                             radius_mm=0.0 if info.role == "wall" else float(np.sqrt(area / np.pi))))
    return replace(mesh, points_mm=moved, faces=infos, provenance={"peeled_wall_slivers": peeled})


def _peeled(mesh: TaggedMesh, collapsed: np.ndarray, boundary: np.ndarray, wall_ids: list[int],
            quality: np.ndarray) -> tuple[TaggedMesh, int]:
    """(mesh without the `collapsed` (M,) tetrahedra, their count) when every one is a wall sliver:
    all four nodes on the boundary (`boundary` (N,)), at least one face on the wall and none on a
    cap; the faces they hid are tagged wall. MorphFailed otherwise (module docstring)."""
    tets = mesh.tets
    owned = np.isin(mesh.boundary_face_tets, np.flatnonzero(collapsed))
    on_cap = np.zeros(len(tets), dtype=bool)
    on_cap[mesh.boundary_face_tets[owned & ~np.isin(mesh.boundary_face_ids, wall_ids)]] = True
    on_wall = np.zeros(len(tets), dtype=bool)
    on_wall[mesh.boundary_face_tets[owned & np.isin(mesh.boundary_face_ids, wall_ids)]] = True
    sliver = collapsed & boundary[tets].all(axis=1) & on_wall & ~on_cap
    if not np.array_equal(sliver, collapsed):
        bad = collapsed & ~sliver
        raise MorphFailed(f"the base mesh cannot follow this offset: {int(bad.sum())} tetrahedra that are not wall "
                          f"slivers would collapse (mean-ratio quality down to {quality[bad].min():.3g}, limit "
                          f"{MIN_QUALITY:g})")
    kept = tets[~collapsed]
    if len(np.unique(kept)) != len(mesh.points_mm):
        raise MorphFailed("the base mesh cannot follow this offset: peeling its collapsed wall slivers would "
                          "leave a node without a tetrahedron")
    faces, owners = boundary_faces_of_tets(kept)
    tag = {tuple(k): i for k, i in zip(np.sort(mesh.boundary_faces, axis=1).tolist(), mesh.boundary_face_ids.tolist())}
    wall_id = wall_ids[0]
    ids = np.array([tag.get(tuple(k), wall_id) for k in np.sort(faces, axis=1).tolist()], dtype=np.int64)
    return replace(mesh, tets=kept, boundary_faces=faces, boundary_face_ids=ids, boundary_face_tets=owners), \
        int(collapsed.sum())
