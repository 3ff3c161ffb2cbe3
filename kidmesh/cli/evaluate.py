"""`kidmesh evaluate`: the paper's reconstruction metrics for one predicted surface (mm)."""
from __future__ import annotations

import argparse
import csv
import io
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from foundation.atomic import atomic_file, write_text_atomic
from foundation.errors import InputError
from foundation.provenance import provenance

# Scalar columns of the CSV, in this order (the JSON holds these and the full validity record).
CSV_COLUMNS = ("pred", "truth", "mask", "assd_mesh", "hd_mesh", "hd95_mesh", "mean_pred_to_ref",
               "mean_ref_to_pred", "p2sd", "fraction_vertices_beyond_3.2mm",
               "fraction_vertices_beyond_6.4mm", "assd_outer", "hd_outer", "hd95_outer", "dice", "jaccard",
               "watertight", "n_self_intersecting_pairs", "euler_characteristic", "simulation_ready",
               "n_samples", "seed", "seconds")


def register(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "evaluate", help="surface distances, Dice/Jaccard and validity counts against the truth",
        description="Compares a predicted surface with the reference surface (ASSD, HD, HD95 from "
                    "dense area-weighted samples with exact point-to-triangle distances; P2SD; share "
                    "of predicted vertices beyond 3.2 and 6.4 mm) and, with --mask, with the "
                    "reference mask (ASSD/HD/HD95 'outer' against its voxel boundary points; Dice and "
                    "Jaccard of the rasterised prediction on the mask's grid); adds the surface "
                    "validity counts. All distances in mm. Surfaces: .vtp/.vtk/.stl/.ply/.obj in "
                    "world mm; masks: NIfTI/NRRD/MHA 0/1.")
    p.add_argument("--pred", required=True, type=Path, metavar="SURF", help="predicted surface")
    p.add_argument("--truth", required=True, type=Path, metavar="SURF", help="reference surface")
    p.add_argument("--mask", type=Path, default=None, metavar="MASK", help="reference mask (0/1)")
    p.add_argument("--label", type=int, default=None, metavar="L",
                   help="for a multi-label segmentation given as --mask: the label to compare with")
    p.add_argument("--json", type=Path, default=None, metavar="OUT.json", help="write all metrics here")
    p.add_argument("--csv", type=Path, default=None, metavar="OUT.csv", help="write one CSV row here")
    p.add_argument("--samples", type=int, default=None, metavar="N",
                   help="points sampled on each surface (default 50000)")
    p.add_argument("--seed", type=int, default=0, metavar="S", help="sampling seed (default 0)")
    return p


def run(args: argparse.Namespace) -> int:
    # late: `kidmesh --help` imports every command's module; torch and VTK load only for the command that runs
    from kidmesh import metrics
    from kidmesh.surface_io import read_surface
    from kidmesh.volume_io import read_mask

    start = time.perf_counter()
    n_samples = metrics.DEFAULT_SAMPLES if args.samples is None else args.samples
    if n_samples < 100:
        raise InputError(f"--samples must be at least 100, got {n_samples}")
    if args.seed < 0:
        raise InputError(f"--seed must be >= 0, got {args.seed}")
    pred = read_surface(args.pred)
    truth = read_surface(args.truth)
    mask = affine = None
    if args.mask is not None:
        m = read_mask(args.mask, label=args.label)
        mask, affine = m.data, m.affine
    elif args.label is not None:
        raise InputError("--label needs --mask")
    _check_units(pred.vertices, args.pred)
    _check_units(truth.vertices, args.truth)
    _check_overlap(pred.vertices, truth.vertices, args.pred, args.truth)
    if mask is not None:
        _check_mask_covers(mask, affine, truth.vertices, args.mask, args.truth)

    result = metrics.surface_report(pred, truth, mask, affine, n_samples=n_samples, seed=args.seed)
    result["seconds"] = time.perf_counter() - start
    inputs = {"pred": args.pred, "truth": args.truth}
    if args.mask is not None:
        inputs["mask"] = args.mask
    record = {"pred": str(args.pred), "truth": str(args.truth),
              "mask": None if args.mask is None else str(args.mask), **result,
              "provenance": provenance(inputs=inputs, parameters={"n_samples": n_samples, "label": args.label},
                                       seed=args.seed, wall_time_s=result["seconds"])}
    text = json.dumps(record, indent=2) + "\n"
    if args.json is not None:
        write_text_atomic(args.json, text)
    if args.csv is not None:
        buffer = io.StringIO()
        writer = csv.writer(buffer, lineterminator="\n")
        writer.writerow(CSV_COLUMNS)
        writer.writerow([_cell(record.get(c)) for c in CSV_COLUMNS])
        with atomic_file(args.csv) as tmp:
            tmp.write_text(buffer.getvalue(), encoding="utf-8")
    if args.json is None and args.csv is None:
        sys.stdout.write(text)
    else:
        print(_summary(record))
    return 0


