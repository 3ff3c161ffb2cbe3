import json

import numpy as np
import pytest
import trimesh

from foundation.errors import InputError
from foundation.geometry import sharp_fold_faces
from foundation.self_intersection import self_intersecting_pairs
from foundation.surface_validity import check_surface


def _sphere(sub=3, r=10.0, centre=(0.0, 0.0, 0.0)):
    s = trimesh.creation.icosphere(subdivisions=sub, radius=r)
    return np.asarray(s.vertices) + np.asarray(centre), np.asarray(s.faces)


def _cube(side=2.0):
    b = trimesh.creation.box(extents=(side, side, side))
    return np.asarray(b.vertices), np.asarray(b.faces)


def _tetra(offset=(0.0, 0.0, 0.0)):
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float) + offset
    f = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    return v, f


def test_icosphere_is_simulation_ready():
    r = check_surface(*_sphere())
    assert r.simulation_ready, r.reasons
    assert (r.watertight, r.edge_manifold, r.vertex_manifold, r.consistently_oriented, r.outward) == (True,) * 5
    assert r.euler_characteristic == 2 and r.genus == 0 and r.n_components == 1
    assert r.n_self_intersecting_pairs == 0 and r.n_sharp_folds == 0 and r.reasons == []
    # inscribed polyhedron: volume just under the sphere's (within 1%: sagitta of 642-vertex mesh)
    assert 0.99 * 4 / 3 * np.pi * 1000 < r.volume < 4 / 3 * np.pi * 1000


def test_cube_volume_area_and_euler_characteristic_exact():
    r = check_surface(*_cube(2.0))
    assert r.euler_characteristic == 2 and r.genus == 0 and r.simulation_ready
    assert r.volume == pytest.approx(8.0, abs=1e-12) and r.signed_volume > 0
    assert r.area == pytest.approx(24.0, abs=1e-12)
    assert (r.n_vertices, r.n_faces, r.n_edges) == (8, 12, 18)


def test_torus_has_genus_one():
    t = trimesh.creation.torus(major_radius=5.0, minor_radius=2.0)
    r = check_surface(t.vertices, t.faces)
    assert r.watertight and r.consistently_oriented and r.outward
    assert r.euler_characteristic == 0 and r.genus == 1 and r.genus_per_component == [1]
    assert not r.simulation_ready and any("genus 1" in s for s in r.reasons)


def test_flipped_face_is_not_consistently_oriented():
    v, f = _sphere(2)
    f = f.copy()
    f[7] = f[7, ::-1]
    r = check_surface(v, f)
    assert r.watertight and not r.consistently_oriented
    assert r.n_misoriented_edges == 3          # the three edges of the flipped face
    assert not r.simulation_ready and any("orientation" in s for s in r.reasons)


def test_all_faces_flipped_is_consistent_but_inward():
    v, f = _sphere(2)
    r = check_surface(v, f[:, ::-1])
    assert r.consistently_oriented and not r.outward and r.signed_volume < 0
    assert any("inward" in s for s in r.reasons)


def test_removed_face_is_not_watertight():
    v, f = _sphere(2)
    r = check_surface(v, f[1:])
    assert not r.watertight and r.n_boundary_edges == 3 and r.edge_manifold
    assert r.genus is None and not r.outward
    assert any("watertight" in s and "3 edges" in s for s in r.reasons)


def test_interpenetrating_spheres_intersect_and_separate_ones_do_not():
    va, fa = _sphere(3)
    vb, fb = _sphere(3, centre=(5.0, 0.0, 0.0))
    r = check_surface(np.r_[va, vb], np.r_[fa, fb + len(va)])
    assert r.n_self_intersecting_pairs > 0 and r.n_components == 2
    assert not r.simulation_ready
    vc, fc = _sphere(3, centre=(20.5, 0.0, 0.0))
    r2 = check_surface(np.r_[va, vc], np.r_[fa, fc + len(va)])
    assert r2.n_self_intersecting_pairs == 0 and r2.n_components == 2
    assert r2.genus_per_component == [0, 0]
    assert any("2 connected components" in s for s in r2.reasons)


