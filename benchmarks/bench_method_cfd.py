"""Which reconstruction gives the right urodynamics? The pressure drop and resistance of the
flow solve on each method's surface against the same solve on the exact synthetic surface.

For every stage of a patients sheet (default: the demo patient, `demo_data/patients.tsv`; with
--split only that split's rows, with --patients only the first N patients) the surface comes
from `kidmesh reconstruct --method M` for each method (default kidmesh and classical) and from
the sheet's `surface_true`; each goes through `kidmesh mesh --edge-mm E` and `kidmesh solve
--model stokes` (urine, 0.002 Pa s, 1050 kg/m3, the flow rate given). The table gives the
pressure drop (Pa), its error against the exact surface's, and the pre/post ratio. Caps are
placed by each surface's own geometry, so the ureter lengths differ a little between methods:
that is part of what a user of each method gets.

    .venv/bin/python benchmarks/bench_method_cfd.py [--sheet demo_data/patients.tsv]
        [--split val] [--patients N] [--methods kidmesh,classical] [--edge-mm 0.6]
        [--flow-rate 1] [--work DIR] [--reuse]
        [--weights PATH | --weights NAME=PATH [NAME=PATH ...]]

--weights PATH runs the network method with PATH instead of the shipped weights; NAME=PATH
pairs add one column `kidmesh-NAME` each (PATH '-' = the shipped weights), replacing `kidmesh`
in --methods. --reuse keeps a case's solve from an earlier run with the same --work (its
summary.json), so that a column can be added without solving the others again.
"""
from __future__ import annotations

import argparse
import csv
import datetime as dt
import json
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent


class StageFailed(Exception):
    """A kidmesh command exited non-zero; the message is its last line on stderr."""


