"""Post-processing on the exact Poiseuille field interpolated on a pytetwild tube (no solve).

u_z = 2Q/(pi R^2) (1 - r^2/R^2) is quadratic, so its P2 interpolant is exact in every tet;
p = G (L - z) is linear, so its P1 interpolant is exact. The remaining differences come from the
faceted wall (nodes within 0.3% of R) and are what the tolerances below allow for.
"""
import numpy as np
import pytest

from cfd.boundary_conditions import ML_MIN_TO_M3_S
from cfd.flow_quantities import (CMH2O_PA, face_perimeter, summarize_flow, viscous_dissipation,
                      wall_shear_stress, weighted_percentile)

MU, RHO = 2e-3, 1050.0
Q = 1.0 * ML_MIN_TO_M3_S
R, L = 1e-3, 6e-3


@pytest.fixture(scope="module")
def poiseuille():
    from cfd.fem.space import P2P1Space
    from tube import tube_mesh

    mesh = tube_mesh()
    space = P2P1Space(mesh.points_mm * 1e-3, mesh.tets)
    x = space.p2_coords
    r2 = x[:, 0] ** 2 + x[:, 1] ** 2
    u = np.zeros((space.n_p2, 3))
    u[:, 2] = 2 * Q / (np.pi * R ** 2) * (1 - r2 / R ** 2)
    grad_p = 8 * MU * Q / (np.pi * R ** 4)
    p = grad_p * (L - space.points[:, 2])
    return mesh, space, u, p, grad_p


def test_summary_of_the_exact_poiseuille_field(poiseuille):
    mesh, space, u, p, grad_p = poiseuille
    s, wss = summarize_flow(space, mesh, u, p, MU, RHO)
    # P1-exact pressure; cap vertices lie within 1e-3 mm of their planes: 1e-3 relative
    assert s["pressure_drop_Pa"] == pytest.approx(grad_p * L, rel=1e-3)
    assert s["pressure_drop_cmH2O"] == pytest.approx(s["pressure_drop_Pa"] / 98.0665, rel=1e-14)
    assert CMH2O_PA == 98.0665
    # cap flux of the exact field on a 64-gon-ish cap: within 1% of Q; sign: inlet negative
    assert s["faces"]["inlet"]["flow_mL_min"] == pytest.approx(-1.0, rel=1e-2)
    assert s["faces"]["outlet"]["flow_mL_min"] == pytest.approx(1.0, rel=1e-2)
    # div u = 0 exactly in every tet, so the boundary fluxes (wall included) cancel to round-off
    assert s["mass_balance_error"] < 1e-9
    assert s["resistance_Pa_s_per_mL"] == pytest.approx(s["pressure_drop_Pa"] / (s["inflow_mL_min"] / 60),
                                                        rel=1e-12)
    assert s["resistance_Pa_s_per_m3"] == pytest.approx(s["resistance_Pa_s_per_mL"] * 1e6, rel=1e-12)
    # Re = rho (Q / pi R^2) 2R / mu with D_h = 4A/P of the polygonal outlet: 1%
    assert s["reynolds"] == pytest.approx(RHO * Q / (np.pi * R ** 2) * 2 * R / MU, rel=1e-2)
    # dissipation of Poiseuille flow equals dp * Q = 8 mu L Q^2 / (pi R^4): 2% (faceted wall)
    assert s["dissipation_W"] == pytest.approx(grad_p * L * Q, rel=2e-2)
    assert s["velocity_mean_m_s"] == pytest.approx(Q / (np.pi * R ** 2), rel=2e-2)
    assert s["velocity_max_m_s"] <= 2 * Q / (np.pi * R ** 2) * (1 + 1e-12)
    # wall shear 4 mu Q / (pi R^3), axial, pointing along the flow (+z) on the wall: 2% on the mean
    tau = 4 * MU * Q / (np.pi * R ** 3)
    assert s["wss_mean_Pa"] == pytest.approx(tau, rel=2e-2)
    assert tau * 0.9 < s["wss_p99_Pa"] <= s["wss_max_Pa"] < tau * 1.1
    mid = np.abs(space.points[wss.nodes, 2] - L / 2) < L / 4
    assert np.all(wss.node_wss[mid, 2] > 0.9 * tau)
    assert np.max(np.abs(wss.node_wss[mid, :2])) < 0.1 * tau
    # WSS is tangential
    assert np.max(np.abs(np.einsum("ka,ka->k", wss.tri_wss, wss.normals))) < 1e-9 * tau


def test_wss_and_dissipation_scale_with_viscosity(poiseuille):
    mesh, space, u, _, _ = poiseuille
    wall = np.isin(mesh.boundary_face_ids, [f.id for f in mesh.faces_with_role("wall")])
    a = wall_shear_stress(space, u, 1e-3, mesh.boundary_faces[wall], mesh.boundary_face_tets[wall])
    b = wall_shear_stress(space, u, 7e-3, mesh.boundary_faces[wall], mesh.boundary_face_tets[wall])
    assert np.allclose(b.tri_wss, 7 * a.tri_wss, rtol=1e-12, atol=0)
    assert viscous_dissipation(space, u, 7e-3) == pytest.approx(7 * viscous_dissipation(space, u, 1e-3),
                                                                rel=1e-12)


def test_rigid_motion_has_no_shear_and_no_dissipation(poiseuille):
    mesh, space, _, _, _ = poiseuille
    x = space.p2_coords
    omega = np.array([0.3, -0.2, 0.5])
    u = np.cross(omega, x) + np.array([1e-3, 2e-3, -1e-3])    # translation + rotation: eps = 0
    wall = np.isin(mesh.boundary_face_ids, [1])
    w = wall_shear_stress(space, u, MU, mesh.boundary_faces[wall], mesh.boundary_face_tets[wall])
    assert np.max(np.abs(w.tri_wss)) < 1e-12
    assert abs(viscous_dissipation(space, u, MU)) < 1e-20


def test_weighted_percentile_and_perimeter():
    values = np.array([5.0, 1.0, 3.0, 2.0])
    assert weighted_percentile(values, np.ones(4), 50.0) == 2.0
    # the smallest value holds 97% of the weight: the 99th percentile is the one reaching 99%
    assert weighted_percentile(values, np.array([1.0, 97.0, 1.0, 1.0]), 99.0) == 3.0
    pts = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], dtype=float)
    assert face_perimeter(pts, np.array([[0, 1, 2], [0, 2, 3]])) == pytest.approx(4.0, rel=1e-15)
