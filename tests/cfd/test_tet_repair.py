"""Repairs of fTetWild tetrahedra (`cfd.tet_repair`): flips that raise the smallest dihedral angles,
and the split of boundary-locked tetrahedra."""
import numpy as np
import pytest

from cfd.meshdir import boundary_faces_of_tets
from cfd.tet_repair import improve_by_flips, locked_tets, repair_tetrahedra, split_boundary_locked_tets
from foundation.geometry import tet_dihedral_angles_deg, tet_signed_volumes


def _flat_pair(height: float) -> tuple[np.ndarray, np.ndarray]:
    """Two tetrahedra on the two sides of a unit equilateral triangle, apexes `height` off its centroid."""
    centre = [0.5, np.sqrt(3) / 6]
    points = np.array([[0, 0, 0], [1, 0, 0], [0.5, np.sqrt(3) / 2, 0], [*centre, height], [*centre, -height]])
    return points, np.array([[0, 1, 2, 3], [0, 2, 1, 4]])


def _boundary(tets: np.ndarray) -> set[tuple[int, ...]]:
    return {tuple(sorted(f)) for f in boundary_faces_of_tets(tets)[0].tolist()}


def _boundary_edges(tets: np.ndarray) -> set[tuple[int, int]]:
    return {tuple(sorted(e)) for f in boundary_faces_of_tets(tets)[0].tolist()
            for e in ((f[0], f[1]), (f[1], f[2]), (f[2], f[0]))}


def test_a_flat_pair_becomes_three_around_the_joining_edge():
    points, tets = _flat_pair(0.05)
    before = tet_dihedral_angles_deg(points, tets).min()
    out, record = improve_by_flips(points, tets)
    assert len(out) == 3 and record["flips_2_3"] == 1
    assert all({3, 4} <= set(t) for t in out.tolist())           # every new tet holds the edge d-e
    assert tet_signed_volumes(points, out).min() > 0
    assert tet_signed_volumes(points, out).sum() == pytest.approx(tet_signed_volumes(points, tets).sum(), rel=1e-12)
    assert _boundary(out) == _boundary(tets)
    assert record["min_dihedral_after_deg"] > 1.9 * before       # 9.8 -> 19.7 degrees
    assert not locked_tets(out, _boundary_edges(out), len(points)).any()


def test_a_locked_pair_is_unlocked_even_when_its_angles_are_good():
    points, tets = _flat_pair(0.5)                               # 60 degrees, but every edge on the boundary
    assert locked_tets(tets, _boundary_edges(tets), len(points)).all()
    out, _ = improve_by_flips(points, tets, target_deg=1.0)
    assert len(out) == 3 and not locked_tets(out, _boundary_edges(out), len(points)).any()


def _jittered_box(amplitude: float):
    """A structured unit-cube mesh (5^3 cubes, 750 tets) with its interior vertices moved at
    random by up to `amplitude` cell widths (seeded): pytetwild's output varies between machines."""
    from cfd.fem.manufactured import box_mesh

    points, tets = box_mesh((5, 5, 5))
    interior = np.setdiff1d(np.arange(len(points)), np.unique(boundary_faces_of_tets(tets)[0]))
    rng = np.random.default_rng(0)
    points[interior] += amplitude * 0.2 * rng.uniform(-1, 1, (len(interior), 3))
    return points, tets


def test_a_mesh_with_nothing_below_the_target_comes_back_as_it_was():
    points, tets = _jittered_box(0.0)
    out, record = improve_by_flips(points, tets, target_deg=10.0)
    assert record["flips_2_3"] == record["flips_3_2"] == 0
    assert np.array_equal(out, tets)


def test_a_jittered_mesh_keeps_its_boundary_and_volume_and_gains_quality(monkeypatch):
    points, tets = _jittered_box(0.3)
    assert tet_signed_volumes(points, tets).min() > 0
    out, record = improve_by_flips(points, tets)
    assert record["edge_removals"] >= 1
    assert _boundary(out) == _boundary(tets)
    assert tet_signed_volumes(points, out).min() > 0
    assert tet_signed_volumes(points, out).sum() == pytest.approx(1.0, rel=1e-12)
    assert record["min_dihedral_before_deg"] == pytest.approx(tet_dihedral_angles_deg(points, tets).min())
    assert record["min_dihedral_after_deg"] > 15.0                                  # 7.5 -> 15.7 degrees
    old, new = ({tuple(sorted(t)) for t in m.tolist()} for m in (tets, out))
    worst = lambda group: tet_dihedral_angles_deg(points, np.array(sorted(group))).min()   # noqa: E731
    assert worst(new - old) > worst(old - new)
    again, _ = improve_by_flips(points, tets)
    assert np.array_equal(again, out)                            # the same mesh, the same flips
    # with rings of three only (2-3 and 3-2 flips) the same mesh gets to 8.7 degrees
    import cfd.tet_repair as repair

    monkeypatch.setattr(repair, "MAX_RING", 3)
    out3, record3 = improve_by_flips(points, tets)
    assert record3["flips_2_3"] >= 1 and record3["flips_3_2"] >= 1 and record3["edge_removals"] == 0
    assert record["min_dihedral_before_deg"] + 1.0 < record3["min_dihedral_after_deg"] < 10.0


