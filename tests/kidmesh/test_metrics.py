import numpy as np
import pytest
import trimesh

from kidmesh import metrics as M
from foundation.errors import InputError

# Icosphere subdivision 4 (2562 vertices): inscribed polyhedron, edge ~0.066 r, circumradius of a
# face ~0.038 r, so every face lies within a sagitta of ~0.00075 r of the sphere
# (0.0075 mm at r = 10, 0.008 mm at r = 11).  Tolerances below add sampling noise to that.
SAGITTA_REL = 0.00075


def _sphere(r, centre=(0.0, 0.0, 0.0), sub=4):
    s = trimesh.creation.icosphere(subdivisions=sub, radius=r)
    return np.asarray(s.vertices) + np.asarray(centre, float), np.asarray(s.faces)


def _grid(h, n, centre=(0.0, 0.0, 0.0)):
    aff = np.diag([h, h, h, 1.0])
    aff[:3, 3] = np.asarray(centre) - (n - 1) / 2 * h
    return aff


def test_concentric_spheres_distances_are_one_mm():
    d = M.surface_distances(_sphere(10.0), _sphere(11.0), n_samples=20_000, seed=1)
    tol = 11 * SAGITTA_REL + 1e-3               # tessellation of both spheres
    for key in ("assd", "hd", "hd95", "mean_pred_to_ref", "mean_ref_to_pred"):
        assert d[key] == pytest.approx(1.0, abs=tol), key


def test_shifted_sphere_hausdorff_is_the_shift():
    d = M.surface_distances(_sphere(10.0), _sphere(10.0, centre=(0.5, 0.0, 0.0)), n_samples=20_000)
    # HD = 0.5 at the poles on the x axis; the sample nearest a pole misses it by < ~0.1 mm of arc,
    # which lowers the distance by 0.5 (1 - cos(0.01)) ~ 3e-5 mm.
    assert d["hd"] == pytest.approx(0.5, abs=0.005)
    # distance ~ d |cos(phi)| (+ O(d^3 / r^2)); its mean over the sphere is d / 2
    assert d["assd"] == pytest.approx(0.25, abs=0.004)
    assert d["hd95"] == pytest.approx(0.475, abs=0.01)   # 95th percentile of 0.5 |c|, c ~ U(-1, 1)


def test_p2sd_and_fraction_beyond():
    small, big = _sphere(10.0), _sphere(11.0)
    # the r = 11 mesh is the r = 10 mesh scaled: each vertex is exactly 1 mm from its image (an upper
    # bound); the faces around that image come closer by at most the sagitta
    assert 1.0 - 11 * SAGITTA_REL < M.p2sd(small, big) <= 1.0 + 1e-9
    frac = M.fraction_beyond(small, _sphere(14.0))
    assert frac == {3.2: 1.0, 6.4: 0.0}
    half = M.fraction_beyond(_sphere(10.0, centre=(4.0, 0, 0)), small, thresholds=(3.2,))
    assert 0.0 < half[3.2] < 1.0


def test_point_to_triangle_distance_cases_and_exactness():
    v = np.array([[0, 0, 0], [2, 0, 0], [0, 2, 0]], float)
    f = np.array([[0, 1, 2]])
    td = M.TriangleDistance(v, f)
    pts = np.array([[0.5, 0.5, 3.0],        # above the interior: height
                    [-1.0, -1.0, 0.0],      # beyond vertex 0
                    [1.0, -2.0, 1.0],       # beyond edge 0-1
                    [2.0, 2.0, 0.0]])       # beyond the hypotenuse
    d, q, _ = td(pts)
    np.testing.assert_allclose(d, [3.0, np.sqrt(2), np.sqrt(5), np.sqrt(2)], atol=1e-12)
    np.testing.assert_allclose(q[3], [1.0, 1.0, 0.0], atol=1e-12)
    # against trimesh's independent implementation on a coarse sphere, points far and near
    sv, sf = _sphere(10.0, sub=2)
    rng = np.random.default_rng(0)
    p = rng.normal(size=(400, 3)) * np.r_[3.0, 9.0, 30.0].repeat([134, 133, 133])[:, None]
    ours = M.point_to_surface(p, (sv, sf))
    theirs = trimesh.proximity.closest_point(trimesh.Trimesh(sv, sf, process=False), p)[1]
    np.testing.assert_allclose(ours, theirs, atol=1e-9)


def test_sampling_is_area_weighted_and_seeded():
    box = trimesh.creation.box(extents=(1.0, 2.0, 4.0))
    pts, face = M.sample_surface(box.vertices, box.faces, 40_000, seed=5)
    again, _ = M.sample_surface(box.vertices, box.faces, 40_000, seed=5)
    np.testing.assert_array_equal(pts, again)
    normal = np.abs(box.face_normals[face]).argmax(axis=1)     # which pair of sides
    share = np.bincount(normal, minlength=3) / len(face)
    areas = np.array([2 * 8.0, 2 * 4.0, 2 * 2.0]) / 28.0        # x-, y-, z-facing sides
    np.testing.assert_allclose(share, areas, atol=0.01)         # ~4 binomial sd
    # points lie on the surface
    assert np.abs(M.point_to_surface(pts[:2000], (box.vertices, box.faces))).max() < 1e-12


def test_rasterized_sphere_volume_and_exact_inside():
    v, f = _sphere(10.0)
    aff = _grid(0.5, 48)
    mask = M.rasterize(v, f, (48, 48, 48), aff)
    assert mask.dtype == np.uint8
    assert mask.sum() * 0.5 ** 3 == pytest.approx(4 / 3 * np.pi * 1000, rel=0.01)
    centres = np.argwhere(np.ones_like(mask)) * 0.5 + aff[:3, 3]
    r = np.linalg.norm(centres, axis=1)
    clear = np.abs(r - 10.0) > 10 * SAGITTA_REL + 1e-6        # centres not within the tessellation band
    assert np.array_equal(mask.ravel().astype(bool)[clear], (r < 10.0)[clear])