def test_pushed_through_vertex_produces_intersecting_pairs():
    v, f = _sphere(2)
    v = v.copy()
    v[0] = -1.3 * v[0]                          # through the centre and out of the far side
    r = check_surface(v, f)
    assert r.watertight and r.n_self_intersecting_pairs > 0 and not r.simulation_ready
    pairs = self_intersecting_pairs(v, f)
    assert pairs.shape == (r.n_self_intersecting_pairs, 2) and np.all(pairs[:, 0] < pairs[:, 1])
    # every intersecting pair involves a face of the moved vertex's fan (the rest is untouched)
    fan = np.flatnonzero((f == 0).any(axis=1))
    assert np.all(np.isin(pairs, fan).any(axis=1))


def test_pairs_sharing_one_vertex_are_tested_beyond_it():
    s, a, b = [0, 0, 0], [1, 0, 0], [0, 1, 0]
    piercing = np.array([s, a, b, [0.2, 0.2, -1.0], [0.2, 0.2, 1.0]], float)
    f = np.array([[0, 1, 2], [0, 3, 4]])
    assert check_surface(piercing, f).n_self_intersecting_pairs == 1
    touching = np.array([s, a, b, [-1.0, -1.0, -1.0], [-1.0, -1.0, 1.0]], float)
    assert check_surface(touching, f).n_self_intersecting_pairs == 0
    # coplanar fan pieces that overlap beyond the common vertex
    overlap = np.array([s, a, b, [1.0, 0.5, 0.0], [0.5, 1.0, 0.0]], float)
    assert check_surface(overlap, f).n_self_intersecting_pairs == 1
    apart = np.array([s, a, b, [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]], float)
    assert check_surface(apart, f).n_self_intersecting_pairs == 0



def test_fan_pieces_with_nearly_collinear_disjoint_rims_do_not_intersect():
    # A planar cap fanned from its centre, where the cut crossed a flat facet: two rim edges lie on
    # one line, apart along it. The rim of one tilts by less than the contact tolerance, so
    # that only one end of the other is within tolerance of its line; still no contact.
    tol = 1e-9 * np.linalg.norm([4.0, 1.0, 0.0])                   # CONTACT_REL of the diagonal
    c = [0.4, -1.0, 0.0]
    p, q = [1.0, 0.0, 0.0], [0.5, 0.5 * tol, 0.0]                   # tilted by tol over 0.5
    u, w = [0.25, 0.0, 0.0], [-3.0, 0.0, 0.0]
    v = np.array([c, p, q, u, w], float)
    f = np.array([[0, 1, 2], [0, 3, 4]])
    assert len(self_intersecting_pairs(v, f)) == 0
    # the same rims overlapping along the line do touch beyond the centre
    v_overlap = np.array([c, p, q, [0.75, 0.0, 0.0], w], float)
    assert len(self_intersecting_pairs(v_overlap, f)) == 1


def test_coplanar_disjoint_triangles_overlap_and_containment():
    big = [[0, 0, 0], [4, 0, 0], [0, 4, 0]]
    inner = [[0.5, 0.5, 0], [1.5, 0.5, 0], [0.5, 1.5, 0]]      # wholly inside the big one
    v = np.array(big + inner, float)
    assert check_surface(v, np.array([[0, 1, 2], [3, 4, 5]])).n_self_intersecting_pairs == 1
    outside = np.array(big + [[5, 5, 0], [6, 5, 0], [5, 6, 0]], float)
    assert check_surface(outside, np.array([[0, 1, 2], [3, 4, 5]])).n_self_intersecting_pairs == 0


def test_sharp_fold_is_detected():
    flat = np.array([[0, 0, 0], [1, 0, 0], [0.5, 1, 0], [0.5, -1, 0]], float)
    f = np.array([[0, 1, 2], [1, 0, 3]])
    assert check_surface(flat, f).n_sharp_folds == 0
    folded = flat.copy()
    folded[3] = [0.5, 0.9, 0.1]                 # second face folded back almost onto the first
    r = check_surface(folded, f)
    assert r.n_sharp_folds == 1 and any("sharp fold" in s for s in r.reasons)
    # a right-angle crease is not a fold at the default 150 degrees, but is at 80
    crease = flat.copy()
    crease[3] = [0.5, 0.0, 1.0]
    assert check_surface(crease, f).n_sharp_folds == 0
    assert check_surface(crease, f, fold_angle_deg=80.0).n_sharp_folds == 1
    # the faces on those edges, for a local fix
    assert sharp_fold_faces(flat, f).tolist() == [] and sharp_fold_faces(folded, f).tolist() == [0, 1]
    assert sharp_fold_faces(crease, f).tolist() == [] and sharp_fold_faces(crease, f, 80.0).tolist() == [0, 1]


