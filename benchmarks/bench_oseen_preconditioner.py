"""One Newton system of a Navier-Stokes flow-rate sweep, solved with variants of the velocity and
pressure parts of the block-triangular preconditioner: which part is the slow one.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_oseen_preconditioner.py --mesh-dir MESHDIR \
        --flow 10 [--variants shipped sd-x2 exact-velocity ...]

The system is the first Newton correction of the sweep's continuation at --flow mL/min: the
Navier-Stokes solution at half that inflow (solved here first, `kidmesh solve`'s defaults: 0.002
Pa.s, 1050 kg/m^3, inflow split by area, zero-pressure outlet) scaled to --flow. Each variant is
GMRES (the shipped `krylov.gmres`, restart 400) to a relative residual of 1e-5, the corrections'
tolerance (`solver_options.ETA_MAX`). Variants:
- shipped: one Ruge-Stuben V-cycle per velocity component on mu K + rho C + streamline
  diffusion (`assembly.streamline_diffusion_p2`), LSC for the pressure;
- sd-xF: the same with the streamline-diffusion term scaled by F (sd-x2: the full longest edge
  as the element length, the code before 2026-12-25);
- exact-velocity: the velocity block solved by SuperLU (the whole Newton block, couplings
  included), LSC: what the pressure approximation alone costs;
- exact-velocity-pcd: the same with PCD for the pressure;
- recycled: the shipped preconditioner, the system solved three times, each solve handed the
  slow modes of the one before (`krylov.SlowModes`).
Prints one Markdown row per variant: Krylov iterations, the relative residual after 25, 50 and
100 of them, and seconds (wall, preconditioner set-up included).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from cfd.boundary_conditions import Inflow, build_dirichlet  # noqa: E402
from cfd.fem import assembly as asm  # noqa: E402
from cfd.fem.krylov import SlowModes, gmres  # noqa: E402
from cfd.fem.linear_solvers import AMGCycle, BlockTriangularPreconditioner, LSCSchurInverse  # noqa: E402
from cfd.fem.navier_stokes import _residual, solve_navier_stokes  # noqa: E402
from cfd.fem.space import P2P1Space  # noqa: E402
from cfd.fem.stokes import SaddlePointSystem  # noqa: E402
from cfd.meshdir import read_mesh_dir  # noqa: E402

MU, RHO, TOL = 0.002, 1050.0, 1e-5
VARIANTS = ("shipped", "sd-x2", "sd-x0.7", "exact-velocity", "exact-velocity-pcd", "recycled")


class NewtonSystem:
    """The reduced Newton system at the velocity w (n_p2, 3) m/s and its preconditioner parts."""

    def __init__(self, space: P2P1Space, dofs: np.ndarray, values: np.ndarray, u: np.ndarray, p: np.ndarray):
        self.space = space
        self.system = system = SaddlePointSystem(space, MU, dofs, values)
        y = system.pack(u, p, np.zeros(system.n_s))
        self.w = w = system.expand_raw(y)[0].reshape(3, -1).T
        self.c = asm.convection_matrix(space, w, RHO)
        oseen = system.A + sp.block_diag([self.c, self.c, self.c], format="csr")
        jac = oseen + asm.newton_matrix(space, w, RHO)
        self.rhs = _residual(system, oseen, system.load(None), y)
        self.F_ff = jac[system.free][:, system.free].tocsr()
        self.matrix = system.reduced_matrix(self.F_ff)
        fn = system.free_nodes
        self.kc = (MU * system.K[fn][:, fn] + self.c[fn][:, fn]).tocsr()
        self.sd = asm.streamline_diffusion_p2(space, w, MU, RHO)[fn][:, fn].tocsr()
        self.coupling = sp.hstack([system.B_f.T, system.C_f]).tocsr()
        self.lsc = LSCSchurInverse(system.B_f, self.F_ff, np.tile(system.mass_p2_diag[fn], 3))

    def amg_velocity(self, sd_scale: float):
        cycle = AMGCycle((self.kc + sd_scale * self.sd).tocsr(), symmetric=False)
        nf = self.system.nf
        return lambda r: np.concatenate([cycle(r[a * nf:(a + 1) * nf]) for a in range(3)])

    def exact_velocity(self):
        return spla.splu(self.F_ff.tocsc()).solve

    def preconditioner(self, velocity, pressure):
        extra = np.zeros(self.coupling.shape[1] - self.space.n_vertices)
        return BlockTriangularPreconditioner(velocity, self.coupling,
                                             np.concatenate([MU / self.system.mp_diag, extra]),
                                             pressure_schur_inverse=pressure, n_pressure=self.space.n_vertices)

    def solve(self, prec, slow_modes=None):
        return gmres(self.matrix.__matmul__, self.rhs, prec, tol=TOL, restart=400, maxiter=1500,
                     slow_modes=slow_modes)


def run(ns: NewtonSystem, variant: str) -> str:
    t0 = time.perf_counter()
    if variant == "recycled":
        prec, slow, its = ns.preconditioner(ns.amg_velocity(1.0), ns.lsc), SlowModes(), []
        for _ in range(3):
            its.append(ns.solve(prec, slow).iterations)
        return f"| {variant} | {' / '.join(map(str, its))} | | | | {time.perf_counter() - t0:.1f} |"
    if variant.startswith("sd-x"):
        prec = ns.preconditioner(ns.amg_velocity(float(variant[4:])), ns.lsc)
    elif variant == "shipped":
        prec = ns.preconditioner(ns.amg_velocity(1.0), ns.lsc)
    elif variant == "exact-velocity":
        prec = ns.preconditioner(ns.exact_velocity(), ns.lsc)
    elif variant == "exact-velocity-pcd":
        prec = ns.preconditioner(ns.exact_velocity(), ns.system.pcd_inverse(ns.w, RHO))
    else:
        raise SystemExit(f"unknown variant {variant!r}; one of {VARIANTS}")
    res = ns.solve(prec)
    at = [f"{res.residuals[k - 1]:.1e}" if len(res.residuals) >= k else "-" for k in (25, 50, 100)]
    its = f"{res.iterations}" + ("" if res.converged else " (not converged)")
    return f"| {variant} | {its} | {' | '.join(at)} | {time.perf_counter() - t0:.1f} |"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--mesh-dir", type=Path, required=True)
    ap.add_argument("--flow", type=float, default=10.0, help="mL/min")
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=VARIANTS)
    args = ap.parse_args()
    mesh = read_mesh_dir(args.mesh_dir)
    space = P2P1Space(mesh.points_mm * 1e-3, mesh.tets)
    half = build_dirichlet(space, mesh, Inflow.from_user(args.flow / 2, None))
    t0 = time.process_time()
    state = solve_navier_stokes(space, MU, RHO, half.dofs, half.values, method="gmres")
    print(f"mesh {args.mesh_dir}: {space.n_tets} tetrahedra; the Navier-Stokes solution at {args.flow / 2:g} "
          f"mL/min took {time.process_time() - t0:.1f} CPU s, scaled by 2 to {args.flow:g} mL/min\n")
    bc = build_dirichlet(space, mesh, Inflow.from_user(args.flow, None))
    ns = NewtonSystem(space, bc.dofs, bc.values, 2.0 * state.velocity, 2.0 * state.pressure)
    print("| variant | Krylov iterations to 1e-5 | after 25 | after 50 | after 100 | s |")
    print("|---|---|---|---|---|---|")
    for variant in args.variants:
        print(run(ns, variant), flush=True)


if __name__ == "__main__":
    main()
