"""Clipping, capping, cap frames and flow extensions on analytic lumens."""
from __future__ import annotations

import ast

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from cfd.capping import clip_and_cap, close_open_ends
from cfd.end_detection import assign_boundaries, extract_centerline
from cfd.lumen import Tube, lumen_from_tubes
from cfd.planar_polygon import (
    ear_clip,
    polygon_area,
    tri_signed_area_2d,
    triangulate_planar_loop,
)
from cfd.plane_clip import clip_plane
from cfd.surface import boundary_loops, validation_report
from cfd.surface_faces import triangle_areas
from foundation.errors import ComputationError
from foundation.geometry import signed_volume
from kidmesh.phantom.cohort import PhantomConfig, make_patient


@pytest.fixture(scope="module")
def tube_kidney():
    """Pelvis r 6 mm, ureter r 1.5 mm along -z (20 mm), one calyx r 2 mm along +x."""
    tubes = [Tube((0, 0, 0), (0, 0, 0), 6, 6), Tube((0, 0, -4), (0, 0, -24), 1.5, 1.5),
             Tube((4, 0, 0), (14, 0, 0), 2.0, 2.0)]
    return lumen_from_tubes(tubes, spacing_mm=0.3)


def test_cylinder_cut_is_exact_and_local():
    m = trimesh.creation.cylinder(radius=2.0, height=20.0, sections=48)
    m = trimesh.Trimesh(*trimesh.remesh.subdivide_to_size(m.vertices, m.faces, 0.5))
    v, f = np.asarray(m.vertices), np.asarray(m.faces)
    v2, f2, _, info = clip_plane(v, f, np.array([0, 0, 6.0]), np.array([0, 0, 1.0]), 2.0)
    loops = boundary_loops(f2)
    assert len(loops) == 1
    z = 6.0 + info["plane_shift_mm"]
    assert abs(info["plane_shift_mm"]) <= 0.25 * info["edge_length_mm"] + 1e-12
    assert np.allclose(v2[loops[0]][:, 2], z, atol=1e-9)             # on the plane
    assert v2[:, 2].max() == pytest.approx(z, abs=1e-9)               # the end beyond is gone
    kept = v[v[:, 2] < z]
    # no original vertex moved: every one below the plane is still there, exactly
    assert cKDTree(v2).query(kept)[0].max() == 0.0
    assert info["closest_vertex_to_plane_mm"] > 0


def test_triangulations_cover_the_polygon():
    theta = np.linspace(0, 2 * np.pi, 40, endpoint=False)
    r = 2 + 0.5 * np.cos(3 * theta)                                   # a non-convex trefoil
    poly = np.stack([r * np.cos(theta), r * np.sin(theta)], 1)
    extra, tri = triangulate_planar_loop(poly)
    pts = np.vstack([poly, extra])
    assert np.all(tri_signed_area_2d(pts, tri) > 0)
    assert tri_signed_area_2d(pts, tri).sum() == pytest.approx(polygon_area(poly), rel=1e-9)
    ears = ear_clip(poly)
    assert len(ears) == len(poly) - 2
    assert tri_signed_area_2d(poly, ears).sum() == pytest.approx(polygon_area(poly), rel=1e-9)
    assert np.all(tri_signed_area_2d(poly, ears) > 0)


