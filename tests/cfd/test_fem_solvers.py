"""Linear solvers and boundary conditions of the Stokes solve: iterative vs direct, iteration
counts under refinement and viscosity changes, do-nothing and resistance outlets, scaling."""
import numpy as np
import pytest

from cfd.fem import assembly as asm
from cfd.fem.manufactured import TrigFlow, box_mesh
from cfd.fem.space import P2P1Space
from cfd.fem.stokes import solve_stokes
from tests.cfd.duct import duct_problem
from foundation.errors import InputError

EXACT = TrigFlow()
DUCT = (4e-3, 1e-3, 1e-3)          # 4 mm long, 1 mm x 1 mm duct, SI metres
U = 1e-3                           # peak inlet velocity, m/s


def _cube(n):
    s = P2P1Space(*box_mesh(n))
    bd = s.boundary_p2_dofs
    return s, bd, EXACT.velocity(s.p2_coords[bd])


def _duct(n=(8, 3, 3)):
    """Inlet x = 0 (profile 16 U y z (1-y)(1-z)), walls no-slip, outlet x = L (not Dirichlet)."""
    return duct_problem(n, DUCT, U)


def _flux(s, u, tris):
    return float(np.sum(asm.face_normal_integrals(s, tris) * u))


def test_minres_matches_direct_on_a_mid_size_problem():
    s, bd, g = _cube(6)
    f = EXACT.stokes_force(1.0)
    d = solve_stokes(s, 1.0, bd, g, body_force=f, method="direct")
    m = solve_stokes(s, 1.0, bd, g, body_force=f, method="minres", tol=1e-12)
    assert d.info["method"] == "direct" and m.info["method"] == "minres"
    # tolerance: 1e-6 relative (max norm) on velocity and pressure
    assert np.abs(m.velocity - d.velocity).max() <= 1e-6 * np.abs(d.velocity).max()
    assert np.abs(m.pressure - d.pressure).max() <= 1e-6 * np.abs(d.pressure).max()
    assert m.info["relative_residual"] < 1e-8 and d.info["relative_residual"] < 1e-12
    assert m.info["residual_history"][-1] <= 1e-12


@pytest.mark.slow
@pytest.mark.parametrize("method", ["minres", "gmres"])
def test_krylov_iterations_flat_under_refinement_and_viscosity(method):
    its = {}
    for n in (6, 12):
        s, bd, g = _cube(n)
        for mu in (1e-3, 1e-1):
            # the exact pressure scales with mu, as in a flow-driven problem (prescribed velocity):
            # then a preconditioner that scales correctly with mu sees the same system
            ex = TrigFlow(pressure_scale=10.0 * mu)
            sol = solve_stokes(s, mu, bd, g, body_force=ex.stokes_force(mu), method=method, tol=1e-8)
            its[n, mu] = sol.info["iterations"]
    # stated factors: 8x more elements costs at most 1.5x more iterations; 100x viscosity
    # changes the count by at most 10 % for MINRES (its stopping norm, ||r||_{P^-1}, scales
    # with the problem) and 20 % for GMRES (the Euclidean residual weights the momentum and
    # continuity rows differently as mu changes)
    allowed = 0.1 if method == "minres" else 0.2
    assert its[12, 1e-3] <= 1.5 * its[6, 1e-3] and its[12, 1e-1] <= 1.5 * its[6, 1e-1], its
    for n in (6, 12):
        assert abs(its[n, 1e-1] - its[n, 1e-3]) <= allowed * its[n, 1e-3], its


