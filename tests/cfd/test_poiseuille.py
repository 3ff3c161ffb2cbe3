"""Hagen-Poiseuille verification of the whole solve stage on a pytetwild tube (R = 1 mm, L = 6 mm).

The faceted, fTetWild-perturbed wall is not the exact circle, so the reference uses the tube's
effective radius R_eff = sqrt(A_inlet / pi) from the mesh's own inlet cap (0.1% below 1 mm).
The parabolic (Poisson) inflow is the developed profile, so the flow is developed from z = 0.
"""
import json

import numpy as np
import pytest

from cfd.boundary_conditions import ML_MIN_TO_M3_S
from cfd.solve import solve_mesh_dir

MU, Q_ML_MIN, L_MM = 2e-3, 1.0, 6.0


@pytest.fixture(scope="module")
def poiseuille(tmp_path_factory):
    from tube import effective_radius_mm, tube_mesh, write_tube_mesh_dir

    root = tmp_path_factory.mktemp("poiseuille")
    write_tube_mesh_dir(root / "mesh", length_mm=L_MM)
    summary = solve_mesh_dir(root / "mesh", root / "res", viscosity=MU, flow_rate_ml_min=Q_ML_MIN,
                             method="iterative")
    r_eff = effective_radius_mm(tube_mesh(length_mm=L_MM)) * 1e-3
    return root, summary, r_eff


def test_pressure_drop_is_hagen_poiseuille(poiseuille):
    _, s, r = poiseuille
    q = Q_ML_MIN * ML_MIN_TO_M3_S
    exact = 8 * MU * L_MM * 1e-3 * q / (np.pi * r ** 4)
    assert s["pressure_drop_Pa"] == pytest.approx(exact, rel=0.02)          # task: 2%
    # sign and units: the inlet is at the higher pressure; cmH2O = Pa / 98.0665
    assert s["faces"]["inlet"]["mean_pressure_Pa"] > s["faces"]["outlet"]["mean_pressure_Pa"]
    assert s["pressure_drop_Pa"] > 0
    assert s["pressure_drop_cmH2O"] * 98.0665 == pytest.approx(s["pressure_drop_Pa"], rel=1e-12)
    assert s["resistance_Pa_s_per_mL"] == pytest.approx(exact / (q * 1e6), rel=0.02)
    # the do-nothing outlet sits at zero mean pressure (to 0.1% of the drop)
    assert abs(s["faces"]["outlet"]["mean_pressure_Pa"]) < 1e-3 * s["pressure_drop_Pa"]


def test_mid_length_wall_shear_stress(poiseuille):
    import pyvista as pv

    root, s, r = poiseuille
    q = Q_ML_MIN * ML_MIN_TO_M3_S
    wall = pv.read(root / "res" / "wall.vtp")
    centres = wall.cell_centers().points
    areas = wall.compute_cell_sizes(length=False, volume=False)["Area"]
    mid = np.abs(centres[:, 2] - L_MM / 2) < 0.2 * L_MM
    tau = np.sum(wall.cell_data["WSS_magnitude"][mid] * areas[mid]) / np.sum(areas[mid])
    exact = 4 * MU * q / (np.pi * r ** 3)
    assert tau == pytest.approx(exact, rel=0.05)                             # task: 5%
    # WSS points downstream (+z) everywhere at mid-length
    assert np.all(wall.cell_data["WSS"][mid, 2] > 0)


def test_mass_balance_and_energy(poiseuille):
    _, s, _ = poiseuille
    # task: 0.5%; the P2 flux is exact, so only the solver tolerance remains
    assert s["mass_balance_error"] < 1e-6
    assert s["faces"]["outlet"]["flow_mL_min"] == pytest.approx(Q_ML_MIN, rel=5e-3)
    assert s["faces"]["inlet"]["flow_mL_min"] == pytest.approx(-Q_ML_MIN, rel=1e-10)
    # viscous dissipation of Poiseuille flow equals dp * Q (1%)
    assert s["dissipation_W"] == pytest.approx(s["pressure_drop_Pa"] * Q_ML_MIN * ML_MIN_TO_M3_S, rel=0.01)


def test_outputs_read_back(poiseuille):
    import pyvista as pv

    from cfd.fem.space import P2P1Space
    from cfd.meshdir import read_mesh_dir

    root, s, _ = poiseuille
    res = root / "res"
    on_disk = json.loads((res / "summary.json").read_text())
    for key in ("pressure_drop_Pa", "pressure_drop_cmH2O", "faces", "mass_balance_error", "wss_mean_Pa",
                "wss_max_Pa", "wss_p99_Pa", "resistance_Pa_s_per_mL", "reynolds", "dissipation_W",
                "velocity_max_m_s", "dofs", "iterations", "residuals", "wall_time_s", "model", "inputs",
                "provenance", "units"):
        assert key in on_disk, key
    assert on_disk["faces"]["outlet"]["role"] == "outlet" and "area_mm2" in on_disk["faces"]["outlet"]
    assert on_disk["inputs"]["viscosity_Pa_s"] == MU
    assert len(on_disk["inputs"]["faces_json_sha256"]) == 64
    grid = pv.read(res / "result.vtu")
    mesh = read_mesh_dir(root / "mesh")
    assert np.allclose(grid.points, mesh.points_mm)                         # mm, same vertex order
    assert grid.point_data["Velocity"].shape == (len(mesh.points_mm), 3)
    inlet = mesh.triangles_of(mesh.face("inlet").id)
    x = mesh.points_mm[inlet]
    areas = 0.5 * np.linalg.norm(np.cross(x[:, 1] - x[:, 0], x[:, 2] - x[:, 0]), axis=1)
    p_file = np.asarray(grid.point_data["Pressure"])[inlet].mean(axis=1)
    assert np.sum(areas * p_file) / np.sum(areas) == pytest.approx(on_disk["faces"]["inlet"]["mean_pressure_Pa"],
                                                                   rel=1e-12)
    assert np.max(grid.point_data["VelocityMagnitude"]) <= on_disk["velocity_max_m_s"] * (1 + 1e-12)
    wall = pv.read(res / "wall.vtp")
    assert np.max(wall.cell_data["WSS_magnitude"]) == pytest.approx(on_disk["wss_max_Pa"], rel=1e-6)

    # result_p2.vtu: VTK's own edge table of each quadratic tetra must give (end, end, mid) with the
    # mid node at the geometric midpoint of the two ends (it would not with a wrong node order)
    p2 = pv.read(res / "result_p2.vtu")
    assert np.all(p2.celltypes == pv.CellType.QUADRATIC_TETRA)
    pts = np.asarray(p2.points)
    for cell_id in np.random.default_rng(0).choice(p2.n_cells, 25, replace=False):
        for edge in p2.get_cell(int(cell_id)).edges:
            a, b, mid = edge.point_ids
            assert np.allclose(pts[mid], 0.5 * (pts[a] + pts[b]), rtol=0, atol=1e-12)
    # the quadratic file carries our P2 field unchanged: same nodes, same velocities
    space = P2P1Space(mesh.points_mm * 1e-3, mesh.tets)
    assert np.allclose(pts, space.p2_coords * 1e3, rtol=0, atol=1e-12)
    assert np.asarray(p2.point_data["Velocity"]).shape == (space.n_p2, 3)
    assert np.array_equal(np.asarray(p2.point_data["Velocity"])[:space.n_vertices],
                          np.asarray(grid.point_data["Velocity"]))
