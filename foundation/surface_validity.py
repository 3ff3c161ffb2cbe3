"""Is a triangle surface fit to be meshed and simulated?  Topology, orientation and geometry checks.

`check_surface(vertices, faces)` returns a `SurfaceReport`: counts of every defect the paper
tracks (dangling nodes, self-intersecting polygons, highly reflective edges / sharp folds, the
Euler characteristic) plus the checks a tetrahedral mesher needs (closed, manifold, outward,
one genus-0 component, no degenerate faces).  Each failed check becomes one sentence in
`reasons`; `simulation_ready` is true only when none failed: closed, edge- and vertex-manifold,
consistently and outward oriented, one component of genus 0, no degenerate faces, no duplicate
vertices, no self-intersections, no sharp folds.  Dangling vertices are only a note (they are not
part of the surface).

Definitions (V referenced vertices, E undirected edges, F faces; lengths in the input unit, mm):
  watertight              every edge is shared by exactly two faces
  edge_manifold           no edge is shared by more than two faces
  vertex_manifold         the faces around every vertex form one fan (a disk, or a half-disk
                          on a boundary): no two cones touching at a vertex
  consistently_oriented   every edge shared by two faces is traversed in opposite directions
  outward                 closed, consistently oriented, and every component encloses a positive
                          signed volume (right-hand normals point out)
  euler_characteristic    V - E + F;  genus per closed orientable component g = (2 - chi_c) / 2
  degenerate face         repeated vertex index, or area <= degenerate_area_rel * longest edge^2
  duplicate vertex        a vertex at the position of another one (within 1e-10 of the size)
  dangling vertex         referenced by no face
  self-intersecting pair  two faces that are not edge neighbours and share a point that is not a
                          common vertex (exact triangle-triangle test, `foundation.self_intersection`)
  sharp fold              two faces on one edge whose normals turn by more than fold_angle_deg
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
from scipy import sparse
from scipy.sparse.csgraph import connected_components

from foundation.geometry import checked_surface_arrays, degenerate_faces, face_volume_contributions, turns_sharply
from foundation.self_intersection import coincident_vertex_labels, intersecting_pairs_among


@dataclass
class SurfaceReport:
    """Result of `check_surface`; lengths in the input unit (mm), volume mm^3, area mm^2."""

    n_vertices: int
    n_faces: int
    n_edges: int
    watertight: bool
    n_boundary_edges: int
    edge_manifold: bool
    n_nonmanifold_edges: int
    vertex_manifold: bool
    n_nonmanifold_vertices: int
    consistently_oriented: bool
    n_misoriented_edges: int
    outward: bool
    volume: float
    signed_volume: float
    area: float
    euler_characteristic: int
    genus: int | None
    genus_per_component: list[int] | None
    n_components: int
    n_degenerate_faces: int
    n_duplicate_vertices: int
    n_dangling_vertices: int
    n_self_intersecting_pairs: int
    n_sharp_folds: int
    fold_angle_deg: float
    reasons: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    simulation_ready: bool = False

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict (plain Python types)."""
        return asdict(self)