def test_do_nothing_outlet_mass_balance_and_viscosity_scaling():
    s, dofs, vals, inlet, outlet = _duct()
    a = solve_stokes(s, 1e-3, dofs, vals)
    b = solve_stokes(s, 1e-2, dofs, vals)
    assert a.info["pressure_nullspace"] is False
    q_in, q_out = _flux(s, a.velocity, inlet), _flux(s, a.velocity, outlet)
    # continuous flux 16 U A / 36; the P2 interpolant of the quartic profile is within 1 %
    assert q_in == pytest.approx(-16 * U * DUCT[1] * DUCT[2] / 36, rel=1e-2)
    # discrete mass balance (the P1 constant tests the divergence): 1e-10 relative
    assert abs(q_in + q_out) < 1e-10 * abs(q_in)
    # Stokes with prescribed velocity: velocity independent of mu, pressure proportional to mu
    assert np.abs(b.velocity - a.velocity).max() < 1e-9 * U
    np.testing.assert_allclose(b.pressure, 10 * a.pressure, atol=1e-9 * np.abs(b.pressure).max())
    # the pressure drops along the duct
    x = s.points[:, 0]
    assert a.pressure[np.isclose(x, 0)].mean() > a.pressure[np.isclose(x, DUCT[0])].mean() > -1e-12


@pytest.mark.parametrize("method", ["direct", "minres", "gmres"])
def test_resistance_outlet_shifts_pressure_by_r_times_q(method):
    s, dofs, vals, inlet, outlet = _duct()
    r = 2.0e9                                           # Pa.s/m^3 (e.g. 2 kPa per mL/s)
    base = solve_stokes(s, 1e-3, dofs, vals, method=method, tol=1e-12)
    res = solve_stokes(s, 1e-3, dofs, vals, outlet_resistances=[(outlet, r)], method=method, tol=1e-12)
    q = _flux(s, base.velocity, outlet)
    # the traction -R Q n is a constant pressure offset: velocity unchanged, p + R Q (1e-8 relative)
    assert np.abs(res.velocity - base.velocity).max() < 1e-8 * U
    np.testing.assert_allclose(res.pressure - base.pressure, r * q, rtol=1e-8)
    assert res.info["outlet_pressures_Pa"][0] == pytest.approx(r * q, rel=1e-8)
    assert res.info["outlet_flows_m3_s"][0] == pytest.approx(q, rel=1e-10)


def test_symmetric_viscous_form_converges_like_laplace():
    from cfd.fem.manufactured import error_norms
    s, bd, g = _cube(4)
    f = EXACT.stokes_force(1.0)
    lap = solve_stokes(s, 1.0, bd, g, body_force=f, viscous_form="laplace")
    sym = solve_stokes(s, 1.0, bd, g, body_force=f, viscous_form="symmetric")
    el, es = error_norms(s, lap.velocity, lap.pressure, EXACT), error_norms(s, sym.velocity, sym.pressure, EXACT)
    # for div-free Dirichlet problems both forms approximate the same solution: errors within 1.5x
    assert es["velocity_l2"] < 1.5 * el["velocity_l2"] and el["velocity_l2"] < 1.5 * es["velocity_l2"]
    m = solve_stokes(s, 1.0, bd, g, body_force=f, viscous_form="symmetric", method="minres", tol=1e-12)
    assert np.abs(m.velocity - sym.velocity).max() < 1e-6 * np.abs(sym.velocity).max()


def test_bad_arguments_raise_input_errors():
    s, bd, g = _cube(2)
    with pytest.raises(InputError, match="viscosity"):
        solve_stokes(s, -1.0, bd, g)
    with pytest.raises(InputError, match="conflicting"):
        solve_stokes(s, 1.0, np.r_[bd, bd[:1]], np.vstack([g, g[:1] + 1.0]))
    with pytest.raises(InputError, match="method"):
        solve_stokes(s, 1.0, bd, g, method="cg")
    with pytest.raises(InputError, match="differ in length"):
        solve_stokes(s, 1.0, bd, g[:-1])
    with pytest.raises(InputError, match="resistance"):
        solve_stokes(s, 1.0, bd, g, outlet_resistances=[(s.boundary_triangles[:2], -5.0)])
    # duplicated dofs with equal values are accepted (rims shared by two faces)
    sol = solve_stokes(s, 1.0, np.r_[bd, bd[:3]], np.vstack([g, g[:3]]))
    assert np.allclose(sol.velocity[bd], g)


