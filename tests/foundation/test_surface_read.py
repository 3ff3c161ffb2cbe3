"""foundation.surface_read: the one surface reader behind cfd.surface and kidmesh.surface_io."""
from __future__ import annotations

import ast
from pathlib import Path

import numpy as np
import pytest
import pyvista as pv

import cfd.surface
import kidmesh.surface_io
from foundation import surface_read
from foundation.errors import InputError
from foundation.surface_read import Surface, read_surface, size_problem

ROOT = Path(__file__).resolve().parents[2]


def _sphere() -> pv.PolyData:
    return pv.Sphere(radius=10.0, theta_resolution=12, phi_resolution=12)


def _mixed(tmp_path: Path) -> Path:
    s = _sphere()
    n = s.n_points
    pts = np.vstack([s.points, np.array([[30.0, 0, 0], [31.0, 0, 0], [32.0, 0, 0]])])
    path = tmp_path / "with_centerline.vtp"
    pv.PolyData(pts, faces=s.faces, lines=[3, n, n + 1, n + 2]).save(path)
    return path


@pytest.mark.parametrize("make, pattern", [
    (lambda d: d / "missing.vtp", "surface file does not exist"),
    (lambda d: (d / "folder.vtp").mkdir() or d / "folder.vtp", "not a file"),
    (lambda d: (d / "s.txt").write_text("x") and d / "s.txt", "unsupported surface format '.txt'"),
    (lambda d: (d / "empty.vtp").write_text("") or d / "empty.vtp", "empty"),
    (lambda d: (d / "notes.vtp").write_text("not xml") and d / "notes.vtp", "cannot read the surface"),
    (lambda d: pv.PolyData(np.random.default_rng(0).random((4, 3)), lines=[4, 0, 1, 2, 3]).save(d / "c.vtp")
     or d / "c.vtp", r"no surface polygons \(only 1 line\)"),
])
def test_refusals_name_the_file_in_one_line(tmp_path, make, pattern):
    path = make(tmp_path)
    for mode in ("refuse", "drop"):
        with pytest.raises(InputError, match=pattern) as err:
            read_surface(path, mixed_cells=mode)
        assert err.value.path == str(path)
        assert "\n" not in str(err.value)


def test_nan_coordinates(tmp_path):
    s = _sphere()
    s.points[3] = np.nan
    s.save(tmp_path / "nan.vtp")
    with pytest.raises(InputError, match="1 vertices have NaN"):
        read_surface(tmp_path / "nan.vtp")


def test_mixed_cells_refused_or_dropped(tmp_path):
    path = _mixed(tmp_path)
    with pytest.raises(InputError, match="mixes polygons with 1 lines"):
        read_surface(path)
    v, f = read_surface(path, mixed_cells="drop")
    s = _sphere()
    assert len(v) == s.n_points and len(f) == s.n_cells      # the centerline's points are gone
    assert f.max() == len(v) - 1
    assert np.allclose(v, s.points)


def test_quads_are_triangulated_and_stl_corners_merged(tmp_path):
    cube = pv.Cube()                                          # 6 quads
    cube.save(tmp_path / "cube.vtp")
    v, f = read_surface(tmp_path / "cube.vtp")
    assert f.shape == (12, 3) and f.dtype == np.int64 and v.dtype == np.float64
    cube.triangulate().save(tmp_path / "cube.stl")
    v, f = read_surface(tmp_path / "cube.stl")
    assert len(v) == 8 and f.shape == (12, 3)


def test_both_packages_use_the_shared_reader(tmp_path):
    path = _mixed(tmp_path)
    _sphere().save(tmp_path / "s.vtp")
    k = kidmesh.surface_io.read_surface(tmp_path / "s.vtp")
    c = cfd.surface.read_surface(tmp_path / "s.vtp")
    assert isinstance(k, Surface) and isinstance(c, tuple)
    assert np.array_equal(k.vertices, c[0]) and np.array_equal(k.faces, c[1])
    with pytest.raises(InputError, match="mixes polygons"):       # kidmesh refuses a centerline...
        kidmesh.surface_io.read_surface(path)
    assert len(cfd.surface.read_surface(path)[1]) == _sphere().n_cells   # ...cfd drops it
    assert cfd.surface.size_problem is size_problem
    assert kidmesh.surface_io.SURFACE_SUFFIXES is cfd.surface.SURFACE_SUFFIXES is surface_read.SURFACE_SUFFIXES


def test_cfd_and_kidmesh_do_not_import_each_other():
    for package, other in (("cfd", "kidmesh"), ("kidmesh", "cfd")):
        for source in (ROOT / package).rglob("*.py"):
            if package == "kidmesh" and "cli" in source.parts:
                continue                   # the command line is where the two packages meet
            for node in ast.walk(ast.parse(source.read_text(encoding="utf-8"))):
                names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                         else [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
                assert not any(n == other or n.startswith(other + ".") for n in names), source


def test_size_problem():
    v = _sphere().points
    assert size_problem(v) is None
    assert "metres" in size_problem(v * 1e-3)
    assert "micrometres" in size_problem(v * 1e3)