def test_boundary_locked_tetrahedra_are_split_at_their_best_interior_point():
    """A tetrahedron whose six edges all lie on the boundary has no free P2 velocity node; split,
    it keeps its boundary triangles and volume, gains interior edges, and its children are no
    flatter than those of a split at the centroid."""
    # two tets sharing a face: every edge of both is a boundary edge
    p = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1]], dtype=float)
    t = np.array([[0, 1, 2, 3], [1, 2, 3, 4]])
    t[tet_signed_volumes(p, t) < 0] = t[tet_signed_volumes(p, t) < 0][:, [0, 2, 1, 3]]
    p2, t2, count = split_boundary_locked_tets(p, t)
    assert count == 2 and len(t2) == 8 and len(p2) == 7
    vol = tet_signed_volumes(p2, t2)
    assert np.all(vol > 0) and vol.sum() == pytest.approx(tet_signed_volumes(p, t).sum(), rel=1e-12)
    assert _boundary(t2) == _boundary(t)
    assert split_boundary_locked_tets(p2, t2)[2] == 0    # nothing locked is left
    centroids = np.vstack([p, p[t].mean(axis=1)])
    at_centroid = np.vstack([np.where(np.arange(4) == i, 5 + k, t[k]) for k in range(2) for i in range(4)])
    assert tet_dihedral_angles_deg(p2, t2).min() > tet_dihedral_angles_deg(centroids, at_centroid).min() + 1.0


def test_repair_flips_before_it_splits():
    """The locked flat pair is mended by a 2-3 flip, so nothing is split."""
    points, tets = _flat_pair(0.05)
    p2, t2, record = repair_tetrahedra(points, tets)
    assert record["split_locked"] == 0 and record["flips_2_3"] == 1 and len(p2) == len(points)
    assert record["min_dihedral_after_deg"] > record["min_dihedral_before_deg"]


def test_four_tetrahedra_around_an_edge_become_four_without_it():
    """Edge removal on a ring of four: fTetWild's tetrahedra around one interior edge of the demo
    patient's 0.6 mm mesh (mm, centred; the edge is 2-3). Neither a 2-3 nor a 3-2 flip applies;
    triangulating the ring's quadrilateral the better way and joining it to both ends of the
    edge raises the smallest dihedral angle from 9.7 to 18.0 degrees."""
    points = np.array([[0.1391, -0.164, -0.0338], [-0.0429, 0.0991, -0.0463], [-0.0695, -0.0627, 0.115],
                       [0.0159, 0.1067, -0.0606], [0.1389, 0.0932, 0.1547], [-0.1814, -0.0723, -0.1291]])
    tets = np.array([[5, 3, 1, 2], [5, 0, 3, 2], [3, 4, 1, 2], [3, 0, 4, 2]])
    negative = tet_signed_volumes(points, tets) < 0
    tets[negative] = tets[negative][:, [0, 2, 1, 3]]
    before = tet_dihedral_angles_deg(points, tets).min()
    out, record = improve_by_flips(points, tets)
    assert record["edge_removals"] == 1 and record["flips_2_3"] == record["flips_3_2"] == 0
    assert len(out) == 4 and not any({2, 3} <= set(t) for t in out.tolist())   # the edge is gone
    assert tet_signed_volumes(points, out).min() > 0
    assert tet_signed_volumes(points, out).sum() == pytest.approx(tet_signed_volumes(points, tets).sum(), rel=1e-9)
    assert _boundary(out) == _boundary(tets)
    assert before < 10 and record["min_dihedral_after_deg"] > 17


def test_edge_removal_refuses_a_ring_that_is_not_one_cycle():
    from cfd.tet_repair import _cycle

    assert _cycle([(1, 2), (2, 3), (3, 4), (4, 1)]) == [1, 2, 3, 4]
    assert _cycle([(1, 2), (2, 3), (3, 1), (4, 5), (5, 6), (6, 4)]) is None    # two triangles
    assert _cycle([(1, 2), (2, 3), (3, 4)]) is None                              # open
    assert _cycle([(1, 2, 3), (2, 3), (3, 1)]) is None