def test_rasterize_on_grid_aligned_faces_and_oblique_grid():
    box = trimesh.creation.box(extents=(4.0, 4.0, 4.0))
    aff = np.eye(4)
    aff[:3, 3] = -5.0                        # the box's faces pass exactly through voxel centres
    mask = M.rasterize(box.vertices, box.faces, (11, 11, 11), aff)
    # half-open ownership: one layer of the closed 5x5x5 block of centres is outside
    assert mask.sum() == 64
    # anisotropic, rotated grid: volume still within 1%
    rot = trimesh.transformations.rotation_matrix(0.3, [1, 2, 3])[:3, :3]
    oblique = np.eye(4)
    oblique[:3, :3] = rot @ np.diag([0.4, 0.5, 0.7])
    oblique[:3, 3] = -oblique[:3, :3] @ np.array([30.0, 25.0, 18.0])
    v, f = _sphere(10.0)
    m = M.rasterize(v, f, (60, 50, 36), oblique)
    assert m.sum() * abs(np.linalg.det(oblique[:3, :3])) == pytest.approx(4 / 3 * np.pi * 1000, rel=0.01)


def test_dice_of_offset_spheres_matches_lens_volume():
    r, d, h, n = 10.0, 6.0, 0.5, 64
    aff = _grid(h, n, centre=(d / 2, 0, 0))
    a = M.rasterize(*_sphere(r), (n, n, n), aff)
    b = M.rasterize(*_sphere(r, centre=(d, 0, 0)), (n, n, n), aff)
    lens = np.pi * (4 * r + d) * (2 * r - d) ** 2 / 12
    expected = lens / (4 / 3 * np.pi * r ** 3)
    assert M.dice(a, b) == pytest.approx(expected, rel=0.01)
    assert M.jaccard(a, b) == pytest.approx(expected / (2 - expected), rel=0.015)
    assert M.dice(a, a) == 1.0 and M.jaccard(a, np.zeros_like(a)) == 0.0


def test_boundary_points_of_a_block():
    mask = np.zeros((5, 5, 5), np.uint8)
    mask[1:4, 1:4, 1:4] = 1
    aff = _grid(2.0, 5)
    pts = M.boundary_points(mask, aff)
    assert len(pts) == 26                    # all but the centre voxel
    assert not np.any(np.all(np.isclose(pts, 0.0), axis=1))     # the centre (world 0) is interior
    assert np.abs(pts).max() == pytest.approx(2.0)


def test_outer_metrics_against_a_rasterized_sphere():
    h, n = 0.5, 48
    aff = _grid(h, n)
    mask = M.rasterize(*_sphere(10.0), (n, n, n), aff)
    # each boundary centre is inside the r=10 surface and has an outside neighbour h away:
    # its distance to r=12 is 2 + [0, h); surface samples of r=12 are >= 2 from every centre.
    out = M.outer_distances(_sphere(12.0), mask, aff, n_samples=20_000)
    assert 2.0 - 0.01 < out["assd_outer"] < 2.0 + h
    assert 2.0 - 0.01 < out["hd_outer"] < 2.0 + np.sqrt(3) * h
    assert M.assd_outer(_sphere(10.0), mask, aff, n_samples=20_000) < h
    assert M.hd_outer(_sphere(10.0), mask, aff, n_samples=20_000) < np.sqrt(3) * h


def test_surface_report_collects_everything():
    h, n = 0.5, 48
    aff = _grid(h, n)
    truth = _sphere(10.0)
    mask = M.rasterize(*truth, (n, n, n), aff)
    rep = M.surface_report(_sphere(10.5, sub=3), ref=truth, mask=mask, affine=aff, n_samples=10_000)
    assert rep["watertight"] and rep["n_self_intersecting_pairs"] == 0 and rep["euler_characteristic"] == 2
    assert rep["assd_mesh"] == pytest.approx(0.5, abs=0.03)      # sub=3 sagitta ~0.03 mm at r=10.5
    assert rep["p2sd"] == pytest.approx(0.5, abs=0.01)           # vertices lie on r = 10.5
    assert rep["fraction_vertices_beyond_3.2mm"] == 0.0
    # Dice of a 10.5 mm ball against a 10 mm one: (2 * 1000) / (1000 + 1157.6)
    assert rep["dice"] == pytest.approx(2 * 1000 / (1000 + 10.5 ** 3), rel=0.02)
    assert rep["validity"]["simulation_ready"] is True
    # the outer metrics do not overwrite the mesh ones
    assert rep["mean_pred_to_ref"] == pytest.approx(0.5, abs=0.03)
    assert rep["mean_pred_to_boundary"] != rep["mean_pred_to_ref"]
    v, f = _sphere(10.0, sub=2)
    open_rep = M.surface_report((v, f[1:]), mask=mask, affine=aff, n_samples=2_000)
    assert open_rep["dice"] is None and "not closed" in open_rep["dice_note"]


def test_bad_inputs_raise():
    with pytest.raises(InputError, match="different shapes"):
        M.dice(np.zeros((2, 2, 2)), np.zeros((2, 2, 3)))
    v, f = _sphere(10.0, sub=1)
    with pytest.raises(InputError, match="open surface"):
        M.rasterize(v, f[1:], (4, 4, 4), np.eye(4))
    with pytest.raises(InputError, match="affine"):
        M.boundary_points(np.ones((2, 2, 2)), np.zeros((4, 4)))
    with pytest.raises(InputError, match="pred"):
        M.surface_distances((np.zeros((3, 2)), f), (v, f))