def test_clip_and_cap_kidney(tube_kidney):
    v, f = tube_kidney
    cl = extract_centerline(v, f)
    specs = assign_boundaries(cl)
    assert [s.name for s in specs] == ["outlet", "inlet_1"]
    capped, cuts = clip_and_cap(v, f, specs)
    report = validation_report(capped.vertices, capped.faces)
    assert report["simulation_ready"], report["reasons"]
    assert sorted(np.unique(capped.face_ids).tolist()) == [1, 2, 3]
    outlet, inlet = capped.caps
    assert outlet.normal @ [0, 0, -1] > 0.99 and inlet.normal @ [1, 0, 0] > 0.99   # outward, axial
    # cut one radius in from the wall at the end of the centerline: effective radius within 10 %
    # of the tube's
    assert outlet.radius_mm == pytest.approx(1.5, rel=0.1)
    assert inlet.radius_mm == pytest.approx(2.0, rel=0.1)
    # cap area = the area of its tagged triangles (planar, so exact to round-off)
    for cap in capped.caps:
        tagged = triangle_areas(capped.vertices, capped.faces[capped.face_ids == cap.id]).sum()
        assert tagged == pytest.approx(cap.area_mm2, rel=1e-9)
    # removed volume = a cylinder from the cut to the segment end plus the rounded end, with the
    # measured cap radius (marching cubes + smoothing make the tube a little thinner) (10 %)
    d_out = outlet.centroid[2] - (-24.0)
    d_in = 14.0 - inlet.centroid[0]
    r_out, r_in = outlet.radius_mm, inlet.radius_mm
    expected = (np.pi * r_out ** 2 * d_out + 2 / 3 * np.pi * r_out ** 3
                + np.pi * r_in ** 2 * d_in + 2 / 3 * np.pi * r_in ** 3)
    removed = signed_volume(v, f) - signed_volume(capped.vertices, capped.faces)
    assert removed == pytest.approx(expected, rel=0.1)
    assert all(abs(c["plane_shift_mm"]) <= 0.25 * c["edge_length_mm"] for c in cuts)


def test_flow_extension_length_and_circularity(tube_kidney):
    v, f = tube_kidney
    specs = assign_boundaries(extract_centerline(v, f))
    plain, _ = clip_and_cap(v, f, specs)
    ext, _ = clip_and_cap(v, f, specs, extension_radii=4.0)
    report = validation_report(ext.vertices, ext.faces)
    assert report["simulation_ready"], report["reasons"]
    for a, b in zip(plain.caps, ext.caps):
        shift = (b.centroid - a.centroid) @ a.normal
        assert shift == pytest.approx(4.0 * a.radius_mm, rel=0.02)   # extension length in radii
        assert b.radius_mm == pytest.approx(a.radius_mm, rel=0.02)   # equal-area circle
        assert b.normal @ a.normal == pytest.approx(1.0, abs=1e-12)
        assert b.loop_max_radius_mm == pytest.approx(b.radius_mm, rel=0.03)  # round at the end


def test_close_open_ends_of_an_open_tube():
    m = trimesh.creation.cylinder(radius=2.0, height=10.0, sections=32)
    keep = np.abs(m.face_normals[:, 2]) < 0.5                         # drop both end discs
    v, f = np.asarray(m.vertices), np.asarray(m.faces)[keep]
    capped, loops = close_open_ends(v, f)
    assert len(loops) == 2 and len(capped.caps) == 2
    report = validation_report(capped.vertices, capped.faces)
    assert report["simulation_ready"], report["reasons"]
    normals = sorted(c.normal[2] for c in capped.caps)
    assert normals[0] == pytest.approx(-1, abs=1e-9) and normals[1] == pytest.approx(1, abs=1e-9)
    polygon = 0.5 * 32 * 4.0 * np.sin(2 * np.pi / 32)                 # regular 32-gon, r = 2
    assert all(c.area_mm2 == pytest.approx(polygon, rel=1e-9) for c in capped.caps)


def test_neighbouring_calyces_are_cut_near_their_own_tips():
    """Phantom syn0006 post (seed 1): two pairs of calyces whose tips lie 5-7 mm apart. Cut one
    radius from the wall at the end of the extended centerline (not one radius in from the
    skeleton's end, which stops 2 mm short), each gets its own cap near its own tip, rather
    than one deeper cut at their common infundibulum serving both."""
    case = make_patient(6, 1, PhantomConfig(size=64, voxel_mm=2.0))["post"]
    v, f = case.surface_vertices, case.surface_faces
    cl = extract_centerline(v, f)
    specs = assign_boundaries(cl)
    capped, cuts = clip_and_cap(v, f, specs, 1.0, 0.0, cl.pelvis_centre, cl.pelvis_radius_mm)
    report = validation_report(capped.vertices, capped.faces)
    assert report["simulation_ready"], report["reasons"]
    assert not any(c["merged"] for c in cuts) and len(capped.caps) == len(specs)
    calyces = case.params["calyces"]
    calyces = ast.literal_eval(calyces) if isinstance(calyces, str) else calyces
    tips = np.array([c["tip_world_mm"] for c in calyces])
    nearest = [int(np.argmin(np.linalg.norm(tips - cap.centroid, axis=1))) for cap in capped.caps
               if cap.role == "inlet"]
    gaps = [float(np.min(np.linalg.norm(tips - cap.centroid, axis=1))) for cap in capped.caps if cap.role == "inlet"]
    # one cap per calyx, nearer its own tip than half the 5-7 mm to a neighbour's
    assert len(set(nearest)) == len(nearest) and max(gaps) < 3.5
    inlets = [c.name for c in capped.caps if c.role == "inlet"]
    assert inlets == [f"inlet_{i + 1}" for i in range(len(inlets))]
    # every cap is a planar section normal to its cut
    for cap, cut in zip(capped.caps, cuts):
        assert abs(cap.normal @ np.asarray(cut["plane_normal"])) > 0.99


