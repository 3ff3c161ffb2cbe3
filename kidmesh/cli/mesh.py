"""`kidmesh mesh`: closed surface -> tagged tetrahedral mesh directory (svMultiPhysics layout)."""
from __future__ import annotations

import argparse
import json
import re
import sys
import time
from pathlib import Path

import numpy as np

from foundation.atomic import atomic_directory
from foundation.errors import InputError, KidMeshError
from foundation.provenance import provenance
from kidmesh.cli.args import point_mm


def register(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "mesh", help="detect the outlet and inlets, clip and cap, tetrahedralize, tag the faces",
        description="Reads a closed, simulation-ready surface (world mm), finds the ureteral outlet "
                    "and the calyx inlets on its centerline (or uses landmarks), cuts the ends normal "
                    "to the centerline, caps them, tetrahedralizes with fTetWild and tags every "
                    "boundary triangle. Writes MESHDIR (mesh-complete.mesh.vtu, "
                    "mesh-complete.exterior.vtp, mesh-surfaces/, walls_combined.vtp, faces.json, "
                    "capped_surface.vtp, mesh_report.json) atomically: on any failure no MESHDIR "
                    "is left behind. A closed, manifold surface wound inward (normals into the lumen, as "
                    "some tools write it) is re-wound first, and mesh_report.json says so; a surface it "
                    "cannot take is refused naming `kidmesh validate --repair`.")
    p.add_argument("-i", "--input", required=True, type=Path, metavar="SURF", help="surface file")
    p.add_argument("-o", "--output", required=True, type=Path, metavar="MESHDIR", help="mesh directory")
    p.add_argument("--outlet", type=point_mm, action="append", default=[], metavar="X,Y,Z",
                   help="landmark near the outlet end (world mm; repeat for several outlets)")
    p.add_argument("--inlet", type=point_mm, action="extend", nargs="+", default=[], metavar="X,Y,Z",
                   help="landmarks near the inlet ends (world mm); default: every calyx end")
    p.add_argument("--landmarks-from", type=Path, default=None, metavar="MESHDIR",
                   help="the outlet and inlet landmarks are the cap centroids of another mesh directory "
                        "(e.g. the pre-operative mesh for a virtual post-operative surface, so that both "
                        "have the same boundaries); not with --outlet/--inlet")
    p.add_argument("--single-inlet", action="store_true",
                   help="one inlet only (the paper's setting): the widest calyx, or a cut through "
                        "the pelvis opposite the ureteropelvic junction when there is no calyx")
    p.add_argument("--edge-mm", type=float, default=None, metavar="L",
                   help="target tetrahedron edge length in mm (default: half the narrowest tube radius; caps are refined to 0.5 x their radius)")
    p.add_argument("--extension-radii", type=float, default=0.0, metavar="R",
                   help="flow extensions of R cap radii at every cap (default 0: none)")
    p.add_argument("--clip-radii", type=float, default=1.0, metavar="C",
                   help="cut each end C radii in from the wall at the end of its centerline, extended "
                        "to the wall along its tangent (default 1)")
    p.add_argument("--cap-open-ends", action="store_true",
                   help="the surface has planar open ends (VMTK/SimVascular style): cap them as the "
                        "flow boundaries instead of refusing an open surface")
    p.add_argument("--max-landmark-distance-mm", type=float, default=5.0, metavar="MM",
                   help="a landmark farther than this from the surface is an error (default 5)")
    p.add_argument("--export", default="", metavar="FMT[,FMT]",
                   help="also write gmsh (2.2 ASCII, physical tags for gmshToFoam), medit, xdmf, or svmp "
                        "(an svMultiPhysics solver.xml and its inflow files beside the mesh: the case "
                        "`kidmesh solve` would run, steady or pulsatile)")
    p.add_argument("--threads", type=int, default=0, metavar="N",
                   help="fTetWild threads (0: all); 1 and 2 threads gave the same mesh "
                        "(benchmarks/results_determinism.md)")
    p.add_argument("--seed", type=int, default=0, metavar="S",
                   help="fTetWild's random seed (default 0): the same surface, options and seed give "
                        "byte-identical mesh files; another seed gives another valid mesh, e.g. to "
                        "measure the run-to-run spread")
    p.add_argument("--stop-energy", type=float, default=10.0, metavar="E",
                   help="fTetWild AMIPS energy at which optimisation stops (default 10; larger is faster)")
    svmp = p.add_argument_group("svMultiPhysics case (with --export svmp; the options and defaults of kidmesh solve)")
    svmp.add_argument("--viscosity", type=float, default=None, metavar="PA_S", help="dynamic viscosity (default 0.002)")
    svmp.add_argument("--density", type=float, default=None, metavar="KG_M3", help="density (default 1050)")
    inflow = svmp.add_mutually_exclusive_group()
    inflow.add_argument("--flow-rate", type=float, default=None, metavar="ML_MIN",
                        help="total steady inflow, split over the inlets by area (default 1)")
    inflow.add_argument("--inlet-velocity", type=float, default=None, metavar="M_S", help="uniform inlet speed instead")
    inflow.add_argument("--waveform", type=Path, default=None, metavar="FILE",
                        help="pulsatile inflow: one period, two columns, time (s) and total inflow (mL/min)")
    svmp.add_argument("--outlet-resistance", type=float, default=None, metavar="PA_S_PER_ML",
                      help="resistance on each outlet (default: zero-pressure outlets)")
    svmp.add_argument("--svmp-profile", choices=("poisson", "parabolic"), default=None,
                      help="inlet profile: ours per node (poisson, default) or svMultiPhysics' parabolic")
    svmp.add_argument("--cycles", type=int, default=None, metavar="N", help="pulsatile: periods to run (default 3)")
    if hasattr(p, "_negative_number_matcher"):
        # let "--outlet -10,20,5" start a coordinate triple like "--outlet=-10,20,5"
        p._negative_number_matcher = re.compile(r"^-\d+$|^-\d*\.\d+$|^-[\d.eE+-]*,[\d.eE+,-]*$")
    return p


