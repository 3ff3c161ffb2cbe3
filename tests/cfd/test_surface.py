"""Surface reading, validation report (units check included), repair, and `kidmesh validate`."""
from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from cfd.surface import (RepairOptions, boundary_loops, read_surface, repair_surface, size_problem,
                         validation_report, write_surface)
from kidmesh.cli import main
from foundation.errors import InputError


def sphere(radius=10.0, subdivisions=3):
    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return np.asarray(m.vertices, float), np.asarray(m.faces, np.int64)


def test_read_write_roundtrip(tmp_path):
    v, f = sphere()
    for suffix in (".vtp", ".stl", ".ply", ".vtk"):
        path = write_surface(tmp_path / f"s{suffix}", v, f)
        v2, f2 = read_surface(path)
        assert len(f2) == len(f)
        # STL stores float32 and unmerged points: compare geometry, not indices (tol 1e-4 mm)
        assert np.allclose(np.sort(v2[f2].reshape(-1, 3), axis=0), np.sort(v[f].reshape(-1, 3), axis=0),
                           atol=1e-4)


def test_read_errors(tmp_path):
    with pytest.raises(InputError, match="does not exist"):
        read_surface(tmp_path / "missing.vtp")
    bad = tmp_path / "bad.vtp"
    bad.write_text("not xml at all")
    with pytest.raises(InputError):
        read_surface(bad)
    txt = tmp_path / "s.txt"
    txt.write_text("x")
    with pytest.raises(InputError, match="unsupported"):
        read_surface(txt)


def test_size_problem_flags_metres_and_micrometres():
    v, _ = sphere(10.0)
    assert size_problem(v) is None
    assert "metres" in size_problem(v * 1e-3)
    assert "micrometres" in size_problem(v * 1e3)


def test_report_of_a_good_sphere_is_ready():
    v, f = sphere()
    report = validation_report(v, f)
    assert report["simulation_ready"] and report["reasons"] == []
    # icosphere volume close to 4/3 pi r^3 (subdivision 3: within 2 %)
    assert report["checks"]["volume"] == pytest.approx(4 / 3 * np.pi * 1000, rel=0.02)


def _defects():
    v, f = sphere()
    yield "open", v, f[5:], "not watertight"
    yield "inside-out", v, f[:, ::-1], "oriented inward"
    v2, f2 = sphere(5.0)
    yield "two components", np.vstack([v, v2 + 40.0]), np.vstack([f, f2 + len(v)]), "connected components"
    fin_v = np.vstack([v, [[0.0, 0.0, 30.0]]])
    fin_f = np.vstack([f, [[f[0, 0], f[0, 1], len(v)]]])
    yield "non-manifold fin", fin_v, fin_f, "edge-manifold"
    pushed = v.copy()
    top = int(np.argmax(v[:, 2]))
    pushed[top] = [0.0, 0.0, -15.0]  # through the bottom of the sphere
    yield "self-intersecting", pushed, f, "intersect"
    yield "metres", v * 1e-3, f, "metres"


@pytest.mark.parametrize("name,v,f,reason", list(_defects()), ids=[d[0] for d in _defects()])
def test_validate_cli_rejects_defects(tmp_path, capsys, name, v, f, reason):
    path = tmp_path / "s.vtp"
    write_surface(path, v, f)
    report_path = tmp_path / "r.json"
    code = main(["validate", "-i", str(path), "--json", str(report_path)])
    err = capsys.readouterr().err
    assert code == 1
    assert reason in err
    record = json.loads(report_path.read_text())
    assert record["simulation_ready"] is False
    assert any(reason in r for r in record["input"]["reasons"])


def test_validate_cli_accepts_sphere_and_unreadable_is_exit_2(tmp_path, capsys):
    path = tmp_path / "s.vtp"
    write_surface(path, *sphere())
    assert main(["validate", "-i", str(path)]) == 0
    assert "simulation-ready" in capsys.readouterr().out
    assert main(["validate", "-i", str(tmp_path / "nope.vtp")]) == 2


