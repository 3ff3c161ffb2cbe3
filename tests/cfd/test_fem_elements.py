"""Quadrature exactness, P1/P2 bases, the P2-P1 space (dof maps, interpolation, gradients)."""
import itertools
import math

import numpy as np
import pytest

from cfd.fem.elements import (LOCAL_EDGES, P2_NODES_BARY, barycentric_gradients, p1_basis,
                              p2_basis, p2_grad_bary, physical_gradients)
from cfd.fem.manufactured import box_mesh
from cfd.fem.quadrature import conical_rule, tet_rule, triangle_rule
from cfd.fem.space import P2P1Space


def _monomial_exact(powers):
    # integral over the reference simplex of prod x_i^a_i = prod a_i! / (sum a_i + d)!
    return math.prod(math.factorial(a) for a in powers) / math.factorial(sum(powers) + len(powers))


@pytest.mark.parametrize("dim, rule", [(3, tet_rule), (2, triangle_rule)])
@pytest.mark.parametrize("degree", range(0, 9))
def test_quadrature_integrates_monomials_exactly(dim, rule, degree):
    bary, w = rule(degree)
    assert bary.shape == (len(w), dim + 1)
    np.testing.assert_allclose(bary.sum(axis=1), 1.0, atol=1e-14)
    assert np.all(w > 0) and np.all(bary >= -1e-14)
    x = bary[:, 1:]
    for powers in itertools.product(range(degree + 1), repeat=dim):
        if sum(powers) > degree:
            continue
        got = np.sum(w * np.prod(x ** np.array(powers), axis=1)) / math.factorial(dim)
        # tolerance: 1e-13 relative (the fixed triangle rules carry 15 significant digits)
        assert got == pytest.approx(_monomial_exact(powers), rel=1e-13), (degree, powers)


def test_quadrature_degree_is_not_overstated():
    # the degree-2 tet rule must miss some degree-3 monomial, or the stated degree is wrong
    bary, w = tet_rule(2)
    got = np.sum(w * bary[:, 1] ** 3) / 6.0
    assert abs(got - _monomial_exact((3, 0, 0))) > 1e-6


def test_conical_rule_matches_fixed_rule_on_degree_5():
    b1, w1 = conical_rule(3, 5)
    b2, w2 = tet_rule(5)
    f = lambda b: b[:, 0] ** 2 * b[:, 1] * b[:, 2] ** 2
    assert np.sum(w1 * f(b1)) == pytest.approx(np.sum(w2 * f(b2)), rel=1e-13)


def test_p2_partition_of_unity_and_kronecker():
    rng = np.random.default_rng(1)
    lam = rng.dirichlet(np.ones(4), size=50)
    np.testing.assert_allclose(p2_basis(lam).sum(axis=1), 1.0, atol=1e-14)
    # sum_k phi_k = 2 (sum lam)^2 - sum lam, so each barycentric derivative of the sum is 3 on
    # the simplex, and its physical gradient 3 * sum_l grad lam_l = 0
    np.testing.assert_allclose(p2_grad_bary(lam).sum(axis=1), 3.0, atol=1e-14)
    np.testing.assert_allclose(p2_basis(P2_NODES_BARY), np.eye(10), atol=1e-15)
    np.testing.assert_allclose(p1_basis(lam).sum(axis=1), 1.0, atol=1e-14)


def test_p2_barycentric_derivatives_match_finite_differences():
    rng = np.random.default_rng(2)
    lam = rng.dirichlet(np.ones(4), size=5)
    g = p2_grad_bary(lam)
    h = 1e-6
    for l in range(4):
        e = np.zeros(4)
        e[l] = h
        fd = (p2_basis(lam + e) - p2_basis(lam - e)) / (2 * h)
        np.testing.assert_allclose(g[:, :, l], fd, atol=1e-8)   # central differences, O(h^2)


def test_physical_gradients_reproduce_a_quadratic_field():
    rng = np.random.default_rng(3)
    pts = rng.standard_normal((4, 3))
    tets = np.array([[0, 1, 2, 3]])
    gl, vol = barycentric_gradients(pts, tets)
    nodes = P2_NODES_BARY @ pts
    f = lambda x: x[:, 0] ** 2 + 3 * x[:, 1] * x[:, 2] - x[:, 2]
    grad_f = lambda x: np.stack([2 * x[:, 0], 3 * x[:, 2], 3 * x[:, 1] - 1], axis=1)
    lam = rng.dirichlet(np.ones(4), size=7)
    x = lam @ pts
    dphi = physical_gradients(p2_grad_bary(lam), gl)[0]          # (Q, 10, 3)
    np.testing.assert_allclose(np.einsum("qkx,k->qx", dphi, f(nodes)), grad_f(x), atol=1e-10)
    assert vol[0] == pytest.approx(abs(np.linalg.det(pts[1:] - pts[0])) / 6, rel=1e-14)