def test_gmres_long_restart_grows_its_basis_and_converges():
    import scipy.sparse as sp
    from scipy.sparse.linalg import spsolve

    from cfd.fem.krylov import MAX_RESTART, MIN_RESTART, gmres, restart_for

    # 150 small eigenvalues spread over 1e-3..1e-1 beside a cluster in [1, 2], mildly
    # non-normal: GMRES needs about one basis vector per outlier, more than the first block
    n = 3000
    main = np.concatenate([np.linspace(1.0, 2.0, n - 150), np.logspace(-3, -1, 150)])
    upper = np.where(np.arange(n - 1) < n - 151, 0.05, 0.0)       # non-normal in the cluster only
    a = sp.diags([main, upper], [0, 1], format="csr")
    b = np.sin(np.linspace(0.0, 7.0, n))
    res = gmres(a.__matmul__, b, lambda r: r, tol=1e-10, restart=400, maxiter=400)
    exact = spsolve(a.tocsc(), b)
    assert res.iterations > 64
    assert np.linalg.norm(a @ res.x - b) <= 1e-9 * np.linalg.norm(b)
    np.testing.assert_allclose(res.x, exact, rtol=0, atol=1e-7 * np.abs(exact).max())
    assert restart_for(187_000) == MAX_RESTART and restart_for(20_000_000) == MIN_RESTART
    assert MIN_RESTART < restart_for(1_000_000) < MAX_RESTART


def test_gmres_restarts_that_keep_their_corrections_do_not_stall():
    """Twenty eigenvalues in 1e-4..1e-2 beside a cluster in [1, 2]: a cycle of 10 steps cannot
    resolve them, so GMRES(10) restarts lose them again and again; keeping the corrections of
    earlier cycles (GCRO) carries them over. A fixed diagonal right preconditioner exercises
    the M^-1 (V y) recovery of the search directions."""
    import scipy.sparse as sp
    from scipy.sparse.linalg import spsolve

    from cfd.fem.krylov import gmres

    n, outliers = 2000, 20
    main = np.concatenate([np.linspace(1.0, 2.0, n - outliers), np.logspace(-4, -2, outliers)])
    upper = np.where(np.arange(n - 1) < n - outliers - 1, 0.05, 0.0)
    a = sp.diags([main, upper], [0, 1], format="csr")
    b = np.sin(np.linspace(0.0, 7.0, n))
    scale = np.random.default_rng(1).uniform(0.5, 1.5, n)
    exact = spsolve(a.tocsc(), b)
    plain = gmres(a.__matmul__, b, lambda r: scale * r, tol=1e-8, restart=10, maxiter=8000)
    kept = gmres(a.__matmul__, b, lambda r: scale * r, tol=1e-8, restart=10, maxiter=8000, recycle=10)
    assert plain.converged and kept.converged
    assert kept.iterations * 5 < plain.iterations, (kept.iterations, plain.iterations)
    for res in (plain, kept):
        assert np.linalg.norm(a @ res.x - b) <= 1e-8 * np.linalg.norm(b) * 1.01
        np.testing.assert_allclose(res.x, exact, rtol=0, atol=1e-6 * np.abs(exact).max())


def test_amg_falls_back_when_ruge_stuben_interpolation_breaks_down():
    """The LSC pressure operator B Q^-1 B^T of a 23.5k-tet phantom mesh made Ruge-Stuben's
    direct interpolation divide by zero (NaN coarse levels; the solve crashed). The fixture is a
    238-row principal block of that operator (unit mean diagonal), three copies so that the
    hierarchy coarsens (max_coarse 500)."""
    from pathlib import Path

    import pyamg
    import scipy.sparse as sp

    from cfd.fem.krylov import gmres
    from cfd.fem.linear_solvers import AMGCycle, _hierarchy_finite

    block = sp.load_npz(Path(__file__).resolve().parents[1] / "data" / "lsc_pressure_block_rs_breakdown.npz")
    a = sp.block_diag([block] * 3).tocsr()
    plain = pyamg.ruge_stuben_solver(a, strength=("classical", {"theta": 0.25}), max_coarse=500, keep=False)
    assert not _hierarchy_finite(plain)                    # the breakdown is real on this matrix
    cycle = AMGCycle(a)
    assert cycle.kind == "smoothed_aggregation"
    b = np.random.default_rng(0).standard_normal(a.shape[0])
    res = gmres(a.__matmul__, b, cycle, tol=1e-8, restart=100, maxiter=100)
    assert res.converged and np.linalg.norm(a @ res.x - b) <= 1e-7 * np.linalg.norm(b)


