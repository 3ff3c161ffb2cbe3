"""The deformation stages of a weights file against the exact surfaces: does the refined mesh beat
the start mesh it was given?

    .venv/bin/python benchmarks/bench_deformation.py --cohort data/phantom_cohort_1mm \
        --weights RUN/best.pt [--split val] [--skip N] [--limit N] [--samples 50000] [--out CSV]
    .venv/bin/python benchmarks/bench_deformation.py --tables CSV [CSV ...]   # the summary of split runs

For every row of the split (a `kidmesh phantom` cohort: surface_true.vtp and params.json per
case) the network of the weights reconstructs the surface twice (`reconstruct_kidmesh`, automatic
location, CPU): as it is ("refined") and with every displacement head zeroed ("start": the start
mesh of the same U-Net, which zero heads leave as it is). Each is scored against the exact
surface: ASSD and HD95 (`kidmesh.metrics.surface_distances`, area-weighted samples and exact
point-to-triangle distances), Dice of the two insides rasterised on a DICE_GRID_MM grid over
both, simulation-ready and genus 0 (`check_surface` of the output: closed, manifold, free of
self-intersections and sharp folds; and whether inference's local fix had to remove crossings or
folds of the network's mesh), and the UPJ radius of `bench_upj_section` over the exact one. The
summary checks the issue's gates: mean ASSD at least 15 % below the start's, no volume losing
more than 0.01 Dice, every output simulation-ready and genus 0, pre-operative UPJ radius median
at least 0.9 of the exact; a
second table gives the mean and median ASSD and the UPJ ratio with patient-bootstrap 95 % intervals.
"""
from __future__ import annotations

import argparse
import csv
import json
import math
import re
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

DICE_GRID_MM = 0.5
DICE_MARGIN_MM = 2.0


def zero_head_weights(weights: Path, folder: Path) -> Path:
    """A copy of the weights with every displacement head zeroed (the network's start mesh)."""
    from kidmesh.checkpoint import load_checkpoint, write_weights

    data = load_checkpoint(weights)
    state = {k: (v.new_zeros(v.shape) if re.fullmatch(r"stages\.\d+\.head\.(weight|bias)", k) else v)
             for k, v in data["model"].items()}
    path = folder / "start.pt"
    write_weights(path, {**data, "model": state})
    return path


def grid_dice(a: tuple[np.ndarray, np.ndarray], b: tuple[np.ndarray, np.ndarray]) -> float:
    """Dice of the insides of two closed surfaces (world mm) on a DICE_GRID_MM grid over both."""
    from kidmesh.metrics import dice, rasterize

    lo = np.minimum(a[0].min(axis=0), b[0].min(axis=0)) - DICE_MARGIN_MM
    hi = np.maximum(a[0].max(axis=0), b[0].max(axis=0)) + DICE_MARGIN_MM
    shape = tuple(int(n) for n in np.ceil((hi - lo) / DICE_GRID_MM) + 1)
    affine = np.diag([DICE_GRID_MM] * 3 + [1.0])
    affine[:3, 3] = lo
    return dice(rasterize(a[0], a[1], shape, affine), rasterize(b[0], b[1], shape, affine))


def score(v: np.ndarray, f: np.ndarray, info: dict, exact, params: dict, samples: int) -> dict:
    """The per-volume figures of one output surface (world mm)."""
    import pyvista as pv
    from bench_upj_section import upj_radius_mm

    from kidmesh.metrics import surface_distances

    surface = info["surface"]
    d = surface_distances((v, f), exact, samples)
    fix = info.get("local_fix", {})
    # what `kidmesh mesh` needs: closed, manifold, no crossing, no sharp fold, and genus 0
    valid = bool(surface["simulation_ready"] and surface["genus"] == 0)
    return {"assd_mm": d["assd"], "hd95_mm": d["hd95"],
            "dice": grid_dice((v, f), exact) if surface["watertight"] else math.nan,
            "valid": valid, "network_self_intersections": int(fix.get("pairs_before", 0)),
            "network_sharp_folds": int(fix.get("folds_before", 0)),
            "upj_mm": upj_radius_mm(pv.PolyData(v, np.c_[np.full(len(f), 3), f].ravel()), params),
            "vertices": len(v)}


