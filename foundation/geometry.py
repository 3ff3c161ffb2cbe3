"""Geometry of triangle surfaces and tetrahedra that both halves use: volumes, topology, angles.

Surfaces are `vertices (V, 3) float` with `faces (F, 3) int` (right-hand winding: normals out);
tetrahedral meshes are `points (N, 3) float` with `tets (M, 4) int`. Lengths are in the input's
unit (mm everywhere in KidMesh), volumes in that unit cubed, angles in degrees.
"""
from __future__ import annotations

from typing import Any

import numpy as np
from scipy import sparse
from scipy.sparse.csgraph import connected_components

from foundation.errors import InputError

MAX_EXTENT = 1e12       # bounding-box limit (length units): volumes stay far from float overflow


def face_volume_contributions(vertices: np.ndarray, faces: np.ndarray,
                              centre: np.ndarray | None = None) -> np.ndarray:
    """(F,) signed volume of the tetrahedron (centre, face), by the divergence theorem; their sum
    is the enclosed volume of a closed surface, positive for outward winding. The centre (the
    vertices' mean unless given) only limits round-off."""
    c = np.mean(vertices, axis=0) if centre is None else np.asarray(centre, dtype=float)
    t = vertices[faces] - c
    return np.einsum("ij,ij->i", t[:, 0], np.cross(t[:, 1], t[:, 2])) / 6.0


def signed_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Enclosed volume of a closed triangle surface, positive for outward winding."""
    return float(face_volume_contributions(vertices, faces).sum())


def surface_topology(faces: np.ndarray, n_vertices: int) -> dict[str, Any]:
    """Euler characteristic V - E + F (V: referenced vertices), connected components (faces
    joined through shared vertices), watertightness (every edge in exactly two faces) and
    consistent winding (every directed edge at most once) of a triangle surface."""
    f = np.asarray(faces, dtype=np.int64)
    heads = f.ravel()
    tails = np.roll(f, -1, axis=1).ravel()
    undirected = np.unique(np.minimum(heads, tails) * n_vertices + np.maximum(heads, tails),
                           return_counts=True)[1]
    directed = np.unique(heads * n_vertices + tails, return_counts=True)[1]
    used = np.unique(heads)
    graph = sparse.coo_matrix((np.ones(len(heads), dtype=np.int8), (heads, tails)),
                              shape=(n_vertices, n_vertices))
    _, labels = connected_components(graph, directed=False)
    return {"euler": int(len(used) - len(undirected) + len(f)), "components": int(len(np.unique(labels[used]))),
            "watertight": bool(np.all(undirected == 2)), "oriented": bool(np.all(directed == 1)),
            "unused_vertices": int(n_vertices - len(used))}


def tet_signed_volumes(points: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """(M,) signed volumes det[b-a, c-a, d-a] / 6: positive for positively oriented tetrahedra."""
    a, b, c, d = (points[tets[:, i]] for i in range(4))
    return np.einsum("ij,ij->i", np.cross(b - a, c - a), d - a) / 6.0


def orient_tets_positive(points: np.ndarray, tets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(tets (M, 4) with every tetrahedron positively oriented, (M,) bool: which were swapped);
    a negative one has its vertices 1 and 2 exchanged. The input is not modified."""
    out = np.array(tets, dtype=np.int64, copy=True)
    negative = tet_signed_volumes(points, out) < 0
    out[negative] = out[negative][:, [0, 2, 1, 3]]
    return out, negative


#: The four faces of a tetrahedron (a, b, c, d), each wound so that its normal points out
#: of a positively oriented tetrahedron.
TET_FACES = np.array([[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]])
#: The six (face, face) pairs that meet at the six edges.
TET_FACE_PAIRS = ((0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3))


