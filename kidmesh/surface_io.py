"""Triangle surfaces on disk <-> (vertices (V, 3) float64, faces (F, 3) int64) arrays.

Formats by suffix: .vtp (VTK XML PolyData, the pipeline's format), .vtk (legacy PolyData),
.stl, .ply, .obj.  Coordinates are written and read unchanged (world RAS mm in KidMesh).

Reading is `foundation.surface_read.read_surface` (the one reader shared with `cfd.surface`; its
docstring lists the rules): polygons are triangulated, exactly coincident STL corners merged;
lines or vertex cells, alone or mixed with polygons, empty files, NaN or infinite coordinates
and unreadable files raise `InputError` naming the file.
Writing is `foundation.surface_write.write_surface` (atomic; the one writer shared with `cfd.surface`).
"""
from __future__ import annotations

from pathlib import Path

from foundation.surface_read import SURFACE_SUFFIXES, Surface  # noqa: F401  (re-exported)
from foundation.surface_read import read_surface as _read_surface
from foundation.surface_write import write_surface  # noqa: F401  (re-exported)


def read_surface(path: str | Path) -> Surface:
    """Read a triangle surface file -> Surface(vertices (V, 3) float64, faces (F, 3) int64)."""
    return _read_surface(path, mixed_cells="refuse")
