"""Virtual pyeloplasty on analytic lumens: the UPJ finder, the funnel's validity and width, the
pelvis reduction, the clear errors and the command line (exit codes, no partial output)."""
from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from cfd.lumen import Tube, lumen_from_tubes
from cfd.pyeloplasty.arguments import check_options
from cfd.pyeloplasty.narrowing import find_upj_narrowing
from cfd.pyeloplasty.operation import virtual_pyeloplasty
from foundation.errors import ComputationError, InputError
from foundation.geometry import signed_volume
from foundation.surface_validity import check_surface
from foundation.surface_write import write_surface
from kidmesh.cli import main

SPACING = 0.2
NECK = (-12.0, -15.0)          # the narrowed neck along z (mm), radius NECK_R
NECK_R, URETER_R, PELVIS_R = 0.6, 1.5, 6.0


def _narrowed_system() -> list[Tube]:
    """A pelvis sphere (r 6 mm) at the origin, a ureter (r 1.5 mm) down -z to z = -45 with a
    3 mm neck of r 0.6 mm between z = -12 and -15 and 2 mm cones either side."""
    return [Tube((0, 0, 0), (0, 0, 0), PELVIS_R, PELVIS_R), Tube((0, 0, -4), (0, 0, -10), 2.0, URETER_R),
            Tube((0, 0, -10), (0, 0, NECK[0]), URETER_R, NECK_R), Tube((0, 0, NECK[0]), (0, 0, NECK[1]), NECK_R, NECK_R),
            Tube((0, 0, NECK[1]), (0, 0, -17), NECK_R, URETER_R), Tube((0, 0, -17), (0, 0, -45), URETER_R, URETER_R)]


@pytest.fixture(scope="module")
def narrowed():
    # no Taubin smoothing: it would narrow a 3-voxel neck below its analytic radius
    return lumen_from_tubes(_narrowed_system(), spacing_mm=SPACING, blend_mm=0.3, smoothing_iterations=0)


@pytest.fixture(scope="module")
def operated(narrowed):
    return virtual_pyeloplasty(*narrowed)


def _axis_radius(vertices: np.ndarray, faces: np.ndarray, z: float, reach: float = 4.0) -> float:
    """Mean distance from the z axis of the section of the lumen by the plane at height z (mm),
    counting the section points within `reach` mm of the axis (the tube's own loop)."""
    segments = trimesh.intersections.mesh_plane(trimesh.Trimesh(vertices, faces, process=False), [0, 0, 1], [0, 0, z])
    r = np.hypot(segments[..., 0], segments[..., 1]).ravel()
    return float(r[r < reach].mean())


def test_finder_returns_the_known_narrowing(narrowed):
    n = find_upj_narrowing(*narrowed)
    assert np.linalg.norm(n.centre_mm - [0, 0, np.mean(NECK)]) <= 2 * SPACING
    assert n.radius_mm == pytest.approx(NECK_R, abs=SPACING / 2)
    assert n.ureter_radius_mm == pytest.approx(URETER_R, abs=SPACING / 2)
    assert n.pelvis_radius_mm == pytest.approx(PELVIS_R, abs=2 * SPACING)
    # below the midpoint radius (1.05 mm): the 3 mm neck and about 1 mm of each cone
    assert 3.0 <= n.length_mm <= 6.0
    assert n.outlet_tip_mm[2] < -40
    json.dumps(n.as_dict())


def test_virtual_post_is_valid_and_as_wide_as_the_ureter(narrowed, operated):
    v, f = narrowed
    new_v, new_f, record = operated
    report = check_surface(new_v, new_f)
    assert report.simulation_ready and report.genus == 0 and report.n_self_intersecting_pairs == 0
    target = record["target_radius_mm"]
    assert target == pytest.approx(URETER_R, abs=SPACING / 2)
    # sliced independently of the code under test, over the old neck and its cones
    for z in np.arange(-10.5, -17.01, 0.5):
        assert _axis_radius(new_v, new_f, z) >= 0.9 * target, z
    assert record["narrowest_radius_after_mm"] >= 0.9 * target
    # funnel-shaped: wider above the anastomosis than the pre-operative cone there
    assert _axis_radius(new_v, new_f, -8.0) > _axis_radius(v, f, -8.0) + 0.1
    # the rest as it was: the distal ureter and the pelvis far from the UPJ
    for z in (-35.0, -25.0):
        assert _axis_radius(new_v, new_f, z) == pytest.approx(_axis_radius(v, f, z), abs=0.03)
    top = new_v[:, 2].max()
    assert top == pytest.approx(v[:, 2].max(), abs=0.05)
    assert record["volume_after_mL"] > record["volume_before_mL"]
    assert record["volume_before_mL"] == pytest.approx(signed_volume(v, f) / 1000, abs=1e-4)   # rounded
    assert record["surface_checks"]["simulation_ready"] and record["funnel_length_mm"] > 0
    # back near the input's resolution, not the operation's fine voxels
    assert len(new_f) <= 3 * len(f) and record["output_edge_mm"] <= target / 2 + 1e-9
    json.dumps(record)


