"""Time and peak memory of validate, centerline + clip/cap, and tetrahedralize + tag + check.

The tagging checks are measured and reported, not enforced (tolerance 1.0), so that coarse
meshes still give timings; the cap-area error column says how far a coarse mesh is from the
2 % that `kidmesh mesh` enforces.
Cases: a synthetic phantom collecting system (`kidmesh phantom`, patient syn0001, pre), the
HuBMAP VH female left collecting system (lumen from its pieces, first 25 mm of ureter), and the
VMTK aorta with its three open ends. Also fTetWild's default optimisation (80 passes) against
ours (20 passes) on the phantom, and (--compare-uniform) our sizing field (coarse outside the
lumen) against a uniform one, as ratios. Needs ../shared/data for the real cases.

    .venv/bin/python benchmarks/bench_meshing.py [--edge-mm 0.6] [--skip-default] [--compare-uniform] [--cases ...]
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pyvista as pv
import trimesh

ROOT = Path(__file__).resolve().parent.parent
SHARED = ROOT.parent / "shared" / "data"
sys.path.insert(0, str(ROOT))

import cfd.volume_mesh as vm  # noqa: E402
from cfd.capping import clip_and_cap, close_open_ends, rename_caps  # noqa: E402
from cfd.end_detection import assign_boundaries, extract_centerline  # noqa: E402
from cfd.lumen import lumen_from_meshes  # noqa: E402
from cfd.surface import read_surface, validation_report  # noqa: E402
from cfd.volume_mesh import CAP_EDGE_RADII, MeshOptions, coarsen_surface, volume_mesh  # noqa: E402
from timing import cpu_seconds, peak_rss_mb  # noqa: E402


def timed(fn, *args, **kwargs):
    t0, c0 = time.perf_counter(), cpu_seconds()
    out = fn(*args, **kwargs)
    return out, time.perf_counter() - t0, cpu_seconds() - c0


def phantom_surface(work: Path):
    subprocess.run([str(ROOT / ".venv" / "bin" / "kidmesh"), "phantom", "--out", str(work / "ph"),
                    "--patients", "1", "--seed", "3"], check=True, capture_output=True)
    return read_surface(work / "ph" / "syn0001" / "pre" / "surface_true.vtp"), {}


def hubmap_surface(work: Path):
    scene = trimesh.load(SHARED / "hubmap-ccf" / "VH_F_Ureter_L.glb")
    pieces = [(np.asarray(g.vertices) * 1000.0, np.asarray(g.faces))
              for name, g in scene.geometry.items() if "papilla" not in name]
    allpts = np.vstack([p[0] for p in pieces])
    low = min(np.asarray(g.vertices)[:, 1].min() * 1000.0 for name, g in scene.geometry.items()
              if "pelvis" in name)
    crop = np.array([allpts[:, 0].min() - 5, low - 50.0, allpts[:, 2].min() - 5])
    v, f = lumen_from_meshes(pieces, spacing_mm=0.4, closing_mm=1.2, crop_min=crop)
    # the superior calyx chain is as long as this ureter stretch: the rule reports it as
    # ambiguous (see tests), so the ureter end is given as a landmark, as a user would
    return (v, f), {"outlets": [v[np.argmin(v[:, 1])]], "single_inlet": True}


def aorta_surface(work: Path):
    v, f = read_surface(SHARED / "vmtk" / "aorta-surface-open-ends.stl")
    c = pv.read(SHARED / "vmtk" / "aorta-centerline.vtp")
    ends = np.array([c.points[c.get_cell(i).point_ids[j]] for i in range(c.n_cells) for j in (0, -1)])
    ends = np.unique(np.round(ends, 3), axis=0)
    proximal = ends[np.argmax(ends[:, 1])]
    distal = ends[np.argsort(ends[:, 1])[:2]]
    return (v, f[:, ::-1]), {"cap_open_ends": True, "inlets": [proximal], "outlets": list(distal),
                             "max_landmark_distance_mm": 10.0}


def run_case(name, surface, extra, edge_mm, num_opt_iter=20, uniform=False):
    v, f = surface
    row = {"case": name, "surface_triangles": int(len(f))}
    if extra.get("cap_open_ends"):
        (pre, _), t_cap, c_cap = timed(close_open_ends, v, f)
        report, t_val, c_val = timed(validation_report, pre.vertices, pre.faces)
        cl = extract_centerline(pre.vertices, pre.faces)
        names = {}
        for cap in pre.caps:
            is_inlet = min(np.linalg.norm(p - cap.centroid) for p in extra["inlets"]) < 10
            names[cap.id] = ("inlet_1" if is_inlet else f"outlet_{len(names) + 1}", "inlet" if is_inlet else "outlet")
        capped = rename_caps(pre, names)
        t_cap += 0.0
    else:
        report, t_val, c_val = timed(validation_report, v, f)

        def cap_stage():  # as `mesh_from_surface` does it: centerline, roles, decimation, cuts
            cl = extract_centerline(v, f)
            specs = assign_boundaries(cl, extra.get("outlets"), None, extra.get("single_inlet", False))
            narrow = min(e.radius_mm for e in cl.tube_ends)
            vc, fc, _ = coarsen_surface(v, f, min(edge_mm, 2 * CAP_EDGE_RADII * narrow))
            return clip_and_cap(vc, fc, specs, 1.0, 0.0, cl.pelvis_centre, cl.pelvis_radius_mm)[0]
        capped, t_cap, c_cap = timed(cap_stage)
    row.update(simulation_ready=report["simulation_ready"], validate_s=round(t_val, 2),
               validate_cpu_s=round(c_val, 2), cap_s=round(t_cap, 2), cap_cpu_s=round(c_cap, 2),
               caps=len(capped.caps), peak_rss_after_cap_mb=round(peak_rss_mb(), 1))
    factor = vm.OUTSIDE_EDGE_FACTOR
    if uniform:  # the alternative: fTetWild's usual single target edge over its whole box
        vm.OUTSIDE_EDGE_FACTOR = 1.0
    try:
        result, t_mesh, c_mesh = timed(volume_mesh, capped, MeshOptions(edge_mm=edge_mm, num_opt_iter=num_opt_iter,
                                                                        tolerance=1.0))
    finally:
        vm.OUTSIDE_EDGE_FACTOR = factor
    r = result.report
    row.update(edge_mm=edge_mm, num_opt_iter=num_opt_iter, mesh_s=round(t_mesh, 2),
               mesh_cpu_s=round(c_mesh, 2), tetwild_s=r["tetrahedralization"]["tetwild_seconds"],
               tetrahedra=r["counts"]["tetrahedra"], points=r["counts"]["points"],
               min_dihedral_deg=round(r["quality"]["dihedral_deg"]["min"], 2),
               p01_dihedral_deg=round(r["quality"]["dihedral_deg"]["p01"], 2),
               volume_rel_error=round(r["checks"]["volume_relative_error"], 4),
               max_cap_area_rel_error=round(max(c["relative_error"] for c in r["checks"]["caps"].values()), 4),
               peak_rss_mb=round(peak_rss_mb(), 1))
    return row


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--edge-mm", type=float, default=1.0)
    ap.add_argument("--cases", nargs="*", default=["phantom", "hubmap", "aorta"])
    ap.add_argument("--skip-default", action="store_true", help="skip the 80-pass fTetWild comparison")
    ap.add_argument("--compare-uniform", action="store_true",
                    help="also mesh each case with a uniform sizing field (no coarse outside), as a ratio")
    args = ap.parse_args()
    loaders = {"phantom": phantom_surface, "hubmap": hubmap_surface, "aorta": aorta_surface}
    edges = {"phantom": args.edge_mm, "hubmap": args.edge_mm, "aorta": 1.5 * args.edge_mm}
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.cases:
            if name != "phantom" and not SHARED.is_dir():
                print(f"skip {name}: {SHARED} absent", file=sys.stderr)
                continue
            surface, extra = loaders[name](Path(tmp))
            rows.append(run_case(name, surface, extra, edges[name]))
            print(json.dumps(rows[-1]), flush=True)
            if args.compare_uniform:
                rows.append(run_case(name + " (uniform sizing)", surface, extra, edges[name], uniform=True))
                print(json.dumps(rows[-1]), flush=True)
            if name == "phantom" and not args.skip_default:
                rows.append(run_case(name + " (fTetWild default 80 passes)", surface, extra, edges[name], 80))
                print(json.dumps(rows[-1]), flush=True)
    print(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