def tet_face_area_vectors(points: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """(M, 4, 3) twice the area vectors of the four faces (`TET_FACES`), outward for positively
    oriented tetrahedra."""
    p = points[tets]
    return np.stack([np.cross(p[:, b] - p[:, a], p[:, c] - p[:, a]) for a, b, c in TET_FACES], axis=1)


def tet_dihedral_angles_deg(points: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """(M, 6) interior dihedral angles (degrees) of tetrahedra (M, 4) on points (N, 3), for
    either orientation (70.53 for all six of the regular tetrahedron)."""
    normals = tet_face_area_vectors(points, tets)
    normals *= np.sign(tet_signed_volumes(points, tets))[:, None, None]   # outward either way
    normals /= np.maximum(np.linalg.norm(normals, axis=2, keepdims=True), 1e-300)
    cos = np.stack([np.einsum("ij,ij->i", normals[:, a], normals[:, b]) for a, b in TET_FACE_PAIRS], axis=1)
    return 180.0 - np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


# --- input checks ---------------------------------------------------------------------------------
def _real_array(values: Any, what: str) -> np.ndarray:
    """`values` as an array of real numbers (integer or float dtype), or InputError."""
    try:
        arr = np.asarray(values)
    except (ValueError, TypeError) as err:       # ragged nested lists
        raise InputError(f"{what} must be a rectangular array of numbers ({str(err).splitlines()[0][:120]})") from None
    if arr.dtype.kind == "O":
        try:
            arr = arr.astype(np.float64)
        except (ValueError, TypeError):
            raise InputError(f"{what} must hold numbers, found other objects") from None
    if arr.dtype.kind not in "iuf":
        raise InputError(f"{what} must hold real numbers, found values of type {arr.dtype}")
    return arr


def _index(x: Any) -> str:
    return f"{x:.0f}" if abs(float(x)) < 1e12 else f"{float(x):.3g}"


def checked_surface_arrays(vertices: Any, faces: Any) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (V, 3) float64, faces (F, 3) int64) of a triangle surface, or InputError (and
    nothing else) for arrays of the wrong shape or of anything but real numbers, non-finite
    coordinates, bad indices or an extent beyond MAX_EXTENT."""
    v = _real_array(vertices, "vertices")
    f = _real_array(faces, "faces")
    if v.ndim != 2 or v.shape[1] != 3:
        raise InputError(f"vertices must be an (V, 3) array, got shape {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3:
        raise InputError(f"faces must be an (F, 3) array of triangles, got shape {f.shape}")
    if len(f) == 0:
        raise InputError("the surface has no faces")
    if f.dtype.kind == "f" and not (np.isfinite(f).all() and np.all(f == np.round(f))):
        raise InputError("face indices must be integers")
    if f.min() < 0 or f.max() >= len(v):            # compared before the cast: no wrap-around
        raise InputError(f"face indices must lie in [0, {len(v) - 1}], found {_index(f.min())}..{_index(f.max())}")
    v = v.astype(np.float64, copy=False)
    f = f.astype(np.int64, copy=False)
    if not np.all(np.isfinite(v)):
        raise InputError(f"{int((~np.isfinite(v).all(axis=1)).sum())} vertices have NaN or infinite coordinates")
    with np.errstate(over="ignore", invalid="ignore"):
        extent = float(np.ptp(v, axis=0).max()) if len(v) else 0.0
    if not extent <= MAX_EXTENT:
        raise InputError(f"the vertices span {extent:.3g} length units, beyond {MAX_EXTENT:.0e}: not a surface "
                         "in mm (the checks would overflow); check the units")
    return v, f



def degenerate_faces(vertices: np.ndarray, faces: np.ndarray, area_rel: float = 1e-10) -> np.ndarray:
    """(F,) bool: a repeated vertex index, or area <= area_rel * (longest edge)^2."""
    tri = vertices[faces]
    double_area = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    longest_sq = np.max(np.sum((tri - np.roll(tri, 1, axis=1)) ** 2, axis=2), axis=1)
    repeated = (faces[:, 0] == faces[:, 1]) | (faces[:, 1] == faces[:, 2]) | (faces[:, 2] == faces[:, 0])
    return repeated | (0.5 * double_area <= area_rel * longest_sq)


def edge_face_pairs(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The two faces of every edge that has exactly two, for faces (F, 3): (pairs (E, 2) face
    indices, consistent (E,) bool: the two faces run the edge in opposite directions)."""
    f = np.asarray(faces, dtype=np.int64)
    half = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])          # (3F, 2), face i at i, F+i, 2F+i
    _, edge, count = np.unique(np.sort(half, axis=1), axis=0, return_inverse=True, return_counts=True)
    edge = edge.ravel()
    order = np.argsort(edge, kind="stable")
    pair = order[count[edge[order]] == 2].reshape(-1, 2)                       # the two half-edges of an edge
    return pair % len(f), half[pair[:, 0], 0] == half[pair[:, 1], 1]


def sharp_fold_faces(vertices: np.ndarray, faces: np.ndarray, fold_angle_deg: float = 150.0) -> np.ndarray:
    """Sorted indices of the faces on an edge where two consistently oriented faces turn by more
    than `fold_angle_deg` (the sharp folds `foundation.surface_validity.check_surface` counts).
    vertices (V, 3), faces (F, 3); edges of more or fewer than two faces, misoriented pairs and
    degenerate faces are left out (they have their own checks)."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if len(f) == 0:
        return np.zeros(0, dtype=np.int64)
    pairs, consistent = edge_face_pairs(f)
    fa, fb = pairs[consistent, 0], pairs[consistent, 1]
    cross = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    good = ~degenerate_faces(v, f)
    keep = good[fa] & good[fb]
    fa, fb = fa[keep], fb[keep]
    sharp = turns_sharply(cross, fa, fb, fold_angle_deg)
    return np.unique(np.concatenate([fa[sharp], fb[sharp]]))


def turns_sharply(face_cross: np.ndarray, fa: np.ndarray, fb: np.ndarray, fold_angle_deg: float) -> np.ndarray:
    """(E,) bool: the normals of faces fa and fb (E,) turn by more than `fold_angle_deg` against
    each other. face_cross (F, 3): each face's (b - a) x (c - a); no face of a pair may be degenerate."""
    na, nb = face_cross[fa], face_cross[fb]
    cos_turn = np.einsum("ij,ij->i", na, nb) / (np.linalg.norm(na, axis=1) * np.linalg.norm(nb, axis=1))
    return cos_turn < np.cos(np.radians(fold_angle_deg))
