"""Steady Navier-Stokes: the Stokes limit, quadratic Newton convergence, failure reporting,
iterative vs direct linear solves, resistance outlets."""
import numpy as np
import pytest

from cfd.fem import assembly as asm
from cfd.fem.manufactured import TrigFlow, box_mesh
from cfd.fem.navier_stokes import solve_navier_stokes
from cfd.fem.solver_options import NonlinearOptions
from cfd.fem.space import P2P1Space
from cfd.fem.stokes import solve_stokes
from tests.cfd.duct import duct_problem
from foundation.errors import ComputationError

EXACT = TrigFlow()       # |u| ~ 2.5 on the unit cube


@pytest.fixture(scope="module")
def cube4():
    s = P2P1Space(*box_mesh(4))
    bd = s.boundary_p2_dofs
    return s, bd, EXACT.velocity(s.p2_coords[bd])


def test_zero_reynolds_limit_agrees_with_stokes(cube4):
    s, bd, g = cube4
    mu, rho = 1.0, 1e-7                     # Re = rho |u| L / mu ~ 3e-7
    f = EXACT.stokes_force(mu)
    st = solve_stokes(s, mu, bd, g, body_force=f, method="direct")
    ns = solve_navier_stokes(s, mu, rho, bd, g, body_force=f, method="direct")
    # relative difference < 1e-6 (max norm) in velocity and pressure
    assert np.abs(ns.velocity - st.velocity).max() < 1e-6 * np.abs(st.velocity).max()
    assert np.abs(ns.pressure - st.pressure).max() < 1e-6 * np.abs(st.pressure).max()
    assert ns.info["history"][0]["kind"] == "stokes"
    assert ns.info["relative_residual"] <= 1e-9


def test_newton_converges_quadratically_at_re_100(cube4):
    s, bd, g = cube4
    mu, rho = 0.025, 1.0                    # Re = 2.5 * 1 / 0.025 = 100
    sol = solve_navier_stokes(s, mu, rho, bd, g, body_force=EXACT.navier_stokes_force(mu, rho),
                              method="direct", nonlinear=NonlinearOptions(newton_tol=1e-12))
    hist = sol.info["history"]
    newton = [h for h in hist if h["kind"] == "newton"]
    assert hist[-1]["relative_residual"] <= 1e-12
    assert sol.info["picard_iterations"] >= 1 and len(newton) >= 2
    # quadratic convergence: r_{k+1} <= 10 r_k^2 for every full Newton step taken in the
    # asymptotic range 1e-13 < r_k < 1e-2 (relative residuals)
    rates = [(b["relative_residual"], a["relative_residual"]) for a, b in zip(newton, newton[1:])
             if b["damping"] == 1.0 and 1e-13 < a["relative_residual"] < 1e-2]
    assert rates, hist
    assert all(r1 <= 10 * r0 ** 2 for r1, r0 in rates), rates
    # and the Newton phase takes few steps
    assert len(newton) <= 8


def test_non_convergence_raises_with_history(cube4):
    s, bd, g = cube4
    mu, rho = 0.025, 1.0
    with pytest.raises(ComputationError) as err:
        solve_navier_stokes(s, mu, rho, bd, g, body_force=EXACT.navier_stokes_force(mu, rho),
                            method="direct", nonlinear=NonlinearOptions(max_picard=1, max_newton=1))
    msg = str(err.value)
    assert "did not converge" in msg and "picard r=" in msg and "newton r=" in msg


def _duct():
    s, dofs, vals, _, outlet = duct_problem((8, 3, 3), (4e-3, 1e-3, 1e-3), 0.02)     # 2 cm/s peak
    return s, dofs, vals, outlet


def test_gmres_matches_direct_for_urine_like_flow():
    s, dofs, vals, outlet = _duct()
    mu, rho = 1e-3, 1000.0                 # urine; Re = rho U D / mu = 20 (a fast jet)
    d = solve_navier_stokes(s, mu, rho, dofs, vals, method="direct")
    it = solve_navier_stokes(s, mu, rho, dofs, vals, method="gmres", tol=1e-12)
    assert it.info["method"] == "gmres" and d.info["method"] == "direct"
    # tolerance: 1e-6 relative in velocity and pressure
    assert np.abs(it.velocity - d.velocity).max() < 1e-6 * np.abs(d.velocity).max()
    assert np.abs(it.pressure - d.pressure).max() < 1e-6 * np.abs(d.pressure).max()
    lsc = solve_navier_stokes(s, mu, rho, dofs, vals, method="gmres", tol=1e-12, schur="lsc")
    assert lsc.info["schur"] == "lsc"
    assert np.abs(lsc.velocity - d.velocity).max() < 1e-6 * np.abs(d.velocity).max()
    # inertia shows at Re = 20 (entrance of the developing profile): pressure drop differs by > 0.2 %
    st = solve_stokes(s, mu, dofs, vals, method="direct")
    inlet = np.isclose(s.points[:, 0], 0)
    dp_ns, dp_st = d.pressure[inlet].mean(), st.pressure[inlet].mean()
    assert abs(dp_ns - dp_st) > 0.002 * abs(dp_st)


def test_resistance_outlet_in_navier_stokes():
    s, dofs, vals, outlet = _duct()
    r = 5e8
    sol = solve_navier_stokes(s, 1e-3, 1000.0, dofs, vals, outlet_resistances=[(outlet, r)], method="direct")
    q = float(np.sum(asm.face_normal_integrals(s, outlet) * sol.velocity))
    assert q > 0
    # the extra unknown is the outlet pressure R Q (1e-9 relative: it is solved with the rest)
    assert sol.info["outlet_pressures_Pa"][0] == pytest.approx(r * q, rel=1e-9)
    assert sol.info["outlet_flows_m3_s"][0] == pytest.approx(q, rel=1e-12)


def test_a_lower_inflow_solution_scaled_up_continues_to_the_same_field():
    """Continuation in the flow rate: the duct at twice the inflow, started from the solution at
    the base inflow scaled by 2, reaches the cold start's field (from Stokes, with Picard steps)
    with Newton steps only and fewer linear iterations; a guess of the wrong size is refused."""
    from cfd.fem.stokes import FlowSolution
    from foundation.errors import InputError

    s, dofs, vals, _ = _duct()
    mu, rho = 1e-3, 1000.0
    low = solve_navier_stokes(s, mu, rho, dofs, vals, method="gmres", tol=1e-12)
    cold = solve_navier_stokes(s, mu, rho, dofs, 2.0 * vals, method="gmres", tol=1e-12)
    guess = FlowSolution(velocity=2.0 * low.velocity, pressure=2.0 * low.pressure, info={})
    warm = solve_navier_stokes(s, mu, rho, dofs, 2.0 * vals, method="gmres", tol=1e-12, initial_guess=guess)
    kinds = [h["kind"] for h in warm.info["history"]]
    assert kinds[0] == "guess" and set(kinds[1:]) == {"newton"}
    assert "picard" in [h["kind"] for h in cold.info["history"]]
    assert warm.info["relative_residual"] <= 1e-9
    assert np.abs(warm.velocity - cold.velocity).max() < 1e-7 * np.abs(cold.velocity).max()
    assert np.abs(warm.pressure - cold.pressure).max() < 1e-7 * np.abs(cold.pressure).max()
    assert warm.info["iterations"] < cold.info["iterations"]
    with pytest.raises(InputError, match="initial guess"):
        solve_navier_stokes(s, mu, rho, dofs, vals, method="gmres",
                            initial_guess=FlowSolution(velocity=low.velocity[:-1], pressure=low.pressure, info={}))
