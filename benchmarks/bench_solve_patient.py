"""Benchmark of the whole solve stage (`cfd.solve.solve_mesh_dir`): time split (read, boundary
conditions, assembly + solve, post-processing, write), unknowns, iterations, and the physics it
reports, on

  1. the pytetwild test tube (R = 1 mm, L = 6 mm, edge 0.4 mm; tests/cfd/tube.py), with the
     Hagen-Poiseuille pressure drop as the accuracy check;
  2. a phantom collecting system: `kidmesh phantom` (patient syn0001, stage pre) then
     `kidmesh mesh --single-inlet --edge-mm 1.5` (the paper's one inlet), unless --skip-phantom
     or a ready mesh directory is given with --mesh-dir.

Each case runs once per linear method (tube: --methods, default "direct,iterative"; phantom:
--phantom-methods, default "iterative"), in this one process, so the methods compare on the
same machine state.

    .venv/bin/python benchmarks/bench_solve_patient.py [--methods direct,iterative]
        [--phantom-methods iterative] [--edge-mm 1.5] [--skip-phantom] [--mesh-dir MESHDIR]
        [--work DIR]
"""
from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests" / "cfd"))

from tube import effective_radius_mm, tube_mesh, write_tube_mesh_dir  # noqa: E402

from cfd.solve import solve_mesh_dir  # noqa: E402


def _run(cmd: list[str]) -> float:
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    return time.perf_counter() - t0


def phantom_mesh(work: Path, edge_mm: float) -> Path:
    kidmesh = str(Path(sys.executable).with_name("kidmesh"))
    cohort, mesh_dir = work / "cohort", work / f"mesh_pre_edge{edge_mm:g}"
    if not mesh_dir.is_dir():
        t_ph = 0.0
        if not (cohort / "syn0001").is_dir():
            t_ph = _run([kidmesh, "phantom", "--out", str(cohort), "--patients", "1", "--seed", "0"])
        t_me = _run([kidmesh, "mesh", "-i", str(cohort / "syn0001" / "pre" / "surface_true.vtp"),
                     "-o", str(mesh_dir), "--single-inlet", "--edge-mm", str(edge_mm), "--threads", "1"])
        print(f"phantom {t_ph:.1f} s, mesh {t_me:.1f} s", flush=True)
    return mesh_dir


def tube_dir(work: Path) -> Path:
    path = work / "tube"
    if not path.is_dir():
        write_tube_mesh_dir(path)
    return path


def run_case(name: str, mesh_dir: Path, out: Path, method: str) -> dict:
    t0 = time.perf_counter()
    c0 = time.process_time()
    s = solve_mesh_dir(mesh_dir, out, viscosity=0.002, flow_rate_ml_min=1.0, method=method)
    row = {"case": name, "method": s["inputs"]["linear_method"], "dofs": s["dofs"],
           "unknowns": s["dofs_detail"]["unknowns_solved"], "tets": s["mesh"]["tetrahedra"],
           "iterations": s["iterations"], "wall_s": time.perf_counter() - t0,
           "cpu_s": time.process_time() - c0, **s["timings_s"],
           "pressure_drop_Pa": s["pressure_drop_Pa"], "wss_mean_Pa": s["wss_mean_Pa"],
           "reynolds": s["reynolds"], "mass_balance_error": s["mass_balance_error"],
           "relative_residual": s["relative_residual"]}
    if name == "tube":
        r = effective_radius_mm(tube_mesh()) * 1e-3
        exact = 8 * 0.002 * 6e-3 * (1e-6 / 60) / (np.pi * r ** 4)
        row["poiseuille_error"] = s["pressure_drop_Pa"] / exact - 1.0
    print(json.dumps(row), flush=True)
    return row


def markdown(rows: list[dict]) -> str:
    cols = ["case", "method", "tets", "dofs", "unknowns", "iterations", "read_s", "boundary_conditions_s",
            "assembly_and_solve_s", "post_s", "write_s", "wall_s", "pressure_drop_Pa", "wss_mean_Pa",
            "reynolds", "mass_balance_error"]
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for r in rows:
        cells = []
        for c in cols:
            v = r.get(c)
            cells.append(f"{v:.4g}" if isinstance(v, float) else str(v))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--methods", default="direct,iterative", help="linear methods for the tube")
    ap.add_argument("--phantom-methods", default="iterative",
                    help="linear methods for the phantom / --mesh-dir case (direct needs a small mesh)")
    ap.add_argument("--edge-mm", type=float, default=1.5,
                    help="phantom tetrahedron edge (mm); the default 0.35 x UPJ radius gives millions of tets")
    ap.add_argument("--skip-phantom", action="store_true")
    ap.add_argument("--skip-tube", action="store_true")
    ap.add_argument("--mesh-dir", type=Path, default=None, help="a ready mesh directory instead of the phantom")
    ap.add_argument("--work", type=Path, default=None, help="scratch folder (default: a temporary one)")
    args = ap.parse_args()
    work = args.work or Path(tempfile.mkdtemp(prefix="bench_solve_"))
    work.mkdir(parents=True, exist_ok=True)
    cases = []
    if not args.skip_tube:
        cases.append(("tube", tube_dir(work), args.methods))
    if args.mesh_dir is not None:
        cases.append(("mesh", args.mesh_dir, args.phantom_methods))
    elif not args.skip_phantom:
        cases.append((f"phantom syn0001 pre, edge {args.edge_mm:g} mm", phantom_mesh(work, args.edge_mm),
                      args.phantom_methods))
    rows = [run_case(name, path, work / f"res_{i}_{m}", m)
            for i, (name, path, methods) in enumerate(cases) for m in methods.split(",")]
    print(f"\nmachine: {platform.node()} {platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} cpus, load {os.getloadavg()[0]:.1f}; date {dt.datetime.now(dt.timezone.utc):%Y-%m-%d %H:%M} UTC; "
          f"peak RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB")
    print(markdown(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