def test_repair_fixes_orientation_duplicates_small_parts_and_holes():
    v, f = sphere()
    # inside-out, a tiny floating component, a hole of one triangle, and a duplicated vertex
    speck_v, speck_f = sphere(0.2, 1)
    bad_v = np.vstack([v, speck_v + 30.0])
    bad_f = np.vstack([f[1:, ::-1], speck_f + len(v)])
    dup = np.vstack([bad_v, bad_v[bad_f[0, 0]][None] + 1e-6])
    bad_f = bad_f.copy()
    bad_f[0, 0] = len(dup) - 1
    assert not validation_report(dup, bad_f)["simulation_ready"]
    fixed = repair_surface(dup, bad_f, RepairOptions(max_hole_perimeter_mm=10.0))
    steps = {c["step"] for c in fixed.changes}
    assert {"merge_duplicate_vertices", "remove_small_components", "fill_small_holes",
            "fix_orientation"} <= steps
    report = validation_report(fixed.vertices, fixed.faces)
    assert report["simulation_ready"], report["reasons"]
    assert fixed.max_displacement_mm <= 1e-4 + 1e-12      # only the merge moved a vertex
    assert report["checks"]["volume"] == pytest.approx(4 / 3 * np.pi * 1000, rel=0.02)


def test_repair_does_not_fill_large_holes():
    v, f = sphere()
    centre = v[f].mean(axis=1)
    open_f = f[centre[:, 2] < 8.0]          # cut off a cap of the sphere: a hole ~ 38 mm around
    fixed = repair_surface(v, open_f, RepairOptions(max_hole_perimeter_mm=10.0))
    assert not any(c["step"] == "fill_small_holes" for c in fixed.changes)
    assert len(boundary_loops(fixed.faces)) == 1


def test_validate_cli_repair_writes_only_ready_output(tmp_path, capsys):
    v, f = sphere()
    path = tmp_path / "in.vtp"
    write_surface(path, v, f[:, ::-1])
    out = tmp_path / "fixed.vtp"
    report = tmp_path / "r.json"
    assert main(["validate", "-i", str(path), "--repair", "-o", str(out), "--json", str(report)]) == 0
    assert out.is_file()
    record = json.loads(report.read_text())
    assert record["input"]["simulation_ready"] is False and record["repaired"]["simulation_ready"]
    assert any(c["step"] == "fix_orientation" for c in record["repair"]["changes"])
    # an open surface with a big hole stays not ready: exit 1, nothing written
    write_surface(path, v, f[v[f].mean(axis=1)[:, 2] < 8.0])
    out2 = tmp_path / "fixed2.vtp"
    assert main(["validate", "-i", str(path), "--repair", "-o", str(out2)]) == 1
    assert not out2.exists()
    assert "not watertight" in capsys.readouterr().err


def test_lines_alone_are_refused_and_lines_with_polygons_dropped(tmp_path, capfd):
    import pyvista as pv

    v, f = sphere()
    n = len(v)
    line_pts = np.array([[30.0, 0, 0], [31.0, 0, 0], [32.0, 0, 0]])
    cells = np.hstack([np.full((len(f), 1), 3), f]).ravel()
    pv.PolyData(np.vstack([v, line_pts]), faces=cells, lines=[3, n, n + 1, n + 2]).save(tmp_path / "mixed.vtp")
    v2, f2 = read_surface(tmp_path / "mixed.vtp")
    assert np.allclose(v2, v) and np.array_equal(f2, f)
    pv.PolyData(line_pts, lines=[3, 0, 1, 2]).save(tmp_path / "centerline.vtp")
    with pytest.raises(InputError, match="no surface polygons"):
        read_surface(tmp_path / "centerline.vtp")
    assert capfd.readouterr().err == ""


def test_only_a_closed_manifold_inward_surface_counts_as_wound_inward():
    from cfd.surface import require_simulation_ready, wound_inward
    from foundation.errors import NotAcceptedError

    v, f = sphere()
    assert wound_inward(v, f[:, ::-1]) and not wound_inward(v, f)
    assert not wound_inward(v, f[5:, ::-1])                          # open: the inside is unknown
    half = len(f) // 2
    assert not wound_inward(v, np.vstack([f[:half], f[half:, ::-1]]))  # inconsistent: no single flip
    v2, f2 = sphere(5.0)
    assert not wound_inward(np.vstack([v, v2 + 40.0]), np.vstack([f, f2 + len(v)])[:, ::-1])
    with pytest.raises(NotAcceptedError, match=r"to fix: `kidmesh validate -i s.vtp --repair -o fixed.vtp`"):
        require_simulation_ready(v, f[5:], "folder/s.vtp")
    with pytest.raises(NotAcceptedError) as err:
        require_simulation_ready(v * 1e-3, f, "m.vtp")                # only the units: no repair to name
    assert "--repair" not in str(err.value)
