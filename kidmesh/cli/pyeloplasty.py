"""`kidmesh pyeloplasty`: a pre-operative surface -> the virtual post-operative surface of an
Anderson-Hynes dismembered pyeloplasty (`cfd.pyeloplasty`)."""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from cfd.pyeloplasty.arguments import MAX_REDUCE_PELVIS, check_options
from foundation.atomic import write_text_atomic
from foundation.errors import InputError, KidMeshError
from foundation.provenance import provenance
from foundation.surface_read import SURFACE_SUFFIXES
from kidmesh.cli.args import point_mm


def register(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "pyeloplasty", help="virtual pyeloplasty: replace the UPJ narrowing by a wide funnel",
        description="Finds the ureteropelvic junction's narrowing on the centerline from the pelvis to "
                    "the ureter of a closed pre-operative surface (world mm) and replaces it by the "
                    "funnel-shaped, wide anastomosis of an Anderson-Hynes dismembered pyeloplasty, "
                    "optionally reducing a redundant pelvis. Writes the virtual post-operative surface "
                    "(closed, genus 0, checked) and, with --json, the record: the narrowing before "
                    "(centre, radius, length), the target radius, the funnel, the volumes and the "
                    "surface checks. Nothing is written on error: an input that is not simulation-ready "
                    "(exit 1, as `kidmesh validate`), no ureter, or no narrowing clearly narrower than "
                    "the ureter below it (exit 3), bad input (exit 2).")
    p.add_argument("-i", "--input", required=True, type=Path, metavar="SURF", help="pre-operative surface")
    p.add_argument("-o", "--output", required=True, type=Path, metavar="POST",
                   help="virtual post-operative surface (" + " ".join(SURFACE_SUFFIXES) + ")")
    p.add_argument("--radius-mm", type=float, default=None, metavar="R",
                   help="radius of the anastomosis in mm (default: the ureter's below the narrowing)")
    p.add_argument("--reduce-pelvis", type=float, default=0.0, metavar="F",
                   help=f"reduce the pelvis by the fraction F of its radius, 0-{MAX_REDUCE_PELVIS} (default 0: none)")
    p.add_argument("--outlet", type=point_mm, default=None, metavar="X,Y,Z",
                   help="landmark at the ureter's end (world mm), when the outlet is ambiguous")
    p.add_argument("--json", type=Path, default=None, metavar="R", help="write the record as JSON")
    return p


def _check_arguments(args: argparse.Namespace) -> None:
    """Refuse bad arguments before anything is read."""
    check_options(args.radius_mm, args.reduce_pelvis, "--radius-mm", "--reduce-pelvis")
    if args.output.suffix.lower() not in SURFACE_SUFFIXES:
        raise InputError("unknown surface format " + (args.output.suffix or "(no suffix)") + "; use one of "
                         + ", ".join(SURFACE_SUFFIXES), args.output)
    if args.output.resolve() == args.input.resolve():
        raise InputError("-o would overwrite the input surface; name another file", args.output)
    if args.json is not None and args.json.resolve() in (args.input.resolve(), args.output.resolve()):
        raise InputError("--json must name a file other than the surfaces", args.json)


def run(args: argparse.Namespace) -> int:
    _check_arguments(args)
    # late: `kidmesh --help` imports every command's module; VTK and the voxel code load only here
    from cfd.pyeloplasty.operation import virtual_pyeloplasty
    from cfd.surface import read_surface, require_simulation_ready, write_surface

    vertices, faces = read_surface(args.input)
    require_simulation_ready(vertices, faces, args.input)     # closed, outward, genus 0: what the voxels need
    new_v, new_f, record = virtual_pyeloplasty(vertices, faces, radius_mm=args.radius_mm,
                                               reduce_pelvis=args.reduce_pelvis, outlet_mm=args.outlet,
                                               source=args.input)
    record["output"] = str(args.output)
    record["provenance"] = provenance(inputs={"surface": args.input},
                                      parameters={"radius_mm": args.radius_mm, "reduce_pelvis": args.reduce_pelvis,
                                                  "outlet": args.outlet})
    text = json.dumps(record, indent=2, default=str)
    write_surface(args.output, new_v, new_f)
    if args.json is not None:
        try:
            write_text_atomic(args.json, text)
        except KidMeshError:
            args.output.unlink(missing_ok=True)      # both files or neither
            raise
    before = record["narrowing_before"]
    print(f"{args.input}: UPJ narrowing radius {before['radius_mm']:.2f} mm over {before['length_mm']:.1f} mm "
          f"(ureter {before['ureter_radius_mm']:.2f} mm) -> anastomosis radius {record['target_radius_mm']:.2f} mm; "
          f"volume {record['volume_before_mL']:.3f} -> {record['volume_after_mL']:.3f} mL; wrote {args.output}")
    return 0
