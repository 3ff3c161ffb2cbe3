"""The virtual pyeloplasty against the phantom's own operation (issue 22, item 3): pressure drops
of the virtual post-operative surface and of the phantom's post-operative surface, over pairs.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_pyeloplasty_pairs.py \
        --cohort data/phantom_cohort_1mm [--split test] [--first N | --patients ID ...] [--edge-mm 1.0] \
        [--workers 2] [--out DIR] [--include PAIRS_JSON]

For every patient of the split (the first N in id order with --first), three exact or derived surfaces are meshed at --edge-mm and
solved (Stokes, 1 mL/min split over the inlets by area, 0.002 Pa.s, zero-pressure outlet), each
through the CLI as a user would run it:
- pre: `pre/surface_true.vtp`, the phantom's pre-operative geometry;
- virtual: `kidmesh pyeloplasty` on that surface (no pelvis reduction), meshed with
  `--landmarks-from` the pre mesh, as the workflow's virtual stage does;
- post: `post/surface_true.vtp`, the phantom's own post-operative geometry. The phantom makes it
  from its own model of the operation (UPJ widened past the ureter, pelvis APD reduced by
  30-60 %), with no code shared with `cfd.pyeloplasty`.

Per pair: the three pressure drops, the virtual's relative error against post, and the predicted
(virtual / pre) against the real (post / pre) ratio. Summary over pairs: median and mean of the
relative error with 95 % bootstrap intervals over patients, and Spearman rank correlations of
virtual with post, beside the no-operation predictor's (pre with post). Each finished step is
kept in DIR, so a rerun resumes. Prints Markdown; writes DIR/pairs.json.
"""
from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
from scipy.stats import spearmanr

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from benchmarks.cli_steps import kidmesh, meshed_and_solved  # noqa: E402
from cfd.meshdir import read_faces  # noqa: E402

def _solved(folder: Path, surface: Path, edge: str, *mesh_args: str) -> dict:
    """Mesh `surface` into folder/mesh and solve it into folder/flow (skipped when already there)."""
    record = meshed_and_solved(folder, surface, edge, *mesh_args)
    inlets = sum(face.role == "inlet" for face in read_faces(folder / "mesh"))
    return {"dp_Pa": float(record["pressure_drop_Pa"]), "inlets": int(inlets)}


def _pair(cohort: Path, patient: str, out: Path, edge: str) -> dict:
    folder, start = out / patient, time.perf_counter()
    folder.mkdir(parents=True, exist_ok=True)
    row: dict = {"patient": patient}
    try:
        pre_surface = cohort / patient / "pre" / "surface_true.vtp"
        row["pre"] = _solved(folder / "pre", pre_surface, edge)
        virtual = folder / "virtual.vtp"
        if not virtual.exists():
            kidmesh("pyeloplasty", "-i", str(pre_surface), "-o", str(virtual), "--json", str(folder / "virtual.json"))
        operation = json.loads((folder / "virtual.json").read_text())
        row["upj_radius_mm"] = operation["narrowing_before"]["radius_mm"]
        row["target_radius_mm"] = operation.get("target_radius_mm")
        row["virtual"] = _solved(folder / "virtual", virtual, edge, "--landmarks-from", str(folder / "pre" / "mesh"))
        row["post"] = _solved(folder / "post", cohort / patient / "post" / "surface_true.vtp", edge)
        row["ok"] = True
    except (RuntimeError, KeyError, OSError) as err:
        row.update(ok=False, error=str(err))
    row["seconds"] = round(time.perf_counter() - start, 1)
    return row


def _bootstrap(values: np.ndarray, stat, n: int = 2000, seed: int = 0) -> tuple[float, float]:
    rng = np.random.default_rng(seed)
    draws = [stat(values[rng.integers(0, len(values), len(values))]) for _ in range(n)]
    return float(np.percentile(draws, 2.5)), float(np.percentile(draws, 97.5))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cohort", type=Path, required=True)
    ap.add_argument("--split", default="test")
    ap.add_argument("--first", type=int, default=None, help="only the first N patients of the split (id order)")
    ap.add_argument("--patients", nargs="+", default=None, metavar="ID", help="only these patients of the split")
    ap.add_argument("--edge-mm", type=float, default=1.0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", type=Path, default=Path("/tmp/bench_pyeloplasty_pairs"))
    ap.add_argument("--include", type=Path, action="append", default=[], metavar="PAIRS_JSON",
                    help="add the pairs of an earlier run (its pairs.json) to the table and the summary")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    with (args.cohort / "patients.tsv").open() as fh:
        patients = sorted({r["patient"] for r in csv.DictReader(fh, delimiter="\t") if r.get("split") == args.split})
    patients = [p for p in patients if args.patients is None or p in args.patients][: args.first]
    with ProcessPoolExecutor(max_workers=args.workers) as pool:
        rows = list(pool.map(_pair, [args.cohort] * len(patients), patients, [args.out] * len(patients),
                             [str(args.edge_mm)] * len(patients)))
    (args.out / "pairs.json").write_text(json.dumps(rows, indent=1))
    rows = [r for earlier in args.include for r in json.loads(earlier.read_text())] + rows
    print("| patient | UPJ r (mm) | target r (mm) | inlets pre / virtual / post | pre dp (Pa) | virtual dp | post dp "
          "| virtual vs post | virtual / pre | post / pre | s |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        if not r["ok"]:
            print(f"| {r['patient']} | failed: {r['error'][:160]} |||||||||| {r['seconds']:.0f} |")
            continue
        pre, vir, post = (r[k]["dp_Pa"] for k in ("pre", "virtual", "post"))
        print(f"| {r['patient']} | {r['upj_radius_mm']:.2f} | {r['target_radius_mm']:.2f} | "
              f"{r['pre']['inlets']} / {r['virtual']['inlets']} / {r['post']['inlets']} | {pre:.3g} | {vir:.3g} | "
              f"{post:.3g} | {100 * (vir - post) / post:+.0f} % | {vir / pre:.3f} | {post / pre:.3f} | {r['seconds']:.0f} |")
    ok = [r for r in rows if r["ok"]]
    if len(ok) < 3:
        print(f"\n{len(ok)} of {len(rows)} pairs finished: too few for a summary")
        return
    pre, vir, post = (np.array([r[k]["dp_Pa"] for r in ok]) for k in ("pre", "virtual", "post"))
    err = np.abs(vir - post) / post
    signed = (vir - post) / post
    lo, hi = _bootstrap(err, np.median)
    mlo, mhi = _bootstrap(err, np.mean)
    slo, shi = _bootstrap(signed, np.median)
    print(f"\n{len(ok)} of {len(rows)} pairs (split {args.split}{' and the included runs' if args.include else ''}, "
          f"edge {args.edge_mm} mm).")
    print(f"- |virtual - post| / post: median {np.median(err):.2f} [{lo:.2f}, {hi:.2f}], "
          f"mean {np.mean(err):.2f} [{mlo:.2f}, {mhi:.2f}]; signed median {np.median(signed):+.2f} [{slo:+.2f}, {shi:+.2f}]")
    print(f"- Spearman rank correlation with post dp: virtual {spearmanr(vir, post)[0]:.2f}, "
          f"pre (no operation) {spearmanr(pre, post)[0]:.2f}")
    print(f"- Spearman of the drop's ratio, virtual / pre against post / pre: {spearmanr(vir / pre, post / pre)[0]:.2f}; "
          f"median virtual / pre {np.median(vir / pre):.3f}, post / pre {np.median(post / pre):.3f}")


if __name__ == "__main__":
    main()