def test_pelvis_reduction_shrinks_the_pelvis_and_stays_valid(narrowed, operated):
    new_v, new_f, record = virtual_pyeloplasty(*narrowed, reduce_pelvis=0.3)
    assert check_surface(new_v, new_f).simulation_ready
    # the sphere's equator: about 70 % of its radius is left
    assert _axis_radius(new_v, new_f, 0.0, reach=10.0) == pytest.approx(0.7 * PELVIS_R, abs=0.5)
    assert record["volume_after_mL"] < operated[2]["volume_after_mL"] - 0.3
    # the ureter still joins the smaller pelvis through the funnel
    assert record["narrowest_radius_after_mm"] >= 0.9 * record["target_radius_mm"]


def test_a_tube_without_narrowing_is_refused():
    v, f = lumen_from_tubes([Tube((0, 0, 0), (0, 0, 0), 6, 6), Tube((0, 0, -4), (0, 0, -40), 1.5, 1.5)],
                            spacing_mm=0.25, blend_mm=0.5)
    with pytest.raises(ComputationError, match="no narrowing found") as err:
        find_upj_narrowing(v, f, source="even.vtp")
    assert "even.vtp" in str(err.value) and "ureter below it" in str(err.value)


def _ureter_with_distal_neck(upj_r: float) -> tuple[np.ndarray, np.ndarray]:
    """Pelvis r 6 mm, ureter r 1.5 mm to z = -60 with a neck of radius `upj_r` at z = -12..-15 and
    a narrower one (r 0.5 mm) at z = -40..-43, 34 mm below the pelvis: a ureteral narrowing."""
    def neck(top: float, bottom: float, r: float) -> list[Tube]:
        return [Tube((0, 0, top + 2), (0, 0, top), URETER_R, r), Tube((0, 0, top), (0, 0, bottom), r, r),
                Tube((0, 0, bottom), (0, 0, bottom - 2), r, URETER_R)]
    tubes = [Tube((0, 0, 0), (0, 0, 0), PELVIS_R, PELVIS_R), Tube((0, 0, -4), (0, 0, -10), 2.0, URETER_R),
             *neck(-12.0, -15.0, upj_r), Tube((0, 0, -17), (0, 0, -38), URETER_R, URETER_R),
             *neck(-40.0, -43.0, 0.5), Tube((0, 0, -45), (0, 0, -60), URETER_R, URETER_R)]
    return lumen_from_tubes(tubes, spacing_mm=0.25, blend_mm=0.3, smoothing_iterations=0)


def test_the_narrowing_is_the_junctions_not_a_narrower_one_down_the_ureter():
    n = find_upj_narrowing(*_ureter_with_distal_neck(0.8))
    assert -16.0 <= n.centre_mm[2] <= -11.0
    assert n.radius_mm == pytest.approx(0.8, abs=0.15)
    assert n.as_dict()["below_pelvis_body_mm"] < 10.0


def test_a_narrowing_only_down_the_ureter_is_refused_and_named():
    with pytest.raises(ComputationError, match="no narrowing found") as err:
        find_upj_narrowing(*_ureter_with_distal_neck(URETER_R), source="distal.vtp")
    assert "ureteral narrowing" in str(err.value) and "distal.vtp" in str(err.value)


def test_a_blob_without_ureter_is_refused():
    m = trimesh.creation.icosphere(subdivisions=3, radius=8.0)
    with pytest.raises(ComputationError, match="no ureter") as err:
        virtual_pyeloplasty(m.vertices, m.faces, source="blob.vtp")
    assert "blob.vtp" in str(err.value)


def test_options_and_a_target_that_would_not_widen_are_refused(narrowed):
    for radius, fraction in ((-1.0, 0.0), (0.0, 0.0), (float("nan"), 0.0), (None, 0.6), (None, -0.1)):
        with pytest.raises(InputError):
            check_options(radius, fraction)
    with pytest.raises(InputError, match="would not widen"):
        virtual_pyeloplasty(*narrowed, radius_mm=0.3)


def test_cli_writes_surface_and_record_or_nothing(tmp_path, narrowed):
    pre = tmp_path / "pre.vtp"
    write_surface(pre, *narrowed)
    post, record = tmp_path / "out" / "post.vtp", tmp_path / "out" / "post.json"
    # bad options are refused before the input is read (it does not exist)
    for bad in (["--radius-mm", "-2"], ["--reduce-pelvis", "0.8"]):
        assert main(["pyeloplasty", "-i", str(tmp_path / "missing.vtp"), "-o", str(post)] + bad) == 2
    assert main(["pyeloplasty", "-i", str(pre), "-o", str(tmp_path / "post.txt")]) == 2
    assert not (tmp_path / "out").exists()
    assert main(["pyeloplasty", "-i", str(pre), "-o", str(post), "--json", str(record),
                 "--outlet", "0,0,-46"]) == 0
    data = json.loads(record.read_text())
    assert data["surface_checks"]["simulation_ready"] and data["narrowing_before"]["radius_mm"] < 0.7
    assert post.stat().st_size > 0
    # no narrowing: exit 3, and neither file
    even = tmp_path / "even.vtp"
    write_surface(even, *lumen_from_tubes([Tube((0, 0, 0), (0, 0, 0), 6, 6), Tube((0, 0, -4), (0, 0, -40), 1.5, 1.5)],
                                          spacing_mm=0.25, blend_mm=0.5))
    post2, record2 = tmp_path / "none" / "post.vtp", tmp_path / "none" / "post.json"
    assert main(["pyeloplasty", "-i", str(even), "-o", str(post2), "--json", str(record2)]) == 3
    assert not post2.exists() and not record2.exists()
