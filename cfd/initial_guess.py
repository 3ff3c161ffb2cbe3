"""A Navier-Stokes initial guess from an earlier solve of the same mesh: continuation in the flow rate.

A flow-rate sweep solves one mesh at increasing inflows. Started from the previous inflow's
Navier-Stokes solution scaled to the new inflow, Newton converges without the Stokes solve and
the Picard steps of a cold start: at 10 mL/min on the demo's 0.6 mm mesh in 799 Krylov
iterations instead of 1541 (benchmarks/results_solve.md, "Streamline diffusion at the P2 node
spacing").
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyvista as pv

from cfd.fem.space import P2P1Space
from cfd.fem.stokes import FlowSolution
from cfd.results_io import RESULT_P2_FILE, SUMMARY_FILE
from foundation.errors import InputError

MATCH_TOLERANCE = 1e-6
"""Largest distance between a guess's P2 node and the mesh's, relative to the mesh's extent."""
GIVE_ANOTHER = "give the results folder of a Navier-Stokes `kidmesh solve` of this mesh, or leave --initial-guess out"


@dataclass(frozen=True)
class InitialGuess:
    """An earlier solution scaled to this solve's inflow (`solution`: velocity (n_p2, 3) m/s,
    vertex pressure (N,) Pa, info["outlet_pressures_Pa"] when it had resistance outlets) and
    where it came from: its folder, inflow (mL/min) and viscosity (Pa.s)."""

    solution: FlowSolution
    results_dir: Path
    inflow_ml_min: float
    viscosity_pa_s: float | None

    def record(self) -> dict:
        return {"results_dir": str(self.results_dir), "inflow_mL_min": self.inflow_ml_min,
                "viscosity_Pa_s": self.viscosity_pa_s}


def _summary(summary_file: Path) -> tuple[float, float | None, list[float]]:
    """(prescribed inflow mL/min, viscosity Pa.s or None, outlet pressures Pa) of a Navier-Stokes
    solve's summary.json; InputError for anything else."""
    try:
        summary = json.loads(summary_file.read_text())
        flow = summary.get("inflow_prescribed_mL_min")
        flow = float(summary["inflow_mL_min"] if flow is None else flow)
        model = summary.get("model")
        viscosity = summary.get("inputs", {}).get("viscosity_Pa_s")
        outlet = [float(v) for v in summary.get("solver", {}).get("outlet_pressures_Pa", [])]
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        raise InputError(f"is not the summary of a `kidmesh solve` run with its inflow_mL_min ({GIVE_ANOTHER})",
                         summary_file) from None
    if model != "navier-stokes":
        raise InputError(f"is a {model} solution: a Navier-Stokes solve starts from its own Stokes solution "
                         f"({GIVE_ANOTHER})", summary_file)
    if not (math.isfinite(flow) and flow > 0):
        raise InputError(f"the initial guess's inflow is {flow!r} mL/min, not a positive number ({GIVE_ANOTHER})",
                         summary_file)
    return flow, None if viscosity is None else float(viscosity), outlet


def read_initial_guess(result_dir: Path, space: P2P1Space, flow_ml_min: float) -> InitialGuess:
    """The Navier-Stokes field of RESDIR (a `kidmesh solve` results folder of the same mesh),
    scaled from its prescribed inflow to `flow_ml_min` (mL/min). Scaling by the flow ratio is
    exact for Stokes flow and a first-order predictor for Navier-Stokes. Raises InputError
    naming the file when RESDIR is missing, lacks result_p2.vtu or summary.json, holds a Stokes
    solution or was solved on another mesh."""
    result_dir = Path(result_dir)
    if not result_dir.is_dir():
        raise InputError(f"the initial guess folder does not exist ({GIVE_ANOTHER})", result_dir)
    p2_file, summary_file = result_dir / RESULT_P2_FILE, result_dir / SUMMARY_FILE
    if not summary_file.is_file():
        raise InputError(f"the initial guess folder has no summary.json ({GIVE_ANOTHER})", summary_file)
    if not p2_file.is_file():
        raise InputError("the initial guess has no result_p2.vtu (solve that case again without "
                         "--no-p2-file, or leave --initial-guess out)", p2_file)
    guess_flow, viscosity, outlet = _summary(summary_file)
    try:
        grid = pv.read(p2_file)
        points = np.asarray(grid.points, dtype=np.float64)
        velocity = np.asarray(grid.point_data["Velocity"], dtype=np.float64)
        pressure = np.asarray(grid.point_data["Pressure"], dtype=np.float64)
    except (OSError, ValueError, KeyError):
        raise InputError(f"cannot be read as a kidmesh P2 result with Velocity and Pressure on the quadratic "
                         f"nodes ({GIVE_ANOTHER})", p2_file) from None
    coords_mm = space.p2_coords * 1e3
    extent = float(np.ptp(coords_mm, axis=0).max()) or 1.0
    if points.shape != coords_mm.shape or float(np.abs(points - coords_mm).max()) > MATCH_TOLERANCE * extent:
        raise InputError(f"was solved on another mesh ({len(points)} quadratic nodes, this mesh has "
                         f"{len(coords_mm)}, or at other positions); {GIVE_ANOTHER}", p2_file)
    if velocity.shape != coords_mm.shape or pressure.shape != (len(coords_mm),):
        raise InputError(f"its Velocity {velocity.shape} or Pressure {pressure.shape} does not hold one value "
                         f"(vector) per quadratic node ({GIVE_ANOTHER})", p2_file)
    if not (np.all(np.isfinite(velocity)) and np.all(np.isfinite(pressure))):
        raise InputError(f"holds non-finite velocity or pressure values ({GIVE_ANOTHER})", p2_file)
    scale = float(flow_ml_min) / guess_flow
    info = {"outlet_pressures_Pa": [scale * v for v in outlet]} if outlet else {}
    solution = FlowSolution(velocity=scale * velocity, pressure=scale * pressure[:space.n_vertices], info=info)
    return InitialGuess(solution, result_dir, guess_flow, viscosity)