def _interval(rows: list[dict], value, statistic) -> str:
    """statistic of value(row) with its patient-bootstrap 95 % interval, as 'x [lo, hi]'."""
    from kidmesh.cohort_statistics import patient_bootstrap_interval

    by_patient: dict[str, list[float]] = {}
    for t in rows:
        by_patient.setdefault(t["patient"], []).append(value(t))
    lo, hi = patient_bootstrap_interval(by_patient, statistic)
    return f"{statistic(np.concatenate(list(by_patient.values()))):.3f} [{lo:.3f}, {hi:.3f}]"


def intervals(table: list[dict]) -> list[str]:
    """Means and medians of ASSD and the pre-operative UPJ ratio, with patient-bootstrap 95 %
    intervals, as markdown lines."""
    pre = [t for t in table if t["stage"] == "pre" and math.isfinite(t["exact_upj_mm"])]
    lines = ["| figure [patient-bootstrap 95 % interval] | start | refined |", "|---|---|---|"]
    for label, rows, key in (("ASSD mean (mm)", table, "assd_mm"), ("ASSD median (mm)", table, "assd_mm"),
                             ("pre-operative UPJ radius / exact, median", pre, "upj_mm")):
        stat = np.mean if "mean" in label else np.median
        denominator = (lambda t: t["exact_upj_mm"]) if key == "upj_mm" else (lambda t: 1.0)
        cells = [_interval(rows, lambda t, m=m: t[f"{m}_{key}"] / denominator(t), stat) if rows else "-"
                 for m in ("start", "refined")]
        lines.append(f"| {label} | {cells[0]} | {cells[1]} |")
    return lines


def summary(table: list[dict]) -> list[str]:
    """The gates as markdown lines."""
    start = np.array([t["start_assd_mm"] for t in table])
    refined = np.array([t["refined_assd_mm"] for t in table])
    dice_change = np.array([t["refined_dice"] - t["start_dice"] for t in table])
    pre = [t for t in table if t["stage"] == "pre" and math.isfinite(t["exact_upj_mm"])]
    ratio = {m: float(np.median([t[f"{m}_upj_mm"] / t["exact_upj_mm"] for t in pre])) if pre else math.nan
             for m in ("start", "refined")}
    change = 100.0 * (refined.mean() / start.mean() - 1.0)
    n_valid = sum(t["refined_valid"] for t in table)
    n_clean = sum(t["refined_valid"] and not t["refined_network_self_intersections"]
                  and not t.get("refined_network_sharp_folds") for t in table)
    return [
        "| figure | start | refined | gate |",
        "|---|---|---|---|",
        f"| mean ASSD (mm) | {start.mean():.4f} | {refined.mean():.4f} ({change:+.1f} %) | -15 % or better: "
        f"{'met' if change <= -15 else 'not met'} |",
        f"| mean HD95 (mm) | {np.mean([t['start_hd95_mm'] for t in table]):.3f} | "
        f"{np.mean([t['refined_hd95_mm'] for t in table]):.3f} | |",
        f"| mean Dice ({DICE_GRID_MM} mm grid) | {np.nanmean([t['start_dice'] for t in table]):.4f} | "
        f"{np.nanmean([t['refined_dice'] for t in table]):.4f} | |",
        f"| worst Dice change | | {np.nanmin(dice_change):+.4f} | no volume below -0.01: "
        f"{'met' if np.nanmin(dice_change) >= -0.01 else 'not met'} |",
        f"| simulation-ready (closed, genus 0, no self-intersection or sharp fold; output) | "
        f"{sum(t['start_valid'] for t in table)}/{len(table)} | "
        f"{n_valid}/{len(table)} | all: {'met' if n_valid == len(table) else 'not met'} |",
        f"| ... with no local fix needed | | {n_clean}/{len(table)} | |",
        f"| pre-operative UPJ radius / exact, median ({len(pre)} volumes) | {ratio['start']:.3f} | "
        f"{ratio['refined']:.3f} | 0.9 or more: {'met' if ratio['refined'] >= 0.9 else 'not met'} |",
        f"| vertices (mean) | {np.mean([t['start_vertices'] for t in table]):.0f} | "
        f"{np.mean([t['refined_vertices'] for t in table]):.0f} | |",
    ]


