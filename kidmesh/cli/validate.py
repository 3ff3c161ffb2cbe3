"""`kidmesh validate`: is a surface ready for meshing and simulation? Optionally repair it."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from foundation.atomic import write_text_atomic
from foundation.errors import InputError, NotAcceptedError
from foundation.provenance import provenance


def register(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "validate", help="check that a surface is simulation-ready (exit 0) or list why not (exit 1)",
        description="Checks a triangle surface (.vtp .vtk .stl .ply .obj, world mm): closed, manifold, "
                    "consistently and outward oriented, one genus-0 component, no degenerate faces, "
                    "no self-intersections, no sharp folds, and a plausible size in millimetres. "
                    "Exit 0 if simulation-ready, 1 with every reason if not, 2 if unreadable. "
                    "--repair fixes what can be fixed within stated limits, reports every change, "
                    "and writes the result to -o only if it is then simulation-ready.")
    p.add_argument("-i", "--input", required=True, type=Path, metavar="SURF", help="surface file")
    p.add_argument("--json", type=Path, default=None, metavar="R", help="write the report as JSON")
    p.add_argument("--repair", action="store_true", help="repair, then validate the result")
    p.add_argument("-o", "--output", type=Path, default=None, metavar="FIXED",
                   help="repaired surface (with --repair; .vtp .vtk .stl .ply)")
    p.add_argument("--max-displacement-mm", type=float, default=0.2, metavar="MM",
                   help="largest vertex move allowed by the repair (default 0.2 mm)")
    p.add_argument("--max-hole-perimeter-mm", type=float, default=10.0, metavar="MM",
                   help="holes with a shorter boundary are filled (default 10 mm)")
    p.add_argument("--min-component-fraction", type=float, default=0.01, metavar="F",
                   help="components with less than this fraction of the area are removed (default 0.01)")
    p.add_argument("--fold-angle-deg", type=float, default=150.0, metavar="DEG",
                   help="an edge whose face normals turn by more than this is a sharp fold (default 150)")
    return p


def run(args: argparse.Namespace) -> int:
    # late: `kidmesh --help` imports every command's module; torch and VTK load only for the command that runs
    from cfd.surface import (RepairOptions, read_surface, repair_surface, size_problem, validation_report,
                             write_surface)

    if args.output is not None and not args.repair:
        raise InputError("-o/--output is only meaningful with --repair")
    if args.repair and args.output is None:
        raise InputError("--repair needs -o FIXED for the repaired surface")
    for name in ("max_displacement_mm", "max_hole_perimeter_mm"):
        if not getattr(args, name) >= 0:
            raise InputError(f"--{name.replace('_', '-')} must be >= 0")
    vertices, faces = read_surface(args.input)
    record = {"input": validation_report(vertices, faces, args.input, args.fold_angle_deg)}
    final = record["input"]
    if args.repair:
        options = RepairOptions(max_displacement_mm=args.max_displacement_mm,
                                max_hole_perimeter_mm=args.max_hole_perimeter_mm,
                                min_component_area_fraction=args.min_component_fraction)
        fixed = repair_surface(vertices, faces, options)
        record["repair"] = {**fixed.as_dict(), "limits": options.__dict__}
        final = record["repaired"] = validation_report(fixed.vertices, fixed.faces, args.output,
                                                       args.fold_angle_deg)
        if final["simulation_ready"]:
            write_surface(args.output, fixed.vertices, fixed.faces)
        record["repaired"]["written"] = bool(final["simulation_ready"])
    record["simulation_ready"] = final["simulation_ready"]
    record["provenance"] = provenance(inputs={"surface": args.input},
                                      parameters={k: v for k, v in vars(args).items()
                                                  if not k.startswith("_") and k != "command"
                                                  and not isinstance(v, Path)})
    if args.json is not None:
        write_text_atomic(args.json, json.dumps(record, indent=2, default=str))
    if args.repair:
        changes = record["repair"]["changes"]
        print(f"repair: {len(changes)} kind(s) of change, max displacement "
              f"{record['repair']['max_displacement_mm']:.4g} mm")
        for change in changes:
            print("  - " + ", ".join(f"{k}={v}" for k, v in change.items()))
    if not final["simulation_ready"]:
        units_only = final["reasons"] == [size_problem(vertices)]
        hint = "" if args.repair or units_only else (
            "\n  to fix: rerun with --repair -o fixed.vtp (it repairs what it can within stated limits, "
            "lists every change, and writes fixed.vtp only if it is then simulation-ready)")
        raise NotAcceptedError("not simulation-ready:\n  - " + "\n  - ".join(final["reasons"]) + hint,
                               args.output if args.repair else args.input)
    print(f"{args.output if args.repair else args.input}: simulation-ready "
          f"({final['n_faces']} triangles, volume {final['checks'].get('volume', float('nan')):.4g} mm3)")
    sys.stdout.flush()
    return 0
