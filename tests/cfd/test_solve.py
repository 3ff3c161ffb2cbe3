"""solve_mesh_dir: argument and mesh checks before any assembly, viscosity scaling, resistance outlet."""
import json

import numpy as np
import pytest

from cfd.boundary_conditions import ML_MIN_TO_M3_S
from cfd.solve import solve_mesh_dir
from foundation.errors import InputError

COARSE = dict(length_mm=4.0, edge_mm=0.6)
"""A small tube (a few thousand unknowns) for the checks that need a solve but no accuracy."""


@pytest.fixture(scope="module")
def coarse_dir(tmp_path_factory):
    from tube import write_tube_mesh_dir

    return write_tube_mesh_dir(tmp_path_factory.mktemp("coarse") / "mesh", **COARSE)


@pytest.fixture
def no_assembly(monkeypatch):
    """Make any finite-element assembly fail loudly: the checks must come first."""
    import cfd.fem.space

    def refuse(*args, **kwargs):
        raise AssertionError("assembly started before the input was checked")

    monkeypatch.setattr(cfd.fem.space, "P2P1Space", refuse)


@pytest.mark.parametrize("kwargs, message", [
    (dict(flow_rate_ml_min=0.0), "positive"),
    (dict(flow_rate_ml_min=-1.0), "positive"),
    (dict(), "exactly one"),
    (dict(flow_rate_ml_min=1.0, inlet_velocity=1e-4), "exactly one"),
    (dict(flow_rate_ml_min=1.0, viscosity=0.0), "viscosity"),
    (dict(flow_rate_ml_min=1.0, viscosity=float("nan")), "viscosity"),
    (dict(flow_rate_ml_min=1.0, density=-1.0), "density"),
    (dict(flow_rate_ml_min=1.0, model="k-epsilon"), "model"),
    (dict(flow_rate_ml_min=1.0, method="cg"), "solver"),
    (dict(flow_rate_ml_min=1.0, outlet_resistance=-5.0), "resistance"),
])
def test_bad_arguments_rejected_before_assembly(coarse_dir, tmp_path, no_assembly, kwargs, message):
    with pytest.raises(InputError, match=message):
        solve_mesh_dir(coarse_dir, tmp_path / "res", **kwargs)
    assert not (tmp_path / "res").exists()


def test_results_folder_may_not_replace_the_mesh(coarse_dir, no_assembly):
    for out in (coarse_dir, coarse_dir / "res", coarse_dir.parent):
        with pytest.raises(InputError, match="must not be the mesh directory"):
            solve_mesh_dir(coarse_dir, out, flow_rate_ml_min=1.0)
    assert (coarse_dir / "faces.json").is_file()


def _break(mesh_dir, how):
    import pyvista as pv

    faces = mesh_dir / "faces.json"
    record = json.loads(faces.read_text())
    if how == "missing faces.json":
        faces.unlink()
    elif how in ("unknown role", "no inlet", "no outlet"):
        role = {"unknown role": ("wall", "porous"), "no inlet": ("inlet", "wall"),
                "no outlet": ("outlet", "wall")}[how]
        for f in record["faces"]:
            if f["role"] == role[0]:
                f["role"] = role[1]
        faces.write_text(json.dumps(record))
    else:
        vol = mesh_dir / "mesh-complete.mesh.vtu"
        grid = pv.read(vol)
        if how == "inverted":
            cells = grid.cells.reshape(-1, 5).copy()
            cells[0, [1, 2]] = cells[0, [2, 1]]
            grid = pv.UnstructuredGrid(cells.ravel(), grid.celltypes, grid.points)
        else:
            pts = grid.points.copy()
            pts[3] = np.nan
            grid.points = pts
        grid.save(vol)


@pytest.mark.parametrize("how, message", [
    ("missing faces.json", "missing faces.json"),
    ("unknown role", "unknown role"),
    ("no inlet", "no face with role 'inlet'"),
    ("no outlet", "no face with role 'outlet'"),
    ("inverted", "inverted"),
    ("nan", "NaN"),
])
def test_bad_mesh_directory(tmp_path, no_assembly, how, message):
    from tube import write_tube_mesh_dir

    mesh_dir = write_tube_mesh_dir(tmp_path / "mesh", **COARSE)
    _break(mesh_dir, how)
    with pytest.raises(InputError, match=message):
        solve_mesh_dir(mesh_dir, tmp_path / "res", flow_rate_ml_min=1.0)
    assert not (tmp_path / "res").exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".res")]


@pytest.fixture(scope="module")
def viscosity_pair(coarse_dir, tmp_path_factory):
    root = tmp_path_factory.mktemp("visc")
    # direct solves: the scaling checks below are then exact to round-off on every mesh fTetWild
    # gives (with FGMRES stopped at a relative residual of 1e-8, two fresh-clone runs on other
    # meshes differed by 2e-5 in the peak velocity and the peak WSS)
    a = solve_mesh_dir(coarse_dir, root / "a", viscosity=0.002, flow_rate_ml_min=1.0, method="direct")
    b = solve_mesh_dir(coarse_dir, root / "b", viscosity=0.02, flow_rate_ml_min=1.0, method="direct")
    return root, a, b


