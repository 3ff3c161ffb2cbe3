"""pytetwild meshing, boundary tagging, checks and quality on an analytic collecting system."""
from __future__ import annotations

import numpy as np
import pytest

from cfd.capping import clip_and_cap
from cfd.end_detection import assign_boundaries, extract_centerline
from cfd.lumen import lumen_from_tubes
from cfd.meshdir import boundary_faces_of_tets, read_mesh_dir, write_mesh_dir
from cfd.volume_mesh import MeshOptions, check_tagged_mesh, coarsen_surface, mesh_quality, volume_mesh
from foundation.errors import ComputationError
from foundation.geometry import signed_volume, tet_signed_volumes
from foundation.surface_validity import check_surface
from kidmesh.phantom.cohort import PhantomConfig, make_patient
from tests.cfd.tube import two_end_kidney_tubes

EDGE_MM = 0.9


@pytest.fixture(scope="module")
def capped():
    """Pelvis r 5 mm, ureter r 2.5 mm (17 mm along -z), calyx r 3 mm (along +x): wide tubes so
    that a coarse 0.9 mm mesh (cap rims of ~17 edges) passes the 2 % cap-area check."""
    v, f = lumen_from_tubes(two_end_kidney_tubes(), spacing_mm=0.35)
    surface, _ = clip_and_cap(v, f, assign_boundaries(extract_centerline(v, f)))
    return surface


@pytest.fixture(scope="module")
def meshed(capped):
    return volume_mesh(capped, MeshOptions(edge_mm=EDGE_MM))


def test_quality_of_the_regular_tetrahedron():
    p = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], dtype=float)
    q = mesh_quality(p, np.array([[0, 1, 2, 3]]))
    assert q["dihedral_deg"]["min"] == pytest.approx(np.degrees(np.arccos(1 / 3)), abs=1e-9)
    assert q["radius_ratio"]["min"] == pytest.approx(1.0, abs=1e-9)


@pytest.mark.slow
def test_mesh_is_tagged_checked_and_positive(meshed, capped):
    mesh, report = meshed.mesh, meshed.report
    assert np.all(tet_signed_volumes(mesh.points_mm, mesh.tets) > 0)
    names = {f.name: f.role for f in mesh.faces}
    assert names == {"wall": "wall", "outlet": "outlet", "inlet_1": "inlet"}
    # every boundary triangle carries one of the listed ids, each cap one patch
    assert set(np.unique(mesh.boundary_face_ids)) == {f.id for f in mesh.faces}
    checks = report["checks"]
    for cap in capped.caps:
        assert checks["caps"][cap.name]["relative_error"] <= 0.02
        assert checks["caps"][cap.name]["patches"] == 1
    assert checks["volume_mm3"] == pytest.approx(signed_volume(capped.vertices, capped.faces), rel=0.02)
    # cap frames carried to faces.json: outlet normal is the ureter axis, outward (-z)
    outlet = mesh.face("outlet")
    assert np.dot(outlet.normal, [0, 0, -1]) > 0.99
    assert outlet.radius_mm == pytest.approx(capped.caps[0].radius_mm, rel=0.02)
    q = report["quality"]["dihedral_deg"]
    assert q["min"] > 5.0 and 60 < q["median"] < 80
    assert report["counts"]["tetrahedra"] == len(mesh.tets)


@pytest.mark.slow
def test_mesh_directory_roundtrip(meshed, tmp_path):
    out = write_mesh_dir(meshed.mesh, tmp_path / "m")
    back = read_mesh_dir(out)                      # the reader re-checks tags and orientation
    assert len(back.tets) == len(meshed.mesh.tets)
    assert np.array_equal(np.sort(back.boundary_face_ids), np.sort(meshed.mesh.boundary_face_ids))


@pytest.mark.slow
def test_checks_catch_a_mistagged_cap(meshed, capped):
    mesh = meshed.mesh
    ids = mesh.boundary_face_ids.copy()
    outlet = mesh.face("outlet").id
    ids[ids == outlet] = 1                          # lose the outlet's tags
    with pytest.raises(ComputationError, match="outlet"):
        check_tagged_mesh(mesh.points_mm, mesh.tets, mesh.boundary_faces, ids, capped)
    flipped = mesh.tets.copy()
    flipped[:5] = flipped[:5][:, [0, 2, 1, 3]]
    with pytest.raises(ComputationError, match="inverted"):
        check_tagged_mesh(mesh.points_mm, flipped, mesh.boundary_faces, mesh.boundary_face_ids, capped)


def test_coarsening_never_hands_on_a_folded_surface():
    """The exact surface of phantom syn0001 pre (seed 1): decimated to a 0.6 mm edge it got 3
    sharp folds, and capping then refused the surface. The coarsening checks its result and
    decimates less instead."""
    case = make_patient(1, 1, PhantomConfig())["pre"]
    v, f = case.surface_vertices, case.surface_faces
    assert check_surface(v, f).simulation_ready
    cv, cf, info = coarsen_surface(v, f, 0.6)
    assert check_surface(cv, cf).simulation_ready
    assert info["decimated"] and len(cf) < len(f)
    assert [r["reasons"] for r in info["rejected"]] == [["3 sharp folds: adjacent faces whose normals turn by "
                                                         "more than 150 degrees"]]    # the full reduction folds


def test_a_cap_keeps_only_its_largest_patch():
    """A wall triangle at a cap's rim that passes the plane, normal and loop tests but touches
    the cap's disc only at a vertex stays wall: the cap is its largest edge-connected patch."""
    from cfd.volume_mesh import _main_patch

    angles = np.linspace(0.0, 2 * np.pi, 13)[:-1]
    rim = np.c_[np.cos(angles), np.sin(angles), np.zeros(12)]
    stray = np.array([[1.3, 0.1, 0.0], [1.3, -0.1, 0.0]])          # beyond rim vertex 0
    points = np.vstack([[0.0, 0.0, 0.0], rim, stray])
    fan = np.array([[0, 1 + i, 1 + (i + 1) % 12] for i in range(12)])
    boundary = np.vstack([fan, [[1, 13, 14]]])                      # shares only vertex 1
    kept = _main_patch(points, boundary, np.arange(13))
    assert sorted(kept.tolist()) == list(range(12))
    assert sorted(_main_patch(points, boundary, np.arange(12)).tolist()) == list(range(12))
    assert _main_patch(points, boundary, np.array([12])).tolist() == [12]