def test_degenerate_tet_is_rejected():
    pts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], float)
    with pytest.raises(ValueError, match="degenerate"):
        barycentric_gradients(pts, np.array([[0, 1, 2, 3]]))


@pytest.fixture(scope="module")
def space():
    pts, tets = box_mesh((3, 2, 2), lengths=(0.3, 0.2, 0.2))
    return P2P1Space(pts, tets)


def test_space_dof_maps(space):
    s = space
    # Euler: a Kuhn box mesh of nx ny nz cubes; each unique edge numbered once
    assert s.n_p2 == s.n_vertices + s.n_edges
    assert len(np.unique(s.edges, axis=0)) == s.n_edges and np.all(s.edges[:, 0] < s.edges[:, 1])
    assert s.tet_p2.shape == (s.n_tets, 10)
    # local edge k of each tet is the right vertex pair
    for k, (i, j) in enumerate(LOCAL_EDGES):
        e = s.tet_p2[:, 4 + k] - s.n_vertices
        np.testing.assert_array_equal(np.sort(s.tets[:, [i, j]], axis=1), s.edges[e])
    np.testing.assert_allclose(s.p2_coords[s.n_vertices:],
                               0.5 * (s.points[s.edges[:, 0]] + s.points[s.edges[:, 1]]))
    assert s.volumes.sum() == pytest.approx(0.3 * 0.2 * 0.2, rel=1e-12)
    e = s.edges[:5]
    np.testing.assert_array_equal(s.edge_dof(e[:, 1], e[:, 0]), s.n_vertices + np.arange(5))
    with pytest.raises(KeyError):
        s.edge_dof(np.array([0]), np.array([s.n_vertices - 1]))


def test_face_p2_and_boundary(space):
    s = space
    tri = s.boundary_triangles
    f6 = s.face_p2(tri)
    assert f6.shape == (len(tri), 6)
    mid = s.p2_coords[f6[:, 3:]]
    expect = 0.5 * (s.points[tri] + s.points[np.roll(tri, -1, axis=1)])
    np.testing.assert_allclose(mid, expect)
    # every boundary node of the box lies on its surface
    x = s.p2_coords[s.boundary_p2_dofs]
    on = np.isclose(x, 0).any(axis=1) | np.isclose(x, [0.3, 0.2, 0.2]).any(axis=1)
    assert on.all()
    interior = np.setdiff1d(np.arange(s.n_p2), s.boundary_p2_dofs)
    xi = s.p2_coords[interior]
    assert not (np.isclose(xi, 0).any(axis=1) | np.isclose(xi, [0.3, 0.2, 0.2]).any(axis=1)).any()


def test_interpolation_and_gradient_of_quadratic_field_are_exact(space):
    s = space
    rng = np.random.default_rng(4)
    a = rng.standard_normal((3, 3))
    quad = lambda x: np.stack([x[:, 0] * x[:, 1], x[:, 2] ** 2, x @ a[0]], axis=1)
    grad = lambda x: np.stack([np.stack([x[:, 1], x[:, 0], 0 * x[:, 0]], 1),
                               np.stack([0 * x[:, 0], 0 * x[:, 0], 2 * x[:, 2]], 1),
                               np.broadcast_to(a[0], x.shape)], axis=1)
    u = quad(s.p2_coords)
    tet_ids = rng.integers(0, s.n_tets, 40)
    bary = rng.dirichlet(np.ones(4), size=40)
    x = np.einsum("nl,nlx->nx", bary, s.points[s.tets[tet_ids]])
    np.testing.assert_allclose(s.interpolate_p2(u, tet_ids, bary), quad(x), atol=1e-13)
    np.testing.assert_allclose(s.velocity_gradient(u, tet_ids, bary), grad(x), atol=1e-11)
    p = s.points @ a[1]
    np.testing.assert_allclose(s.interpolate_p1(p, tet_ids, bary), x @ a[1], atol=1e-13)


def test_space_rejects_bad_input():
    with pytest.raises(ValueError, match="out of range"):
        P2P1Space(np.zeros((3, 3)), np.array([[0, 1, 2, 3]]))
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        P2P1Space(np.zeros((4, 2)), np.array([[0, 1, 2, 3]]))
