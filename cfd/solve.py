"""The flow-solve stage: a mesh directory in, a results folder out.

    solve_mesh_dir(MESHDIR, RESDIR, model="stokes", viscosity=0.002, density=1050.0,
                   flow_rate_ml_min=1.0)

Steps: check every argument, read and check the mesh directory (cfd.meshdir), convert mm -> m
once, build the P2-P1 space and the boundary conditions (cfd.boundary_conditions), solve Stokes
or Navier-Stokes (cfd.fem), post-process (cfd.flow_quantities), write result.vtu, result_p2.vtu, wall.vtp
and summary.json (cfd.results_io). All checks of user input happen before any assembly.

Defaults are the paper's urine properties (density 1050 kg/m^3, viscosity 0.002 Pa.s). A
resistance outlet takes R in Pa.s/mL (= Pa per mL/s, the unit of `resistance_Pa_s_per_mL` in
summary.json; 1 Pa.s/mL = 1e6 Pa.s/m^3) and is applied to every outlet: p_outlet = R Q_outlet.
"""
from __future__ import annotations

import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from cfd.boundary_conditions import ML_MIN_TO_M3_S, Inflow, build_dirichlet, checked_outlet_resistance
from cfd.fem.navier_stokes import solve_navier_stokes
from cfd.fem.solver_options import NonlinearOptions
from cfd.fem.space import P2P1Space
from cfd.fem.stokes import solve_stokes
from cfd.flow_quantities import summarize_flow
from cfd.inflow_profile import check_profile_fits, read_node_profile
from cfd.initial_guess import read_initial_guess
from cfd.meshdir import FACES_FILE, SURFACES_DIR, VOLUME_FILE, TaggedMesh, read_mesh_dir
from cfd.results_io import UNITS, write_results
from cfd.simvascular import read_simvascular_dir
from foundation.errors import InputError
from foundation.provenance import provenance, sha256_of
from foundation.values import positive_finite

MODELS = ("stokes", "navier-stokes")
SOLVERS = ("auto", "direct", "iterative", "minres", "gmres")
MM = 1e-3
PA_S_PER_ML_TO_SI = 1e6
"""1 Pa.s/mL (Pa per mL/s) in Pa.s/m^3."""
_MAX_RESIDUALS = 500
NS_MAX_PICARD = 5
"""Navier-Stokes: at most this many Picard steps before Newton; a few bring the Stokes guess into
Newton's basin, where Picard alone contracts slowly (benchmarks/results_solve.md)."""
PROGRESS_MIN_DOFS = 20_000
"""Solves with more dofs than this print Krylov / nonlinear progress lines to stderr (at most a
few per linear solve: every cfd.fem.krylov.PROGRESS_EVERY iterations and at the end);
smaller ones take seconds and stay quiet."""


def _stderr_progress(line: str) -> None:
    print(f"kidmesh solve: {line}", file=sys.stderr, flush=True)


def _linear_method(model: str, solver: str) -> str:
    # GMRES with the block-triangular preconditioner needs fewer iterations than MINRES with the
    # block-diagonal one (benchmarks/results_solver.md, section 4), so "iterative" means GMRES
    # for both models; MINRES stays available by name.
    if solver == "iterative":
        return "gmres"
    if model == "navier-stokes" and solver == "minres":
        return "gmres"      # Oseen / Newton systems are not symmetric
    return solver


