"""An inflow profile given per inlet node in a file: a measured or analytic velocity profile on the caps.

    profile = read_node_profile(FILE)           # format checks, names FILE on any problem
    check_profile_fits(profile, mesh)           # every node on an inlet, every inlet node given

File format, that of svMultiPhysics' 'User_defined' spatial profile (`Spatial_profile_file_path`,
and what `cfd.svmp_export` writes): one line per node, `index value`; `index` is the node's
0-based index in the mesh (GlobalNodeID - 1), `value` the speed INTO the domain along the cap's
normal, in m/s. Blank lines and lines starting with '#' are skipped. The index is the node's
position in the volume mesh file, which in a `kidmesh mesh` directory is GlobalNodeID - 1.

How the solver uses it (`cfd.boundary_conditions.build_dirichlet`): the file gives the vertices;
the rim, which belongs to the wall, is no-slip whatever the file says there (the summary records
the largest speed the file gave on a rim node). Each quadratic edge dof takes the value at its
midpoint of the least-squares quadratic through the vertices of the triangles around its two ends
(`quadratic_midpoint_values`), so that a parabolic profile is imposed exactly and the flux of a
smooth one is right to third order in the edge length; the mean of the two ends, the linear
interpolant, carries a paraboloid's flow only to second order. Used as given, the speeds fix the
flow rate; with a total flow rate as well, they are scaled by one factor to carry it, keeping
the file's shape and its split between inlets.
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from foundation.errors import InputError
from foundation.provenance import sha256_of

if TYPE_CHECKING:
    from cfd.meshdir import TaggedMesh

INDEX_PATTERN = re.compile(r"[0-9]{1,18}")
FORMAT_HINT = ("one line per inlet node, 'index value': the node's 0-based index (GlobalNodeID - 1) and its "
               "inward speed in m/s")


@dataclass(frozen=True)
class NodeProfile:
    """Inward normal speeds at mesh nodes. nodes: (k,) int64, sorted and unique; speeds_m_s: (k,) float64."""

    path: Path
    nodes: np.ndarray
    speeds_m_s: np.ndarray
    sha256: str

    def vertex_speeds(self, n_vertices: int) -> np.ndarray:
        """(n_vertices,) speeds in m/s, nan at the nodes the file does not give."""
        out = np.full(n_vertices, np.nan)
        out[self.nodes] = self.speeds_m_s
        return out

    def record(self) -> dict:
        return {"file": str(self.path), "sha256": self.sha256, "nodes": int(len(self.nodes)),
                "speed_max_m_s": float(self.speeds_m_s.max())}


def _rows(path: Path) -> list[tuple[int, str, str]]:
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as err:
        raise InputError(f"cannot read the inflow profile ({err.__class__.__name__}); give a text file, "
                         f"{FORMAT_HINT}", path) from None
    rows = []
    for number, line in enumerate(text.splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        fields = line.split()
        if len(fields) != 2:
            raise InputError(f"line {number} has {len(fields)} fields, not 2; the format is {FORMAT_HINT}", path)
        rows.append((number, fields[0], fields[1]))
    if not rows:
        raise InputError(f"the inflow profile has no nodes; the format is {FORMAT_HINT}", path)
    return rows


def read_node_profile(path: str | Path) -> NodeProfile:
    """The profile in `path`; InputError naming the file and line on any format problem: not two
    fields, an index that is not a non-negative integer, a value that is not a finite number, a
    node given twice, or a speed that is negative everywhere."""
    path = Path(path)
    if not path.is_file():
        raise InputError("the inflow profile file does not exist; give the path to a text file, "
                         f"{FORMAT_HINT}", path)
    nodes, speeds = [], []
    for number, index, value in _rows(path):
        if not INDEX_PATTERN.fullmatch(index):
            raise InputError(f"line {number}: the node index {index!r} is not a non-negative integer of at most "
                             "18 digits (0-based: GlobalNodeID - 1)", path)
        try:
            speed = float(value)
        except ValueError:
            raise InputError(f"line {number}: the speed {value!r} is not a number (m/s)", path) from None
        if not np.isfinite(speed):
            raise InputError(f"line {number}: the speed {value!r} is not finite", path)
        nodes.append(int(index))
        speeds.append(speed)
    nodes_a, speeds_a = np.asarray(nodes, dtype=np.int64), np.asarray(speeds)
    unique, counts = np.unique(nodes_a, return_counts=True)
    if (counts > 1).any():
        raise InputError(f"node {int(unique[counts > 1][0])} is given {int(counts.max())} times; give each "
                         "node once", path)
    if not (speeds_a > 0).any():
        raise InputError("no node has a positive speed: the values are the speed INTO the domain (m/s), so an "
                         "inflow profile needs positive values", path)
    order = np.argsort(nodes_a)
    return NodeProfile(path, nodes_a[order], speeds_a[order], sha256_of(path))


def check_profile_fits(profile: NodeProfile, mesh: "TaggedMesh") -> None:
    """InputError naming the file unless every node of `profile` is a vertex of an inlet face of
    `mesh` and every inlet vertex off the wall (the rim) has a speed."""
    n = len(mesh.points_mm)
    if profile.nodes[-1] >= n:
        raise InputError(f"node {int(profile.nodes[-1])} is not in the mesh, which has {n} nodes (indices "
                         f"0 to {n - 1}): is the profile for another mesh?", profile.path)
    inlet_ids = [f.id for f in mesh.faces_with_role("inlet")]
    wall_ids = [f.id for f in mesh.faces_with_role("wall")]
    on_inlet = np.unique(mesh.boundary_faces[np.isin(mesh.boundary_face_ids, inlet_ids)])
    on_wall = np.unique(mesh.boundary_faces[np.isin(mesh.boundary_face_ids, wall_ids)])
    foreign = np.setdiff1d(profile.nodes, on_inlet)
    if len(foreign):
        raise InputError(f"{len(foreign)} of its nodes are not on an inlet face (the first: node "
                         f"{int(foreign[0])}): is the profile for another mesh, or are its indices 1-based? "
                         "They are 0-based (GlobalNodeID - 1)", profile.path)
    missing = np.setdiff1d(np.setdiff1d(on_inlet, on_wall), profile.nodes)
    if len(missing):
        raise InputError(f"{len(missing)} inlet nodes off the wall have no speed (the first: node "
                         f"{int(missing[0])}); give every node of every inlet cap", profile.path)


def _plane_coordinates(points: np.ndarray) -> np.ndarray:
    """(n, 2) coordinates of (n, 3) nearly coplanar points in their best-fit plane."""
    centred = points - points.mean(axis=0)
    _, _, axes = np.linalg.svd(centred, full_matrices=False)
    return centred @ axes[:2].T


def quadratic_midpoint_values(points: np.ndarray, triangles: np.ndarray, values: np.ndarray,
                              edges: np.ndarray) -> np.ndarray:
    """(E,) values at the midpoints of `edges` (E, 2) of a flat cap from its vertex `values` (n,).

    points (n, 3) the cap's vertices (any length unit), triangles (K, 3) indexing them. For each
    edge, the least-squares quadratic in the cap's plane through the vertices of every triangle
    touching either end, evaluated at the midpoint; exact for quadratic data. Where that stencil
    cannot fix a quadratic (fewer than 6 vertices, or collinear), the mean of the two ends.
    """
    xy = _plane_coordinates(points)
    n = len(points)
    touching = [[] for _ in range(n)]
    for k, tri in enumerate(triangles):
        for v in tri:
            touching[v].append(k)
    out = 0.5 * (values[edges[:, 0]] + values[edges[:, 1]])
    for e, (a, b) in enumerate(edges):
        stencil = np.unique(triangles[touching[a] + touching[b]])
        if len(stencil) < 6:
            continue
        mid = 0.5 * (xy[a] + xy[b])
        scale = np.linalg.norm(xy[a] - xy[b])
        d = (xy[stencil] - mid) / scale
        basis = np.stack([np.ones(len(d)), d[:, 0], d[:, 1], d[:, 0] ** 2, d[:, 0] * d[:, 1], d[:, 1] ** 2], axis=1)
        coef, _, rank, _ = np.linalg.lstsq(basis, values[stencil], rcond=None)
        if rank == 6:
            out[e] = coef[0]
    return out
