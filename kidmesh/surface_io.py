"""Triangle surfaces on disk <-> (vertices (V, 3) float64, faces (F, 3) int64) arrays.

Formats by suffix: .vtp (VTK XML PolyData, the pipeline's format), .vtk (legacy PolyData),
.stl, .ply, .obj.  Coordinates are written and read unchanged (world RAS mm in KidMesh).

Reading is `foundation.surface_read.read_surface` (the one reader shared with `cfd.surface`; its
docstring lists the rules): polygons are triangulated, exactly coincident STL corners merged;
lines or vertex cells, alone or mixed with polygons, empty files, NaN or infinite coordinates
and unreadable files raise `InputError` naming the file.
Writing is atomic (`foundation.atomic.atomic_file`).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from foundation.atomic import atomic_file
from foundation.errors import InputError
from foundation.surface_read import SURFACE_SUFFIXES, Surface  # noqa: F401  (re-exported)
from foundation.surface_read import read_surface as _read_surface


def _suffix(path: Path) -> str:
    suffix = path.suffix.lower()
    if suffix not in SURFACE_SUFFIXES:
        raise InputError(f"unknown surface format {path.suffix or '(no suffix)'}; use one of "
                         + ", ".join(SURFACE_SUFFIXES), path)
    return suffix


def read_surface(path: str | Path) -> Surface:
    """Read a triangle surface file -> Surface(vertices (V, 3) float64, faces (F, 3) int64)."""
    return _read_surface(path, mixed_cells="refuse")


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
