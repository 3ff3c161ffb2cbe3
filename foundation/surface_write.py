"""Writing triangle surfaces: the one writer behind `kidmesh.surface_io` and `cfd.surface`.

Formats by suffix: .vtp (VTK XML PolyData, the pipeline's format), .vtk (legacy PolyData),
.stl, .ply, .obj. Coordinates are written unchanged (world RAS mm in KidMesh); point and cell
arrays are kept by .vtp and .vtk (.stl, .ply and .obj store geometry only). Writing is atomic
(`foundation.atomic.atomic_file`): a failed or killed write leaves no partial file.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pyvista as pv

from foundation.atomic import atomic_file
from foundation.errors import InputError
from foundation.surface_read import SURFACE_SUFFIXES


def surface_polydata(vertices: np.ndarray, faces: np.ndarray, point_data: dict[str, np.ndarray] | None = None,
                     cell_data: dict[str, np.ndarray] | None = None):
    """A pyvista PolyData of a triangle surface (vertices (V, 3) mm, faces (F, 3)) with optional
    arrays of length V (point_data) and F (cell_data)."""
    mesh = pv.PolyData.from_regular_faces(np.asarray(vertices, dtype=np.float64), np.asarray(faces, dtype=np.int64))
    for name, values in (point_data or {}).items():
        mesh.point_data[name] = np.asarray(values)
    for name, values in (cell_data or {}).items():
        mesh.cell_data[name] = np.asarray(values)
    return mesh


def write_surface(path: str | Path, vertices: np.ndarray, faces: np.ndarray,
                  point_data: dict[str, np.ndarray] | None = None,
                  cell_data: dict[str, np.ndarray] | None = None) -> Path:
    """Write a triangle surface atomically; the format follows the suffix. Refuses (InputError
    naming the file) an unknown suffix, arrays that are not (V, 3) vertices and (F, 3) faces,
    non-finite coordinates and face indices outside the vertices. Returns the path."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in SURFACE_SUFFIXES:
        raise InputError(f"unknown surface format {path.suffix or '(no suffix)'}; use one of "
                         + ", ".join(SURFACE_SUFFIXES), path)
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
        raise InputError(f"write_surface needs vertices (V, 3) and faces (F, 3), got {v.shape} and {f.shape}",
                         path)
    if not np.isfinite(v).all():
        raise InputError("refusing to write vertices with NaN or infinite coordinates", path)
    if f.min() < 0 or f.max() >= len(v):
        raise InputError("face indices out of range of the vertices", path)
    mesh = surface_polydata(v, f, point_data, cell_data)
    with atomic_file(path) as tmp:
        mesh.save(str(tmp), binary=True) if suffix != ".obj" else mesh.save(str(tmp))
    return path