_SVMP_OPTIONS = ("viscosity", "density", "flow_rate", "inlet_velocity", "waveform", "outlet_resistance",
                 "svmp_profile", "cycles")


def _svmp_case(args: argparse.Namespace, formats: list[str]):
    """The physics of `--export svmp` (None without it); the svmp options are refused without it."""
    from cfd.boundary_conditions import Inflow   # late: as in `run`
    from cfd.svmp_export import SvmpCase, read_waveform

    given = [f"--{name.replace('_', '-')}" for name in _SVMP_OPTIONS if getattr(args, name) is not None]
    if "svmp" not in formats:
        if given:
            raise InputError(f"{', '.join(given)} describe the svMultiPhysics case: they apply with --export svmp")
        return None
    case = {"viscosity_Pa_s": args.viscosity, "density_kg_m3": args.density, "cycles": args.cycles,
            "outlet_resistance_Pa_s_per_mL": args.outlet_resistance, "profile": args.svmp_profile}
    if args.waveform is not None:
        case["waveform"] = read_waveform(args.waveform)
    elif args.flow_rate is not None or args.inlet_velocity is not None:
        case["inflow"] = Inflow.from_user(args.flow_rate, args.inlet_velocity)
    return SvmpCase(**{k: v for k, v in case.items() if v is not None})   # the rest: kidmesh solve's defaults


def _landmarks_from(mesh_dir: Path) -> tuple[list[tuple[float, ...]], list[tuple[float, ...]], float]:
    """(outlet, inlet) cap centroids (world mm) of a mesh directory's faces.json, and its widest
    cap's radius (mm)."""
    from cfd.meshdir import read_faces

    faces = read_faces(mesh_dir)
    outlets = [tuple(f.centroid) for f in faces if f.role == "outlet"]
    inlets = [tuple(f.centroid) for f in faces if f.role == "inlet"]
    if not outlets or not inlets:
        raise InputError("--landmarks-from needs a mesh with an outlet and an inlet cap; this one has "
                         f"{len(outlets)} outlet(s) and {len(inlets)} inlet(s)", mesh_dir / "faces.json")
    return outlets, inlets, max(f.radius_mm for f in faces if f.role in ("outlet", "inlet"))