def check_surface(vertices: np.ndarray, faces: np.ndarray, *, fold_angle_deg: float = 150.0,
                  degenerate_area_rel: float = 1e-10) -> SurfaceReport:
    """Check a triangle surface.

    vertices: (V, 3) float, any length unit (world mm in KidMesh).  faces: (F, 3) int indices.
    fold_angle_deg: an edge is a sharp fold when its two face normals turn by more than this.
    degenerate_area_rel: a face is degenerate when area <= degenerate_area_rel * (longest edge)^2.
    Raises InputError (and nothing else) on arrays of the wrong shape or of anything but real
    numbers, non-finite coordinates or bad indices.
    """
    v, f = checked_surface_arrays(vertices, faces)
    n_v, n_f = len(v), len(f)
    scale = float(np.linalg.norm(np.ptp(v, axis=0))) if n_v else 0.0

    referenced = np.zeros(n_v, dtype=bool)
    referenced[f.ravel()] = True
    n_dangling = int(n_v - referenced.sum())

    tri = v[f]                                            # (F, 3, 3)
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area = float(0.5 * np.linalg.norm(cross, axis=1).sum())
    repeated = (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 2] == f[:, 0])
    degenerate = degenerate_faces(v, f, degenerate_area_rel)

    # Topology on the faces that have three distinct vertices.
    tf = f[~repeated]
    topo = _topology(tf, n_v)
    canonical = coincident_vertex_labels(v, scale)
    n_duplicates = int(n_v - len(np.unique(canonical)))

    # Enclosed volume per component (divergence theorem about the centroid, for round-off).
    centre = v[referenced].mean(axis=0) if referenced.any() else np.zeros(3)
    signed_tet = face_volume_contributions(v, tf, centre)
    comp_of_face = topo["vertex_component"][tf[:, 0]] if len(tf) else np.zeros(0, dtype=np.int64)
    comp_volume = np.bincount(comp_of_face, weights=signed_tet, minlength=topo["n_components"])
    signed_volume = float(signed_tet.sum())
    closed_oriented = topo["watertight"] and topo["edge_manifold"] and topo["consistent"]
    outward = bool(closed_oriented and len(tf) > 0 and np.all(comp_volume > 0))

    genus_per = None
    if closed_oriented and topo["n_components"] > 0:
        genus_per = [int(g) for g in (2 - topo["chi_per_component"]) // 2]

    kept = np.flatnonzero(~repeated)                      # topology face index -> input face index
    fa, fb, aligned = topo["pair_faces"]
    n_folds = _sharp_folds(cross, degenerate, kept[fa], kept[fb], aligned, fold_angle_deg)
    n_intersections = len(intersecting_pairs_among(v, f, canonical, degenerate, scale))

    report = SurfaceReport(
        n_vertices=n_v, n_faces=n_f, n_edges=topo["n_edges"],
        watertight=topo["watertight"], n_boundary_edges=topo["n_boundary_edges"],
        edge_manifold=topo["edge_manifold"], n_nonmanifold_edges=topo["n_nonmanifold_edges"],
        vertex_manifold=topo["n_nonmanifold_vertices"] == 0,
        n_nonmanifold_vertices=topo["n_nonmanifold_vertices"],
        consistently_oriented=topo["consistent"], n_misoriented_edges=topo["n_misoriented_edges"],
        outward=outward, volume=abs(signed_volume), signed_volume=signed_volume, area=area,
        euler_characteristic=topo["chi"],
        genus=None if genus_per is None else int(sum(genus_per)), genus_per_component=genus_per,
        n_components=topo["n_components"], n_degenerate_faces=int(degenerate.sum()),
        n_duplicate_vertices=n_duplicates, n_dangling_vertices=n_dangling,
        n_self_intersecting_pairs=n_intersections, n_sharp_folds=n_folds,
        fold_angle_deg=float(fold_angle_deg))
    report.reasons = _reasons(report)
    if n_dangling:
        report.notes.append(f"{_plural(n_dangling, 'vertex is', 'vertices are')} referenced by no face "
                            "(dangling; ignored by meshing)")
    report.simulation_ready = not report.reasons
    return report


# ----------------------------------------------------------------------------------------------
def _topology(tf: np.ndarray, n_v: int) -> dict[str, Any]:
    """Edges, boundary, manifoldness, orientation, components and Euler characteristic."""
    n_tf = len(tf)
    heads = tf.ravel()                                    # half-edge h = 3*face + k: tf[f,k] -> tf[f,k+1]
    tails = np.roll(tf, -1, axis=1).ravel()
    lo, hi = np.minimum(heads, tails), np.maximum(heads, tails)
    key = lo * n_v + hi
    edge_keys, edge_of_half, edge_count = np.unique(key, return_inverse=True, return_counts=True)
    n_edges = len(edge_keys)
    directed_count = np.unique(heads * n_v + tails, return_inverse=True, return_counts=True)
    same_direction = directed_count[2][directed_count[1]] > 1          # (3F,) half-edge repeated
    manifold_pair = edge_count[edge_of_half] == 2
    n_misoriented = int(np.unique(edge_of_half[same_direction & manifold_pair]).size)

    # Pair up the two half-edges of each two-face edge.
    order = np.argsort(edge_of_half, kind="stable")
    grouped_edge = edge_of_half[order]
    first_in_group = np.ones(len(grouped_edge), dtype=bool)
    first_in_group[1:] = grouped_edge[1:] != grouped_edge[:-1]
    start = order[first_in_group]
    two = edge_count == 2
    h1 = start[two]
    h2 = order[np.flatnonzero(first_in_group)[two] + 1]

    # Corner graph: corner 3f+k sits at vertex tf[f,k]; the two faces on an edge join the
    # corners they have at each end of that edge.  One corner-component per vertex = one fan.
    def corners(h: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return h, 3 * (h // 3) + (h % 3 + 1) % 3
    s1, e1 = corners(h1)
    s2, e2 = corners(h2)
    aligned = heads[h1] == heads[h2]
    link_a = np.where(aligned, s2, e2)
    link_b = np.where(aligned, e2, s2)
    rows = np.r_[s1, e1]
    cols = np.r_[link_a, link_b]
    n_corners = 3 * n_tf
    graph = sparse.coo_matrix((np.ones(len(rows), dtype=np.int8), (rows, cols)), shape=(n_corners, n_corners))
    _, corner_label = connected_components(graph, directed=False)
    vertex_label = np.unique(heads.astype(np.int64) * n_corners + corner_label)
    fans_per_vertex = np.bincount(vertex_label // n_corners, minlength=n_v)
    n_nonmanifold_vertices = int((fans_per_vertex > 1).sum())

    # Connected components of the surface (faces joined through shared vertices).
    vgraph = sparse.coo_matrix((np.ones(len(heads), dtype=np.int8), (heads, tails)), shape=(n_v, n_v))
    _, vlabel = connected_components(vgraph, directed=False)
    used = np.zeros(n_v, dtype=bool)
    used[heads] = True
    used_labels, vertex_component = np.unique(vlabel[used], return_inverse=True)
    comp = np.full(n_v, -1, dtype=np.int64)
    comp[used] = vertex_component
    n_components = len(used_labels)
    edge_vertex = (edge_keys // n_v).astype(np.int64)
    chi_c = (np.bincount(comp[used], minlength=n_components)
             - np.bincount(comp[edge_vertex], minlength=n_components)
             + np.bincount(comp[tf[:, 0]], minlength=n_components)) if n_tf else np.zeros(0, np.int64)
    return {
        "n_edges": int(n_edges),
        "n_boundary_edges": int((edge_count == 1).sum()),
        "n_nonmanifold_edges": int((edge_count > 2).sum()),
        "watertight": bool(n_tf > 0 and np.all(edge_count == 2)),
        "edge_manifold": bool(np.all(edge_count <= 2)),
        "consistent": n_misoriented == 0,
        "n_misoriented_edges": n_misoriented,
        "n_nonmanifold_vertices": n_nonmanifold_vertices,
        "n_components": int(n_components),
        "vertex_component": comp,
        "chi": int(used.sum() - n_edges + n_tf),
        "chi_per_component": chi_c.astype(np.int64),
        "pair_faces": (h1 // 3, h2 // 3, aligned),
    }


def _sharp_folds(cross: np.ndarray, degenerate: np.ndarray, fa: np.ndarray, fb: np.ndarray,
                 aligned: np.ndarray, fold_angle_deg: float) -> int:
    """Edges of two consistently oriented, non-degenerate faces whose normals turn > the angle."""
    keep = ~aligned & ~degenerate[fa] & ~degenerate[fb]
    return int(turns_sharply(cross, fa[keep], fb[keep], fold_angle_deg).sum())


# --- reasons -------------------------------------------------------------------------------------
def _plural(n: int, one: str, many: str) -> str:
    return f"{n} {one if n == 1 else many}"


def _reasons(r: SurfaceReport) -> list[str]:
    out = []
    if not r.watertight:
        out.append(f"not watertight: {_plural(r.n_boundary_edges, 'edge is', 'edges are')} used by only one face "
                   f"(the surface has holes)" if r.n_boundary_edges else "not watertight")
    if not r.edge_manifold:
        out.append(f"not edge-manifold: {_plural(r.n_nonmanifold_edges, 'edge is', 'edges are')} shared by "
                   "more than two faces")
    if not r.vertex_manifold:
        out.append(f"not vertex-manifold: {_plural(r.n_nonmanifold_vertices, 'vertex joins', 'vertices join')} "
                   "several separate fans of faces")
    if not r.consistently_oriented:
        out.append(f"inconsistent orientation: {_plural(r.n_misoriented_edges, 'edge is', 'edges are')} "
                   "traversed in the same direction by both faces")
    elif r.watertight and r.edge_manifold and not r.outward:
        out.append(f"oriented inward: a component encloses a negative signed volume "
                   f"(total {r.signed_volume:.6g}); normals must point out")
    if r.n_components != 1:
        out.append(f"{_plural(r.n_components, 'connected component', 'connected components')}; exactly one is required")
    if r.genus is not None and r.genus != 0:
        out.append(f"genus {r.genus} (Euler characteristic {r.euler_characteristic}): handles or tunnels; "
                   "a genus-0 surface is required")
    if r.n_degenerate_faces:
        out.append(f"{_plural(r.n_degenerate_faces, 'degenerate face', 'degenerate faces')} "
                   "(zero area or repeated vertex)")
    if r.n_duplicate_vertices:
        out.append(f"{_plural(r.n_duplicate_vertices, 'duplicate vertex', 'duplicate vertices')} "
                   "at the position of another vertex")
    if r.n_self_intersecting_pairs:
        out.append(f"{_plural(r.n_self_intersecting_pairs, 'pair', 'pairs')} of faces intersect each other")
    if r.n_sharp_folds:
        out.append(f"{_plural(r.n_sharp_folds, 'sharp fold', 'sharp folds')}: adjacent faces whose normals "
                   f"turn by more than {r.fold_angle_deg:g} degrees")
    return out
