"""Property-based tests of `foundation.surface_validity.check_surface` on random small triangle soups.

Properties: whatever the arrays hold, check_surface returns a report or raises a KidMeshError
(an InputError), nothing else; every flag and count of the report agrees with a plain
recount of the faces (a watertight surface uses every edge exactly twice, a consistently
oriented one traverses every two-face edge in opposite directions, the Euler characteristic is
V - E + F, ...); `simulation_ready` means no reason and every check passed; the report is JSON.
The same style as tests/kidmesh/test_volume_io_fuzz.py: hypothesis, a bounded max_examples, no deadline.
"""
from __future__ import annotations

import json
from collections import Counter

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from scipy.spatial import ConvexHull

from foundation.errors import InputError, KidMeshError
from foundation.surface_validity import check_surface

FUZZ = settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])

# Lattice points make coincident vertices, collinear corners and coplanar faces common.
lattice = st.integers(-2, 2).map(float)
coordinate = lattice | st.floats(-50.0, 50.0, allow_nan=False, allow_infinity=False)


@st.composite
def soups(draw):
    n_v = draw(st.integers(3, 10))
    n_f = draw(st.integers(1, 14))
    v = draw(hnp.arrays(np.float64, (n_v, 3), elements=coordinate))
    f = draw(hnp.arrays(np.int64, (n_f, 3), elements=st.integers(0, n_v - 1)))
    return v, f


def _components(faces: np.ndarray) -> int:
    parent: dict[int, int] = {}

    def find(x: int) -> int:
        parent.setdefault(x, x)
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x
    for a, b, c in faces.tolist():
        parent[find(a)] = find(b)
        parent[find(b)] = find(c)
    return len({find(x) for x in list(parent)})


def _assert_consistent(v: np.ndarray, f: np.ndarray, r) -> None:
    """Every flag and count of report `r` against a recount of the faces."""
    tf = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 2] != f[:, 0])]
    undirected, directed = Counter(), Counter()
    for tri in tf.tolist():
        for a, b in zip(tri, tri[1:] + tri[:1]):
            undirected[(min(a, b), max(a, b))] += 1
            directed[(a, b)] += 1
    counts = list(undirected.values())
    assert r.n_vertices == len(v) and r.n_faces == len(f)
    assert r.n_edges == len(undirected)
    assert r.n_boundary_edges == sum(c == 1 for c in counts)
    assert r.n_nonmanifold_edges == sum(c > 2 for c in counts)
    assert r.watertight == (len(tf) > 0 and all(c == 2 for c in counts))
    if r.watertight:                      # the defining property, stated on its own
        assert r.n_boundary_edges == 0 and r.n_nonmanifold_edges == 0 and len(tf) * 3 == 2 * r.n_edges
    assert r.edge_manifold == all(c <= 2 for c in counts)
    misoriented = sum(1 for (a, b), c in undirected.items()
                      if c == 2 and (directed[(a, b)] == 2 or directed[(b, a)] == 2))
    assert r.n_misoriented_edges == misoriented
    assert r.consistently_oriented == (misoriented == 0)
    used = set(tf.ravel().tolist())
    assert r.euler_characteristic == len(used) - len(undirected) + len(tf)
    assert r.n_dangling_vertices == len(v) - len(set(f.ravel().tolist()))
    assert r.n_components == _components(tf)
    assert r.vertex_manifold == (r.n_nonmanifold_vertices == 0)
    assert 0 <= r.n_nonmanifold_vertices <= len(used)
    closed = r.watertight and r.edge_manifold and r.consistently_oriented
    assert (r.genus is not None) == (closed and r.n_components > 0)
    if r.genus is not None:
        assert len(r.genus_per_component) == r.n_components and r.genus == sum(r.genus_per_component)
    if r.outward:
        assert closed and r.signed_volume > 0
    assert r.volume == abs(r.signed_volume) and r.area >= 0
    tri = v[f]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1).sum()
    assert np.isclose(r.area, area, rtol=1e-9, atol=1e-12)
    assert 0 <= r.n_degenerate_faces <= len(f) and len(f) - len(tf) <= r.n_degenerate_faces
    assert 0 <= r.n_duplicate_vertices < len(v)
    assert r.n_self_intersecting_pairs >= 0 and r.n_sharp_folds >= 0
    assert r.simulation_ready == (not r.reasons)
    if r.simulation_ready:
        assert closed and r.outward and r.vertex_manifold and r.n_components == 1 and r.genus == 0
        assert r.n_degenerate_faces == r.n_duplicate_vertices == r.n_self_intersecting_pairs == 0
        assert r.n_sharp_folds == 0
    json.dumps(r.to_dict())               # plain Python types only


