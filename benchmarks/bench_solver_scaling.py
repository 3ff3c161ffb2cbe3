"""Scaling of the Taylor-Hood Stokes solve (MINRES + Ruge-Stuben AMG / pressure-mass
block preconditioner) on the unit-cube manufactured solution, and the direct/iterative
crossover that sets DIRECT_MAX_UNKNOWNS.

Problem: cfd.fem.manufactured.TrigFlow on the unit cube (n^3 cubes x 6 Kuhn tets, Dirichlet
everywhere, zero-mean pressure), mu = 1 Pa.s, MINRES relative tolerance 1e-8 (preconditioned
residual). Each size runs in its own subprocess (ru_maxrss is that process's peak).

    .venv/bin/python benchmarks/bench_solver_scaling.py --sizes 12 20 34
    .venv/bin/python benchmarks/bench_solver_scaling.py --crossover 3 4 5 6 7
    .venv/bin/python benchmarks/bench_solver_scaling.py --mms 2 4 8 16
"""
from __future__ import annotations

import argparse
import json
import math
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from cfd.fem.manufactured import TrigFlow, box_mesh, error_norms  # noqa: E402
from cfd.fem.space import P2P1Space  # noqa: E402
from cfd.fem.stokes import solve_stokes  # noqa: E402


def one(n: int, method: str, tol: float) -> dict:
    ex = TrigFlow()
    t0 = time.perf_counter()
    pts, tets = box_mesh(n)
    s = P2P1Space(pts, tets)
    bd = s.boundary_p2_dofs
    t_space = time.perf_counter() - t0
    sol = solve_stokes(s, 1.0, bd, ex.velocity(s.p2_coords[bd]), body_force=ex.stokes_force(1.0),
                       method=method, tol=tol)
    wall = time.perf_counter() - t0
    err = error_norms(s, sol.velocity, sol.pressure, ex, degree=5)
    i = sol.info
    return {"n": n, "tets": int(s.n_tets), "unknowns": int(i["n_unknowns"]), "dofs": int(s.n_dofs),
            "method": i["method"], "space_s": t_space, "assembly_s": i["assembly_s"],
            "amg_setup_s": i.get("preconditioner_setup_s", 0.0), "solve_s": i["solve_s"], "wall_s": wall,
            "iterations": i["iterations"], "relative_residual": i["relative_residual"],
            "velocity_l2_rel": err["velocity_l2"] / err["velocity_l2_norm"], "pressure_l2": err["pressure_l2"],
            "velocity_l2_norm": err["velocity_l2_norm"], "velocity_h1": err["velocity_h1"],
            "maxrss_MiB": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}


def run(n: int, method: str, tol: float) -> dict:
    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")
    out = subprocess.run([sys.executable, __file__, "--one", str(n), method, str(tol)],
                         capture_output=True, text=True, env=env)
    if out.returncode:
        raise RuntimeError(out.stderr)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", type=int, nargs="*", default=[])
    ap.add_argument("--crossover", type=int, nargs="*", default=[])
    ap.add_argument("--mms", type=int, nargs="*", default=[], help="convergence table over these n")
    ap.add_argument("--tol", type=float, default=1e-8)
    ap.add_argument("--method", default="minres", help="Krylov method of the --sizes table")
    ap.add_argument("--one", nargs=3, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.one:
        print(json.dumps(one(int(args.one[0]), args.one[1], float(args.one[2]))))
        return
    if args.sizes:
        print(f"method {args.method}")
        print("| n | tets | unknowns | assembly s | AMG setup s | solve s (incl. setup) | iterations | wall s | max RSS MiB | rel. velocity L2 error | rel. residual |")
        print("|---|---|---|---|---|---|---|---|---|---|---|")
        for n in args.sizes:
            r = run(n, args.method, args.tol)
            print(f"| {n} | {r['tets']} | {r['unknowns']} | {r['space_s'] + r['assembly_s']:.2f} | {r['amg_setup_s']:.2f} | "
                  f"{r['solve_s']:.2f} | {r['iterations']} | {r['wall_s']:.1f} | {r['maxrss_MiB']:.0f} | "
                  f"{r['velocity_l2_rel']:.3e} | {r['relative_residual']:.1e} |", flush=True)
    if args.mms:
        print("\n| n | unknowns | velocity L2 | rate | velocity H1 | rate | pressure L2 | rate |")
        print("|---|---|---|---|---|---|---|---|")
        prev = None
        for n in args.mms:
            r = run(n, "auto", 1e-11)
            e = (r["velocity_l2_rel"] * r["velocity_l2_norm"], r["velocity_h1"], r["pressure_l2"])
            rates = ["" if prev is None else f"{math.log2(a / b):.2f}" for a, b in zip(prev or e, e)]
            print(f"| {n} | {r['unknowns']} | {e[0]:.3e} | {rates[0]} | {e[1]:.3e} | {rates[1]} | {e[2]:.3e} | {rates[2]} |", flush=True)
            prev = e
    if args.crossover:
        print("\n| n | unknowns | direct solve s | direct RSS MiB | minres solve s | minres RSS MiB | ratio direct/minres |")
        print("|---|---|---|---|---|---|---|")
        for n in args.crossover:
            d, m = run(n, "direct", args.tol), run(n, "minres", args.tol)
            print(f"| {n} | {d['unknowns']} | {d['solve_s']:.2f} | {d['maxrss_MiB']:.0f} | {m['solve_s']:.2f} | "
                  f"{m['maxrss_MiB']:.0f} | {d['solve_s'] / m['solve_s']:.2f} |", flush=True)


if __name__ == "__main__":
    main()
