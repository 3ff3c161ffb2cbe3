"""End cuts: whole-loop splits on coarse surfaces, the volume each cut takes, cuts near the tip."""
from __future__ import annotations

import numpy as np
import pytest

from cfd.capping import _require_on_plane, clip_and_cap
from cfd.end_detection import assign_boundaries, extract_centerline
from cfd.lumen import Tube, lumen_from_tubes
from cfd.plane_clip import clip_plane
from cfd.surface import boundary_loops, surface_polydata, validation_report
from cfd.volume_mesh import MeshOptions, volume_mesh
from foundation.errors import ComputationError
from foundation.geometry import signed_volume


def ring_tube(radius: float, ring_z: list[np.ndarray], sections: int) -> tuple[np.ndarray, np.ndarray]:
    """A closed, outward prism-like tube along z (mm): rings of `sections` vertices at the
    heights `ring_z` (one (sections,) array per ring), closed by a fan at either end."""
    t = 2 * np.pi * np.arange(sections) / sections
    rings = [np.stack([radius * np.cos(t), radius * np.sin(t), np.broadcast_to(z, t.shape)], 1) for z in ring_z]
    v = np.vstack(rings + [[[0, 0, np.min(ring_z[0])], [0, 0, np.max(ring_z[-1])]]])
    k, faces = sections, []
    for r in range(len(rings) - 1):
        a, b = r * k + np.arange(k), (r + 1) * k + np.arange(k)
        faces += [np.stack([a, np.roll(a, -1), b], 1), np.stack([np.roll(a, -1), np.roll(b, -1), b], 1)]
    lo, hi, top = len(v) - 2, len(v) - 1, (len(rings) - 1) * k + np.arange(k)
    faces += [np.stack([np.full(k, lo), np.roll(np.arange(k), -1), np.arange(k)], 1),
              np.stack([np.full(k, hi), top, np.roll(top, -1)], 1)]
    return v, np.vstack(faces)


def test_a_cut_through_triangles_longer_than_the_tube_splits_the_whole_loop():
    """A thin coarse tube (r 0.6 mm) whose lower ring zigzags between z 0.5 and 2.5 mm and whose
    triangles reach z 6: half the triangles the plane z 3 crosses have no vertex within the
    search ball (1.5 mm). Splitting only the others left a crack (and, on a network surface, a
    wall vertex on the cap's rim 0.44 mm off its plane: a cap the volume mesh lost 55 % of)."""
    k = 12
    zigzag = np.where(np.arange(k) % 2 == 0, 0.5, 2.5)
    v, f = ring_tube(0.6, [np.full(k, -6.0), zigzag, np.full(k, 6.0)], k)
    v2, f2, _, info = clip_plane(v, f, np.array([0, 0, 3.0]), np.array([0, 0, 1.0]), 0.6)
    loops = boundary_loops(f2)
    z = 3.0 + info["plane_shift_mm"]
    assert len(loops) == 1 and len(loops[0]) == 2 * k                  # every crossing face split
    assert np.abs(v2[loops[0]][:, 2] - z).max() <= 1e-12               # the whole rim on the plane
    assert v2[:, 2].max() == pytest.approx(z, abs=1e-12)


def test_removed_volume_of_a_prism_cut_is_exact():
    k = 16
    v, f = ring_tube(1.0, [np.full(k, -5.0), np.full(k, 0.0), np.full(k, 5.0)], k)
    _, _, _, info = clip_plane(v, f, np.array([0, 0, 2.0]), np.array([0, 0, 1.0]), 1.0)
    polygon = 0.5 * k * np.sin(2 * np.pi / k)                         # regular k-gon, r = 1
    z = 2.0 + info["plane_shift_mm"]
    assert info["removed_volume_mm3"] == pytest.approx(polygon * (5.0 - z), rel=1e-12)


@pytest.fixture(scope="module")
def kidney():
    """Pelvis r 6 mm, ureter r 1.5 mm to z -24 (rounded: its wall ends at z -25.5), one calyx
    r 2 mm to x 14 (wall at x 16)."""
    tubes = [Tube((0, 0, 0), (0, 0, 0), 6, 6), Tube((0, 0, -4), (0, 0, -24), 1.5, 1.5),
             Tube((4, 0, 0), (14, 0, 0), 2.0, 2.0)]
    v, f = lumen_from_tubes(tubes, spacing_mm=0.3)
    cl = extract_centerline(v, f)
    capped, cuts = clip_and_cap(v, f, assign_boundaries(cl), 1.0, 0.0, cl.pelvis_centre, cl.pelvis_radius_mm)
    return v, f, cl, capped, cuts


