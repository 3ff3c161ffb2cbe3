"""KidMesh's Taylor-Hood Stokes solver vs scikit-fem's on the same duct mesh, side by side.

Problem: a 4.0 x 0.9 x 0.9 mm duct (Kuhn tetrahedra, 0.1 mm cubes), urine viscosity
1e-3 Pa.s, inlet x = 0 with the profile 16 U y z (1-y)(1-z) (U = 1 mm/s), no-slip walls,
do-nothing outlet x = L. Both use P2-P1 Taylor-Hood and the Laplace viscous form.
scikit-fem: ElementVector(ElementTetP2()) + ElementTetP1, asm(vector_laplace), asm(divergence),
skfem.condense + skfem.solve (its default: scipy spsolve / SuperLU). KidMesh: solve_stokes
with method "auto" (GMRES + AMG at this size) and, for reference, "direct".
Each solver runs in its own subprocess (fair ru_maxrss); tracemalloc peak is reported too.

    .venv/bin/python benchmarks/bench_solver_vs_skfem.py [--cells 40 9 9] [--skip-direct]
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np
import scipy.sparse as sp

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from cfd.fem.manufactured import box_mesh  # noqa: E402
from cfd.fem.space import P2P1Space  # noqa: E402
from cfd.fem.stokes import solve_stokes  # noqa: E402

H = 1e-4                      # cube edge, m
MU, U = 1e-3, 1e-3


def _mesh(cells):
    lengths = tuple(c * H for c in cells)
    pts, tets = box_mesh(tuple(cells), lengths=lengths)
    return pts, tets, lengths


def _profile(x, lengths):
    yy, zz = x[:, 1] / lengths[1], x[:, 2] / lengths[2]
    return 16 * U * yy * (1 - yy) * zz * (1 - zz)


def run_kidmesh(cells, method, out):
    pts, tets, lengths = _mesh(cells)
    t0 = time.perf_counter()
    s = P2P1Space(pts, tets)
    x = s.p2_coords[s.boundary_p2_dofs]
    outlet_only = np.isclose(x[:, 0], lengths[0]) & ~(np.isclose(x[:, 1:], 0) | np.isclose(x[:, 1:], lengths[1:])).any(axis=1)
    dofs = s.boundary_p2_dofs[~outlet_only]
    xd = s.p2_coords[dofs]
    vals = np.zeros((len(dofs), 3))
    inlet = np.isclose(xd[:, 0], 0)
    vals[inlet, 0] = _profile(xd[inlet], lengths)
    t_space = time.perf_counter() - t0
    sol = solve_stokes(s, MU, dofs, vals, method=method, tol=1e-10)
    total = time.perf_counter() - t0
    np.savez(out, u_vertices=sol.velocity[:s.n_vertices], p=sol.pressure)
    return {"assembly_s": t_space + sol.info["assembly_s"], "solve_s": sol.info["solve_s"], "total_s": total,
            "iterations": sol.info["iterations"], "unknowns": sol.info["n_unknowns"], "dofs": s.n_dofs,
            "method": sol.info["method"]}


def run_skfem(cells, out):
    # late: scikit-fem is a test-only (optional) dependency that only this comparison needs
    from skfem import Basis, ElementTetP1, ElementTetP2, ElementVector, MeshTet, asm, condense, solve
    from skfem.models.general import divergence
    from skfem.models.poisson import vector_laplace
    pts, tets, lengths = _mesh(cells)
    t0 = time.perf_counter()
    mesh = MeshTet(pts.T.copy(), tets.T.copy())
    basis = Basis(mesh, ElementVector(ElementTetP2()), intorder=2)
    pbasis = basis.with_element(ElementTetP1())
    a = MU * asm(vector_laplace, basis)
    b = asm(divergence, basis, pbasis)
    k = sp.bmat([[a, -b.T], [-b, None]], format="csr")
    outlet = mesh.facets_satisfying(lambda x: np.isclose(x[0], lengths[0]))
    others = np.setdiff1d(mesh.boundary_facets(), outlet)
    inlet = mesh.facets_satisfying(lambda x: np.isclose(x[0], 0.0))
    d = basis.get_dofs(others).all()
    xfull = np.zeros(k.shape[0])
    ux = basis.get_dofs(inlet).all("u^1")
    xfull[ux] = _profile(basis.doflocs[:, ux].T, lengths)
    rim = basis.get_dofs(np.setdiff1d(others, inlet)).all()
    xfull[rim] = 0.0
    t_asm = time.perf_counter() - t0
    t1 = time.perf_counter()
    sol = solve(*condense(k, np.zeros(k.shape[0]), x=xfull, D=d))
    t_solve = time.perf_counter() - t1
    u = sol[:basis.N]
    p = sol[basis.N:]
    np.savez(out, u_vertices=u[basis.nodal_dofs].T, p=p)
    return {"assembly_s": t_asm, "solve_s": t_solve, "total_s": time.perf_counter() - t0, "iterations": 1,
            "unknowns": int(k.shape[0] - len(d)), "dofs": int(k.shape[0]), "method": "skfem condense + spsolve"}


def child(args):
    tracemalloc.start()
    if args.solver == "skfem":
        rec = run_skfem(args.cells, args.out)
    else:
        rec = run_kidmesh(args.cells, args.solver.split(":")[1], args.out)
    rec["tracemalloc_peak_MiB"] = tracemalloc.get_traced_memory()[1] / 2 ** 20
    rec["maxrss_MiB"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(json.dumps(rec))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--cells", type=int, nargs=3, default=[40, 9, 9])
    ap.add_argument("--solver", help=argparse.SUPPRESS)
    ap.add_argument("--out", help=argparse.SUPPRESS)
    ap.add_argument("--skip-direct", action="store_true", help="skip KidMesh's own direct solve")
    ap.add_argument("--timeout", type=float, default=None, help="wall-clock limit per solver, s")
    ap.add_argument("--solvers", nargs="*", default=None,
                    help="subset of kidmesh:auto skfem kidmesh:direct (default: all)")
    args = ap.parse_args()
    if args.solver:
        return child(args)
    solvers = args.solvers or (["kidmesh:auto", "skfem"] + ([] if args.skip_direct else ["kidmesh:direct"]))
    res, tmp = {}, tempfile.mkdtemp()
    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")
    for name in solvers:
        out = os.path.join(tmp, name.replace(":", "_") + ".npz")
        cmd = [sys.executable, __file__, "--solver", name, "--out", out, "--cells", *map(str, args.cells)]
        t0 = time.perf_counter()
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=args.timeout)
        except subprocess.TimeoutExpired:
            print(f"{name}: did not finish within {args.timeout:.0f} s wall", flush=True)
            continue
        if proc.returncode:
            print(proc.stderr, file=sys.stderr)
            continue
        res[name] = json.loads(proc.stdout.strip().splitlines()[-1])
        res[name]["file"] = out
        print(f"{name}: {json.dumps(res[name])} ({time.perf_counter() - t0:.0f} s wall)", flush=True)
    ref = np.load(res["skfem"]["file"]) if "skfem" in res else None
    pts, _, lengths = _mesh(args.cells)
    inlet, outlet = np.isclose(pts[:, 0], 0), np.isclose(pts[:, 0], lengths[0])
    print(f"mesh: {args.cells} cubes of {H * 1e3:.1f} mm, 6 tets each; python {sys.version.split()[0]}")
    print("| solver | method | unknowns | assembly s | solve s | total s | iterations | tracemalloc peak MiB | max RSS MiB | dp Pa (vertex mean inlet - outlet) | max |u - u_skfem| / max|u| | max |p - p_skfem| / max|p| |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for name, r in res.items():
        d = np.load(r["file"])
        dp = d["p"][inlet].mean() - d["p"][outlet].mean()
        du = dpp = float("nan")
        if ref is not None:
            du = np.abs(d["u_vertices"] - ref["u_vertices"]).max() / np.abs(ref["u_vertices"]).max()
            dpp = np.abs(d["p"] - ref["p"]).max() / np.abs(ref["p"]).max()
        print(f"| {name} | {r['method']} | {r['unknowns']} | {r['assembly_s']:.2f} | {r['solve_s']:.2f} | {r['total_s']:.2f} | "
              f"{r['iterations']} | {r['tracemalloc_peak_MiB']:.0f} | {r['maxrss_MiB']:.0f} | {dp:.6e} | {du:.2e} | {dpp:.2e} |")
    if "skfem" in res and "kidmesh:auto" in res:
        print(f"\nspeed-up total time skfem / kidmesh:auto = {res['skfem']['total_s'] / res['kidmesh:auto']['total_s']:.1f}x; "
              f"solve only = {res['skfem']['solve_s'] / res['kidmesh:auto']['solve_s']:.1f}x; "
              f"RSS ratio = {res['skfem']['maxrss_MiB'] / res['kidmesh:auto']['maxrss_MiB']:.1f}x")


if __name__ == "__main__":
    main()
