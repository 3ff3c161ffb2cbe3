"""The mesh directory: a tagged tetrahedral mesh in the svMultiPhysics layout.

    MESHDIR/mesh-complete.mesh.vtu       tetrahedra; point data GlobalNodeID (1-based),
                                         cell data GlobalElementID (1-based), ModelRegionID
    MESHDIR/mesh-complete.exterior.vtp   every boundary triangle; GlobalNodeID, GlobalElementID
                                         (the tetrahedron it bounds), ModelFaceID
    MESHDIR/mesh-surfaces/<face>.vtp     one file per face, same arrays
    MESHDIR/walls_combined.vtp           every wall triangle
    MESHDIR/faces.json                   {"units": "mm", "faces": [{name, id, role, area_mm2,
                                          centroid, normal, radius_mm}, ...], "provenance": ...}

Coordinates are world RAS millimetres. Tetrahedra are positively oriented and boundary
triangles are wound so that their right-hand normal points out of the domain.
"""
from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyvista as pv

from foundation.atomic import atomic_directory
from foundation.errors import InputError
from foundation.geometry import TET_FACES, orient_tets_positive, tet_signed_volumes
from foundation.json_file import read_json
from foundation.vtk_read import quiet_read

ROLES = ("wall", "inlet", "outlet")
VOLUME_FILE = "mesh-complete.mesh.vtu"
EXTERIOR_FILE = "mesh-complete.exterior.vtp"
SURFACES_DIR = "mesh-surfaces"
WALLS_FILE = "walls_combined.vtp"
FACES_FILE = "faces.json"
FACE_NAME_PATTERN = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]{0,63}$")


@dataclass
class FaceInfo:
    """One tagged boundary face (a cap or the wall); lengths in mm."""

    name: str
    id: int
    role: str
    area_mm2: float
    centroid: list[float]
    normal: list[float]
    radius_mm: float

    def as_dict(self) -> dict[str, Any]:
        return {"name": self.name, "id": int(self.id), "role": self.role,
                "area_mm2": float(self.area_mm2), "centroid": [float(c) for c in self.centroid],
                "normal": [float(c) for c in self.normal], "radius_mm": float(self.radius_mm)}


@dataclass
class TaggedMesh:
    """A tetrahedral mesh with tagged boundary triangles.

    points_mm: (N, 3) float64, world mm. tets: (M, 4) int64, positively oriented.
    boundary_faces: (K, 3) int64, outward wound. boundary_face_ids: (K,) int64 ModelFaceID.
    boundary_face_tets: (K,) int64, 0-based index of the tetrahedron each triangle bounds.
    """

    points_mm: np.ndarray
    tets: np.ndarray
    boundary_faces: np.ndarray
    boundary_face_ids: np.ndarray
    boundary_face_tets: np.ndarray
    faces: list[FaceInfo]
    provenance: dict[str, Any] = field(default_factory=dict)

    def face(self, name: str) -> FaceInfo:
        for info in self.faces:
            if info.name == name:
                return info
        raise KeyError(name)

    def faces_with_role(self, role: str) -> list[FaceInfo]:
        return [info for info in self.faces if info.role == role]

    def triangles_of(self, face_id: int) -> np.ndarray:
        """(k, 3) boundary triangles tagged `face_id`."""
        return self.boundary_faces[self.boundary_face_ids == face_id]


def boundary_faces_of_tets(tets: np.ndarray, points: np.ndarray | None = None
                           ) -> tuple[np.ndarray, np.ndarray]:
    """Triangles that belong to exactly one tetrahedron.

    Returns (faces (K,3), owner tet (K,)). For positively oriented tets the faces are wound with
    outward normals (local faces `foundation.geometry.TET_FACES`). If `points` is given the
    orientation of each tet is checked and its faces flipped where the tet is negative.
    """
    tets = np.asarray(tets, dtype=np.int64)
    all_faces = tets[:, TET_FACES].reshape(-1, 3)
    owner = np.repeat(np.arange(len(tets)), 4)
    if points is not None:
        negative = np.repeat(tet_signed_volumes(points, tets) < 0, 4)
        all_faces[negative] = all_faces[negative][:, ::-1]
    key = np.sort(all_faces, axis=1)
    _, inverse, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    once = counts[inverse.ravel()] == 1
    return all_faces[once], owner[once]


def _polydata(points_mm: np.ndarray, tris: np.ndarray, tet_index: np.ndarray, face_ids: np.ndarray):
    used, local = np.unique(tris, return_inverse=True)
    local = local.reshape(-1, 3)
    cells = np.hstack([np.full((len(local), 1), 3), local]).ravel()
    poly = pv.PolyData(points_mm[used], cells)
    poly.point_data["GlobalNodeID"] = (used + 1).astype(np.int32)
    poly.cell_data["GlobalElementID"] = (tet_index + 1).astype(np.int32)
    poly.cell_data["ModelFaceID"] = face_ids.astype(np.int32)
    return poly


