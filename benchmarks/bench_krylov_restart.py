"""Restarted Krylov solves of one large Stokes system: the shipped GMRES (fixed right
preconditioning, basis V only, corrections kept across restarts) against the earlier flexible
GMRES's restart length without recycling, and scipy's GCROT(m, k) at the flexible memory.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_krylov_restart.py --mesh-dir MESHDIR \
        [--variants previous shipped scipy] [--maxiter 3000]

The system is the one `kidmesh solve` builds with its defaults (Stokes, 1 mL/min split over the
inlets by area with parabolic profiles, 0.002 Pa.s, zero-pressure outlet), preconditioned by the
same block-triangular AMG / least-squares-commutator operator for every variant:
- previous: GMRES with the restart the flexible GMRES had (2 GiB for V and Z, so half the
  rows; at least 100) and no recycling. With a fixed preconditioner flexible GMRES and right-
  preconditioned GMRES build the same iterates, so this is the earlier solver's convergence;
- shipped: `krylov.gmres` as `SaddlePointSystem.solve_iterative` calls it
  (`restart_for`, RECYCLED_CORRECTIONS);
- scipy: scipy.sparse.linalg.gcrotmk (flexible GCROT(m, k), Hicken and Zingg 2010) with m the
  previous restart and k = 20.
Per variant: matrix-vector products, whether the relative residual reached 1e-8, the true
relative residual ||b - A x|| / ||b||, wall seconds and the rows of n doubles the method keeps.
Prints Markdown.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import scipy.sparse.linalg as spla

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from cfd.boundary_conditions import Inflow, build_dirichlet  # noqa: E402
from cfd.fem import krylov as ls  # noqa: E402
from cfd.fem.space import P2P1Space  # noqa: E402
from cfd.fem.stokes import SaddlePointSystem  # noqa: E402
from cfd.meshdir import read_mesh_dir  # noqa: E402

TOL = 1e-8
SCIPY_K = 20


def previous_restart(n: int) -> int:
    """The flexible GMRES's restart: 2 GiB for both V and Z rows, within [100, 500]."""
    return int(np.clip(ls.RESTART_MEMORY_BYTES // (16 * n), ls.MIN_RESTART, ls.MAX_RESTART))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--mesh-dir", type=Path, required=True)
    ap.add_argument("--variants", nargs="+", default=["previous", "shipped", "scipy"],
                    choices=["previous", "shipped", "scipy"])
    ap.add_argument("--maxiter", type=int, default=3000,
                    help="matrix-vector products per variant (scipy: this over m cycles)")
    args = ap.parse_args()

    mesh = read_mesh_dir(args.mesh_dir)
    space = P2P1Space(mesh.points_mm * 1e-3, mesh.tets)
    bc = build_dirichlet(space, mesh, Inflow.from_user(1.0, None))
    system = SaddlePointSystem(space, 0.002, bc.dofs, bc.values)
    viscous = (system.mu * system.K[system.free_nodes][:, system.free_nodes]).tocsr()
    F_ff = system.A[system.free][:, system.free].tocsr()
    rhs = system.reduced_rhs(system.A, system.load(None))
    mat = system.reduced_matrix(F_ff)
    prec = system.block_triangular_preconditioner(F_ff, [viscous] * 3)
    n = len(rhs)
    bnorm = float(np.linalg.norm(rhs))
    print(f"{args.mesh_dir}: {len(mesh.tets)} tetrahedra, {n} unknowns, schur {system.schur_kind()}\n")
    print("| variant | restart m | kept k | rows of n kept | products | reached 1e-8 | true rel. residual | wall s |")
    print("|---|---|---|---|---|---|---|---|")
    for variant in args.variants:
        count = [0]

        def product(v, count=count):
            count[0] += 1
            return mat @ v

        t0 = time.perf_counter()
        if variant == "scipy":
            m, k = previous_restart(n), SCIPY_K
            rows = 2 * (m + k) + 1          # V and Z of its first, longest cycle (m + k steps)
            x, _ = spla.gcrotmk(spla.LinearOperator(mat.shape, matvec=product), rhs, rtol=TOL,
                                maxiter=max(1, args.maxiter // m),      # its maxiter counts cycles
                                M=spla.LinearOperator(mat.shape, matvec=prec), m=m, k=k)
            done = None
        else:
            m = previous_restart(n) if variant == "previous" else ls.restart_for(n)
            k = 0 if variant == "previous" else ls.RECYCLED_CORRECTIONS
            rows = m + 1 + 2 * k
            res = ls.gmres(product, rhs, prec, tol=TOL, restart=m, maxiter=args.maxiter, recycle=k)
            x, done = res.x, res.converged
        wall = time.perf_counter() - t0
        true = float(np.linalg.norm(rhs - mat @ x)) / bnorm
        reached = (true <= 1.01 * TOL) if done is None else done
        print(f"| {variant} | {m} | {k} | {rows} | {count[0]} | {'yes' if reached else 'no'} | {true:.2e} | {wall:.0f} |",
              flush=True)


if __name__ == "__main__":
    main()
