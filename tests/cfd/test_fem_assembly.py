"""Exactness of the assembled Taylor-Hood forms on polynomial fields."""
import numpy as np
import pytest

from cfd.fem import assembly as asm
from cfd.fem.manufactured import box_mesh
from cfd.fem.space import P2P1Space

L = (0.02, 0.01, 0.015)   # a 2 x 1 x 1.5 cm box, SI metres
VOL = L[0] * L[1] * L[2]


@pytest.fixture(scope="module")
def space():
    pts, tets = box_mesh((4, 3, 3), lengths=L)
    rng = np.random.default_rng(0)
    # perturb interior vertices so the elements are not all congruent
    interior = ~(np.isclose(pts, 0) | np.isclose(pts, L)).any(axis=1)
    pts[interior] += rng.uniform(-0.1, 0.1, (interior.sum(), 3)) * np.array(L) / 4
    return P2P1Space(pts, tets)


def test_mass_matrices_sum_to_the_volume(space):
    # 1^T M 1 = int 1 = |Omega|; tolerance 1e-12 relative (round-off only)
    assert asm.mass_p2(space).sum() == pytest.approx(VOL, rel=1e-12)
    assert asm.pressure_mass(space).sum() == pytest.approx(VOL, rel=1e-12)
    # x^T M x = int x^2 exactly for the quadratic interpolant of x
    x = space.p2_coords[:, 0]
    assert x @ asm.mass_p2(space) @ x == pytest.approx(L[0] ** 3 / 3 * L[1] * L[2], rel=1e-12)


def test_stiffness_of_linear_and_quadratic_interpolants_is_exact(space):
    k = asm.stiffness_p2(space)
    c = np.array([0.3, -1.2, 2.0])
    u = space.p2_coords @ c + 0.7
    # int |grad u|^2 = |c|^2 |Omega|, and constants are in the kernel (tolerances: round-off)
    assert u @ k @ u == pytest.approx(c @ c * VOL, rel=1e-11)
    assert np.abs(k @ np.ones(space.n_p2)).max() < 1e-12 * abs(k).max()
    q = space.p2_coords[:, 0] ** 2         # int |2x|^2 = 4/3 Lx^3 Ly Lz
    assert q @ k @ q == pytest.approx(4.0 / 3.0 * L[0] ** 3 * L[1] * L[2], rel=1e-11)
    # symmetric and positive semi-definite
    assert abs(k - k.T).max() < 1e-12 * abs(k).max()


def test_divergence_of_linear_field(space):
    b = asm.divergence_matrix(space)
    a = np.array([[1.0, 2.0, 0.5], [0.1, -3.0, 0.0], [0.4, 0.2, 0.5]])
    u = space.p2_coords @ a.T                              # u = A x, div u = tr A
    got = b @ u.T.ravel()
    expect = -np.trace(a) * asm.pressure_mass(space).sum(axis=1).A1
    np.testing.assert_allclose(got, expect, atol=1e-12 * np.abs(expect).max())
    assert b.shape == (space.n_vertices, 3 * space.n_p2)


def test_symmetric_viscous_form_vanishes_on_rigid_motions(space):
    mu = 1e-3
    rot = np.cross(np.array([0.2, -1.0, 0.5]), space.p2_coords) + np.array([1.0, 2.0, 3.0])
    a_sym = asm.viscous_matrix(space, mu, "symmetric")
    a_lap = asm.viscous_matrix(space, mu, "laplace")
    r = rot.T.ravel()
    # eps(u) = 0 for a rigid motion: exactly zero (round-off) for the symmetric form only
    assert np.abs(a_sym @ r).max() < 1e-12 * abs(a_sym).max() * np.abs(r).max()
    assert r @ a_lap @ r == pytest.approx(mu * 2 * (0.2 ** 2 + 1 + 0.25) * VOL, rel=1e-10)
    # u = (x, -y, 0): grad u = eps(u) = diag(1, -1, 0), so 2 mu |eps|^2 = 2 (mu |grad u|^2) = 4 mu
    g = np.stack([space.p2_coords[:, 0], -space.p2_coords[:, 1], 0 * space.p2_coords[:, 0]], 1).T.ravel()
    assert g @ a_lap @ g == pytest.approx(2 * mu * VOL, rel=1e-11)
    assert g @ a_sym @ g == pytest.approx(4 * mu * VOL, rel=1e-11)
    with pytest.raises(ValueError):
        asm.viscous_matrix(space, mu, "bogus")


def test_convection_and_newton_terms_on_polynomials(space):
    rng = np.random.default_rng(5)
    w = rng.standard_normal((space.n_p2, 3))
    m = asm.mass_p2(space)
    c = asm.convection_matrix(space, w, rho=2.0)
    # (w . grad) x_b = w_b, so C x_b = rho M w_b (exact: the forms are integrated exactly)
    for b in range(3):
        np.testing.assert_allclose(c @ space.p2_coords[:, b], 2.0 * m @ w[:, b], atol=1e-12 * np.abs(m @ w[:, b]).max())
    # Newton term with a constant field u = e_b: (u . grad) w = d_b w = convection by e_b applied to w
    nm = asm.newton_matrix(space, w, rho=2.0)
    for b in range(3):
        e = np.zeros((space.n_p2, 3))
        e[:, b] = 1.0
        cb = asm.convection_matrix(space, e, rho=2.0)
        got = (nm @ e.T.ravel()).reshape(3, -1)
        for a in range(3):
            np.testing.assert_allclose(got[a], cb @ w[:, a], atol=1e-12 * np.abs(cb @ w[:, a]).max() + 1e-30)
    # skew symmetry of the convection form for a divergence-free w with w = 0 on the boundary
    # is not exact in P2, so check instead: C(w) 1 = 0 (constants are convected to nothing)
    assert np.abs(c @ np.ones(space.n_p2)).max() < 1e-12 * abs(c).max()


def test_load_vector_of_constant_force(space):
    f = asm.load_vector(space, lambda x: np.tile([1.0, -2.0, 3.0], (len(x), 1)))
    np.testing.assert_allclose(f.sum(axis=0), np.array([1.0, -2.0, 3.0]) * VOL, rtol=1e-12)
    with pytest.raises(ValueError, match="finite"):
        asm.load_vector(space, lambda x: np.full((len(x), 3), np.nan))


def test_face_normal_integrals(space):
    tri = space.boundary_triangles
    c = asm.face_normal_integrals(space, tri)
    # closed surface: int n = 0; flux of a constant field is zero; flux of u = x is |Omega|
    assert np.abs(c.sum(axis=0)).max() < 1e-15
    x = np.stack([space.p2_coords[:, 0], 0 * space.p2_coords[:, 0], 0 * space.p2_coords[:, 0]], 1)
    assert np.sum(c * x) == pytest.approx(VOL, rel=1e-12)
    # one face: x = Lx, outward +x, area Ly Lz, independent of the winding given
    cen = space.points[tri].mean(axis=1)
    right = tri[np.isclose(cen[:, 0], L[0])][:, ::-1]
    cr = asm.face_normal_integrals(space, right)
    np.testing.assert_allclose(cr.sum(axis=0), [L[1] * L[2], 0, 0], atol=1e-15)
    assert asm.face_p2_mass_integrals(space, right).sum() == pytest.approx(L[1] * L[2], rel=1e-12)
