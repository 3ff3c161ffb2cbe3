"""A SimVascular `mesh-complete/` folder as a tagged mesh: the roles from the command line, the cap
frames computed here.

SimVascular (and svMultiPhysics' examples) write a mesh as

    FOLDER/mesh-complete.mesh.vtu        tetrahedra, point data GlobalNodeID
    FOLDER/mesh-surfaces/<face>.vtp      one file per face: its triangles, point data GlobalNodeID
                                         (the volume's node ids)

with no roles and no frames (`mesh-complete.exterior.vtp` and `walls_combined.vtp`, if present, are
not needed). `read_simvascular_dir(FOLDER, inlets, outlets)` tags every boundary triangle of the
volume with the face whose file holds it, gives the named faces their roles (every other face is a
wall), and measures each cap: area, area-weighted centroid and outward normal, equivalent radius
sqrt(area / pi). It refuses a face name that is not a file, a boundary triangle in no face or in
two, and a face triangle that is not on the boundary. Tetrahedra wound the other way (another
tool's convention) are re-ordered, not refused. Coordinates must be millimetres, as in ours.
"""
from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pyvista as pv

from cfd.meshdir import (FACE_NAME_PATTERN, SURFACES_DIR, VOLUME_FILE, FaceInfo, TaggedMesh, boundary_faces_of_tets,
                         read_volume_mesh, read_vtk_dataset)
from foundation.errors import InputError
from foundation.surface_read import size_problem


def face_files(folder: Path) -> list[Path]:
    """The face files of the folder, sorted by name; InputError when there are none."""
    surfaces = folder / SURFACES_DIR
    files = sorted(surfaces.glob("*.vtp")) if surfaces.is_dir() else []
    if not files:
        raise InputError(f"no face files {SURFACES_DIR}/*.vtp: not a SimVascular mesh-complete folder", folder)
    return files


def _node_index(grid: pv.UnstructuredGrid, path: Path) -> dict[int, int] | None:
    """GlobalNodeID -> index of the volume's points (None: the ids are index + 1)."""
    if "GlobalNodeID" not in grid.point_data:
        return None
    ids = np.asarray(grid.point_data["GlobalNodeID"], dtype=np.int64)
    if len(np.unique(ids)) != len(ids):
        raise InputError("the volume mesh's GlobalNodeID values are not unique", path)
    if np.array_equal(ids, np.arange(1, len(ids) + 1)):
        return None
    return {int(g): i for i, g in enumerate(ids)}


def _face_triangles(path: Path, node_index: dict[int, int] | None, n_points: int) -> tuple[np.ndarray, int | None]:
    """(triangles (k, 3) as volume point indices, the file's ModelFaceID if it has one value)."""
    poly = read_vtk_dataset(path)
    if not isinstance(poly, pv.PolyData) or poly.n_cells == 0 or not poly.is_all_triangles:
        raise InputError("a face file must hold triangles only (and at least one)", path)
    if "GlobalNodeID" not in poly.point_data:
        raise InputError("the face file lacks the point data GlobalNodeID (the volume's node ids)", path)
    ids = np.asarray(poly.point_data["GlobalNodeID"], dtype=np.int64)
    if node_index is None:
        index = ids - 1
        bad = (index < 0) | (index >= n_points)
    else:
        index = np.array([node_index.get(int(g), -1) for g in ids], dtype=np.int64)
        bad = index < 0
    if np.any(bad):
        raise InputError(f"{int(bad.sum())} GlobalNodeID values are not nodes of the volume mesh", path)
    model_ids = None
    if "ModelFaceID" in poly.cell_data:
        values = np.unique(np.asarray(poly.cell_data["ModelFaceID"], dtype=np.int64))
        model_ids = int(values[0]) if len(values) == 1 and values[0] > 0 else None
    return index[poly.faces.reshape(-1, 4)[:, 1:]], model_ids


def _check_roles(names: list[str], inlets: Sequence[str], outlets: Sequence[str], folder: Path) -> dict[str, str]:
    listed = ", ".join(names)
    if not inlets or not outlets:
        raise InputError("a SimVascular folder carries no roles: name at least one inlet face (--inlet-face "
                         f"NAME) and one outlet face (--outlet-face NAME); its faces: {listed}", folder)
    for name in [*inlets, *outlets]:
        if name not in names:
            raise InputError(f"no face named {name!r} in {SURFACES_DIR}/ (its faces: {listed})", folder)
    both = sorted(set(inlets) & set(outlets))
    if both:
        raise InputError(f"face {both[0]!r} is named both an inlet and an outlet", folder)
    return {**{n: "wall" for n in names}, **{n: "inlet" for n in inlets}, **{n: "outlet" for n in outlets}}