def test_a_system_without_a_long_tube_has_no_ureter():
    """Three short calyces on a pelvis and no ureter (a reconstruction that lost it): the
    anatomy rule refuses to call a calyx the outlet."""
    tubes = [Tube((0, 0, 0), (0, 0, 0), 6, 6)] + [Tube((0, 0, 0), tuple(10 * np.array(d)), 1.5, 1.5)
                                                    for d in ((1, 0, 0), (0, 1, 0), (0, -0.6, 0.8))]
    v, f = lumen_from_tubes(tubes, spacing_mm=0.3)
    with pytest.raises(ComputationError, match="no tube is long enough to be the ureter"):
        assign_boundaries(extract_centerline(v, f))


@pytest.fixture(scope="module")
def clubbed_system():
    """Pelvis r 7 mm, ureter r 1.5 mm down about -z for 35 mm, and three clubbed calyces, the
    shapes the tube rule missed: one ball (r 3 mm) on a 4 mm neck (r 1.5 mm) along +x, and two
    balls (r 2.4 mm) on 5 mm minor calyces (r 1.6 mm) that branch from one infundibulum
    (r 2 mm) 14 mm up +z, so that neither minor is long beyond their junction. Returns the
    surface and the calyces' far tips (3, 3) mm."""
    # the ureter leans a little off the grid's axis: a straight, axis-aligned tube of exactly
    # round section can thin away entirely at some grid offsets
    tubes = [Tube((0, 0, 0), (0, 0, 0), 7.0, 7.0), Tube((0, 0, -5), (3, 1, -40), 1.5, 1.5),
             Tube((5, 0, 0), (9, 0, 0), 1.5, 1.5), Tube((11, 0, 0), (11, 0, 0), 3.0, 3.0),
             Tube((0, 0, 5), (0, 0, 14), 2.0, 2.0)]
    tips = [np.array([14.0, 0.0, 0.0])]
    for side in (1, -1):
        direction = np.array([side * 0.8, 0.0, 0.6])
        ball = np.array([0.0, 0.0, 14.0]) + 6.0 * direction
        tubes += [Tube((0, 0, 14), tuple(ball - 2.0 * direction), 1.6, 1.6), Tube(tuple(ball), tuple(ball), 2.4, 2.4)]
        tips.append(ball + 2.4 * direction)
    v, f = lumen_from_tubes(tubes, spacing_mm=0.3)
    return v, f, np.array(tips)


def test_clubbed_calyces_on_short_necks_are_inlets(clubbed_system):
    """Every clubbed calyx gets an inlet cap within 5 mm of its far tip, and there is no
    other inlet; every skeleton end is a candidate with its score."""
    v, f, tips = clubbed_system
    cl = extract_centerline(v, f)
    assert len(cl.tube_ends) == 4 and all(e.score >= 2.5 for e in cl.tube_ends)
    assert {"score", "protrusion_mm", "significant", "spur_of_tip_mm"} <= set(cl.ends[0].candidate_dict())
    specs = assign_boundaries(cl)
    assert specs[0].end.tip[2] < -30                              # the ureter is the outlet
    capped, cuts = clip_and_cap(v, f, specs, 1.0, 0.0, cl.pelvis_centre, cl.pelvis_radius_mm)
    inlets = np.array([c.centroid for c in capped.caps if c.role == "inlet"])
    assert len(inlets) == 3
    gaps = np.linalg.norm(tips[:, None] - inlets[None], axis=2).min(axis=1)
    assert gaps.max() < 5.0
    assert sum(c["removed_volume_fraction"] for c in cuts) < 0.05