@FUZZ
@given(soup=soups())
def test_random_soups_give_a_consistent_report(soup):
    v, f = soup
    _assert_consistent(v, f, check_surface(v, f))


@FUZZ
@given(soup=soups(), angle=st.floats(0.0, 180.0))
def test_fold_angle_changes_only_the_fold_count(soup, angle):
    v, f = soup
    a, b = check_surface(v, f), check_surface(v, f, fold_angle_deg=angle)
    assert a.to_dict() | {"n_sharp_folds": 0, "fold_angle_deg": 0, "reasons": [], "simulation_ready": 0} == \
        b.to_dict() | {"n_sharp_folds": 0, "fold_angle_deg": 0, "reasons": [], "simulation_ready": 0}
    _assert_consistent(v, f, b)


_garbage = st.one_of(
    st.none(), st.integers(), st.floats(), st.text(max_size=5),
    st.lists(st.lists(st.one_of(st.integers(-3, 12), st.floats(), st.none(), st.text(max_size=2)),
                      max_size=4), max_size=6),
    hnp.arrays(hnp.scalar_dtypes(), hnp.array_shapes(max_dims=3, max_side=5)),
)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(vertices=_garbage | soups().map(lambda s: s[0]), faces=_garbage | soups().map(lambda s: s[1]))
def test_any_input_gives_a_report_or_a_kidmesh_error(vertices, faces):
    try:
        r = check_surface(vertices, faces)
    except KidMeshError as err:
        assert isinstance(err, InputError) and str(err).strip()
        return
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces).astype(np.int64)
    _assert_consistent(v, f, r)


def _hull(seed: int, n: int, scale: float, shift: tuple[float, float, float]):
    """The convex hull of n random points on a sphere, outward wound: a closed genus-0 surface."""
    rng = np.random.default_rng(seed)
    p = rng.normal(size=(n, 3))
    p = p / np.linalg.norm(p, axis=1, keepdims=True) * scale + np.asarray(shift)
    hull = ConvexHull(p)
    f = hull.simplices.copy()
    normal = np.cross(p[f[:, 1]] - p[f[:, 0]], p[f[:, 2]] - p[f[:, 0]])
    inward = np.einsum("ij,ij->i", normal, hull.equations[:, :3]) < 0
    f[inward] = f[inward][:, ::-1]
    used = np.unique(f)
    remap = np.full(n, -1)
    remap[used] = np.arange(len(used))
    return p[used], remap[f]


@FUZZ
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(6, 40), scale=st.floats(1.0, 100.0),
       shift=st.tuples(*[st.floats(-300.0, 300.0)] * 3), which=st.integers(0, 10**6))
def test_closed_hulls_and_their_defects(seed, n, scale, shift, which):
    v, f = _hull(seed, n, scale, shift)
    r = check_surface(v, f)
    _assert_consistent(v, f, r)
    assert r.watertight and r.edge_manifold and r.vertex_manifold and r.consistently_oriented and r.outward
    assert r.n_components == 1 and r.genus == 0 and r.euler_characteristic == 2
    k = which % len(f)
    opened = np.delete(f, k, axis=0)                        # a hole: its three edges become boundary
    r = check_surface(v, opened)
    _assert_consistent(v, opened, r)
    assert not r.watertight and r.n_boundary_edges == 3 and r.genus is None and not r.simulation_ready
    flipped = f.copy()
    flipped[k] = flipped[k][::-1]                           # one face against its neighbours
    r = check_surface(v, flipped)
    _assert_consistent(v, flipped, r)
    assert not r.consistently_oriented and r.n_misoriented_edges == 3 and not r.simulation_ready
    r = check_surface(v, f[:, ::-1])                        # inside out
    _assert_consistent(v, f[:, ::-1], r)
    assert r.consistently_oriented and not r.outward and r.signed_volume < 0 and not r.simulation_ready
    soup = v[f].reshape(-1, 3)                              # STL-like: every face its own corners
    r = check_surface(soup, np.arange(len(soup)).reshape(-1, 3))
    assert not r.watertight and r.n_boundary_edges == 3 * len(f) and r.n_duplicate_vertices > 0
