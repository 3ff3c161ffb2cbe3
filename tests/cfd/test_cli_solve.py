"""`kidmesh solve` end to end through the console-script dispatcher."""
import json

import pytest

from kidmesh.cli import main

COARSE = dict(length_mm=4.0, edge_mm=0.6)


@pytest.fixture(scope="module")
def mesh_dir(tmp_path_factory):
    from tube import write_tube_mesh_dir

    return write_tube_mesh_dir(tmp_path_factory.mktemp("cli") / "mesh", **COARSE)


def test_solve_writes_the_results_folder(mesh_dir, tmp_path, capsys):
    import pyvista as pv

    out = tmp_path / "res"
    code = main(["solve", "-m", str(mesh_dir), "-o", str(out), "--viscosity", "0.003",
                 "--flow-rate", "2", "--solver", "iterative"])
    assert code == 0
    line = capsys.readouterr().out
    assert "pressure drop" in line and "cmH2O" in line
    s = json.loads((out / "summary.json").read_text())
    assert s["inputs"]["viscosity_Pa_s"] == 0.003
    assert s["inputs"]["inflow"]["flow_rate_mL_min"] == 2.0
    assert s["faces"]["outlet"]["flow_mL_min"] == pytest.approx(2.0, rel=1e-6)
    assert s["pressure_drop_Pa"] > 0
    for name in ("result.vtu", "result_p2.vtu", "wall.vtp"):
        data = pv.read(out / name)
        assert data.n_points > 0
    assert set(pv.read(out / "wall.vtp").point_data) >= {"WSS", "WSS_magnitude", "Pressure"}
    assert set(pv.read(out / "result.vtu").point_data) >= {"Velocity", "Pressure", "VelocityMagnitude"}
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".partial")]


def test_default_inflow_is_one_ml_per_minute(mesh_dir, tmp_path, monkeypatch):
    import cfd.solve

    seen = {}

    def record(mesh, out, **kwargs):
        seen.update(kwargs)
        return {"model": "stokes", "dofs": 1, "inflow_mL_min": 1.0, "pressure_drop_Pa": 1.0,
                "pressure_drop_cmH2O": 0.01, "wss_mean_Pa": 0.1, "reynolds": 0.1,
                "mass_balance_error": 0.0, "wall_time_s": 0.0}

    monkeypatch.setattr(cfd.solve, "solve_mesh_dir", record)
    assert main(["solve", "-m", str(mesh_dir), "-o", str(tmp_path / "r")]) == 0
    assert seen["flow_rate_ml_min"] == 1.0 and seen["inlet_velocity"] is None
    assert seen["model"] == "stokes" and seen["viscosity"] == 0.002 and seen["density"] == 1050.0
    assert main(["solve", "-m", str(mesh_dir), "-o", str(tmp_path / "r"), "--inlet-velocity", "1e-4"]) == 0
    assert seen["flow_rate_ml_min"] is None and seen["inlet_velocity"] == 1e-4


def test_help_documents_units_and_default(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["solve", "--help"])
    assert exit_info.value.code == 0
    text = " ".join(capsys.readouterr().out.split())
    assert "1.0 mL/min" in text and "Pa.s/mL" in text and "m/s" in text


def test_flow_rate_and_velocity_are_exclusive(mesh_dir, tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["solve", "-m", str(mesh_dir), "-o", str(tmp_path / "r"), "--flow-rate", "1",
              "--inlet-velocity", "1e-4"])
    assert exit_info.value.code == 2
    assert "not allowed with" in capsys.readouterr().err


@pytest.mark.parametrize("args, message", [
    (["--flow-rate", "-1"], "positive"),
    (["--viscosity", "0"], "viscosity"),
])
def test_bad_arguments_exit_2(mesh_dir, tmp_path, capsys, args, message):
    out = tmp_path / "res"
    assert main(["solve", "-m", str(mesh_dir), "-o", str(out)] + args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("kidmesh solve: error:") and message in err[0]
    assert not out.exists()


def test_bad_mesh_directory_exit_2(tmp_path, capsys):
    from tube import write_tube_mesh_dir

    mesh = write_tube_mesh_dir(tmp_path / "mesh", **COARSE)
    (mesh / "faces.json").unlink()
    out = tmp_path / "res"
    assert main(["solve", "-m", str(mesh), "-o", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "missing faces.json" in err[0] and "Traceback" not in err[0]
    assert not out.exists()


def test_navier_stokes_continues_from_a_lower_inflow(mesh_dir, tmp_path, capsys):
    """--initial-guess: the 4 mL/min Navier-Stokes solve started from the 2 mL/min one (scaled)
    gives the cold start's pressure drop, takes Newton steps only and records its guess."""
    ns = ["solve", "-m", str(mesh_dir), "--model", "navier-stokes", "--solver", "iterative"]
    low, cold, warm = tmp_path / "q2", tmp_path / "q4_cold", tmp_path / "q4_warm"
    assert main(ns + ["-o", str(low), "--flow-rate", "2"]) == 0
    assert main(ns + ["-o", str(cold), "--flow-rate", "4"]) == 0
    assert main(ns + ["-o", str(warm), "--flow-rate", "4", "--initial-guess", str(low)]) == 0
    capsys.readouterr()
    s_cold, s_warm = (json.loads((d / "summary.json").read_text()) for d in (cold, warm))
    assert s_warm["inputs"]["initial_guess"] == {"results_dir": str(low), "inflow_mL_min": pytest.approx(2.0),
                                                 "viscosity_Pa_s": 0.002}
    assert "initial_guess" not in s_cold["inputs"]
    kinds = [h["kind"] for h in s_warm["solver"]["history"]]
    assert kinds[0] == "guess" and set(kinds[1:]) == {"newton"}
    assert s_warm["pressure_drop_Pa"] == pytest.approx(s_cold["pressure_drop_Pa"], rel=1e-6)


def test_a_bad_initial_guess_exits_2_naming_it(mesh_dir, tmp_path, capsys):
    from tube import write_tube_mesh_dir

    other_mesh = write_tube_mesh_dir(tmp_path / "other", length_mm=5.0, edge_mm=0.6)
    no_p2, stokes, other = tmp_path / "no_p2", tmp_path / "stokes_res", tmp_path / "other_res"
    assert main(["solve", "-m", str(mesh_dir), "-o", str(no_p2), "--no-p2-file"]) == 0
    assert main(["solve", "-m", str(mesh_dir), "-o", str(stokes)]) == 0
    assert main(["solve", "-m", str(other_mesh), "-o", str(other), "--model", "navier-stokes"]) == 0
    capsys.readouterr()
    ns = ["solve", "-m", str(mesh_dir), "--model", "navier-stokes", "--flow-rate", "2"]
    cases = [(ns + ["--initial-guess", str(no_p2)], "result_p2.vtu", "without --no-p2-file"),
             (ns + ["--initial-guess", str(other)], "result_p2.vtu", "another mesh"),
             (ns + ["--initial-guess", str(stokes)], "summary.json", "is a stokes solution"),
             (ns + ["--initial-guess", str(tmp_path / "none")], "none", "does not exist"),
             (["solve", "-m", str(mesh_dir), "--initial-guess", str(other)], str(other), "navier-stokes only")]
    for i, (args, path, message) in enumerate(cases):
        out = tmp_path / f"res{i}"
        assert main(args + ["-o", str(out)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and path in err[0] and message in err[0], err
        assert not out.exists()
