"""Write a flow solution as a results folder (atomically: the folder appears complete or not at all).

    RESDIR/result.vtu      the linear tetrahedral mesh in mm; point data Velocity (m/s, the P2
                           field at the vertices), Pressure (Pa), VelocityMagnitude (m/s),
                           GlobalNodeID (1-based, as in the mesh directory)
    RESDIR/result_p2.vtu   the full P2 field on quadratic tetrahedra (VTK_QUADRATIC_TETRA, 10
                           nodes in VTK order: vertices, then edges 01, 12, 20, 03, 13, 23), mm;
                           Velocity at every P2 node, Pressure (P1, linear along each edge)
    RESDIR/wall.vtp        wall triangles in mm; point data WSS (Pa, area-weighted nodal mean),
                           WSS_magnitude, Pressure; cell data WSS and WSS_magnitude at the
                           triangle centroids, ModelFaceID
    RESDIR/summary.json    the numbers (see cfd.solve), with units and provenance
    RESDIR/faces.json      only for a mesh folder without one (SimVascular's): the faces, their
                           roles and the cap frames the solve computed, as in a mesh directory

Each VTK file carries a field-data string array `units`.
"""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pyvista as pv

from cfd.fem.space import P2P1Space
from cfd.flow_quantities import WallShear
from cfd.meshdir import TaggedMesh
from foundation.atomic import atomic_directory

RESULT_FILE = "result.vtu"
RESULT_P2_FILE = "result_p2.vtu"
WALL_FILE = "wall.vtp"
SUMMARY_FILE = "summary.json"
FACES_RECORD_FILE = "faces.json"

VTK_QUADRATIC_TETRA_ORDER = np.array([0, 1, 2, 3, 4, 7, 5, 6, 8, 9])
"""Columns of `P2P1Space.tet_p2` (edges 01, 02, 03, 12, 13, 23) in VTK's quadratic-tetra order
(edges 01, 12, 20, 03, 13, 23)."""

UNITS = {"coordinates": "mm", "Velocity": "m/s", "VelocityMagnitude": "m/s", "Pressure": "Pa",
         "WSS": "Pa", "WSS_magnitude": "Pa"}


