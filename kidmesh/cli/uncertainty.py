"""`kidmesh uncertainty`: the uncertainty band of a stage's urodynamic numbers (`cfd.uncertainty`):
an ensemble of plausible surfaces around the reconstructed one, each carried to a mesh and solved."""
from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

from cfd.uncertainty.arguments import check_options
from foundation.atomic import write_text_atomic
from foundation.errors import InputError, KidMeshError


def register(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "uncertainty", help="uncertainty band: an ensemble of plausible surfaces, each carried to a mesh and solved",
        description="Moves a closed surface (world mm) along its vertex normals by K smooth random fields "
                    "(plane waves of 10-40 mm wavelength, RMS --sigma-mm, inward offsets limited to half the "
                    "local lumen radius), checks every sample (closed, genus 0, no self-intersection; a failing "
                    "draw is redrawn up to 5 times), caps each at the inlets and outlet of the base mesh, "
                    "meshes it at --edge-mm and solves Stokes flow at the base solve's inflow and viscosity. "
                    "Each sample's number is the base number times its ratio to the unperturbed surface on the "
                    "same coarse mesh settings, so the coarse mesh's error cancels and sigma 0 gives the base "
                    "number. With --move-base-mesh no sample is meshed: the base mesh follows it (its wall "
                    "moved with the sample, its caps and interior by harmonic extensions; a draw that would "
                    "collapse a tetrahedron is redrawn), a few times faster and free of the mesher's run-to-run "
                    "noise. Writes OUT_DIR (band.json: median and 5-95 % interval of the pressure drop, "
                    "resistance and WSS, the Whitaker class as 'obstructed in k of K'; reference/ and "
                    "sample_NN/ with each surface, mesh and flow) atomically: nothing on error. Exit 2 bad "
                    "input, 1 a surface that is not simulation-ready, 3 no valid sample or a failed mesh/solve.")
    p.add_argument("-i", "--input", required=True, type=Path, metavar="SURF",
                   help="the surface the base mesh was made from")
    p.add_argument("--mesh-dir", required=True, type=Path, metavar="MESHDIR",
                   help="the base mesh directory of `kidmesh mesh` (its inlets, outlet and options are reused)")
    p.add_argument("--results", required=True, type=Path, metavar="RESDIR",
                   help="the base solve of that mesh (`kidmesh solve`): its inflow, viscosity and numbers")
    p.add_argument("-o", "--output", required=True, type=Path, metavar="OUT_DIR", help="folder to write")
    p.add_argument("--samples", required=True, type=int, metavar="K", help="number of samples (1-200)")
    p.add_argument("--sigma-mm", required=True, type=float, metavar="S",
                   help="RMS normal offset in mm: the reconstruction's measured error (e.g. its ASSD)")
    p.add_argument("--edge-mm", type=float, default=None, metavar="E",
                   help="target tetrahedron edge of the samples' meshes (default 1.2 mm, twice the workflow's base)")
    p.add_argument("--move-base-mesh", action="store_true",
                   help="move the base mesh with each sample instead of meshing it (no --edge-mm)")
    p.add_argument("--seed", type=int, default=0, metavar="N", help="seed of the random fields (default 0)")
    p.add_argument("--threads", type=int, default=0, metavar="N", help="fTetWild threads (0: all)")
    p.add_argument("--json", type=Path, default=None, metavar="BAND", help="also write band.json here")
    return p


def _check_arguments(args: argparse.Namespace) -> None:
    """Refuse bad arguments before anything is read."""
    check_options(args.samples, args.sigma_mm, args.edge_mm, args.seed,
                  ("--samples", "--sigma-mm", "--edge-mm", "--seed"))
    if args.move_base_mesh and args.edge_mm is not None:
        raise InputError("--move-base-mesh moves the base mesh, so it takes no --edge-mm; give one or the other")
    if args.threads < 0:
        raise InputError(f"--threads must be 0 (all) or more, got {args.threads}")
    if not args.input.is_file():
        raise InputError("the surface does not exist", args.input)
    for folder, flag in ((args.mesh_dir, "--mesh-dir"), (args.results, "--results")):
        if not folder.is_dir():
            raise InputError(f"{flag} must name an existing folder", folder)
    out = args.output.resolve()
    for folder in (args.mesh_dir, args.results):
        if out == folder.resolve() or folder.resolve() in out.parents or out in folder.resolve().parents:
            raise InputError("-o must not be the base mesh or results folder, inside it or above it (it is "
                             "replaced as a whole)", args.output)
    if args.output.exists() and not args.output.is_dir():
        raise InputError("the output exists and is not a folder", args.output)
    if args.json is not None and (args.json.resolve() == args.input.resolve() or out in args.json.resolve().parents):
        raise InputError("--json must name a file outside -o, other than the surface", args.json)


def run(args: argparse.Namespace) -> int:
    _check_arguments(args)
    # late: `kidmesh --help` imports every command's module; VTK, fTetWild and the solver load only here
    from cfd.uncertainty.run import DEFAULT_EDGE_MM, EnsembleOptions, run_uncertainty

    edge = None if args.move_base_mesh else args.edge_mm if args.edge_mm is not None else DEFAULT_EDGE_MM
    options = EnsembleOptions(samples=args.samples, sigma_mm=args.sigma_mm, edge_mm=edge, seed=args.seed,
                              threads=args.threads)
    record = run_uncertainty(args.input, args.mesh_dir, args.results, args.output, options)
    if args.json is not None:
        try:
            write_text_atomic(args.json, json.dumps(record, indent=2, default=str))
        except KidMeshError:
            shutil.rmtree(args.output, ignore_errors=True)      # both or neither
            raise
    band = record["band"]
    dp = band["quantities"].get("pressure_drop_Pa")
    text = (f"pressure drop {dp['base']:.4g} Pa, median {dp['median']:.4g} [{dp['p5']:.4g}, {dp['p95']:.4g}] Pa"
            if dp else "no pressure drop")
    w = band.get("whitaker")
    if w:
        text += f"; Whitaker obstructed in {w['counts']['obstructed']} of {w['of']}"
    print(f"kidmesh uncertainty: {args.output}: {args.samples} samples of {args.sigma_mm:g} mm RMS; {text}; "
          f"{record['cost']['wall_time_s']:.0f} s")
    return 0
