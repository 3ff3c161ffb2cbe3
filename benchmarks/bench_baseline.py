"""Classical baseline on a synthetic test split: the paper's metrics, mean +- sd, and time per case.

    .venv/bin/python benchmarks/bench_baseline.py --cohort /tmp/bench_baseline/cohort \
        [--patients 16 --seed 2026] [--out /tmp/bench_baseline/results]

If --cohort holds no patients.tsv, the cohort is generated first with
`kidmesh phantom --out COHORT --patients N --seed S --split 0,0,N` (all patients in the test split).
For every test-split row (pre and post) it runs
  * classical, paper chain: `classical_reconstruct_with_info(image, opening_mm=1.0)` (automatic
    kidney location, 1 mm, 128^3, opening and closing with a 1 mm ball);
  * classical, default: the same without the opening (`kidmesh reconstruct --method classical`;
    the opening erases tubes narrower than about three voxels, such as the UPJ and ureter);
  * mask+post: `voxel_mask_to_surface(truth mask)`, the same post-processing applied to the true
    mask: what the chain itself costs, without any segmentation error (a reference row);
  * with --weights NAME=PATH: 'kidmesh NAME', the network's mesh (`reconstruct_kidmesh`), and
    'voxel NAME', the network's own segmentation through the same post-processing
    (`reconstruct_voxel`, the paper's voxel baseline); a case a method fails on counts as not
    watertight and is left out of the means;
and evaluates each with `kidmesh.metrics.surface_report` against surface_true.vtp and mask.nii.gz.
Writes per-case rows (CSV) and the summary (Markdown) under --out and prints the summary.
"""
from __future__ import annotations

import argparse
import csv
import json
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

METRICS = ("assd_mesh", "hd_mesh", "hd95_mesh", "assd_outer", "hd_outer", "p2sd", "dice", "jaccard",
           "fraction_vertices_beyond_3.2mm", "fraction_vertices_beyond_6.4mm")


def _rows(cohort: Path) -> list[dict[str, str]]:
    with (cohort / "patients.tsv").open() as fh:
        rows = list(csv.DictReader(fh, delimiter="\t"))
    return [r for r in rows if r.get("split", "test") == "test"]


def _evaluate(v, f, truth, mask, n_samples):
    from kidmesh import metrics

    t0 = time.perf_counter()
    rep = metrics.surface_report((v, f), truth, mask.data, mask.affine, n_samples=n_samples)
    rep["eval_seconds"] = time.perf_counter() - t0
    return rep


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cohort", type=Path, required=True)
    ap.add_argument("--patients", type=int, default=16)
    ap.add_argument("--seed", type=int, default=2026)
    ap.add_argument("--samples", type=int, default=50_000)
    ap.add_argument("--out", type=Path, default=Path("/tmp/bench_baseline/results"))
    ap.add_argument("--timing-only", action="store_true", help="only the check / distance timings")
    ap.add_argument("--weights", nargs="*", default=[], metavar="NAME=PATH",
                    help="also evaluate these KidMesh weights: the network's mesh ('kidmesh NAME') and its "
                         "own segmentation through the paper's post-processing ('voxel NAME')")
    ap.add_argument("--skip-classical", action="store_true", help="only the network rows (with --weights)")
    args = ap.parse_args(argv)
    timing = _timings()
    print(timing, flush=True)
    if args.timing_only:
        return 0

    if not (args.cohort / "patients.tsv").is_file():
        cmd = [sys.executable, "-m", "kidmesh", "phantom", "--out", str(args.cohort), "--patients",
               str(args.patients), "--seed", str(args.seed), "--split", f"0,0,{args.patients}"]
        print("generating:", " ".join(cmd), flush=True)
        subprocess.run(cmd, check=True)

    from kidmesh.classical import classical_reconstruct_with_info, voxel_mask_to_surface
    from kidmesh.volume_io import read_mask, read_volume
    from kidmesh.surface_io import read_surface

    from kidmesh.infer import reconstruct_kidmesh, reconstruct_voxel

    networks = [tuple(w.split("=", 1)) for w in args.weights]
    records = []
    for row in _rows(args.cohort):
        case = f"{row['patient']}/{row['stage']}"
        image = read_volume(args.cohort / row["image"])
        mask = read_mask(args.cohort / row["mask"])
        truth = read_surface(args.cohort / row["surface_true"])
        runs = {}
        if not args.skip_classical:
            runs["classical, paper chain (opening 1 mm)"] = lambda: classical_reconstruct_with_info(image, opening_mm=1.0)
            runs["classical, default (no opening)"] = lambda: classical_reconstruct_with_info(image, opening_mm=0.0)
            runs["mask+post"] = lambda: voxel_mask_to_surface(mask.data, mask.affine)
        for name, path in networks:
            runs[f"kidmesh {name}"] = lambda p=path: reconstruct_kidmesh(image, p, "cpu", log=lambda m: None)
            runs[f"voxel {name}"] = lambda p=path: reconstruct_voxel(image, p, "cpu", log=lambda m: None)
        results = []
        for method, fn in runs.items():
            t0 = time.perf_counter()
            try:
                vv, ff, _ = fn()
            except Exception as err:          # a failed reconstruction is a result of the method
                print(f"{case:14s} {method:38s} failed: {err}", flush=True)
                results.append((method, (None, None, time.perf_counter() - t0)))
                continue
            results.append((method, (vv, ff, time.perf_counter() - t0)))
        for method, (vv, ff, secs) in results:
            if vv is None:
                records.append({"case": case, "method": method, "seconds": secs, "n_vertices": 0, "watertight": False,
                                "self_intersections": 0, "simulation_ready": False, "eval_seconds": 0.0,
                                **{m: None for m in METRICS}})
                continue
            rep = _evaluate(vv, ff, truth, mask, args.samples)
            rec = {"case": case, "method": method, "seconds": secs, "n_vertices": len(vv),
                   "watertight": rep["watertight"], "self_intersections": rep["n_self_intersecting_pairs"],
                   "simulation_ready": rep["simulation_ready"], "eval_seconds": rep["eval_seconds"],
                   **{m: rep[m] for m in METRICS}}
            records.append(rec)
            print(f"{case:14s} {method:38s} {secs:5.1f} s  ASSD {rec['assd_mesh']:.3f}  HD {rec['hd_mesh']:.2f}  "
                  f"HD95 {rec['hd95_mesh']:.2f}  P2SD {rec['p2sd']:.3f}  Dice {rec['dice']:.3f}  "
                  f"ready {rec['simulation_ready']}", flush=True)

    args.out.mkdir(parents=True, exist_ok=True)
    with (args.out / "cases.csv").open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(records[0]))
        w.writeheader()
        w.writerows(records)
    summary = _summary(records) + "\n" + timing
    (args.out / "summary.md").write_text(summary)
    (args.out / "machine.json").write_text(json.dumps({"platform": platform.platform(),
                                                       "python": platform.python_version()}, indent=2))
    print(summary)
    return 0


