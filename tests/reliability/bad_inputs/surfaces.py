"""Bad surface files for `validate`, `mesh` and `evaluate`.

Each builder writes one bad surface (mm) into the case's folder and returns its path;
`SURFACE_CASES` pairs each with its description, the expected exit code of `validate` and the
pattern of the message; `CORRUPT_SURFACE_TEXTS` holds one broken ASCII file per other format.
"""
from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pyvista as pv

from reliability_assets import CENTRE_MM, icosphere

from .common import Env, InputBuilder, absent, file_with

Triangles = tuple[np.ndarray, np.ndarray]      # vertices (V, 3) mm, faces (F, 3)


def write_poly(path: Path, vertices: np.ndarray, faces: np.ndarray) -> Path:
    """Write with pyvista directly (write_surface refuses NaN, which is the point of some cases)."""
    pv.PolyData.from_regular_faces(np.asarray(vertices, float), np.asarray(faces, np.int64)).save(path)
    return path


def sphere_variant(name: str, change: Callable[[np.ndarray, np.ndarray], Triangles], **sphere) -> InputBuilder:
    """A builder of the icosphere (keywords of `icosphere`) passed through `change`, written as `name`."""
    def build(e: Env) -> Path:
        return write_poly(e.p(name), *change(*icosphere(**sphere)))
    return build


def _nan_vertex(v: np.ndarray, f: np.ndarray) -> Triangles:
    v[5] = np.nan
    return v, f


def _nonmanifold_edge(v: np.ndarray, f: np.ndarray) -> Triangles:
    """Two more faces on the edge of face 0, meeting at a new vertex 20 mm away."""
    a, b = f[0, 0], f[0, 1]
    v2 = np.vstack([v, v[[a, b]].mean(axis=0) + [0.0, 0.0, 20.0]])
    return v2, np.vstack([f, [a, b, len(v)], [b, a, len(v)]])


def _pushed_through(v: np.ndarray, f: np.ndarray) -> Triangles:
    """The top vertex pushed straight through the opposite side of the sphere."""
    top = int(np.argmax(v[:, 2]))
    v[top] = np.asarray(CENTRE_MM) + [0.0, 0.0, -12.0]
    return v, f


def _collapsed_edge(v: np.ndarray, f: np.ndarray) -> Triangles:
    """An edge collapsed: zero-area faces, coincident vertices."""
    v[f[0, 1]] = v[f[0, 0]]
    return v, f


def surf_lines(e: Env) -> Path:
    p = e.p("centerline.vtp")
    pv.lines_from_points(np.c_[np.linspace(0, 10, 20), np.zeros(20), np.zeros(20)]).save(p)
    return p


def surf_two_components(e: Env) -> Path:
    v1, f1 = icosphere(8.0, CENTRE_MM)
    v2, f2 = icosphere(5.0, (CENTRE_MM[0] + 30, CENTRE_MM[1], CENTRE_MM[2]))
    return write_poly(e.p("two_kidneys.vtp"), np.vstack([v1, v2]), np.vstack([f1, f2 + len(v1)]))


surf_open = sphere_variant("open.vtp", lambda v, f: (v, f[3:]))

SURFACE_CASES: list[tuple[str, str, InputBuilder, int, str]] = [
    # (id, description, builder, code, pattern)
    ("missing", "surface file does not exist", absent("missing.vtp"), 2, r"does not exist|no such"),
    ("not-a-mesh", "a text file named .vtp", file_with("notes.vtp", "surface exported from the viewer failed\n"), 2,
     r"cannot read|not a"),
    ("empty", "an empty .vtp file", file_with("empty.vtp", b""), 2, r"empty|cannot read"),
    ("nan", "a vertex with NaN coordinates", sphere_variant("nan.vtp", _nan_vertex), 2, r"NaN"),
    ("lines", "a polyline (centerline) instead of a surface", surf_lines, 2, r"no polygons|lines|no surface"),
    ("open", "an open surface (three faces removed)", surf_open, 1, r"not closed|boundary|open|watertight"),
    ("nonmanifold", "an edge shared by four faces", sphere_variant("nonmanifold.vtp", _nonmanifold_edge), 1,
     r"manifold"),
    ("two-components", "two disjoint closed components", surf_two_components, 1, r"component"),
    ("inside-out", "inward-oriented (inside-out) faces", sphere_variant("inside_out.vtp", lambda v, f: (v, f[:, ::-1])),
     1, r"inward|outward|orient"),
    ("self-intersecting", "a vertex pushed through the opposite wall",
     sphere_variant("self_intersecting.vtp", _pushed_through), 1, r"self-intersect|intersect"),
    ("degenerate", "an edge collapsed: zero-area faces", sphere_variant("degenerate.vtp", _collapsed_edge), 1,
     r"degenerate"),
    ("metres", "a 16 mm sphere written in metres",
     sphere_variant("in_metres.vtp", lambda v, f: (v * 1e-3, f), centre=(60.0, -40.0, 30.0)), 1, r"metres"),
]

CORRUPT_SURFACE_TEXTS = (
    # (suffix, content)
    (".stl", "solid broken\n facet normal 0 0 1\n  outer loop\n   vertex 0 0\n"),
    (".ply", "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nend_header\n1\n"),
    (".obj", "v 0 0\nf 1 2 3\n"),
    (".vtk", "# vtk DataFile Version 3.0\ngarbage\nASCII\nDATASET POLYDATA\nPOINTS 3 float\n1 2\n"),
)
