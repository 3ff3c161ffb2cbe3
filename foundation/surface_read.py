"""Reading triangle surfaces: the one implementation behind `kidmesh.surface_io.read_surface`
and `cfd.surface.read_surface`, and the units (size) check both sides use.

Formats by suffix: .vtp (VTK XML PolyData, the pipeline's format), .vtk (legacy PolyData),
.stl, .ply, .obj.  Coordinates are read unchanged (world RAS mm in KidMesh).

Reading rules (each documented, none silent):
  * polygons with more than three corners and triangle strips are split into triangles (a
    lossless change of representation);
  * a file of lines or vertices only, an empty file or a file without points is refused;
    lines or vertex cells mixed with polygons are refused (`mixed_cells="refuse"`) or dropped
    together with the points only they use (`mixed_cells="drop"`, e.g. a centerline stored
    with its surface);
  * STL stores every triangle's corners separately: exactly coincident corners are merged,
    since that sharing is what the format cannot express; other formats are read as stored;
  * STL and PLY store single precision (about 1e-7 relative);
  * NaN or infinite coordinates or an unreadable file raise `InputError` naming the file, in one
    line (VTK's own console errors are switched off, `foundation.vtk_read.quiet_read`).
"""
from __future__ import annotations

from pathlib import Path
from typing import Literal, NamedTuple

import numpy as np
import pyvista as pv

from foundation.errors import InputError
from foundation.vtk_read import quiet_read

SURFACE_SUFFIXES = (".vtp", ".vtk", ".stl", ".ply", ".obj")

# Plausible sizes of a renal collecting system (or any organ surface) in millimetres: the largest
# bounding-box extent of a surface in metres is below 1, in micrometres above 1000.
MIN_EXTENT_MM = 1.0
MAX_EXTENT_MM = 1000.0


class Surface(NamedTuple):
    """A triangle surface: vertices (V, 3) float64 (mm), faces (F, 3) int64."""

    vertices: np.ndarray
    faces: np.ndarray


def _first_line(err: BaseException) -> str:
    text = str(err).strip()
    return (text.splitlines()[0] if text else type(err).__name__)[:200]


def read_surface(path: str | Path, *, mixed_cells: Literal["refuse", "drop"] = "refuse") -> Surface:
    """Read a triangle surface file -> Surface(vertices (V, 3) float64, faces (F, 3) int64).

    Raises InputError naming `path` for a missing file or folder, an unsupported suffix, an
    empty, unreadable or pointless file, a file without polygons, lines or vertex cells mixed
    with polygons (unless `mixed_cells="drop"`), and NaN or infinite coordinates.
    """
    if mixed_cells not in ("refuse", "drop"):
        raise ValueError(f"mixed_cells must be 'refuse' or 'drop', got {mixed_cells!r}")
    path = Path(path)
    if not path.exists():
        raise InputError("surface file does not exist", path)
    if not path.is_file():
        raise InputError("not a file (a folder?): expected a surface file", path)
    suffix = path.suffix.lower()
    if suffix not in SURFACE_SUFFIXES:
        raise InputError(f"unsupported surface format {path.suffix or '(no suffix)'!r} (expected one of "
                         f"{', '.join(SURFACE_SUFFIXES)})", path)
    if path.stat().st_size == 0:
        raise InputError("the surface file is empty (0 bytes)", path)
    try:
        mesh = quiet_read(path)
    except Exception as err:  # VTK and meshio raise many types for corrupt files
        raise InputError(f"cannot read the surface ({_first_line(err)})", path) from None
    if mesh is not None and not isinstance(mesh, pv.PolyData):
        try:
            mesh = mesh.extract_surface()
        except Exception:
            raise InputError(f"not a surface file (read a {type(mesh).__name__})", path) from None
    if mesh is None or mesh.n_points == 0:
        raise InputError(f"cannot read the surface: the file holds no points (empty, or not a valid "
                         f"{suffix} file)", path)
    if mesh.n_faces == 0 and mesh.n_strips == 0:
        kinds = (f"only {mesh.n_lines} line{'s' if mesh.n_lines != 1 else ''}" if mesh.n_lines
                 else "only vertex cells" if mesh.n_verts else "no cells")
        raise InputError(f"the file holds no surface polygons ({kinds})", path)
    dropped = mesh.n_lines or mesh.n_verts
    if dropped:
        if mixed_cells == "refuse":
            raise InputError(f"the file mixes polygons with {mesh.n_lines} lines and {mesh.n_verts} "
                             "vertex cells; a closed triangle surface is expected", path)
        mesh = pv.PolyData(np.asarray(mesh.points), faces=mesh.faces, strips=mesh.strips)
    if not mesh.is_all_triangles:
        mesh = mesh.triangulate()
    vertices = np.asarray(mesh.points, dtype=np.float64)
    faces = np.asarray(mesh.regular_faces, dtype=np.int64).reshape(-1, 3)
    if dropped:
        vertices, faces = _only_used(vertices, faces)
    if not np.isfinite(vertices).all():
        raise InputError(f"{int((~np.isfinite(vertices).all(axis=1)).sum())} vertices have NaN or "
                         "infinite coordinates", path)
    if suffix == ".stl":
        vertices, faces = _merge_identical(vertices, faces)
    return Surface(vertices, faces)


def _only_used(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Drop the vertices no face uses (those of dropped lines), keeping the order of the rest."""
    used = np.zeros(len(vertices), dtype=bool)
    used[faces.ravel()] = True
    if used.all():
        return vertices, faces
    new_index = np.cumsum(used) - 1
    return vertices[used], new_index[faces]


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


def size_problem(vertices: np.ndarray) -> str | None:
    """A reason string if the bounding box is implausible for a collecting system in mm."""
    extent = float(np.max(np.ptp(vertices, axis=0))) if len(vertices) else 0.0
    if extent < MIN_EXTENT_MM:
        return (f"largest bounding-box extent is {extent:.4g} mm (< {MIN_EXTENT_MM:g} mm): the "
                "surface is probably in metres; convert it to millimetres")
    if extent > MAX_EXTENT_MM:
        return (f"largest bounding-box extent is {extent:.4g} mm (> {MAX_EXTENT_MM:g} mm): the "
                "surface is probably in micrometres or another unit; convert it to millimetres")
    return None