def _best_of(fn, repeat: int = 3) -> float:
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def _timings() -> str:
    """check_surface on ~100k faces; exact point-to-surface distance against trimesh's
    (rtree + exact closest point), the same 20k points, best of 3."""
    import trimesh
    from scipy import ndimage
    from skimage.measure import marching_cubes

    from kidmesh.metrics import TriangleDistance
    from foundation.surface_validity import check_surface

    rng = np.random.default_rng(0)
    blob = ndimage.gaussian_filter(rng.random((64, 64, 64)), 3)
    v_mc, f_mc, _, _ = marching_cubes(blob, np.percentile(blob, 60))
    sphere = trimesh.creation.icosphere(subdivisions=6, radius=10.0)
    lines = ["| operation | faces | seconds (best of 3) |", "|---|---|---|"]
    for name, (v, f) in (("check_surface, marching-cubes blob (open, many components)", (v_mc, f_mc)),
                         ("check_surface, icosphere (closed)", (sphere.vertices, sphere.faces))):
        lines.append(f"| {name} | {len(f)} | {_best_of(lambda: check_surface(v, f)):.2f} |")
    mesh = trimesh.creation.icosphere(subdivisions=5, radius=10.0)
    pts = rng.normal(size=(20_000, 3))
    pts = pts / np.linalg.norm(pts, axis=1)[:, None] * rng.uniform(8.0, 13.0, (20_000, 1))
    ours = _best_of(lambda: TriangleDistance(mesh.vertices, mesh.faces)(pts))
    theirs = _best_of(lambda: trimesh.proximity.closest_point(trimesh.Trimesh(mesh.vertices, mesh.faces), pts),
                      repeat=1)
    d_ours = TriangleDistance(mesh.vertices, mesh.faces)(pts)[0]
    d_theirs = trimesh.proximity.closest_point(trimesh.Trimesh(mesh.vertices, mesh.faces), pts)[1]
    lines.append(f"| point-to-surface, 20k points, kidmesh.metrics.TriangleDistance | {len(mesh.faces)} | {ours:.2f} |")
    lines.append(f"| point-to-surface, 20k points, trimesh.proximity.closest_point | {len(mesh.faces)} | {theirs:.2f} |")
    lines.append(f"\nspeed-up over trimesh: {theirs / ours:.1f}x; largest difference between the two: "
                 f"{np.abs(d_ours - d_theirs).max():.1e} mm\n")
    return "\n".join(lines) + "\n"


def _summary(records: list[dict]) -> str:
    lines = ["| method | n | " + " | ".join(METRICS) + " | watertight | self-int. pairs (total) | "
             "simulation-ready | s / case |",
             "|" + "---|" * (len(METRICS) + 6)]
    for method in dict.fromkeys(r["method"] for r in records):
        rs = [r for r in records if r["method"] == method]
        cells = []
        for m in METRICS:
            x = np.array([r[m] for r in rs if r[m] is not None], dtype=float)
            scale = 100.0 if m.startswith("fraction") or m in ("dice", "jaccard") else 1.0
            cells.append(f"{scale * x.mean():.3g} +- {scale * x.std(ddof=1):.2g}" if len(x) > 1 else "n/a")
        t = np.array([r["seconds"] for r in rs])
        lines.append(f"| {method} | {len(rs)} | " + " | ".join(cells)
                     + f" | {sum(r['watertight'] for r in rs)}/{len(rs)} | {sum(r['self_intersections'] for r in rs)}"
                     + f" | {sum(r['simulation_ready'] for r in rs)}/{len(rs)} | {t.mean():.2f} +- {t.std(ddof=1):.2f} |")
    return "\n".join(lines) + "\n\n(Dice, Jaccard and the vertex fractions in %; distances in mm.)\n"


if __name__ == "__main__":
    sys.exit(main())