def test_gmres_stops_on_the_true_residual_not_its_estimate():
    """A preconditioner that rounds to single precision breaks the Arnoldi relation at 1e-7:
    the recurrence's estimate reaches 1e-11 while b - A x does not. GMRES goes on from the true
    residual (like iterative refinement) until that is below tol too."""
    import scipy.sparse as sp

    from cfd.fem.krylov import gmres

    n = 400
    rng = np.random.default_rng(2)
    a = sp.diags([np.linspace(1.0, 50.0, n), 0.3 * np.ones(n - 1)], [0, 1], format="csr")
    b = rng.standard_normal(n)
    res = gmres(a.__matmul__, b, lambda r: (r / a.diagonal()).astype(np.float32).astype(np.float64),
                tol=1e-11, restart=200, maxiter=600)
    assert res.converged
    assert np.linalg.norm(b - a @ res.x) <= 1e-11 * np.linalg.norm(b)


def test_slow_modes_carried_to_a_nearby_system_save_iterations_and_keep_the_solution():
    """A sequence of nearby systems with the same twelve small eigenvalues (1e-4..1e-3) beside a
    cluster in [1, 2]: the first solve finds the slow modes (harmonic Ritz vectors) and hands
    them on; the second, for a perturbed matrix and another right-hand side, starts from them
    and needs fewer iterations than a cold start, to the same solution."""
    import scipy.sparse as sp
    from scipy.sparse.linalg import spsolve

    from cfd.fem.krylov import SlowModes, gmres

    n, outliers = 1500, 12
    rng = np.random.default_rng(4)
    main = np.concatenate([np.linspace(1.0, 2.0, n - outliers), np.logspace(-4, -3, outliers)])
    v = rng.standard_normal((n, 1))
    mix = sp.identity(n) - sp.csr_matrix(2.0 * v @ v.T / float(np.sum(v * v)))   # a Householder reflection
    base = (mix @ sp.diags(main) @ mix).tocsr()
    second = (base + sp.diags(1e-3 * rng.uniform(-1.0, 1.0, n), 1, shape=(n, n))).tocsr()
    precond = lambda r: r       # noqa: E731
    slow = SlowModes(size=12, per_solve=12)
    first = gmres(base.__matmul__, rng.standard_normal(n), precond, tol=1e-10, restart=300, maxiter=600,
                  slow_modes=slow)
    assert first.converged and slow.vectors is not None and len(slow.vectors) == 12
    b = rng.standard_normal(n)
    cold = gmres(second.__matmul__, b, precond, tol=1e-10, restart=300, maxiter=600)
    warm = gmres(second.__matmul__, b, precond, tol=1e-10, restart=300, maxiter=600, slow_modes=slow)
    assert cold.converged and warm.converged
    assert warm.iterations < 0.8 * cold.iterations, (warm.iterations, cold.iterations)
    exact = spsolve(second.tocsc(), b)
    for res in (cold, warm):
        assert np.linalg.norm(second @ res.x - b) <= 1e-10 * np.linalg.norm(b) * 1.01
        np.testing.assert_allclose(res.x, exact, rtol=0, atol=1e-5 * np.abs(exact).max())
    with pytest.raises(ValueError):
        SlowModes(size=2, per_solve=3)