def _check_paths(mesh_dir: Path, out_dir: Path) -> None:
    mesh_r, out_r = mesh_dir.resolve(), out_dir.resolve()
    if out_r == mesh_r or mesh_r in out_r.parents or out_r in mesh_r.parents:
        raise InputError("the results folder must not be the mesh directory, inside it or above it "
                         "(it is replaced as a whole)", out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise InputError("the results path exists and is not a folder", out_dir)


def _regime_note(reynolds: float, model: str) -> str:
    if reynolds < 1.0:
        note = (f"Re = {reynolds:.3g} < 1: creeping (Stokes) flow. At a prescribed flow rate the velocity "
                "field does not depend on viscosity, while pressure drop and wall shear stress scale "
                "in proportion to it; a turbulence model (the paper's k-epsilon) does not apply.")
    elif reynolds < 2000.0:
        note = f"Re = {reynolds:.3g}: laminar flow; inertia matters above Re ~ 1, so prefer navier-stokes."
    else:
        note = f"Re = {reynolds:.3g}: at or above the laminar-turbulent transition of pipe flow."
    if model == "stokes" and reynolds >= 1.0:
        note += " This run neglected inertia (Stokes)."
    return note


def read_mesh(mesh_dir: Path, inlet_faces: Sequence[str] = (), outlet_faces: Sequence[str] = ()) -> TaggedMesh:
    """The tagged mesh of a mesh directory (`cfd.meshdir`), or of a SimVascular mesh-complete
    folder without faces.json with the roles named here (`cfd.simvascular`)."""
    if inlet_faces or outlet_faces:
        if (mesh_dir / FACES_FILE).is_file():
            raise InputError("this mesh directory has a faces.json, which gives the roles; --inlet-face and "
                             "--outlet-face are for a folder without one (SimVascular's mesh-complete)",
                             mesh_dir / FACES_FILE)
        return read_simvascular_dir(mesh_dir, inlet_faces, outlet_faces)
    return read_mesh_dir(mesh_dir)


def solve_mesh_dir(mesh_dir: str | Path, out_dir: str | Path, *, model: str = "stokes",
                   viscosity: float = 0.002, density: float = 1050.0,
                   flow_rate_ml_min: float | None = None, inlet_velocity: float | None = None,
                   outlet_resistance: float | None = None, method: str = "auto",
                   write_p2: bool = True, inlet_faces: Sequence[str] = (),
                   outlet_faces: Sequence[str] = (), initial_guess: str | Path | None = None,
                   inflow_profile: str | Path | None = None) -> dict[str, Any]:
    """Solve steady flow on a mesh directory and write the results folder; returns the summary.

    viscosity Pa.s, density kg/m^3; inflow: exactly one of `flow_rate_ml_min` (total over the
    inlets, parabolic profiles), `inlet_velocity` (m/s, uniform) or `inflow_profile`, a file of
    inward speeds (m/s) per inlet node (`cfd.inflow_profile`; with `flow_rate_ml_min` as well,
    scaled to that total). outlet_resistance: Pa.s/mL
    on each outlet (None: zero-pressure outlets). method: "auto" | "direct" | "iterative"
    (block-preconditioned GMRES) | "minres" (Stokes only) | "gmres". inlet_faces, outlet_faces:
    the roles of the faces of a SimVascular mesh-complete folder (no faces.json; the other
    faces are walls), whose cap frames are then computed and written to RESDIR/faces.json.
    initial_guess: a results folder of an earlier solve of this mesh (Navier-Stokes only), whose
    field, scaled to this inflow, starts the Newton iteration in place of the Stokes solution
    (`cfd.initial_guess`; continuation in the flow rate).
    Raises InputError (bad arguments or mesh, before any assembly), ComputationError (the
    solver failed), EnvironmentFailure (the output cannot be written). RESDIR is replaced
    atomically; on any failure nothing is left behind.
    """
    t_start = time.perf_counter()
    timings: dict[str, float] = {}
    if model not in MODELS:
        raise InputError(f"model must be one of {', '.join(MODELS)}, got {model!r}")
    if method not in SOLVERS:
        raise InputError(f"solver must be one of {', '.join(SOLVERS)}, got {method!r}")
    mu = positive_finite(viscosity, "viscosity (Pa.s)")
    rho = positive_finite(density, "density (kg/m^3)")
    if inflow_profile is not None and inlet_velocity is not None:
        raise InputError("an inflow profile file gives the inlet speeds: leave the uniform inlet velocity out "
                         "(a flow rate with it scales the profile)", inflow_profile)
    profile = None if inflow_profile is None else read_node_profile(inflow_profile)
    inflow = Inflow.from_user(flow_rate_ml_min, inlet_velocity, profile)
    resistance = None if outlet_resistance is None else checked_outlet_resistance(outlet_resistance)
    mesh_dir, out_dir = Path(mesh_dir), Path(out_dir)
    _check_paths(mesh_dir, out_dir)
    linear = _linear_method(model, method)
    if initial_guess is not None and model != "navier-stokes":
        raise InputError("an initial guess is for --model navier-stokes only: a Stokes solve is linear "
                         "and needs none (leave --initial-guess out)", initial_guess)

    t0 = time.perf_counter()
    mesh = read_mesh(mesh_dir, inlet_faces, outlet_faces)
    from_simvascular = bool(inlet_faces or outlet_faces)
    if profile is not None:
        check_profile_fits(profile, mesh)
    timings["read_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    try:
        space = P2P1Space(mesh.points_mm * MM, mesh.tets)
    except ValueError as err:
        raise InputError(f"the mesh cannot carry a finite-element space: {err}", mesh_dir / VOLUME_FILE) from None
    try:
        bc = build_dirichlet(space, mesh, inflow)
    except InputError as err:
        about_profile = profile is not None and "inflow profile" in err.problem
        raise InputError(err.problem, profile.path if about_profile else mesh_dir) from None
    outlet_terms = []
    if resistance:
        outlet_terms = [(mesh.triangles_of(f.id), resistance * PA_S_PER_ML_TO_SI)
                        for f in mesh.faces_with_role("outlet")]
    guess = None
    if initial_guess is not None:
        guess = read_initial_guess(Path(initial_guess), space, bc.total_inflow_m3_s / ML_MIN_TO_M3_S)
    timings["boundary_conditions_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    progress = _stderr_progress if space.n_dofs > PROGRESS_MIN_DOFS else None
    if model == "stokes":
        solution = solve_stokes(space, mu, bc.dofs, bc.values, outlet_resistances=outlet_terms, method=linear,
                                progress=progress)
    else:
        solution = solve_navier_stokes(space, mu, rho, bc.dofs, bc.values, outlet_resistances=outlet_terms,
                                       method=linear, progress=progress,
                                       nonlinear=NonlinearOptions(max_picard=NS_MAX_PICARD),
                                       initial_guess=None if guess is None else guess.solution)
    timings["assembly_and_solve_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    physics, wss = summarize_flow(space, mesh, solution.velocity, solution.pressure, mu, rho)
    timings["post_s"] = time.perf_counter() - t0
    summary = _summary(mesh_dir, mesh, space, bc, inflow, solution, physics, model=model, mu=mu, rho=rho,
                       resistance=resistance, method=method, linear=linear)
    if guess is not None:
        summary["inputs"]["initial_guess"] = guess.record()
    if bc.profile_rim_speed_max_m_s is not None:
        summary["inputs"]["inflow"]["rim_speed_set_to_zero_max_m_s"] = bc.profile_rim_speed_max_m_s

    t0 = time.perf_counter()
    wall_ids = [f.id for f in mesh.faces_with_role("wall")]
    on_wall = np.isin(mesh.boundary_face_ids, wall_ids)
    summary["timings_s"] = timings        # the file cannot hold its own write time; the return value does
    summary["wall_time_s"] = time.perf_counter() - t_start
    inputs = {"faces.json": mesh_dir / FACES_FILE, "volume_mesh": mesh_dir / VOLUME_FILE}
    if from_simvascular:
        inputs = {"volume_mesh": inputs["volume_mesh"],
                  **{f"face.{f.name}": mesh_dir / SURFACES_DIR / f"{f.name}.vtp" for f in mesh.faces}}
    if profile is not None:
        inputs["inflow_profile"] = profile.path
    summary["provenance"] = provenance(inputs=inputs, parameters=summary["inputs"],
                                       wall_time_s=summary["wall_time_s"])
    faces_record = None
    if from_simvascular:
        faces_record = {"units": "mm", "faces": [f.as_dict() for f in mesh.faces], "provenance": mesh.provenance}
    write_results(out_dir, mesh, space, solution.velocity, solution.pressure, wss,
                  mesh.boundary_face_ids[on_wall], summary, write_p2=write_p2, faces_record=faces_record)
    summary = dict(summary, timings_s=dict(timings, write_s=time.perf_counter() - t0),
                   wall_time_s=time.perf_counter() - t_start)
    return summary


def _solver_record(info: dict[str, Any]) -> tuple[dict[str, Any], int, list[float]]:
    record = {k: v for k, v in info.items() if k not in ("residual_history", "history")}
    if "history" in info:   # Navier-Stokes: one entry per nonlinear iteration
        record["history"] = info["history"]
        residuals = [float(h.get("residual", np.nan)) for h in info["history"] if isinstance(h, dict)]
        iterations = len(info["history"])
        record["linear_iterations_total"] = int(sum(int(h.get("linear_iterations") or 0)
                                                    for h in info["history"] if isinstance(h, dict)))
    else:
        residuals = [float(r) for r in info.get("residual_history", [])]
        iterations = int(info.get("iterations", len(residuals)))
    if len(residuals) > _MAX_RESIDUALS:   # keep the summary small: first and last entries
        half = _MAX_RESIDUALS // 2
        residuals = residuals[:half] + residuals[-half:]
        record["residuals_truncated"] = True
    return record, iterations, residuals


def _summary(mesh_dir: Path, mesh, space, bc, inflow: Inflow, solution, physics: dict[str, Any], *,
             model: str, mu: float, rho: float, resistance: float | None, method: str,
             linear: str) -> dict[str, Any]:
    solver, iterations, residuals = _solver_record(solution.info)
    inputs = {
        "mesh_dir": str(mesh_dir),
        "faces_json_sha256": sha256_of(mesh_dir / FACES_FILE) if (mesh_dir / FACES_FILE).is_file() else None,
        "volume_mesh_sha256": sha256_of(mesh_dir / VOLUME_FILE),
        "model": model,
        "viscosity_Pa_s": mu,
        "density_kg_m3": rho,
        "inflow": inflow.as_dict(),
        "outlet": ("zero pressure (do-nothing)" if not resistance else
                   f"resistance {resistance} Pa.s/mL on each outlet (p = R Q)"),
        "outlet_resistance_Pa_s_per_mL": resistance,
        "solver": method,
        "linear_method": linear,
        "viscous_form": solution.info.get("viscous_form", "laplace"),
    }
    summary: dict[str, Any] = {
        "model": model,
        "units": {**UNITS, "flow": "mL/min (and m^3/s)", "pressure_drop": "Pa and cmH2O",
                  "resistance": "Pa.s/mL (= Pa per mL/s) and Pa.s/m^3", "dissipation": "W"},
        **physics,
        "inflow_prescribed_mL_min": bc.total_inflow_m3_s / ML_MIN_TO_M3_S,
        "inlet_nonplanarity": bc.inlet_nonplanarity,
        "regime_note": _regime_note(physics["reynolds_max_over_caps"], model),
        "dofs": int(space.n_dofs),
        "dofs_detail": {"p2_nodes": int(space.n_p2), "velocity": int(3 * space.n_p2),
                        "pressure": int(space.n_vertices), "dirichlet_nodes": int(len(bc.dofs)),
                        "unknowns_solved": solution.info.get("n_unknowns")},
        "mesh": {"vertices": int(space.n_vertices), "tetrahedra": int(space.n_tets),
                 "boundary_triangles": int(len(mesh.boundary_faces))},
        "iterations": iterations,
        "residuals": residuals,
        "relative_residual": solution.info.get("relative_residual"),
        "solver": solver,
        "inputs": inputs,
    }
    return summary
