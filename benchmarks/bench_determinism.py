"""Mesh one surface several times with `kidmesh mesh`, solve each mesh, compare.

    .venv/bin/python benchmarks/bench_determinism.py SURFACE OUT [--edge-mm 1] [--threads 0,1]
        [--runs 2] [--seeds 1,2,3] [--no-solve]

For every thread count in --threads, --runs meshes with the default seed (0): their wall time,
points, tetrahedra, the SHA-256 of mesh-complete.mesh.vtu and whether every mesh file is
byte-identical to the first run's (faces.json and mesh_report.json compared without their
provenance, which names the thread count, and their timings). Then one mesh per seed in --seeds (default threads), to show the spread
a different draw of fTetWild gives. Each mesh is solved (Stokes, 0.002 Pa s, 1050 kg/m3,
1 mL/min) for its pressure drop. Prints a markdown table.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from fault_kill import _without_volatile  # noqa: E402  (the fault benchmark's comparison of records)

KIDMESH = str(Path(sys.executable).with_name("kidmesh"))
MESH_FILES = ("mesh-complete.mesh.vtu", "mesh-complete.exterior.vtp", "walls_combined.vtp", "capped_surface.vtp")


def _fingerprint(mesh_dir: Path) -> dict:
    """Bytes of the mesh files (and the surfaces folder), JSON records without volatile keys."""
    files = sorted(p.relative_to(mesh_dir).as_posix() for p in (mesh_dir / "mesh-surfaces").glob("*.vtp"))
    digest = {name: hashlib.sha256((mesh_dir / name).read_bytes()).hexdigest()
              for name in (*MESH_FILES, *files)}
    for name in ("faces.json", "mesh_report.json"):
        record = json.loads((mesh_dir / name).read_text())
        record.get("tetrahedralization", {}).pop("tetwild_seconds", None)
        digest[name] = _without_volatile(record)
    return digest


def _mesh(surface: Path, out: Path, edge: float, threads: int, seed: int) -> dict:
    shutil.rmtree(out, ignore_errors=True)
    t0 = time.perf_counter()
    subprocess.run([KIDMESH, "mesh", "-i", str(surface), "-o", str(out), "--edge-mm", str(edge),
                    "--threads", str(threads), "--seed", str(seed)], check=True, capture_output=True)
    wall = time.perf_counter() - t0
    counts = json.loads((out / "faces.json").read_text())["counts"]
    return {"wall_s": wall, "points": counts["points"], "tets": counts["tetrahedra"],
            "vtu_sha": hashlib.sha256((out / MESH_FILES[0]).read_bytes()).hexdigest()[:12],
            "fingerprint": _fingerprint(out)}


def _solve(mesh_dir: Path, out: Path) -> float:
    subprocess.run([KIDMESH, "solve", "-m", str(mesh_dir), "-o", str(out), "--model", "stokes",
                    "--viscosity", "0.002", "--density", "1050", "--flow-rate", "1"],
                   check=True, capture_output=True)
    return float(json.loads((out / "summary.json").read_text())["pressure_drop_Pa"])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("surface", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("--edge-mm", type=float, default=1.0)
    ap.add_argument("--threads", default="0,1")
    ap.add_argument("--runs", type=int, default=2)
    ap.add_argument("--seeds", default="1,2,3")
    ap.add_argument("--no-solve", action="store_true")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    plan = [(int(t), 0, r) for t in args.threads.split(",") for r in range(1, args.runs + 1)]
    plan += [(0, int(s), 1) for s in args.seeds.split(",") if s]
    rows, reference = [], None
    for threads, seed, run in plan:
        name = f"t{threads}_s{seed}_r{run}"
        row = {"threads": threads, "seed": seed, "run": run, **_mesh(args.surface, args.out / name,
                                                                    args.edge_mm, threads, seed)}
        if seed == 0:
            reference = reference or row["fingerprint"]
            row["identical"] = row["fingerprint"] == reference
        row["drop_Pa"] = None if args.no_solve else _solve(args.out / name, args.out / f"{name}_solve")
        rows.append(row)
        print(json.dumps({k: v for k, v in row.items() if k != "fingerprint"}), flush=True)
    print("\n| threads | seed | run | wall (s) | points | tetrahedra | mesh-complete.mesh.vtu SHA-256 | "
          "all files identical to run 1 | pressure drop (Pa) |\n|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        same = {True: "yes", False: "**no**"}.get(r.get("identical"), "(other seed)")
        drop = "-" if r["drop_Pa"] is None else f"{r['drop_Pa']:.3f}"
        print(f"| {r['threads'] or 'all'} | {r['seed']} | {r['run']} | {r['wall_s']:.1f} | {r['points']} | "
              f"{r['tets']} | {r['vtu_sha']} | {same} | {drop} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