def json_ready(value: Any) -> Any:
    """Recursively turn numpy scalars/arrays into Python numbers/lists; non-finite floats -> None."""
    if isinstance(value, dict):
        return {str(k): json_ready(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_ready(v) for v in value]
    if isinstance(value, np.ndarray):
        return json_ready(value.tolist())
    if isinstance(value, (np.bool_, bool)):
        return bool(value)
    if isinstance(value, (np.integer, int)):
        return int(value)
    if isinstance(value, (np.floating, float)):
        v = float(value)
        return v if math.isfinite(v) else None
    if value is None or isinstance(value, str):
        return value
    return str(value)


def _units_field(dataset, fields: tuple[str, ...]) -> None:
    dataset.field_data["units"] = np.array([f"{k}: {UNITS[k]}" for k in ("coordinates",) + fields])


def linear_grid(mesh: "TaggedMesh", velocity: np.ndarray, pressure: np.ndarray):
    """pyvista UnstructuredGrid of the linear tets (mm) with the vertex values of the solution."""
    n = len(mesh.points_mm)
    cells = np.hstack([np.full((len(mesh.tets), 1), 4), mesh.tets]).ravel()
    grid = pv.UnstructuredGrid(cells, np.full(len(mesh.tets), pv.CellType.TETRA, np.uint8), mesh.points_mm)
    u = np.ascontiguousarray(velocity[:n])
    grid.point_data["Velocity"] = u
    grid.point_data["Pressure"] = np.asarray(pressure, dtype=np.float64)
    grid.point_data["VelocityMagnitude"] = np.linalg.norm(u, axis=1)
    grid.point_data["GlobalNodeID"] = np.arange(1, n + 1, dtype=np.int32)
    _units_field(grid, ("Velocity", "VelocityMagnitude", "Pressure"))
    return grid


def quadratic_grid(space: "P2P1Space", velocity: np.ndarray, pressure: np.ndarray):
    """pyvista UnstructuredGrid of VTK_QUADRATIC_TETRA cells (mm) carrying the whole P2 field."""
    conn = space.tet_p2[:, VTK_QUADRATIC_TETRA_ORDER]
    cells = np.hstack([np.full((len(conn), 1), 10), conn]).ravel()
    grid = pv.UnstructuredGrid(cells, np.full(len(conn), pv.CellType.QUADRATIC_TETRA, np.uint8),
                               space.p2_coords * 1e3)
    p2_pressure = np.concatenate([pressure, 0.5 * (pressure[space.edges[:, 0]] + pressure[space.edges[:, 1]])])
    grid.point_data["Velocity"] = np.ascontiguousarray(velocity)
    grid.point_data["Pressure"] = p2_pressure
    grid.point_data["VelocityMagnitude"] = np.linalg.norm(velocity, axis=1)
    _units_field(grid, ("Velocity", "VelocityMagnitude", "Pressure"))
    return grid


def wall_polydata(mesh: "TaggedMesh", wss: "WallShear", pressure: np.ndarray, face_ids: np.ndarray):
    """pyvista PolyData of the wall triangles (mm) with WSS at nodes and centroids."""
    local = np.searchsorted(wss.nodes, wss.triangles)
    cells = np.hstack([np.full((len(local), 1), 3), local]).ravel()
    poly = pv.PolyData(mesh.points_mm[wss.nodes], cells)
    poly.point_data["WSS"] = wss.node_wss
    poly.point_data["WSS_magnitude"] = np.linalg.norm(wss.node_wss, axis=1)
    poly.point_data["Pressure"] = np.asarray(pressure, dtype=np.float64)[wss.nodes]
    poly.point_data["GlobalNodeID"] = (wss.nodes + 1).astype(np.int32)
    poly.cell_data["WSS"] = wss.tri_wss
    poly.cell_data["WSS_magnitude"] = wss.tri_magnitude
    poly.cell_data["ModelFaceID"] = np.asarray(face_ids, dtype=np.int32)
    _units_field(poly, ("WSS", "WSS_magnitude", "Pressure"))
    return poly


def write_results(out_dir: str | Path, mesh: "TaggedMesh", space: "P2P1Space", velocity: np.ndarray,
                  pressure: np.ndarray, wss: "WallShear", wall_face_ids: np.ndarray,
                  summary: dict[str, Any], *, write_p2: bool = True, faces_record: dict[str, Any] | None = None
                  ) -> Path:
    """Write the four outputs into `out_dir`, replacing it atomically; returns the path.

    velocity (n_p2, 3) m/s, pressure (n_vertices,) Pa; `wall_face_ids` (K,) the ModelFaceID of
    each WSS triangle; `summary` must be JSON-ready after `json_ready`. `faces_record`: also
    write it as RESDIR/faces.json (the faces and frames the solve computed for a mesh folder
    without one, e.g. SimVascular's).
    """
    out_dir = Path(out_dir)
    with atomic_directory(out_dir) as tmp:
        linear_grid(mesh, velocity, pressure).save(tmp / RESULT_FILE)
        if write_p2:
            quadratic_grid(space, velocity, pressure).save(tmp / RESULT_P2_FILE)
        wall_polydata(mesh, wss, pressure, wall_face_ids).save(tmp / WALL_FILE)
        (tmp / SUMMARY_FILE).write_text(json.dumps(json_ready(summary), indent=2, allow_nan=False) + "\n",
                                        encoding="utf-8")
        if faces_record is not None:
            (tmp / FACES_RECORD_FILE).write_text(json.dumps(json_ready(faces_record), indent=2) + "\n",
                                                 encoding="utf-8")
    return out_dir