def _check_units(vertices, path: Path) -> None:
    """Refuse a surface whose size is implausible for a kidney in mm (largest extent < 1 mm: in
    metres; > 1000 mm: micrometres): even when both surfaces share the wrong unit, every distance
    would be reported in mm while being metres."""
    # late: `kidmesh --help` imports every command's module; torch and VTK load only for the command that runs
    from foundation.surface_read import size_problem

    problem = size_problem(vertices)
    if problem:
        raise InputError(problem, path)


def _check_overlap(pv, tv, pred_path: Path, truth_path: Path) -> None:
    """Refuse surfaces whose boxes are far apart or whose sizes differ by more than 20 times: almost
    always a unit (m vs mm) or LPS/RAS mix-up."""
    lo = np.maximum(pv.min(0), tv.min(0))
    hi = np.minimum(pv.max(0), tv.max(0))
    size = max(float(np.ptp(tv, axis=0).max()), float(np.ptp(pv, axis=0).max()))
    gap = float(np.linalg.norm(np.maximum(lo - hi, 0.0)))
    if gap > size:
        raise InputError(f"the predicted and reference surfaces do not overlap (their bounding boxes are "
                         f"{gap:.1f} mm apart, larger than either surface): check that both are in world "
                         f"RAS millimetres (not metres, not LPS); reference: {truth_path}", pred_path)
    # A factor near 1000 between the sizes is metres against millimetres; 20 leaves room for real
    # (even very wrong) predictions of one organ.
    ratio = float(np.ptp(pv, axis=0).max()) / max(float(np.ptp(tv, axis=0).max()), 1e-300)
    if not 1 / 20 < ratio < 20:
        raise InputError(f"the predicted surface is {ratio:.3g} times the size of the reference ({truth_path}): "
                         "check that both are in millimetres (a factor of 1000 is metres against mm)", pred_path)


def _check_mask_covers(mask, affine, truth_vertices, mask_path: Path, truth_path: Path) -> None:
    """Refuse a mask whose foreground lies away from the reference surface (another scan's grid)."""
    ijk = np.argwhere(mask > 0)
    corners = np.stack([ijk.min(0) - 0.5, ijk.max(0) + 0.5])
    box = np.array(np.meshgrid(*corners.T, indexing="ij")).reshape(3, -1).T @ affine[:3, :3].T + affine[:3, 3]
    lo = np.maximum(box.min(0), truth_vertices.min(0))
    hi = np.minimum(box.max(0), truth_vertices.max(0))
    gap = float(np.linalg.norm(np.maximum(lo - hi, 0.0)))
    if gap > 0.0:
        raise InputError(f"the mask's foreground lies {gap:.1f} mm outside the reference surface's bounding box "
                         f"({truth_path}): the mask is on another grid or from another scan", mask_path)


def _cell(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return f"{value:.6g}"
    return str(value)


def _summary(r: dict[str, Any]) -> str:
    parts = [f"ASSD {r['assd_mesh']:.3f} mm", f"HD {r['hd_mesh']:.2f} mm", f"HD95 {r['hd95_mesh']:.2f} mm",
             f"P2SD {r['p2sd']:.3f} mm"]
    if r.get("dice") is not None:
        parts.append(f"Dice {r['dice']:.3f}")
    parts.append("simulation-ready" if r["simulation_ready"] else "not simulation-ready")
    return f"kidmesh evaluate: {r['pred']}: " + ", ".join(parts) + f" ({r['seconds']:.1f} s)"
