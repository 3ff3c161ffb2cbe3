"""Navier-Stokes against Stokes on one patient mesh, at several inflows: cold starts and the
flow-rate sweep's continuation, each timed beside the Stokes solve of the same mesh.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_ns_vs_stokes.py --mesh-dir MESHDIR \
        [--flows 1 5 10 20] [--max-picard N]

The systems are those `kidmesh solve` builds with its defaults (inflow split over the inlets by
area with parabolic profiles, 0.002 Pa.s, 1050 kg/m^3, zero-pressure outlet, GMRES with the
block-triangular preconditioner). Per inflow, lowest first:
- Stokes: `solve_stokes` to the relative residual 1e-8 (the driver's Stokes solve);
- cold: `solve_navier_stokes` from the Stokes solution with the driver's Picard cap
  (`cfd.solve.NS_MAX_PICARD`, or --max-picard) to its newton_tol;
- continued: from the previous inflow's Navier-Stokes solution scaled to this inflow (what the
  workflow's flow-rate sweep does, `kidmesh solve --initial-guess`); none for the first inflow.
CPU seconds (`time.process_time`) of each solve, assembly included, mesh reading and post-
processing excluded; the Krylov iterations; the pressure drop (`summarize_flow`). Prints
Markdown: the table, then each Navier-Stokes solve's steps.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from cfd.boundary_conditions import Inflow, build_dirichlet  # noqa: E402
from cfd.fem.navier_stokes import solve_navier_stokes  # noqa: E402
from cfd.fem.solver_options import NonlinearOptions  # noqa: E402
from cfd.fem.space import P2P1Space  # noqa: E402
from cfd.fem.stokes import FlowSolution, solve_stokes  # noqa: E402
from cfd.flow_quantities import summarize_flow  # noqa: E402
from cfd.meshdir import read_mesh_dir  # noqa: E402
from cfd.solve import NS_MAX_PICARD  # noqa: E402

MU, RHO = 0.002, 1050.0


def timed(solve):
    t0 = time.process_time()
    sol = solve()
    return sol, time.process_time() - t0


def steps(sol) -> str:
    return ", ".join(f"{h['kind']} {h['linear_iterations']}" for h in sol.info["history"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--mesh-dir", type=Path, required=True)
    ap.add_argument("--flows", type=float, nargs="+", default=[1.0, 5.0, 10.0, 20.0], help="mL/min")
    ap.add_argument("--max-picard", type=int, default=NS_MAX_PICARD, help="Picard cap of the cold starts")
    args = ap.parse_args()
    mesh = read_mesh_dir(args.mesh_dir)
    space = P2P1Space(mesh.points_mm * 1e-3, mesh.tets)
    nonlinear = NonlinearOptions(max_picard=args.max_picard)
    print(f"mesh {args.mesh_dir}: {space.n_tets} tetrahedra, {space.n_dofs} dofs; cold starts with at most "
          f"{args.max_picard} Picard steps\n")
    print("| mL/min | Stokes CPU s (its) | NS cold CPU s (its) | cold / Stokes | NS continued CPU s (its) "
          "| continued / Stokes | dp Stokes Pa | dp NS Pa | NS / Stokes - 1 | dp continued - cold, relative |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    previous: tuple[float, FlowSolution] | None = None
    details = []
    for q in sorted(args.flows):
        bc = build_dirichlet(space, mesh, Inflow.from_user(q, None))

        def dp(sol) -> float:
            return summarize_flow(space, mesh, sol.velocity, sol.pressure, MU, RHO)[0]["pressure_drop_Pa"]

        st, t_st = timed(lambda: solve_stokes(space, MU, bc.dofs, bc.values, method="gmres"))
        cold, t_cold = timed(lambda: solve_navier_stokes(space, MU, RHO, bc.dofs, bc.values, method="gmres",
                                                         nonlinear=nonlinear))
        cont_cell = "- | -"
        cont_dp = "-"
        if previous is not None:
            q0, sol0 = previous
            guess = FlowSolution(velocity=sol0.velocity * q / q0, pressure=sol0.pressure * q / q0, info={})
            cont, t_cont = timed(lambda: solve_navier_stokes(space, MU, RHO, bc.dofs, bc.values, method="gmres",
                                                             initial_guess=guess))
            cont_cell = f"{t_cont:.1f} ({cont.info['iterations']}) | {t_cont / t_st:.1f}"
            cont_dp = f"{dp(cont) / dp(cold) - 1:.1e}"
            details.append((q, "continued", cont, t_cont))
        details.append((q, "cold", cold, t_cold))
        dp_st, dp_ns = dp(st), dp(cold)
        print(f"| {q:g} | {t_st:.1f} ({st.info['iterations']}) | {t_cold:.1f} ({cold.info['iterations']}) | "
              f"{t_cold / t_st:.1f} | {cont_cell} | {dp_st:.6g} | {dp_ns:.8g} | {dp_ns / dp_st - 1:+.1%} | {cont_dp} |",
              flush=True)
        previous = (q, cold)
    print("\n| mL/min | start | CPU s | steps (kind, Krylov iterations) | final relative residual |")
    print("|---|---|---|---|---|")
    for q, start, sol, t in details:
        print(f"| {q:g} | {start} | {t:.1f} | {steps(sol)} | {sol.info['relative_residual']:.1e} |")


if __name__ == "__main__":
    main()
