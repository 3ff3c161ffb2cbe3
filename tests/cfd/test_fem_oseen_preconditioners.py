"""Oseen / Newton preconditioners for Navier-Stokes at Re ~ 50: the pressure forms of PCD, the
streamline-diffusion velocity AMG, GMRES augmentation, and iterative Navier-Stokes with tight
corrections against SuperLU."""
import numpy as np
import pytest
import scipy.sparse as sp

from cfd.fem import assembly as asm
from cfd.fem.krylov import gmres
from cfd.fem.manufactured import box_mesh
from cfd.fem.navier_stokes import solve_navier_stokes
from cfd.fem.solver_options import KrylovOptions, NonlinearOptions
from cfd.fem.space import P2P1Space
from cfd.fem.stokes import SaddlePointSystem, solve_stokes
from tests.cfd.duct import duct_problem
from foundation.errors import InputError

MU, RHO = 1e-3, 1000.0
PEAK = 0.05                 # 5 cm/s peak in a 1 mm duct: Re = rho U_peak D / mu = 50


def _duct(n=(10, 3, 3), peak=PEAK):
    return duct_problem(n, (4e-3, 1e-3, 1e-3), peak)[:3]


@pytest.fixture(scope="module")
def duct():
    return _duct()


def test_pressure_forms_satisfy_exact_identities():
    s = P2P1Space(*box_mesh(3))
    w = np.tile([0.3, -0.2, 0.5], (s.n_p2, 1))
    n = asm.convection_p1(s, w, 2.0)
    ones = np.ones(s.n_vertices)
    assert np.abs(n @ ones).max() < 1e-14                          # w . grad 1 = 0
    x = s.points @ np.array([1.0, 2.0, 3.0])
    assert ones @ n @ x == pytest.approx(2.0 * (0.3 * 1 - 0.2 * 2 + 0.5 * 3), rel=1e-12)   # rho int w . grad x
    # the inflow Robin term integrates -rho (w . n) over the three inflow faces of the unit cube
    assert asm.inflow_robin_p1(s, w, 2.0).sum() == pytest.approx(2.0 * (0.3 + 0.2 + 0.5), rel=1e-12)
    a = asm.stiffness_p1(s)
    assert np.abs(a @ ones).max() < 1e-13
    sd = asm.streamline_diffusion_p2(s, 100 * w, 0.01, 1.0)       # element Peclet ~ 1.5-3: active
    assert np.abs((sd - sd.T).data).max() < 1e-14 and sd.diagonal().min() > 0
    assert abs(asm.streamline_diffusion_p2(s, w, 10.0, 1.0)).max() == 0       # Peclet < 1: no term


def test_streamline_diffusion_uses_the_node_spacing_of_a_quadratic_element():
    """The element Peclet number is taken at half the longest edge: where the longest edge gives
    Pe 1.5 the term is off, where half of it does it is on."""
    s = P2P1Space(*box_mesh(3))
    w = np.tile([0.3, -0.2, 0.5], (s.n_p2, 1))
    pts = s.points[s.tets]
    h_max = np.linalg.norm(pts[:, [0, 0, 0, 1, 1, 2]] - pts[:, [1, 2, 3, 2, 3, 3]], axis=2).max()
    speed = np.linalg.norm(w[0])
    mu_full = speed * h_max / (2 * 1.5)         # Pe 1.5 with the whole edge, 0.75 with half of it
    assert abs(asm.streamline_diffusion_p2(s, w, mu_full, 1.0)).max() == 0
    assert abs(asm.streamline_diffusion_p2(s, w, mu_full / 2, 1.0)).max() > 0


