"""`kidmesh solve`: steady Stokes / Navier-Stokes flow on a tagged mesh directory."""
from __future__ import annotations

import argparse
from pathlib import Path

DEFAULT_FLOW_ML_MIN = 1.0
"""Default inflow when neither --flow-rate nor --inlet-velocity is given: about one kidney's
physiological urine output."""


def register(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "solve", help="Taylor-Hood P2-P1 flow solve on a mesh directory -> result.vtu, wall.vtp, summary.json",
        description="Solves steady incompressible flow (Stokes by default, or Navier-Stokes) with our own "
                    "Taylor-Hood P2-P1 finite elements on a mesh directory written by `kidmesh mesh`, or on "
                    "a SimVascular mesh-complete folder (mesh-complete.mesh.vtu, mesh-surfaces/*.vtp, no "
                    "faces.json) with the roles given by --inlet-face and --outlet-face "
                    "(coordinates in mm; the solver works in SI). Walls are no-slip; the inflow is either a "
                    "total flow rate split over the inlets by area, each with a parabolic profile computed "
                    "on the cap's own shape, a uniform inlet velocity (the paper's 1e-4 m/s), or a profile per inlet "
                    "node from a file (--inflow-profile); outlets are "
                    "zero-pressure unless --outlet-resistance is given. Writes RESDIR/result.vtu "
                    "(Velocity m/s, Pressure Pa), result_p2.vtu (the quadratic field), wall.vtp (WSS Pa) and "
                    "summary.json (pressure drop in Pa and cmH2O, face flows, resistance, WSS statistics, "
                    "Reynolds number, dissipation, solver record, provenance). RESDIR is replaced as a "
                    "whole and only once the solve succeeded.")
    p.add_argument("-m", "--mesh", required=True, type=Path, metavar="MESHDIR",
                   help="mesh directory (faces.json, mesh-complete.mesh.vtu, mesh-complete.exterior.vtp)")
    p.add_argument("-o", "--out", required=True, type=Path, metavar="RESDIR", help="results folder to write")
    p.add_argument("--model", choices=("stokes", "navier-stokes"), default="stokes",
                   help="flow model (default stokes: inertia neglected; summary.json gives the Reynolds "
                        "number, a few units in a 2 mm ureteropelvic junction at 1 mL/min, to judge that)")
    p.add_argument("--viscosity", type=float, default=0.002, metavar="PA_S",
                   help="dynamic viscosity in Pa.s (default 0.002, the paper's urine)")
    p.add_argument("--density", type=float, default=1050.0, metavar="KG_M3",
                   help="density in kg/m^3 (default 1050; used by Navier-Stokes and the Reynolds number)")
    inflow = p.add_mutually_exclusive_group()
    inflow.add_argument("--flow-rate", type=float, default=None, metavar="ML_MIN",
                        help=f"total inflow in mL/min, parabolic profiles (default when neither option is "
                             f"given: {DEFAULT_FLOW_ML_MIN} mL/min, a physiological single-kidney urine output)")
    inflow.add_argument("--inlet-velocity", type=float, default=None, metavar="M_S",
                        help="uniform (plug) inlet speed in m/s instead of a flow rate (the paper: 1e-4)")
    p.add_argument("--inflow-profile", type=Path, default=None, metavar="FILE",
                   help="inflow profile per inlet node, svMultiPhysics' 'User_defined' format: one line per node, "
                        "'index value', the 0-based node index (GlobalNodeID - 1) and the speed into the domain "
                        "along the cap's normal in m/s; edge midpoints from a local quadratic fit, no-slip on the "
                        "rim. Used as given, or with --flow-rate scaled to that total (keeping the file's shape "
                        "and its split between inlets); not with --inlet-velocity")
    p.add_argument("--outlet-resistance", type=float, default=None, metavar="PA_S_PER_ML",
                   help="resistance on each outlet, in Pa.s/mL (Pa per mL/s; 1 Pa.s/mL = 1e6 Pa.s/m^3): "
                        "outlet pressure = R x outlet flow; default: zero-pressure outlets")
    p.add_argument("--inlet-face", action="append", default=[], metavar="NAME",
                   help="for a SimVascular mesh-complete folder without faces.json: a face (mesh-surfaces/"
                        "NAME.vtp) that is an inlet; repeat for several. The faces not named are walls; the "
                        "cap frames are computed and written to RESDIR/faces.json")
    p.add_argument("--outlet-face", action="append", default=[], metavar="NAME",
                   help="for a SimVascular mesh-complete folder: a face that is an outlet; repeat for several")
    p.add_argument("--solver", choices=("auto", "direct", "iterative"), default="auto",
                   help="linear solver: sparse direct, iterative (GMRES with a block-triangular AMG "
                        "preconditioner), or auto by problem size (default)")
    p.add_argument("--initial-guess", type=Path, default=None, metavar="RESDIR",
                   help="with --model navier-stokes: the results folder of an earlier solve of this mesh "
                        "(at another flow rate, say); its field, scaled to this inflow, starts the Newton "
                        "iteration in place of the Stokes solution (continuation in the flow rate; needs "
                        "its result_p2.vtu)")
    p.add_argument("--no-p2-file", action="store_true",
                   help="skip result_p2.vtu (the quadratic field), to save disk space")
    return p


def run(args: argparse.Namespace) -> int:
    # late: `kidmesh --help` imports every command's module; torch and VTK load only for the command that runs
    from cfd.solve import solve_mesh_dir

    flow = args.flow_rate
    if flow is None and args.inlet_velocity is None and args.inflow_profile is None:
        flow = DEFAULT_FLOW_ML_MIN
    s = solve_mesh_dir(args.mesh, args.out, model=args.model, viscosity=args.viscosity, density=args.density,
                       flow_rate_ml_min=flow, inlet_velocity=args.inlet_velocity,
                       outlet_resistance=args.outlet_resistance, method=args.solver,
                       write_p2=not args.no_p2_file, inlet_faces=args.inlet_face, outlet_faces=args.outlet_face,
                       initial_guess=args.initial_guess, inflow_profile=args.inflow_profile)
    print(f"kidmesh solve: {args.out}: {s['model']}, {s['dofs']} dofs, inflow {s['inflow_mL_min']:.4g} mL/min, "
          f"pressure drop {s['pressure_drop_Pa']:.4g} Pa ({s['pressure_drop_cmH2O']:.4g} cmH2O), "
          f"WSS mean {s['wss_mean_Pa']:.3g} Pa, Re {s['reynolds']:.3g}, "
          f"mass balance {s['mass_balance_error']:.1e} ({s['wall_time_s']:.1f} s)")
    return 0