def read_table(paths: list[Path]) -> list[dict]:
    """The per-volume rows of earlier runs' CSV files (`--out`), with their numbers and flags."""
    def value(text: str):
        if text in ("True", "False"):
            return text == "True"
        try:
            return float(text)
        except ValueError:
            return text
    return [{k: value(x) for k, x in row.items()} for path in paths for row in csv.DictReader(path.open())]


def main() -> None:
    if len(sys.argv) > 2 and sys.argv[1] == "--tables":
        table = read_table([Path(p) for p in sys.argv[2:]])
        print(f"{len(table)} volumes from {', '.join(sys.argv[2:])}\n")
        print("\n".join(summary(table)) + "\n\n" + "\n".join(intervals(table)))
        return
    import pyvista as pv
    import torch

    from bench_upj_section import upj_radius_mm
    from kidmesh.infer import reconstruct_kidmesh
    from kidmesh.surface_io import read_surface
    from kidmesh.volume_io import read_volume

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cohort", type=Path, required=True)
    ap.add_argument("--weights", type=Path, required=True)
    ap.add_argument("--split", default="val", help="the split scored (default val; never tune on test)")
    ap.add_argument("--skip", type=int, default=0, help="leave out the first N rows of the split (to split a run)")
    ap.add_argument("--limit", type=int, default=None, help="only the first N rows of the split (after --skip)")
    ap.add_argument("--samples", type=int, default=50_000, help="surface samples per direction (ASSD, HD95)")
    ap.add_argument("--out", type=Path, default=Path("/tmp/bench_deformation.csv"))
    args = ap.parse_args()
    torch.set_num_threads(1)
    warnings.filterwarnings("ignore", module="pyvista")
    rows = [r for r in csv.DictReader((args.cohort / "patients.tsv").open(), delimiter="\t")
            if r.get("split") == args.split][args.skip:][: args.limit]
    table = []
    with tempfile.TemporaryDirectory() as tmp:
        methods = {"start": zero_head_weights(args.weights, Path(tmp)), "refined": args.weights}
        for r in rows:
            case = args.cohort / r["patient"] / r["stage"]
            params = json.loads((case / "params.json").read_text())
            truth = read_surface(case / "surface_true.vtp")
            exact = (truth.vertices, truth.faces)
            volume = read_volume(case / "image.nii.gz")
            exact_mesh = pv.PolyData(exact[0], np.c_[np.full(len(exact[1]), 3), exact[1]].ravel())
            row = {"patient": r["patient"], "stage": r["stage"], "exact_upj_mm": upj_radius_mm(exact_mesh, params)}
            for name, path in methods.items():
                t0 = time.perf_counter()
                v, f, info = reconstruct_kidmesh(volume, path, device="cpu", log=lambda m: None)
                figures = score(v, f, info, exact, params, args.samples)
                row.update({f"{name}_{k}": x for k, x in figures.items()})
                row[f"{name}_seconds"] = time.perf_counter() - t0
            table.append(row)
            print(r["patient"], r["stage"], " ".join(f"{m}: ASSD {row[f'{m}_assd_mm']:.3f} Dice {row[f'{m}_dice']:.4f} "
                                                     f"UPJ {row[f'{m}_upj_mm']:.2f}" for m in methods),
                  f"exact UPJ {row['exact_upj_mm']:.2f}", flush=True)
    with args.out.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(table[0]))
        w.writeheader()
        w.writerows(table)
    print(f"\n{len(table)} volumes of the {args.split} split, weights {args.weights}\n")
    print("\n".join(summary(table)))
    print()
    print("\n".join(intervals(table)))
    print(f"\nper-volume rows: {args.out}")


if __name__ == "__main__":
    sys.exit(main())