@pytest.mark.parametrize("schur,velocity", [("pcd", "streamline"), ("lsc", "streamline"), ("pcd", "stokes")])
def test_oseen_solve_at_re_50_matches_direct(duct, schur, velocity):
    s, dofs, vals = duct
    stokes = solve_stokes(s, MU, dofs, vals, method="direct")
    system = SaddlePointSystem(s, MU, dofs, vals, krylov=KrylovOptions(schur=schur))
    c = asm.convection_matrix(s, stokes.velocity, RHO)
    F = system.A + sp.block_diag([c, c, c], format="csr")
    F_ff = F[system.free][:, system.free].tocsr()
    rhs = system.reduced_rhs(F, np.zeros(3 * s.n_p2))
    y_ref, _ = system.solve_direct(F_ff, rhs)
    kf = MU * system.K[system.free_nodes][:, system.free_nodes]
    blk = kf
    if velocity == "streamline":
        sd = asm.streamline_diffusion_p2(s, stokes.velocity, MU, RHO)
        blk = kf + c[system.free_nodes][:, system.free_nodes] + sd[system.free_nodes][:, system.free_nodes]
    blk = blk.tocsr()
    y, info = system.solve_reduced(F_ff, rhs, "gmres", 1e-12, 400, [blk, blk, blk],
                                   convecting_velocity=stokes.velocity, density=RHO)
    assert info["converged"], info["iterations"]
    nf3 = len(system.free)
    # 1e-6 relative in velocity and pressure against SuperLU
    assert np.abs(y[:nf3] - y_ref[:nf3]).max() < 1e-6 * np.abs(y_ref[:nf3]).max()
    assert np.abs(y[nf3:] - y_ref[nf3:]).max() < 1e-6 * np.abs(y_ref[nf3:]).max()


def test_pcd_needs_fewer_iterations_than_the_mass_schur_at_re_50(duct):
    s, dofs, vals = duct
    stokes = solve_stokes(s, MU, dofs, vals, method="direct")
    its = {}
    for schur in ("mass", "pcd"):
        system = SaddlePointSystem(s, MU, dofs, vals, krylov=KrylovOptions(schur=schur))
        c = asm.convection_matrix(s, stokes.velocity, RHO)
        F = system.A + sp.block_diag([c, c, c], format="csr")
        F_ff = F[system.free][:, system.free].tocsr()
        rhs = system.reduced_rhs(F, np.zeros(3 * s.n_p2))
        blk = (MU * system.K[system.free_nodes][:, system.free_nodes] + c[system.free_nodes][:, system.free_nodes]).tocsr()
        _, info = system.solve_reduced(F_ff, rhs, "gmres", 1e-8, 400, [blk, blk, blk],
                                       convecting_velocity=stokes.velocity, density=RHO)
        its[schur] = info["iterations"]
    assert its["pcd"] < its["mass"], its


def test_gmres_augmentation_keeps_the_solution_and_uses_the_given_direction():
    rng = np.random.default_rng(3)
    n = 60
    a = np.eye(n) * 4 + rng.standard_normal((n, n)) * 0.3
    b = rng.standard_normal(n)
    x = np.linalg.solve(a, b)
    plain = gmres(a.__matmul__, b, lambda r: r, tol=1e-12, restart=80, maxiter=200)
    # the exact solution as the one augmentation vector: converged after that single direction
    aug = gmres(a.__matmul__, b, lambda r: r, tol=1e-12, restart=80, maxiter=200, augment=[3.0 * x])
    assert aug.iterations == 1 and np.abs(aug.x - x).max() < 1e-10
    # arbitrary vectors (one of them zero) do not change the solution
    other = gmres(a.__matmul__, b, lambda r: r, tol=1e-12, restart=80, maxiter=200,
                  augment=[rng.standard_normal(n), np.zeros(n)])
    assert plain.converged and other.converged
    assert np.abs(other.x - x).max() < 1e-9 and np.abs(plain.x - x).max() < 1e-9


def test_iterative_navier_stokes_at_re_50_matches_direct(duct):
    s, dofs, vals = duct
    d = solve_navier_stokes(s, MU, RHO, dofs, vals, method="direct", nonlinear=NonlinearOptions(newton_tol=1e-10))
    tight = NonlinearOptions(newton_tol=1e-10, eta_max=1e-6, velocity_amg="streamline")
    for schur in ("auto", "pcd"):
        it = solve_navier_stokes(s, MU, RHO, dofs, vals, method="gmres", schur=schur, nonlinear=tight)
        assert it.info["relative_residual"] <= 1e-10
        assert np.abs(it.velocity - d.velocity).max() < 1e-6 * np.abs(d.velocity).max()
        assert np.abs(it.pressure - d.pressure).max() < 1e-6 * np.abs(d.pressure).max()
    with pytest.raises(InputError):
        solve_navier_stokes(s, MU, RHO, dofs, vals, method="gmres", nonlinear=NonlinearOptions(velocity_amg="bogus"))
