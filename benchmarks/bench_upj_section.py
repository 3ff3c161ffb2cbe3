"""The UPJ's lumen in each method's surface against the exact one: the narrowing that sets the
pressure drop (Poiseuille resistance goes with r^-4).

    .venv/bin/python benchmarks/bench_upj_section.py --cohort COHORT [--split val] \
        --weights NAME=PATH [NAME=PATH ...] [--out upj.csv]

For every row of COHORT/patients.tsv (a `kidmesh phantom` cohort: it needs each stage's
params.json and surface_true.vtp; with --split only that split's rows) each weights file's
network surface is reconstructed (`reconstruct_kidmesh`, automatic location; PATH '-' = the
shipped weights). The UPJ radius of a surface is the smallest equivalent radius sqrt(A / pi) of
its sections by planes normal to the pelvis-centre -> UPJ-centre direction, at 13 offsets within
+-3 mm of the phantom's UPJ centre, counting only the section loops that pass within 4 mm of the
axis. Per stage (pre, post) and method the summary gives the median and mean of log(r / r_exact),
the mean |log ratio| and how many surfaces are more than 30 % narrower; a surface with no such
section (the UPJ lost) is counted apart. Writes the per-case radii (CSV) and prints the summary.
"""
from __future__ import annotations

import argparse
import csv
import json
import math
import warnings
from pathlib import Path

import numpy as np

OFFSETS_MM = np.linspace(-3.0, 3.0, 13)
AXIS_REACH_MM = 4.0


def _section_radius(mesh, origin: np.ndarray, normal: np.ndarray) -> float:
    """Smallest equivalent radius (mm) of the section loops of `mesh` by the plane through
    `origin` normal to `normal` that pass within AXIS_REACH_MM of `origin`; nan if none."""
    cut = mesh.slice(normal=normal, origin=origin)
    if cut.n_points == 0:
        return math.nan
    loops = cut.connectivity()
    e1 = np.cross(normal, [1.0, 0.0, 0.0] if abs(normal[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(normal, e1)
    best = math.nan
    for region in np.unique(loops["RegionId"]):
        pts = np.asarray(loops.extract_points(loops["RegionId"] == region).points) - origin
        xy = np.c_[pts @ e1, pts @ e2]
        if np.linalg.norm(xy, axis=1).min() > AXIS_REACH_MM:
            continue
        xy = xy[np.argsort(np.arctan2(*(xy - xy.mean(axis=0)).T[::-1]))]      # around the loop
        area = 0.5 * abs(float(np.sum(xy[:, 0] * np.roll(xy[:, 1], -1) - np.roll(xy[:, 0], -1) * xy[:, 1])))
        best = float(np.nanmin([best, math.sqrt(area / math.pi)]))
    return best


def upj_radius_mm(mesh, params: dict) -> float:
    centre = np.asarray(params["upj_center_world_mm"], dtype=float)
    axis = centre - np.asarray(params["pelvis_center_world_mm"], dtype=float)
    axis /= np.linalg.norm(axis)
    return float(np.nanmin([_section_radius(mesh, centre + t * axis, axis) for t in OFFSETS_MM] + [math.inf]))


def main() -> None:
    import pyvista as pv

    from kidmesh.infer import reconstruct_kidmesh
    from kidmesh.volume_io import read_volume

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cohort", type=Path, required=True)
    ap.add_argument("--split", default=None)
    ap.add_argument("--weights", nargs="+", required=True, metavar="NAME=PATH")
    ap.add_argument("--out", type=Path, default=Path("/tmp/bench_upj_section.csv"))
    args = ap.parse_args()
    weights = dict(w.split("=", 1) for w in args.weights)
    rows = list(csv.DictReader((args.cohort / "patients.tsv").open(), delimiter="\t"))
    if args.split:
        rows = [r for r in rows if r.get("split") == args.split]
    warnings.filterwarnings("ignore", module="pyvista")
    table = []
    for r in rows:
        case = args.cohort / r["patient"] / r["stage"]
        params = json.loads((case / "params.json").read_text())
        radii = {"exact": upj_radius_mm(pv.read(case / "surface_true.vtp"), params)}
        volume = read_volume(case / "image.nii.gz")
        for name, path in weights.items():
            v, f, _ = reconstruct_kidmesh(volume, None if path == "-" else path, device="cpu", log=lambda m: None)
            radii[name] = upj_radius_mm(pv.PolyData(v, np.c_[np.full(len(f), 3), f].ravel()), params)
        table.append({"patient": r["patient"], "stage": r["stage"], **radii})
        print(r["patient"], r["stage"], " ".join(f"{k} {x:.2f}" for k, x in radii.items()), flush=True)
    with args.out.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(table[0]))
        w.writeheader()
        w.writerows(table)
    print(f"\n| stage | method | n | median log(r/r_exact) | mean | mean abs | > 30 % narrower | UPJ lost |")
    print("|---|---|---|---|---|---|---|---|")
    for stage in ("pre", "post"):
        for name in weights:
            logs = [math.log(t[name] / t["exact"]) for t in table if t["stage"] == stage
                    and math.isfinite(t[name]) and math.isfinite(t["exact"])]
            lost = sum(1 for t in table if t["stage"] == stage and not math.isfinite(t[name]))
            if logs:
                print(f"| {stage} | {name} | {len(logs)} | {np.median(logs):+.3f} | {np.mean(logs):+.3f} | "
                      f"{np.mean(np.abs(logs)):.3f} | {sum(x < math.log(0.7) for x in logs)} | {lost} |")
    print(f"\nper-case radii: {args.out}")


if __name__ == "__main__":
    main()