def _kidmesh(*args: str) -> None:
    exe = str(Path(sys.executable).with_name("kidmesh"))
    done = subprocess.run([exe, *args], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    if done.returncode != 0:
        lines = done.stderr.strip().splitlines() or [f"exit {done.returncode}"]
        raise StageFailed(f"kidmesh {args[0]}: {lines[-1]}")


def _solve(surface: Path, work: Path, edge_mm: float, flow_mL_min: float) -> dict:
    mesh, flow = work / "mesh", work / "flow"
    _kidmesh("mesh", "-i", str(surface), "-o", str(mesh), "--edge-mm", f"{edge_mm:g}")
    _kidmesh("solve", "-m", str(mesh), "-o", str(flow), "--model", "stokes", "--viscosity", "0.002",
             "--density", "1050.0", "--flow-rate", f"{flow_mL_min:g}")
    return json.loads((flow / "summary.json").read_text())


def method_columns(methods: str, weights: list[str] | None) -> dict[str, tuple[str, str | None]]:
    """Column name -> (`kidmesh reconstruct --method`, weights path or None for the shipped ones)."""
    named = [w for w in weights or [] if "=" in w]
    if named and len(named) != len(weights):
        raise SystemExit("--weights: give either one PATH or NAME=PATH pairs, not both")
    columns: dict[str, tuple[str, str | None]] = {"exact": ("exact", None)}
    for m in (m for m in methods.split(",") if m):
        if m == "kidmesh" and named:
            for pair in named:
                name, path = pair.split("=", 1)
                columns[f"kidmesh-{name}"] = ("kidmesh", None if path == "-" else path)
        else:
            columns[m] = (m, weights[0] if weights and m.startswith("kidmesh") else None)
    return columns


def _case_drop(row: dict, base: Path, work: Path, method: str, weights: str | None, args) -> dict:
    """The solve's summary for one case and method, reused from `work` with --reuse."""
    summary_file = work / "flow" / "summary.json"
    if args.reuse and summary_file.is_file():
        return json.loads(summary_file.read_text())
    if method == "exact":
        surface = base / row["surface_true"]
    else:
        surface = work / "surface.vtp"
        _kidmesh("reconstruct", "-i", str(base / row["image"]), "-o", str(surface), "--method", method,
                 *(["--weights", weights] if weights else []))
    return _solve(surface, work, args.edge_mm, args.flow_rate)


def _print_tables(rows: list[dict], columns: list[str], drops: dict) -> None:
    print("\n| case | " + " | ".join(f"{m} dP (Pa)" for m in columns) + " | "
          + " | ".join(f"{m} error" for m in columns[1:]) + " |")
    print("|---" * (2 * len(columns)) + "|")
    errors: dict[str, list[float]] = {m: [] for m in columns[1:]}
    for row in rows:
        case = f"{row['patient']}_{row['stage']}"
        exact = drops[(case, "exact")]
        cells = ["failed" if drops[(case, m)] is None else f"{drops[(case, m)]:.3f}" for m in columns]
        relative = []
        for m in columns[1:]:
            if exact is None or drops[(case, m)] is None:
                relative.append("-")
                continue
            errors[m].append(100 * (drops[(case, m)] / exact - 1))
            relative.append(f"{errors[m][-1]:+.0f} %")
        print(f"| {case} | " + " | ".join(cells + relative) + " |")
    for m, values in errors.items():
        if values:
            failed = sum(1 for r in rows if drops[(f"{r['patient']}_{r['stage']}", m)] is None)
            print(f"\n{m}: median |error| {np.median(np.abs(values)):.0f} %, median error "
                  f"{np.median(values):+.0f} %, largest {np.max(np.abs(values)):.0f} % "
                  f"({len(values)} stages with an exact reference, {failed} failed)")
    for patient in sorted({r["patient"] for r in rows}):
        pre, post = f"{patient}_pre", f"{patient}_post"
        ratios = {m: drops[(pre, m)] / drops[(post, m)] for m in columns
                  if drops.get((pre, m)) is not None and drops.get((post, m)) is not None}
        if ratios:
            print(f"{patient} pre/post pressure-drop ratio: " + ", ".join(f"{m} {r:.2f}" for m, r in ratios.items()))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sheet", type=Path, default=ROOT / "demo_data" / "patients.tsv")
    ap.add_argument("--split", default=None, help="only the sheet's rows of this split")
    ap.add_argument("--patients", type=int, default=None, help="only the first N patients")
    ap.add_argument("--methods", default="kidmesh,classical")
    ap.add_argument("--edge-mm", type=float, default=0.6)
    ap.add_argument("--flow-rate", type=float, default=1.0, help="mL/min")
    ap.add_argument("--work", type=Path, default=Path("/tmp/bench_method_cfd"))
    ap.add_argument("--weights", nargs="+", default=None, metavar="PATH | NAME=PATH")
    ap.add_argument("--reuse", action="store_true", help="keep solves already in --work")
    args = ap.parse_args()
    rows = list(csv.DictReader(args.sheet.open(), delimiter="\t"))
    if args.split:
        rows = [r for r in rows if r.get("split") == args.split]
    if args.patients:
        keep = list(dict.fromkeys(r["patient"] for r in rows))[:args.patients]
        rows = [r for r in rows if r["patient"] in keep]
    base = args.sheet.parent
    columns = method_columns(args.methods, args.weights)
    drops: dict[tuple[str, str], float | None] = {}
    print(f"# {dt.datetime.now(dt.timezone.utc):%Y-%m-%d %H:%M} UTC, {platform.platform()}, "
          f"edge {args.edge_mm:g} mm, {args.flow_rate:g} mL/min, Stokes, "
          + ", ".join(f"{c}: {w or 'shipped'}" for c, (m, w) in columns.items() if m.startswith("kidmesh")))
    for row in rows:
        case = f"{row['patient']}_{row['stage']}"
        for column, (method, weights) in columns.items():
            work = args.work / case / column
            work.mkdir(parents=True, exist_ok=True)
            t0 = time.perf_counter()
            try:
                summary = _case_drop(row, base, work, method, weights, args)
            except StageFailed as err:
                drops[(case, column)] = None
                print(f"{case:16s} {column:16s} failed: {err}", flush=True)
                continue
            drops[(case, column)] = summary["pressure_drop_Pa"]
            print(f"{case:16s} {column:16s} dP {summary['pressure_drop_Pa']:.3f} Pa  resistance "
                  f"{summary['resistance_Pa_s_per_mL']:.1f} Pa s/mL  ({time.perf_counter() - t0:.0f} s)", flush=True)
    _print_tables(rows, list(columns), drops)


if __name__ == "__main__":
    main()