def test_two_tetrahedra_touching_at_a_vertex_are_not_vertex_manifold():
    va, fa = _tetra()
    vb, fb = _tetra(offset=(1.0, 0.0, 0.0))     # vertex 1 of the first = vertex 0 of the second
    v = np.r_[va, vb[1:]]
    fb = fb + 3
    fb[fb == 3] = 1
    r = check_surface(v, np.r_[fa, fb])
    assert r.watertight and r.edge_manifold and not r.vertex_manifold
    assert r.n_nonmanifold_vertices == 1 and r.n_components == 1
    assert any("vertex-manifold" in s for s in r.reasons)


def test_degenerate_duplicate_and_dangling():
    v, f = _cube()
    r = check_surface(np.r_[v, [[9.0, 9.0, 9.0]]], f)
    assert r.n_dangling_vertices == 1 and r.simulation_ready and r.notes
    collinear = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0]], float)
    assert check_surface(collinear, np.array([[0, 1, 2]])).n_degenerate_faces == 1
    assert check_surface(v, np.r_[f, [[0, 0, 1]]]).n_degenerate_faces == 1
    only_degenerate = check_surface(np.eye(3), np.array([[0, 0, 1]]))    # nothing left to analyse
    assert not only_degenerate.simulation_ready and only_degenerate.n_degenerate_faces == 1
    all_at_one_point = check_surface(np.zeros((3, 3)), np.array([[0, 1, 2]]))
    assert all_at_one_point.n_degenerate_faces == 1 and all_at_one_point.n_duplicate_vertices == 2
    # a triangle soup (as read from STL without merging): duplicates, holes, no intersections
    soup_v = v[f].reshape(-1, 3)
    soup = check_surface(soup_v, np.arange(len(soup_v)).reshape(-1, 3))
    assert soup.n_duplicate_vertices == len(soup_v) - 8
    assert not soup.watertight and soup.n_self_intersecting_pairs == 0


def test_rigid_motion_and_scale_do_not_change_the_verdict():
    v, f = _sphere(2)
    rng = np.random.default_rng(3)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.linalg.det(q))
    for scale in (1e-3, 1.0, 1e3):
        r = check_surface(scale * v @ q.T + rng.normal(size=3) * 100 * scale, f)
        assert r.simulation_ready and r.n_self_intersecting_pairs == 0
        assert r.volume == pytest.approx(check_surface(v, f).volume * scale ** 3, rel=1e-9)


def test_report_is_json_ready():
    d = check_surface(*_cube()).to_dict()
    back = json.loads(json.dumps(d))
    assert back["simulation_ready"] is True and back["euler_characteristic"] == 2


@pytest.mark.parametrize("v,f,msg", [
    (np.zeros((4, 2)), np.array([[0, 1, 2]]), "(V, 3)"),
    (np.zeros((4, 3)), np.array([[0, 1]]), "(F, 3)"),
    (np.zeros((4, 3)), np.array([[0, 1, 7]]), "indices"),
    (np.array([[0, 0, np.nan], [1, 0, 0], [0, 1, 0]]), np.array([[0, 1, 2]]), "NaN"),
    (np.zeros((4, 3)), np.zeros((0, 3), int), "no faces"),
    (np.array([[1e300, -1e300, 0.0], [-1e300, 0.0, 0.0], [0.0, 1e300, 0.0]]), np.array([[0, 1, 2]]), "units"),
])
def test_bad_arrays_raise_input_error(v, f, msg):
    with pytest.raises(InputError, match=msg.replace("(", r"\(").replace(")", r"\)")):
        check_surface(v, f)