def write_mesh_dir(mesh: TaggedMesh, out_dir: str | Path) -> Path:
    """Write `mesh` in the layout above, atomically (a partial folder never appears)."""
    out_dir = Path(out_dir)
    with atomic_directory(out_dir) as tmp:
        cells = np.hstack([np.full((len(mesh.tets), 1), 4), mesh.tets]).ravel()
        grid = pv.UnstructuredGrid(cells, np.full(len(mesh.tets), pv.CellType.TETRA, np.uint8),
                                   mesh.points_mm)
        grid.point_data["GlobalNodeID"] = np.arange(1, len(mesh.points_mm) + 1, dtype=np.int32)
        grid.cell_data["GlobalElementID"] = np.arange(1, len(mesh.tets) + 1, dtype=np.int32)
        grid.cell_data["ModelRegionID"] = np.ones(len(mesh.tets), dtype=np.int32)
        grid.save(tmp / VOLUME_FILE)
        _polydata(mesh.points_mm, mesh.boundary_faces, mesh.boundary_face_tets,
                  mesh.boundary_face_ids).save(tmp / EXTERIOR_FILE)
        (tmp / SURFACES_DIR).mkdir()
        walls = np.zeros(len(mesh.boundary_faces), dtype=bool)
        for info in mesh.faces:
            sel = mesh.boundary_face_ids == info.id
            walls |= sel & (info.role == "wall")
            _polydata(mesh.points_mm, mesh.boundary_faces[sel], mesh.boundary_face_tets[sel],
                      mesh.boundary_face_ids[sel]).save(tmp / SURFACES_DIR / f"{info.name}.vtp")
        _polydata(mesh.points_mm, mesh.boundary_faces[walls], mesh.boundary_face_tets[walls],
                  mesh.boundary_face_ids[walls]).save(tmp / WALLS_FILE)
        record = {"units": "mm", "faces": [f.as_dict() for f in mesh.faces],
                  "counts": {"points": int(len(mesh.points_mm)), "tetrahedra": int(len(mesh.tets)),
                             "boundary_triangles": int(len(mesh.boundary_faces))},
                  "provenance": mesh.provenance}
        (tmp / FACES_FILE).write_text(json.dumps(record, indent=2), encoding="utf-8")
    return out_dir


def _parse_faces(record: Any, path: Path) -> list[FaceInfo]:
    """The faces of a parsed faces.json `record` (read from `path`), checked."""
    if not isinstance(record, dict) or not isinstance(record.get("faces"), list) or not record["faces"]:
        raise InputError("expected an object with a non-empty 'faces' list", path)
    if record.get("units", "mm") != "mm":
        raise InputError(f"units must be 'mm', found {record.get('units')!r}", path)
    faces: list[FaceInfo] = []
    keys = ("name", "id", "role", "area_mm2", "centroid", "normal", "radius_mm")
    for i, entry in enumerate(record["faces"]):
        if not isinstance(entry, dict) or any(k not in entry for k in keys):
            raise InputError(f"face {i} must have the keys {', '.join(keys)}", path)
        if entry["role"] not in ROLES:
            raise InputError(f"face {entry['name']!r} has unknown role {entry['role']!r} "
                             f"(expected one of {', '.join(ROLES)})", path)
        if not isinstance(entry["name"], str) or not FACE_NAME_PATTERN.match(entry["name"]):
            raise InputError(f"face {i} has an unsafe or empty name {entry['name']!r}", path)
        if not isinstance(entry["id"], int) or entry["id"] < 1:
            raise InputError(f"face {entry['name']!r} must have a positive integer id", path)
        faces.append(FaceInfo(**{k: entry[k] for k in keys}))
    names = [f.name for f in faces]
    ids = [f.id for f in faces]
    if len(set(names)) != len(names) or len(set(ids)) != len(ids):
        raise InputError("face names and ids must be unique", path)
    roles = {f.role for f in faces}
    for needed in ("inlet", "outlet"):
        if needed not in roles:
            raise InputError(f"no face with role '{needed}': a flow problem needs at least one", path)
    return faces


def read_vtk_dataset(path: Path):
    """The VTK dataset in `path`; InputError naming it when it is unreadable or empty."""
    try:
        data = quiet_read(path)
    except Exception as err:  # VTK raises bare exceptions on corrupt XML
        raise InputError(f"cannot read the file ({err})", path) from None
    if data is None or data.n_points == 0:
        raise InputError("cannot read the file: empty or not a valid VTK XML file", path)
    return data


