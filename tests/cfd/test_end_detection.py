"""Centerline end detection, the anatomy rule, ambiguity and landmarks on analytic lumens."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

from cfd.end_detection import (assign_boundaries, check_landmarks, detect_outlet, extract_centerline)
from cfd.lumen import Tube, collecting_system_tubes, lumen_from_tubes, voxelize_closed
from foundation.errors import ComputationError, InputError


@pytest.fixture(scope="module")
def kidney():
    """Pelvis r 8 mm at the origin, ureter r 1.5 mm down -z for 40 mm, three calyces r 2.5 mm."""
    return lumen_from_tubes(collecting_system_tubes(), spacing_mm=0.35)


def test_voxelize_closed_volume_of_a_sphere():
    m = trimesh.creation.icosphere(subdivisions=4, radius=5.0)
    mask, grid = voxelize_closed(m.vertices, m.faces, 0.25)
    # voxel count volume vs the polyhedron's: within 2 % at 20 voxels per radius
    assert mask.sum() * 0.25 ** 3 == pytest.approx(m.volume, rel=0.02)


def test_kidney_ends_radii_and_outlet(kidney):
    v, f = kidney
    cl = extract_centerline(v, f)
    tubes = cl.tube_ends
    assert len(tubes) == 4                      # ureter + three calyces, no spurs
    assert cl.pelvis_radius_mm == pytest.approx(8.0, abs=1.0)
    outlet = detect_outlet(cl)
    # the ureter's rounded end is at z = -0.7*8 - 40 - 1.5 = -47.1; the centerline stops inside it
    assert outlet.tip[2] < -42 and np.hypot(outlet.tip[0], outlet.tip[1]) < 0.6
    assert outlet.radius_mm == pytest.approx(1.5, abs=0.4)   # 0.35 mm voxels
    calyx = [e for e in tubes if e is not outlet]
    for e in calyx:
        assert e.radius_mm == pytest.approx(2.5, abs=0.4)
    specs = assign_boundaries(cl)
    assert [s.name for s in specs] == ["outlet", "inlet_1", "inlet_2", "inlet_3"]
    assert specs[0].end is outlet
    # the tangent at the cut points along the tube, towards its tip (within 5 degrees)
    point, tangent = outlet.frame_at(outlet.radius_mm)
    assert np.degrees(np.arccos(abs(tangent @ [0, 0, -1]))) < 5 and tangent[2] < 0


def test_single_inlet_takes_the_widest_calyx(kidney):
    cl = extract_centerline(*kidney)
    specs = assign_boundaries(cl, single_inlet=True)
    assert [s.role for s in specs] == ["outlet", "inlet"]
    assert specs[1].end.radius_mm == max(e.radius_mm for e in cl.tube_ends if e is not specs[0].end)


def test_single_inlet_without_calyx_cuts_the_pelvis_opposite_the_upj():
    v, f = lumen_from_tubes([Tube((0, 0, 0), (0, 0, 0), 7, 7), Tube((0, 0, -5), (0, 0, -35), 1.5, 1.5)],
                            spacing_mm=0.4)
    cl = extract_centerline(v, f)
    specs = assign_boundaries(cl, single_inlet=True)
    inlet = specs[1]
    assert inlet.end is None and inlet.normal[2] > 0.95   # opposite the ureter, which leaves at -z


def test_two_similar_tubes_are_ambiguous():
    tubes = [Tube((0, 0, 0), (0, 0, 0), 7, 7), Tube((0, 0, -5), (0, -12, -30), 1.5, 1.5),
             Tube((0, 0, -5), (0, 12, -30), 1.5, 1.5)]
    cl = extract_centerline(*lumen_from_tubes(tubes, spacing_mm=0.4))
    with pytest.raises(ComputationError, match="ambiguous outlet") as err:
        detect_outlet(cl)
    # the message lists both candidates with coordinates and radius
    assert str(err.value).count("radius") >= 2 and "--outlet" in str(err.value)
    # a landmark at one of them resolves it
    specs = assign_boundaries(cl, outlets=[np.array([0.0, 12.0, -31.0])])
    assert specs[0].end.tip[1] > 8


def test_sphere_has_no_tubular_end():
    m = trimesh.creation.icosphere(subdivisions=3, radius=8.0)
    with pytest.raises(ComputationError, match="no tubular end|no centerline"):
        assign_boundaries(extract_centerline(m.vertices, m.faces))


def test_landmark_far_from_surface_is_an_input_error(kidney):
    v, f = kidney
    check_landmarks(v, f, {"outlet 1": np.array([0.0, 0.0, -47.0])}, 5.0)
    with pytest.raises(InputError, match="too far"):
        check_landmarks(v, f, {"outlet 1": np.array([0.0, 50.0, -47.0])}, 5.0)


def test_two_landmarks_on_one_end_are_refused(kidney):
    cl = extract_centerline(*kidney)
    with pytest.raises(InputError, match="same tube end"):
        assign_boundaries(cl, outlets=[np.array([0, 0, -46.0])], inlets=[np.array([0, 0, -45.0])])


def test_a_bulb_on_a_thin_tube_is_found_at_the_finer_spacing():
    """A clubbed minor calyx on a short neck at the side of a 1 mm calyx tube (as the phantom
    draws them): thinning at the first spacing (0.5 mm, two voxels across the tube's radius)
    leaves the bulb no skeleton branch; the second extraction, at three voxels across the tube
    ends' median radius, gives it its own end."""
    bulb = np.array([2.1, 0.0, 30.0])
    tubes = [Tube((0, 0, 0), (0, 0, 0), 6, 6), Tube((0, 0, -4), (0, 0, -45), 1.2, 1.2),
             Tube((0, 0, 4), (0, 0, 40), 1.0, 1.0), Tube((0.3, 0, 30), tuple(bulb), 0.8, 1.17)]
    v, f = lumen_from_tubes(tubes, spacing_mm=0.3, blend_mm=1.0)
    cl = extract_centerline(v, f)
    assert cl.diagnostics["first_spacing_mm"] == pytest.approx(0.5)
    assert cl.diagnostics["finer_spacing_tried_mm"][-1] == pytest.approx(cl.spacing_mm, abs=1e-4)
    assert cl.spacing_mm < 0.3
    tips = np.array([e.tip for e in cl.tube_ends])
    assert len(tips) == 3                                   # ureter, calyx, bulb
    assert np.min(np.linalg.norm(tips - bulb, axis=1)) < 1.5
    assert np.min(np.linalg.norm(tips - [0, 0, -46.2], axis=1)) < 3.0   # the ureter is kept
    # the anatomy rule gives the bulb its own inlet
    specs = assign_boundaries(cl)
    assert [s.role for s in specs] == ["outlet", "inlet", "inlet"]
    # an explicit spacing is used as given: no second extraction
    assert extract_centerline(v, f, spacing_mm=0.5).spacing_mm == pytest.approx(0.5)


def test_a_finer_centerline_that_loses_an_end_is_not_used():
    from cfd.end_detection import Centerline, TubeEnd, _keeps_every_end

    def end(tip, radius=1.0):
        pts = np.array([tip, [0.0, 0.0, 0.0]], dtype=float)
        return TubeEnd(tip=np.array(tip, float), radius_mm=radius, length_mm=10.0, path_length_mm=10.0,
                       points=pts, arc_mm=np.array([0.0, 10.0]), radii_mm=np.array([radius, radius]),
                       significant=True)

    def line(*ends):
        return Centerline(ends=list(ends), pelvis_centre=np.zeros(3), pelvis_radius_mm=5.0,
                          spacing_mm=0.3, n_skeleton_voxels=100)

    first = line(end([0, 0, -40]), end([0, 0, 40]))
    assert _keeps_every_end(line(end([0, 0.5, -39]), end([0, 0, 41]), end([3, 0, 30])), first)
    # the ureter's end is gone (thinning dropped its branch at that grid): keep the first
    assert not _keeps_every_end(line(end([0, 0, 41]), end([3, 0, 30])), first)
    # within max(3 mm, 2 radii): a wide tube's end may move further
    assert _keeps_every_end(line(end([0, 0, -35]), end([0, 0, 40])), line(end([0, 0, -40], 3.0), end([0, 0, 40])))