def test_an_inlet_end_with_no_clean_cut_is_served_by_its_neighbour(tube_kidney):
    """An inlet end whose every plane along it fails (here one placed inside the pelvis, whose
    sections are far wider than the end's radius) is served by the nearest inlet cut and
    recorded there with its reason; an outlet, or a last inlet, that cannot be cut still
    stops with the error."""
    from cfd.end_detection import BoundarySpec, TubeEnd

    v, f = tube_kidney
    cl = extract_centerline(v, f)
    specs = assign_boundaries(cl)
    tip = cl.pelvis_centre + np.array([0.0, 0.0, 2.0])
    points = tip + np.linspace(0.0, -2.0, 9)[:, None] * np.array([0.0, 0.0, 1.0])
    inside = TubeEnd(tip=tip, radius_mm=1.0, length_mm=6.0, path_length_mm=2.0, points=points,
                     arc_mm=np.linspace(0.0, 2.0, 9), radii_mm=np.full(9, 1.0), significant=True)
    bogus = BoundarySpec(name=f"inlet_{len(specs)}", role="inlet", end=inside)
    capped, cuts = clip_and_cap(v, f, specs + [bogus], 1.0, 0.0, cl.pelvis_centre, cl.pelvis_radius_mm)
    assert len(capped.caps) == len(specs)
    holders = [c for c in cuts if c.get("not_cut")]
    assert len(holders) == 1 and holders[0]["role"] == "inlet"
    assert holders[0]["not_cut"][0]["name"] == bogus.name and "cannot cut" in holders[0]["not_cut"][0]["reason"]
    assert bogus.name in holders[0]["merged"]
    with pytest.raises(ComputationError, match="cannot cut"):
        clip_and_cap(v, f, [specs[0], bogus], 1.0, 0.0, cl.pelvis_centre, cl.pelvis_radius_mm)


def test_a_deep_cut_that_would_take_a_later_calyx_is_made_after_it(monkeypatch):
    """Calyx B branches off calyx A at x = 10. A's first plane fails and its next one lies at
    x = 8, below B's branch (as when a lobed end has no clean section near its tip): that cut
    would take B's tip with it. B is cut first instead, the x = 8 plane would then remove B's
    cap, and A gets its own cap further out."""
    import cfd.capping as capping

    tubes = [Tube((0, 0, 0), (0, 0, 0), 6, 6), Tube((0, 0, -4), (0, 0, -34), 1.5, 1.5),
             Tube((4, 0, 0), (18, 0, 0), 1.5, 1.5), Tube((10, 0, 0), (10, 9, 0), 1.0, 1.0)]
    v, f = lumen_from_tubes(tubes, spacing_mm=0.3)
    cl = extract_centerline(v, f)
    specs = assign_boundaries(cl)
    a_end = max((s.end for s in specs if s.role == "inlet"), key=lambda e: e.tip[0])
    assert a_end.tip[0] > 15 and len(specs) == 3
    shipped = capping._cut_distances

    def distances(end, *args):
        tries = shipped(end, *args)
        if end is a_end:  # beyond the tip (no section: fails), then below B's branch, then the usual
            return [-30.0, float(end.tip[0] - 8.0)] + tries
        return tries

    monkeypatch.setattr(capping, "_cut_distances", distances)
    capped, cuts = clip_and_cap(v, f, specs, 1.0, 0.0, cl.pelvis_centre, cl.pelvis_radius_mm)
    inlets = [c for c in capped.caps if c.role == "inlet"]
    assert len(inlets) == 2 and not any(c["merged"] for c in cuts)
    a_cap = max(inlets, key=lambda c: c.centroid[0])
    assert a_cap.centroid[0] > 14                             # A's own cap, near its tip
    a_cut = next(c for c in cuts if c["boundary"]["tip_mm"][0] > 15)
    assert a_cut["attempt"] >= 3                              # its x = 8 plane was refused
    assert sum(c["removed_volume_fraction"] for c in cuts) < 0.05
