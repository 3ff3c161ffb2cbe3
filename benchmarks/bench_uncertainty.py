"""Calibration of the uncertainty band on phantoms, where the truth is known (issue 22, item 3).

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_uncertainty.py --cohort data/phantom_cohort_1mm \
        [--split test] [--samples 5] [--sigma-mm 0.5] [--edge-mm 1.0] [--budget-min 25] [--out DIR]

For each row of the split (pre and post of each patient, in the sheet's order) until the wall-time
budget is spent: the image is reconstructed with `kidmesh reconstruct --method classical` (the
workflow's classical crop, 1 mm, 128 voxels); the reconstruction and the exact surface
(`surface_true.vtp`) are meshed at --edge-mm and solved (Stokes, 1 mL/min, 0.002 Pa.s); then
`kidmesh uncertainty` on the reconstruction, with its samples on the same edge (so the base solve
is their reference). Reported per case: the exact surface's pressure drop, the reconstruction's,
the band's median and 5-95 % interval, whether the exact value lies inside, and the interval's
width relative to its median. Prints Markdown and writes DIR/calibration.json. Each step runs the
CLI, as a user would.
"""
from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks.cli_steps import kidmesh, meshed_and_solved  # noqa: E402


def _dp(folder: Path, surface: Path, edge: str, threads: str) -> float:
    return float(meshed_and_solved(folder, surface, edge, threads=threads)["pressure_drop_Pa"])


def _case(cohort: Path, row: dict, out: Path, args: argparse.Namespace) -> dict:
    name = f"{row['patient']}_{row['stage']}"
    folder, start = out / name, time.perf_counter()
    folder.mkdir(parents=True, exist_ok=True)
    recon = folder / "recon.vtp"
    kidmesh("reconstruct", "-i", str(cohort / row["image"]), "-o", str(recon), "--method", "classical",
            "--spacing", "1.0", "--size", "128", "--device", "cpu")
    edge = str(args.edge_mm)
    truth = _dp(folder / "truth", cohort / row["surface_true"], edge, args.threads)
    base = _dp(folder / "recon", recon, edge, args.threads)
    kidmesh("uncertainty", "-i", str(recon), "--mesh-dir", str(folder / "recon" / "mesh"), "--results",
            str(folder / "recon" / "flow"), "-o", str(folder / "band"), "--samples", str(args.samples),
            "--sigma-mm", str(args.sigma_mm), "--edge-mm", edge, "--seed", "0", "--threads", args.threads)
    band = json.loads((folder / "band" / "band.json").read_text())
    q = band["band"]["quantities"]["pressure_drop_Pa"]
    return {"case": name, "truth_Pa": truth, "reconstruction_Pa": base, "median_Pa": q["median"], "p5_Pa": q["p5"],
            "p95_Pa": q["p95"], "inside": bool(q["p5"] <= truth <= q["p95"]),
            "relative_width": (q["p95"] - q["p5"]) / q["median"], "seconds": round(time.perf_counter() - start, 1),
            "band_seconds": band["cost"]["wall_time_s"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cohort", type=Path, required=True)
    ap.add_argument("--split", default="test")
    ap.add_argument("--samples", type=int, default=5)
    ap.add_argument("--sigma-mm", type=float, default=0.5,
                    help="RMS normal offset (default 0.5 mm; the classical method's mean test-split ASSD, 1.74 mm, is "
                         "set by its failures and pinches more than 5 %% of these surfaces: "
                         "benchmarks/results_planning.md, section 4)")
    ap.add_argument("--edge-mm", type=float, default=1.0)
    ap.add_argument("--threads", default="1")
    ap.add_argument("--budget-min", type=float, default=25.0, help="start no case after this many minutes")
    ap.add_argument("--out", type=Path, default=Path("/tmp/bench_uncertainty"))
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    sheet = csv.DictReader((args.cohort / "patients.tsv").open(), delimiter="\t")
    rows = [r for r in sheet if r.get("split") == args.split]
    start, results = time.perf_counter(), []
    for row in rows:
        if time.perf_counter() - start > 60 * args.budget_min:
            break
        try:
            results.append(_case(args.cohort, row, args.out, args))
        except RuntimeError as err:
            results.append({"case": f"{row['patient']}_{row['stage']}", "failed": str(err)})
        print(json.dumps(results[-1]), flush=True)
        (args.out / "calibration.json").write_text(json.dumps(results, indent=1))
    done = [r for r in results if "failed" not in r]
    print("\n| case | exact dp (Pa) | reconstruction dp (Pa) | band median [5 %, 95 %] (Pa) | exact inside "
          "| relative width | s |")
    print("|---|---|---|---|---|---|---|")
    for r in results:
        if "failed" in r:
            print(f"| {r['case']} | failed: {r['failed']} | | | | | |")
            continue
        print(f"| {r['case']} | {r['truth_Pa']:.4g} | {r['reconstruction_Pa']:.4g} | {r['median_Pa']:.4g} "
              f"[{r['p5_Pa']:.4g}, {r['p95_Pa']:.4g}] | {'yes' if r['inside'] else 'no'} | {r['relative_width']:.2f} | "
              f"{r['seconds']:.0f} |")
    if done:
        print(f"\ncoverage {sum(r['inside'] for r in done)} of {len(done)}; median relative width "
              f"{float(np.median([r['relative_width'] for r in done])):.2f}; {len(results)} of {len(rows)} cases in "
              f"{(time.perf_counter() - start) / 60:.1f} min")


if __name__ == "__main__":
    main()
