"""A Navier-Stokes initial guess from an earlier solve of the same mesh: continuation in the flow rate.

A flow-rate sweep solves one mesh at increasing inflows. Started from the previous inflow's
solution scaled to the new inflow, Newton converges without the Stokes solve and the Picard
steps that a cold start needs (benchmarks/results_solve.md, "Continuation in the flow rate").
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pyvista as pv

from cfd.fem.space import P2P1Space
from cfd.fem.stokes import FlowSolution
from cfd.results_io import RESULT_P2_FILE, SUMMARY_FILE
from foundation.errors import InputError

MATCH_TOLERANCE = 1e-6
"""Largest distance between a guess's P2 node and the mesh's, relative to the mesh's extent."""


def read_initial_guess(result_dir: Path, space: P2P1Space, flow_ml_min: float) -> tuple[FlowSolution, float]:
    """The flow field of RESDIR (a `kidmesh solve` results folder of the same mesh), scaled from
    its prescribed inflow to `flow_ml_min`: (FlowSolution with velocity (n_p2, 3) m/s and vertex pressure
    (N,) Pa, the guess's own inflow in mL/min). Scaling by the flow ratio is exact for Stokes
    flow and a first-order predictor for Navier-Stokes. Raises InputError naming the file when
    RESDIR is missing, lacks result_p2.vtu or summary.json, or was solved on another mesh."""
    result_dir = Path(result_dir)
    if not result_dir.is_dir():
        raise InputError("the initial guess folder does not exist (give the results folder of an earlier "
                         "`kidmesh solve` of this mesh)", result_dir)
    p2_file, summary_file = result_dir / RESULT_P2_FILE, result_dir / SUMMARY_FILE
    for path in (p2_file, summary_file):
        if not path.is_file():
            raise InputError(f"the initial guess has no {path.name} (solve that case again without "
                             "--no-p2-file, or leave --initial-guess out)", path)
    try:
        summary = json.loads(summary_file.read_text())
        guess_flow = float(summary.get("inflow_prescribed_mL_min", summary["inflow_mL_min"]))
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        raise InputError("is not a kidmesh solve summary with an inflow_mL_min (give the results folder "
                         "of a `kidmesh solve` run)", summary_file) from None
    if not (math.isfinite(guess_flow) and guess_flow > 0):
        raise InputError(f"the initial guess's inflow is {guess_flow!r} mL/min; it must be positive", summary_file)
    try:
        grid = pv.read(p2_file)
        points = np.asarray(grid.points, dtype=np.float64)
        velocity = np.asarray(grid.point_data["Velocity"], dtype=np.float64)
        pressure = np.asarray(grid.point_data["Pressure"], dtype=np.float64)
    except (OSError, ValueError, KeyError):
        raise InputError("cannot be read as a kidmesh P2 result (Velocity and Pressure on the quadratic "
                         "nodes)", p2_file) from None
    coords_mm = space.p2_coords * 1e3
    extent = float(np.ptp(coords_mm, axis=0).max()) or 1.0
    if points.shape != coords_mm.shape or velocity.shape != coords_mm.shape \
            or float(np.abs(points - coords_mm).max()) > MATCH_TOLERANCE * extent:
        raise InputError(f"was solved on another mesh ({len(points)} quadratic nodes, this mesh has "
                         f"{len(coords_mm)}); give the results folder of a solve of this mesh", p2_file)
    if not (np.all(np.isfinite(velocity)) and np.all(np.isfinite(pressure))):
        raise InputError("holds non-finite velocity or pressure values", p2_file)
    scale = float(flow_ml_min) / guess_flow
    return FlowSolution(velocity=scale * velocity, pressure=scale * pressure[:space.n_vertices], info={}), guess_flow