def run(args: argparse.Namespace) -> int:
    # late: `kidmesh --help` imports every command's module; VTK and fTetWild load only for the command that runs
    from cfd.exports import export_mesh, parse_formats
    from cfd.meshdir import write_mesh_dir
    from cfd.surface import read_surface, write_surface
    from cfd.volume_mesh import MeshOptions, PipelineOptions, mesh_from_surface

    start = time.perf_counter()
    formats = parse_formats(args.export) if args.export else []
    svmp_case = _svmp_case(args, formats)
    if args.edge_mm is not None and not 0.01 <= args.edge_mm <= 50:
        raise InputError(f"--edge-mm must be within 0.01-50 mm, got {args.edge_mm}")
    if not 0 <= args.extension_radii <= 50:
        raise InputError(f"--extension-radii must be within 0-50, got {args.extension_radii}")
    if not 0.25 <= args.clip_radii <= 5:
        raise InputError(f"--clip-radii must be within 0.25-5, got {args.clip_radii}")
    if not 0 <= args.seed < 2 ** 32:
        raise InputError(f"--seed must be within 0-{2 ** 32 - 1}, got {args.seed}")
    if args.landmarks_from is not None:
        if args.outlet or args.inlet:
            raise InputError("--landmarks-from gives the landmarks: do not also pass --outlet/--inlet")
        args.outlet, args.inlet, widest = _landmarks_from(args.landmarks_from)
        # a cap's centroid lies a cap radius inside the wall: a wide cap's is farther than 5 mm
        args.max_landmark_distance_mm = max(args.max_landmark_distance_mm, 1.5 * widest)
    if args.single_inlet and len(args.inlet) > 1:
        raise InputError("--single-inlet takes at most one --inlet landmark")
    if args.output.exists() and not args.output.is_dir():
        raise InputError("the output exists and is not a folder", args.output)
    vertices, faces = read_surface(args.input)
    options = PipelineOptions(outlets=[np.array(p) for p in args.outlet],
                              inlets=[np.array(p) for p in args.inlet], single_inlet=args.single_inlet,
                              edge_mm=args.edge_mm, extension_radii=args.extension_radii,
                              clip_radii=args.clip_radii, cap_open_ends=args.cap_open_ends,
                              max_landmark_distance_mm=args.max_landmark_distance_mm,
                              mesh=MeshOptions(stop_energy=args.stop_energy, num_threads=args.threads,
                                               seed=args.seed))
    try:
        result, capped = mesh_from_surface(vertices, faces, options, source=str(args.input))
    except KidMeshError as err:
        if err.path is not None:
            raise
        # detection, cutting and meshing speak of the geometry: say which surface it was
        named = KidMeshError.__new__(type(err))
        KidMeshError.__init__(named, err.problem, args.input)
        raise named from None
    parameters = {k: v for k, v in vars(args).items() if not k.startswith("_") and k != "command"
                  and not isinstance(v, Path)}
    inputs = {"surface": args.input}
    if args.landmarks_from is not None:
        inputs["landmarks_from"] = args.landmarks_from / "faces.json"
    result.mesh.provenance = provenance(inputs=inputs, parameters=parameters,
                                        wall_time_s=time.perf_counter() - start)
    with atomic_directory(args.output) as tmp:
        write_mesh_dir(result.mesh, tmp)
        write_surface(tmp / "capped_surface.vtp", capped.vertices, capped.faces,
                      cell_data={"ModelFaceID": capped.face_ids.astype(np.int32)})
        exported = export_mesh(result.mesh, tmp, formats, svmp_case)
        result.report["exports"] = [str(p.relative_to(tmp)) for p in exported]
        result.report["provenance"] = result.mesh.provenance
        (tmp / "mesh_report.json").write_text(json.dumps(result.report, indent=2, default=_json),
                                              encoding="utf-8")
    if result.report.get("orientation", {}).get("reoriented"):
        print(f"kidmesh mesh: note: {args.input} was wound inward (normals into the lumen); every face was "
              "re-wound before meshing (mesh_report.json: orientation)", file=sys.stderr)
    counts, quality = result.report["counts"], result.report["quality"]
    print(f"{args.output}: {counts['tetrahedra']} tetrahedra, {counts['points']} points, faces "
          + ", ".join(f"{f.name} ({f.role}, {f.area_mm2:.2f} mm2)" for f in result.mesh.faces)
          + f"; min dihedral {quality['dihedral_deg']['min']:.1f} deg; "
          f"{time.perf_counter() - start:.1f} s")
    return 0


def _json(value):
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    return str(value)
