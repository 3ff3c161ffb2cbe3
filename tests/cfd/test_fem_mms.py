"""Manufactured solutions on the unit cube (6 Kuhn tetrahedra per cube, n = 2, 4, 8 per side):
observed convergence rates of Taylor-Hood P2-P1 for Stokes and Navier-Stokes.

Expected: velocity L2 ~ h^3, velocity H1 ~ h^2, pressure L2 ~ h^2. Accepted over the two
finest refinements: >= 2.7, >= 1.8, >= 1.8. Dirichlet data everywhere, pressure mean zero.
"""
import numpy as np
import pytest

from cfd.fem.manufactured import TrigFlow, box_mesh, error_norms
from cfd.fem.navier_stokes import solve_navier_stokes
from cfd.fem.space import P2P1Space
from cfd.fem.stokes import solve_stokes

EXACT = TrigFlow()
SIZES = (2, 4, 8)


def _spaces():
    return [P2P1Space(*box_mesh(n)) for n in SIZES]


def _rates(errors):
    return {k: [np.log2(a[k] / b[k]) for a, b in zip(errors, errors[1:])] for k in errors[0]}


@pytest.fixture(scope="module")
def spaces():
    return _spaces()


def _check_rates(rates):
    assert rates["velocity_l2"][-1] >= 2.7, rates
    assert rates["velocity_h1"][-1] >= 1.8, rates
    assert rates["pressure_l2"][-1] >= 1.8, rates
    # and the error actually decreases at every refinement
    assert all(r > 0.5 for k in ("velocity_l2", "velocity_h1", "pressure_l2") for r in rates[k]), rates


def test_stokes_mms_convergence_rates(spaces):
    # mu = 1 Pa.s balances the viscous and pressure terms of the exact solution; with a small mu
    # the velocity error of Taylor-Hood carries the pressure error / mu and the coarse meshes
    # are pre-asymptotic (the rates themselves do not depend on mu)
    mu = 1.0
    errors = []
    for s in spaces:
        bd = s.boundary_p2_dofs
        sol = solve_stokes(s, mu, bd, EXACT.velocity(s.p2_coords[bd]), body_force=EXACT.stokes_force(mu))
        assert sol.info["pressure_nullspace"] is True
        # zero-mean pressure (volume mean), tolerance 1e-10 of the pressure scale
        assert abs(_mean(s, sol.pressure)) < 1e-10
        errors.append(error_norms(s, sol.velocity, sol.pressure, EXACT))
    _check_rates(_rates(errors))
    # absolute accuracy at n = 8: relative velocity L2 error below 1e-3
    assert errors[-1]["velocity_l2"] / errors[-1]["velocity_l2_norm"] < 1e-3


def _mean(space, p):
    from cfd.fem.assembly import pressure_mass
    return float(np.ones(space.n_vertices) @ pressure_mass(space) @ p) / space.volumes.sum()


@pytest.mark.slow
def test_navier_stokes_mms_convergence_rates(spaces):
    mu, rho = 0.1, 1.0  # Re = rho |u| L / mu ~ 25
    errors = []
    for s in spaces:
        bd = s.boundary_p2_dofs
        sol = solve_navier_stokes(s, mu, rho, bd, EXACT.velocity(s.p2_coords[bd]),
                                  body_force=EXACT.navier_stokes_force(mu, rho))
        assert sol.info["history"][-1]["relative_residual"] <= 1e-9
        errors.append(error_norms(s, sol.velocity, sol.pressure, EXACT))
    _check_rates(_rates(errors))