def test_cut_volumes_add_up_to_what_capping_removed(kidney):
    v, f, _, capped, cuts = kidney
    closed, kept = signed_volume(v, f), signed_volume(capped.vertices, capped.faces)
    assert sum(c["removed_volume_mm3"] for c in cuts) == pytest.approx(closed - kept, rel=1e-9)
    for cut in cuts:
        assert cut["removed_volume_fraction"] == pytest.approx(cut["removed_volume_mm3"] / closed, rel=1e-12)


def test_cuts_sit_one_radius_in_from_the_wall_normal_to_the_axis(kidney):
    """The skeleton stops short of the wall; extended to the wall along its
    tangent, the cut lands one radius in from the tip: about the rounded end (a hemisphere,
    2/3 pi r^3) is what it takes, and the cap is normal to the tube."""
    v, _, cl, capped, cuts = kidney
    axes = {"outlet": np.array([0, 0, -1.0]), "inlet_1": np.array([1.0, 0, 0])}
    for cap, cut in zip(capped.caps, cuts):
        axis, radius = axes[cap.name], cap.radius_mm
        assert cap.normal @ axis > np.cos(np.radians(2.0))
        assert cut["axis_angle_deg"] <= 10.0
        depth = float(np.max(v @ axis) - cap.centroid @ axis)          # from the wall's tip
        assert depth == pytest.approx(radius, rel=0.25)
        assert cut["distance_from_surface_tip_mm"] == pytest.approx(depth, rel=0.25)
        # what a hemispherical end of the cap's radius loses to a plane `depth` below its tip
        h = min(depth, radius)
        expected = np.pi * h ** 2 * (3 * radius - h) / 3 + np.pi * radius ** 2 * max(depth - radius, 0.0)
        assert cut["removed_volume_mm3"] == pytest.approx(expected, rel=0.15)
    for end in cl.tube_ends:  # the extended centerline ends on the wall (thinning stopped 2-3 mm short)
        tip, axis = end.frame_at(0.0)
        assert end.extension_mm > end.radius_mm
        assert (tip + end.extension_mm * axis) @ axis == pytest.approx(np.max(v @ axis), abs=0.2)
    assert validation_report(capped.vertices, capped.faces)["simulation_ready"]


def test_a_rim_off_its_plane_is_refused():
    """The guard behind the cap-area check: a cut whose rim is not on its plane (here, a loop
    record whose plane is tilted against the cut actually made) fails before meshing, naming
    the cut."""
    rim = np.array([[1.0, 0, 0], [0, 1.0, 0], [-1.0, 0, 0], [0, -1.0, 0.4]])
    with pytest.raises(ComputationError, match="inlet_4.*not on its plane.*0.4 mm off"):
        _require_on_plane(rim, {"name": "inlet_4", "plane_origin_mm": [0, 0, 0], "plane_normal": [0, 0, 1.0]})


@pytest.mark.slow
def test_a_cap_narrower_than_the_edge_meshes_within_the_area_check():
    """A coarse surface (edges ~1.5 mm, as the network writes them) of a pelvis with a ureter,
    a calyx and a thin side branch (cap radius ~0.6 mm) meshed at a 1.5 mm edge: the branch's
    cap, narrower than one edge, is refined by the sizing field on its own and keeps its area
    within the 2 % check."""
    tubes = [Tube((0, 0, 0), (0, 0, 0), 5, 5), Tube((0, 0, -4), (0, 0, -26), 1.5, 1.5),
             Tube((4, 0, 0), (14, 0, 0), 2.0, 2.0), Tube((0, 3, 0), (0, 13, 0), 0.8, 0.8)]
    poly = surface_polydata(*lumen_from_tubes(tubes, spacing_mm=0.3)).decimate(0.98, volume_preservation=True)
    v = np.asarray(poly.points, dtype=float)
    f = np.asarray(poly.faces).reshape(-1, 4)[:, 1:]
    cl = extract_centerline(v, f)
    capped, _ = clip_and_cap(v, f, assign_boundaries(cl), 1.0, 0.0, cl.pelvis_centre, cl.pelvis_radius_mm)
    small = min(capped.caps, key=lambda c: c.radius_mm)
    assert 2 * small.radius_mm < 1.5
    assert max(c.planarity_mm for c in capped.caps) < 1e-9
    checks = volume_mesh(capped, MeshOptions(edge_mm=1.5)).report["checks"]
    assert all(c["relative_error"] <= 0.02 and c["patches"] == 1 for c in checks["caps"].values())