def _tag(bfaces: np.ndarray, faces_of: dict[str, np.ndarray], folder: Path) -> dict[str, np.ndarray]:
    """For each face name, the indices into `bfaces` of its triangles; every boundary triangle in
    exactly one face."""
    names = list(faces_of)
    listed = np.vstack([faces_of[n] for n in names])
    owner = np.repeat(np.arange(len(names)), [len(faces_of[n]) for n in names])
    both = np.vstack([np.sort(bfaces, axis=1), np.sort(listed, axis=1)])
    _, inverse = np.unique(both, axis=0, return_inverse=True)
    inverse = inverse.ravel()
    lookup = np.full(inverse.max() + 1, -1, dtype=np.int64)
    lookup[inverse[:len(bfaces)]] = np.arange(len(bfaces))
    position = lookup[inverse[len(bfaces):]]
    if np.any(position < 0):
        name = names[owner[np.flatnonzero(position < 0)[0]]]
        raise InputError(f"{int((position < 0).sum())} triangles of the face files (the first in {name!r}) are not "
                         "boundary faces of the volume mesh", folder / SURFACES_DIR)
    count = np.bincount(position, minlength=len(bfaces))
    if np.any(count > 1):
        raise InputError(f"{int((count > 1).sum())} boundary triangles belong to two face files", folder / SURFACES_DIR)
    if np.any(count == 0):
        raise InputError(f"{int((count == 0).sum())} boundary triangles of the volume mesh are in no face file",
                         folder / SURFACES_DIR)
    return {n: position[owner == k] for k, n in enumerate(names)}


def face_frame(points: np.ndarray, triangles: np.ndarray, name: str, face_id: int, role: str) -> FaceInfo:
    """A face's record: area (mm^2); for a cap the area-weighted centroid, the unit outward normal
    of the (outward-wound) triangles and the radius sqrt(area / pi); a wall keeps no frame."""
    x = points[triangles]
    cross = np.cross(x[:, 1] - x[:, 0], x[:, 2] - x[:, 0])
    areas = 0.5 * np.linalg.norm(cross, axis=1)
    area = float(areas.sum())
    centroid = (areas[:, None] * x.mean(axis=1)).sum(axis=0) / max(area, 1e-300)
    if role == "wall":
        return FaceInfo(name, face_id, role, area, x.mean(axis=(0, 1)).tolist(), [0.0, 0.0, 0.0], 0.0)
    normal = cross.sum(axis=0)
    normal /= max(float(np.linalg.norm(normal)), 1e-300)
    return FaceInfo(name, face_id, role, area, centroid.tolist(), normal.tolist(), float(np.sqrt(area / np.pi)))


def read_simvascular_dir(folder: str | Path, inlets: Sequence[str], outlets: Sequence[str]) -> TaggedMesh:
    """The tagged mesh of a SimVascular mesh-complete folder with the named inlet and outlet faces
    (the rest walls); see the module docstring. InputError naming the file and the problem."""
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError("mesh directory does not exist", folder)
    files = face_files(folder)
    names = [p.stem for p in files]
    unsafe = [n for n in names if not FACE_NAME_PATTERN.match(n)]
    if unsafe:
        raise InputError(f"face file name {unsafe[0]!r} is not a safe face name (letters, digits, _ . -)",
                         folder / SURFACES_DIR)
    roles = _check_roles(names, inlets, outlets, folder)
    points, tets, reordered, grid = read_volume_mesh(folder / VOLUME_FILE, reorder_inverted=True)
    units = size_problem(points)
    if units:
        raise InputError(f"{units}; the mesh must be in millimetres", folder / VOLUME_FILE)
    node_index = _node_index(grid, folder / VOLUME_FILE)
    faces_of, model_ids = {}, {}
    for name, path in zip(names, files):
        faces_of[name], model_ids[name] = _face_triangles(path, node_index, len(points))
    ids = list(model_ids.values())
    if None in ids or len(set(ids)) != len(ids):
        ids = list(range(1, len(names) + 1))        # no usable ModelFaceID: number them by name
    bfaces, owners = boundary_faces_of_tets(tets)
    tagged = _tag(bfaces, faces_of, folder)
    face_ids = np.zeros(len(bfaces), dtype=np.int64)
    infos = []
    for name, face_id in zip(names, ids):
        face_ids[tagged[name]] = face_id
        infos.append(face_frame(points, bfaces[tagged[name]], name, int(face_id), roles[name]))
    provenance = {"source": "SimVascular mesh-complete folder", "roles_from": "command line",
                  "roles": roles, "reordered_tetrahedra": reordered}
    return TaggedMesh(points_mm=points, tets=tets, boundary_faces=bfaces, boundary_face_ids=face_ids,
                      boundary_face_tets=owners, faces=infos, provenance=provenance)
