"""Steady Navier-Stokes on a ~200k-unknown duct: Picard and Newton iterations and time.

Problem: a 5.0 x 1.2 x 1.2 mm duct (50 x 12 x 12 cubes of 0.1 mm, 6 Kuhn tets each),
urine (mu = 1e-3 Pa.s, rho = 1000 kg/m^3), inlet profile 16 U y z (1-y)(1-z), no-slip walls,
do-nothing outlet; U chosen for Re = rho U D / mu (D = 1.2 mm). Linear solves: the defaults of
`solve_navier_stokes` (GMRES with the block-triangular preconditioner above 3000 unknowns).

    .venv/bin/python benchmarks/bench_navier_stokes.py [--cells 50 12 12] [--re 1 10]
"""
from __future__ import annotations

import argparse
import resource
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from cfd.fem.manufactured import box_mesh  # noqa: E402
from cfd.fem.navier_stokes import solve_navier_stokes  # noqa: E402
from cfd.fem.space import P2P1Space  # noqa: E402
from cfd.fem.stokes import solve_stokes  # noqa: E402

H, MU, RHO = 1e-4, 1e-3, 1000.0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--cells", type=int, nargs=3, default=[50, 12, 12])
    ap.add_argument("--re", type=float, nargs="*", default=[1.0, 10.0])
    ap.add_argument("--method", default="auto")
    ap.add_argument("--with-stokes", action="store_true", help="also solve Stokes for the dp comparison")
    args = ap.parse_args()
    lengths = tuple(c * H for c in args.cells)
    t0 = time.perf_counter()
    s = P2P1Space(*box_mesh(tuple(args.cells), lengths=lengths))
    x = s.p2_coords[s.boundary_p2_dofs]
    outlet_only = np.isclose(x[:, 0], lengths[0]) & ~(np.isclose(x[:, 1:], 0) | np.isclose(x[:, 1:], lengths[1:])).any(axis=1)
    dofs = s.boundary_p2_dofs[~outlet_only]
    xd = s.p2_coords[dofs]
    inlet = np.isclose(xd[:, 0], 0)
    shape = 16 * (xd[inlet, 1] / lengths[1]) * (1 - xd[inlet, 1] / lengths[1]) * \
        (xd[inlet, 2] / lengths[2]) * (1 - xd[inlet, 2] / lengths[2])
    print(f"mesh {args.cells}: {s.n_tets} tets, {s.n_dofs} dofs, space built in {time.perf_counter() - t0:.1f} s")
    print("| Re | U m/s | method | unknowns | Picard | Newton | linear iterations (per step) | assembly s | solve s | final rel. residual | dp NS Pa | dp Stokes Pa |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    pin, pout = np.isclose(s.points[:, 0], 0), np.isclose(s.points[:, 0], lengths[0])
    for re in args.re:
        u0 = re * MU / (RHO * lengths[1])
        vals = np.zeros((len(dofs), 3))
        vals[inlet, 0] = u0 * shape
        sol = solve_navier_stokes(s, MU, RHO, dofs, vals, method=args.method)
        st = solve_stokes(s, MU, dofs, vals, method=args.method) if args.with_stokes else None
        i = sol.info
        per = [h["linear_iterations"] for h in i["history"]]
        dp = sol.pressure[pin].mean() - sol.pressure[pout].mean()
        dps = st.pressure[pin].mean() - st.pressure[pout].mean() if st is not None else float("nan")
        print(f"| {re:g} | {u0:.3e} | {i['method']} | {i['n_unknowns']} | {i['picard_iterations']} | {i['newton_iterations']} | "
              f"{per} | {i['assembly_s']:.1f} | {i['solve_s']:.1f} | {i['relative_residual']:.1e} | {dp:.5e} | {dps:.5e} |", flush=True)
        for h in i["history"]:
            print(f"|   | {h['kind']} | r = {h['relative_residual']:.2e} | du = {h['update']:.2e} | {h['linear_iterations']} its | {h['seconds']:.1f} s |")
    print(f"max RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB")


if __name__ == "__main__":
    main()
