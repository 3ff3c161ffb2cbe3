"""Triangle surfaces on disk <-> (vertices (V, 3) float64, faces (F, 3) int64) arrays.

Formats by suffix: .vtp (VTK XML PolyData, the pipeline's format), .vtk (legacy PolyData),
.stl, .ply, .obj.  Coordinates are written and read unchanged (world RAS mm in KidMesh).

Reading rules (each documented, none silent):
  * polygons with more than three corners are split into triangles (a lossless change of
    representation); lines, vertices and empty files are refused;
  * STL stores every triangle's corners separately: exactly coincident corners are merged,
    since that sharing is what the format cannot express; other formats are read as stored;
  * STL and PLY store single precision (about 1e-7 relative);
  * NaN or infinite coordinates, a file without triangles, or an unreadable file raise
    `InputError` naming the file.
Writing is atomic (`kmcommon.atomic.atomic_file`).
"""
from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import numpy as np

from kmcommon.atomic import atomic_file
from kmcommon.errors import InputError
from kmcommon.vtk_read import quiet_read

SURFACE_SUFFIXES = (".vtp", ".vtk", ".stl", ".ply", ".obj")


class Surface(NamedTuple):
    """A triangle surface: vertices (V, 3) float64 (mm), faces (F, 3) int64."""

    vertices: np.ndarray
    faces: np.ndarray


def _suffix(path: Path) -> str:
    suffix = path.suffix.lower()
    if suffix not in SURFACE_SUFFIXES:
        raise InputError(f"unknown surface format {path.suffix or '(no suffix)'}; use one of "
                         + ", ".join(SURFACE_SUFFIXES), path)
    return suffix


def read_surface(path: str | Path) -> Surface:
    """Read a triangle surface file -> Surface(vertices (V, 3) float64, faces (F, 3) int64)."""
    import pyvista as pv

    path = Path(path)
    suffix = _suffix(path)
    if not path.is_file():
        raise InputError("no such surface file" if not path.exists() else "not a file", path)
    if path.stat().st_size == 0:
        raise InputError("the surface file is empty", path)
    try:
        mesh = quiet_read(path)
    except Exception as err:  # VTK and meshio raise many types for corrupt files
        raise InputError(f"cannot read the surface: {err}", path) from None
    if not isinstance(mesh, pv.PolyData):
        try:
            mesh = mesh.extract_surface()
        except Exception:
            raise InputError(f"not a surface file (read a {type(mesh).__name__})", path) from None
    if mesh.n_points == 0:
        raise InputError(f"the file holds no points: empty, or not a valid {suffix} file", path)
    if mesh.n_faces == 0:
        kinds = "lines" if mesh.n_lines else "vertices only" if mesh.n_verts else "no cells"
        raise InputError(f"the file holds no surface polygons ({kinds})", path)
    if mesh.n_lines or mesh.n_verts:
        raise InputError(f"the file mixes polygons with {mesh.n_lines} lines and {mesh.n_verts} "
                         "vertex cells; a closed triangle surface is expected", path)
    if not mesh.is_all_triangles:
        mesh = mesh.triangulate()
    vertices = np.asarray(mesh.points, dtype=np.float64)
    faces = np.asarray(mesh.regular_faces, dtype=np.int64).reshape(-1, 3)
    if not np.isfinite(vertices).all():
        raise InputError(f"{int((~np.isfinite(vertices).all(axis=1)).sum())} vertices have NaN or "
                         "infinite coordinates", path)
    if suffix == ".stl":
        vertices, faces = _merge_identical(vertices, faces)
    return Surface(vertices, faces)


def _merge_identical(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    unique, inverse = np.unique(vertices, axis=0, return_inverse=True)
    if len(unique) == len(vertices):
        return vertices, faces
    # Keep the first-seen order so that merged files stay close to the original numbering.
    first = np.full(len(unique), len(vertices), dtype=np.int64)
    np.minimum.at(first, inverse.ravel(), np.arange(len(vertices)))
    order = np.argsort(first)
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    return unique[order], rank[inverse.ravel()][faces]


def write_surface(path: str | Path, vertices: np.ndarray, faces: np.ndarray,
                  point_data: dict[str, np.ndarray] | None = None,
                  cell_data: dict[str, np.ndarray] | None = None) -> None:
    """Write a triangle surface atomically; the format follows the suffix.

    vertices (V, 3) float (mm), faces (F, 3) int; point_data / cell_data: optional arrays of
    length V / F (kept by .vtp and .vtk; .stl/.ply/.obj store geometry only).
    """
    import pyvista as pv

    path = Path(path)
    suffix = _suffix(path)
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
        raise InputError(f"write_surface needs vertices (V, 3) and faces (F, 3), got {v.shape} and {f.shape}",
                         path)
    if not np.isfinite(v).all():
        raise InputError("refusing to write vertices with NaN or infinite coordinates", path)
    if f.min() < 0 or f.max() >= len(v):
        raise InputError("face indices out of range of the vertices", path)
    mesh = pv.PolyData.from_regular_faces(v, f.astype(np.int64))
    for name, values in (point_data or {}).items():
        mesh.point_data[name] = np.asarray(values)
    for name, values in (cell_data or {}).items():
        mesh.cell_data[name] = np.asarray(values)
    with atomic_file(path) as tmp:
        mesh.save(str(tmp), binary=True) if suffix in (".vtp", ".vtk", ".stl", ".ply") else mesh.save(str(tmp))