def test_stokes_viscosity_scaling(viscosity_pair):
    import pyvista as pv

    root, a, b = viscosity_pair
    ua = pv.read(root / "a" / "result_p2.vtu").point_data["Velocity"]
    ub = pv.read(root / "b" / "result_p2.vtu").point_data["Velocity"]
    # at a prescribed flow rate Stokes velocity does not depend on viscosity
    assert np.max(np.abs(ua - ub)) < 1e-8 * np.abs(ua).max()
    # pressure drop, WSS and dissipation are proportional to it (task: 1e-6 relative)
    for key in ("pressure_drop_Pa", "wss_mean_Pa", "wss_max_Pa", "wss_p99_Pa", "resistance_Pa_s_per_mL",
                "dissipation_W"):
        assert b[key] == pytest.approx(10.0 * a[key], rel=1e-6), key
    assert b["reynolds"] == pytest.approx(a["reynolds"] / 10.0, rel=1e-6)


def test_resistance_outlet_adds_r_times_q(coarse_dir, viscosity_pair, tmp_path):
    _, free, _ = viscosity_pair
    r = 50.0                                   # Pa.s/mL
    s = solve_mesh_dir(coarse_dir, tmp_path / "res", viscosity=0.002, flow_rate_ml_min=1.0,
                       outlet_resistance=r, method="iterative")
    q_ml_s = 1.0 / 60.0
    # the outlet's mean pressure becomes R Q (0.5%: P1 pressure vs the imposed uniform traction)
    assert s["faces"]["outlet"]["mean_pressure_Pa"] == pytest.approx(r * q_ml_s, rel=5e-3)
    # the lumen's own drop is unchanged (Stokes is linear; 0.5%)
    assert s["pressure_drop_Pa"] == pytest.approx(free["pressure_drop_Pa"], rel=5e-3)
    assert s["inputs"]["outlet_resistance_Pa_s_per_mL"] == r
    assert s["mass_balance_error"] < 1e-7   # Krylov tol 1e-8 (stokes.DEFAULT_TOL)


def test_plug_inflow_reports_its_flow(coarse_dir, tmp_path):
    s = solve_mesh_dir(coarse_dir, tmp_path / "res", inlet_velocity=1e-4, method="iterative")
    area_m2 = s["faces"]["inlet"]["area_mm2"] * 1e-6
    inflow = s["inflow_mL_min"] * ML_MIN_TO_M3_S
    # no-slip rim: the plug carries between 60% and 100% of U A on this coarse cap
    assert 0.6 * 1e-4 * area_m2 < inflow < 1e-4 * area_m2
    assert s["inflow_prescribed_mL_min"] == pytest.approx(s["inflow_mL_min"], rel=1e-8)
    assert s["inputs"]["inflow"]["kind"] == "velocity"
    assert s["reynolds"] < 1.0 and "Stokes" in s["regime_note"]


@pytest.mark.slow
def test_navier_stokes_in_a_straight_tube_matches_stokes(coarse_dir, viscosity_pair, tmp_path):
    # developed Poiseuille flow has u . grad u = 0, so at Re ~ 5 Navier-Stokes must give the
    # Stokes pressure drop (1%: the discrete field is not exactly developed near the caps)
    _, stokes, _ = viscosity_pair
    s = solve_mesh_dir(coarse_dir, tmp_path / "ns", model="navier-stokes", viscosity=0.002,
                       density=1050.0, flow_rate_ml_min=1.0, method="iterative")
    assert s["model"] == "navier-stokes" and s["reynolds"] > 1.0
    assert s["pressure_drop_Pa"] == pytest.approx(stokes["pressure_drop_Pa"], rel=0.01)
    kinds = [h["kind"] for h in s["solver"]["history"]]
    assert kinds[0] == "stokes" and kinds[-1] in ("newton", "picard")
    assert s["iterations"] == len(kinds) and len(s["residuals"]) == len(kinds)
    # the solver's contract: the relative nonlinear residual ends at most newton_tol (1e-9); the
    # first one is the inexact Stokes guess's (solved to 1e-3), so the drop is 1e-6 only roughly
    from cfd.fem.solver_options import NonlinearOptions
    history = s["solver"]["history"]
    assert history[-1]["relative_residual"] <= NonlinearOptions().newton_tol < 1e-5 * history[0]["relative_residual"]
    assert s["residuals"][-1] < 1e-5 * s["residuals"][0]
    assert s["mass_balance_error"] < 1e-6


def test_solver_record_keeps_history_and_bounds_residuals():
    from cfd.solve import _MAX_RESIDUALS, _solver_record

    info = {"history": [{"kind": "stokes", "residual": 1.0, "linear_iterations": 30},
                        {"kind": "picard", "residual": 1e-3, "linear_iterations": 20},
                        {"kind": "newton", "residual": 1e-9, "linear_iterations": None}]}
    record, iterations, residuals = _solver_record(info)
    assert iterations == 3 and residuals == [1.0, 1e-3, 1e-9]
    assert record["linear_iterations_total"] == 50
    long = {"iterations": 2000, "residual_history": list(np.geomspace(1, 1e-10, 2000))}
    record, iterations, residuals = _solver_record(long)
    assert iterations == 2000 and len(residuals) == _MAX_RESIDUALS and record["residuals_truncated"]
    assert residuals[0] == 1.0 and residuals[-1] == pytest.approx(1e-10, rel=1e-12)