def read_volume_mesh(path: Path, reorder_inverted: bool = False) -> tuple[np.ndarray, np.ndarray, int, pv.UnstructuredGrid]:
    """(points (N, 3) mm, tets (M, 4), how many were re-ordered, the grid) of a volume mesh file:
    linear tetrahedra only, finite coordinates, no degenerate tetrahedron; an inverted one is
    an error, or, with `reorder_inverted`, re-ordered (another tool's convention)."""
    if not path.is_file():
        raise InputError("missing file of the mesh directory", path)
    grid = read_vtk_dataset(path)
    if not isinstance(grid, pv.UnstructuredGrid):
        raise InputError("cannot read the volume mesh: not an unstructured grid", path)
    if grid.n_cells == 0 or not np.all(grid.celltypes == pv.CellType.TETRA):
        raise InputError("the volume mesh must contain only linear tetrahedra (and at least one)", path)
    points = np.asarray(grid.points, dtype=np.float64)
    if not np.all(np.isfinite(points)):
        raise InputError("the volume mesh has NaN or infinite coordinates", path)
    tets = grid.cells.reshape(-1, 5)[:, 1:].astype(np.int64)
    volumes = tet_signed_volumes(points, tets)
    scale = np.mean(np.abs(volumes)) if len(volumes) else 0.0
    degenerate = np.abs(volumes) <= 1e-12 * max(scale, 1e-300)
    if np.any(degenerate):
        raise InputError(f"{int(degenerate.sum())} degenerate (zero-volume) tetrahedra", path)
    reordered = 0
    if np.any(volumes < 0):
        if not reorder_inverted:
            raise InputError(f"{int((volumes < 0).sum())} inverted tetrahedra (negative volume)", path)
        tets, negative = orient_tets_positive(points, tets)
        reordered = int(negative.sum())
    return points, tets, reordered, grid


def read_faces(mesh_dir: str | Path) -> list[FaceInfo]:
    """The checked faces of a mesh directory's faces.json alone (no volume mesh read): names,
    roles, cap centroids (world mm). Raises InputError naming the file and the problem."""
    mesh_dir = Path(mesh_dir)
    if not mesh_dir.is_dir():
        raise InputError("mesh directory does not exist" if not mesh_dir.exists()
                         else "not a mesh directory (it is a file)", mesh_dir)
    record = read_json(mesh_dir / FACES_FILE, FACES_FILE, missing_hint="not a mesh directory of `kidmesh mesh`")
    return _parse_faces(record, mesh_dir / FACES_FILE)


def read_mesh_dir(mesh_dir: str | Path) -> TaggedMesh:
    """Read and check a mesh directory. Raises InputError naming the file and the problem:
    missing files, unknown roles, no inlet or outlet, NaN coordinates, degenerate or inverted
    tetrahedra, untagged or doubly tagged boundary triangles, ids absent from faces.json."""
    mesh_dir = Path(mesh_dir)
    if mesh_dir.exists() and not mesh_dir.is_dir():
        raise InputError("not a mesh directory (it is a file)", mesh_dir)
    if not mesh_dir.is_dir():
        raise InputError("mesh directory does not exist", mesh_dir)
    record = read_json(mesh_dir / FACES_FILE, FACES_FILE,
                       missing_hint="not a mesh directory of `kidmesh mesh`; for a SimVascular mesh-complete "
                                    "folder, name its faces' roles with --inlet-face NAME and --outlet-face NAME")
    faces = _parse_faces(record, mesh_dir / FACES_FILE)
    vol_path, ext_path = mesh_dir / VOLUME_FILE, mesh_dir / EXTERIOR_FILE
    for p in (vol_path, ext_path):
        if not p.is_file():
            raise InputError("missing file of the mesh directory", p)
    points, tets, _, _ = read_volume_mesh(vol_path)
    exterior = read_vtk_dataset(ext_path)
    if not isinstance(exterior, pv.PolyData):
        raise InputError("cannot read the exterior surface: not a polygonal surface", ext_path)
    if "ModelFaceID" not in exterior.cell_data or "GlobalNodeID" not in exterior.point_data:
        raise InputError("exterior surface lacks ModelFaceID or GlobalNodeID", ext_path)
    ext_tris = exterior.faces.reshape(-1, 4)[:, 1:]
    ext_global = np.asarray(exterior.point_data["GlobalNodeID"], dtype=np.int64) - 1
    if ext_global.min() < 0 or ext_global.max() >= len(points):
        raise InputError("GlobalNodeID out of range of the volume mesh", ext_path)
    ext_faces = ext_global[ext_tris]
    ext_ids = np.asarray(exterior.cell_data["ModelFaceID"], dtype=np.int64)
    known = {f.id for f in faces}
    unknown = sorted(set(ext_ids.tolist()) - known)
    if unknown:
        raise InputError(f"ModelFaceID {unknown} not listed in faces.json", ext_path)
    bfaces, owners = boundary_faces_of_tets(tets)
    key_b = {tuple(sorted(f)): i for i, f in enumerate(bfaces.tolist())}
    order = np.full(len(bfaces), -1, dtype=np.int64)
    for j, tri in enumerate(ext_faces.tolist()):
        i = key_b.get(tuple(sorted(tri)))
        if i is None:
            raise InputError(f"exterior triangle {j} is not a boundary face of the volume mesh", ext_path)
        if order[i] != -1:
            raise InputError(f"boundary triangle {i} is tagged twice", ext_path)
        order[i] = j
    if np.any(order < 0):
        raise InputError(f"{int((order < 0).sum())} boundary triangles of the volume mesh carry no tag",
                         ext_path)
    return TaggedMesh(points_mm=points, tets=tets, boundary_faces=bfaces,
                      boundary_face_ids=ext_ids[order], boundary_face_tets=owners, faces=faces,
                      provenance=record.get("provenance", {}))
