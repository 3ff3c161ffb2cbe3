"""The uncertainty band's cost, moving the base mesh against meshing every sample again (issue 22,
item 2: "at most 2x the base solve per stage"), on the same surfaces, seeds and samples.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_band_cost.py --cohort data/phantom_cohort_1mm \
        [--split test] [--cases 4] [--patients P1,P2] [--stage pre] [--samples 5] [--sigma-mm 0.31] \
        [--edge-mm 1.0] [--out DIR]

For the first --cases rows of the split (pre and post in the sheet's order; only --stage, only
--patients when given), the exact surface
(`surface_true.vtp`) is meshed at --edge-mm and solved (Stokes, 1 mL/min, 0.002 Pa.s) as the base
case; then `kidmesh uncertainty` runs twice with the same seed and samples: `--move-base-mesh`
(the base mesh moved with each sample) and `--edge-mm` at the base edge (every sample capped and
meshed again; the base solve is then the reference of both). Per case: the base mesh-and-solve wall
time, each band's wall time and its ratio to the base (`cost` in band.json), redrawn samples, and
the pressure-drop band of each. Prints Markdown; writes DIR/band_cost.json. Each step runs the
CLI, as a user would; fTetWild on one thread.
"""
from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks.cli_steps import kidmesh, meshed_and_solved  # noqa: E402


def _band(folder: Path, surface: Path, args: argparse.Namespace, *extra: str) -> dict:
    """One band's cost and pressure-drop interval, or {"failed": the command's message}."""
    try:
        return _band_record(folder, surface, args, *extra)
    except RuntimeError as err:
        return {"failed": str(err)}


def _band_record(folder: Path, surface: Path, args: argparse.Namespace, *extra: str) -> dict:
    if not (folder / "band.json").exists():
        kidmesh("uncertainty", "-i", str(surface), "--mesh-dir", str(folder.parent / "mesh"), "--results",
                str(folder.parent / "flow"), "-o", str(folder), "--samples", str(args.samples), "--sigma-mm",
                str(args.sigma_mm), "--seed", "0", "--threads", "1", *extra)
    record = json.loads((folder / "band.json").read_text())
    q = record["band"]["quantities"]["pressure_drop_Pa"]
    return {"wall_s": record["cost"]["wall_time_s"], "ratio": record["cost"]["ratio_to_base"],
            "base_s": record["cost"]["base_mesh_and_solve_s"], "median": q["median"], "p5": q["p5"], "p95": q["p95"],
            "redrawn": sum(s["draw"] > 0 for s in record["samples"]),
            "peeled": sum(int(s.get("peeled_wall_slivers", 0)) for s in record["samples"])}


def _case(cohort: Path, row: dict, out: Path, args: argparse.Namespace) -> dict:
    name = f"{row['patient']}_{row['stage']}"
    folder, surface, edge = out / name, cohort / row["surface_true"], str(args.edge_mm)
    folder.mkdir(parents=True, exist_ok=True)
    base_dp = meshed_and_solved(folder, surface, edge)["pressure_drop_Pa"]
    return {"case": name, "base_dp_Pa": base_dp, "moved": _band(folder / "band_moved", surface, args, "--move-base-mesh"),
            "remeshed": _band(folder / "band_remeshed", surface, args, "--edge-mm", edge)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cohort", type=Path, required=True)
    ap.add_argument("--split", default="test")
    ap.add_argument("--cases", type=int, default=4)
    ap.add_argument("--patients", default=None, help="comma-separated patient ids (default: all of the split)")
    ap.add_argument("--stage", choices=("pre", "post"), default=None)
    ap.add_argument("--samples", type=int, default=5)
    ap.add_argument("--sigma-mm", type=float, default=0.31)
    ap.add_argument("--edge-mm", type=float, default=1.0)
    ap.add_argument("--out", type=Path, default=Path("/tmp/bench_band_cost"))
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    with (args.cohort / "patients.tsv").open() as fh:
        rows = [r for r in csv.DictReader(fh, delimiter="\t") if r.get("split") == args.split
                and (args.stage is None or r["stage"] == args.stage)
                and (args.patients is None or r["patient"] in args.patients.split(","))][: args.cases]
    results = []
    for row in rows:
        try:
            results.append(_case(args.cohort, row, args.out, args))
        except RuntimeError as err:
            results.append({"case": f"{row['patient']}_{row['stage']}", "failed": str(err)})
        print(json.dumps(results[-1]), flush=True)
        (args.out / "band_cost.json").write_text(json.dumps(results, indent=1))
    print("\n| case | base mesh + solve (s) | moved: band s (x base) | remeshed: band s (x base) | base dp (Pa) "
          "| moved: dp median [5 %, 95 %] | remeshed: dp median [5 %, 95 %] | redrawn moved / remeshed |")
    print("|---|---|---|---|---|---|---|---|")
    for r in results:
        if "failed" in r:
            print(f"| {r['case']} | failed: {r['failed'][:200]} |||||||")
            continue
        m, s = r["moved"], r["remeshed"]
        base_s = next((b["base_s"] for b in (m, s) if "base_s" in b), float("nan"))
        cost = [f"failed: {b['failed'][:120]}" if "failed" in b else f"{b['wall_s']:.0f} ({b['ratio']:.2f})"
                for b in (m, s)]
        dp = ["" if "failed" in b else f"{b['median']:.4g} [{b['p5']:.4g}, {b['p95']:.4g}]" for b in (m, s)]
        redrawn = " / ".join("-" if "failed" in b else str(b["redrawn"]) for b in (m, s))
        print(f"| {r['case']} | {base_s:.0f} | {cost[0]} | {cost[1]} | {r['base_dp_Pa']:.4g} | {dp[0]} | {dp[1]} "
              f"| {redrawn} |")


if __name__ == "__main__":
    main()
