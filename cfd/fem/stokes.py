"""Steady Stokes flow with Taylor-Hood P2-P1 elements.

    -div(mu grad u) + grad p = f,   div u = 0   in Omega
    u = g on the Dirichlet dofs; do-nothing (mu du/dn - p n = 0 with the default "laplace"
    viscous form, (2 mu eps(u) - p I) n = 0 with "symmetric") on every other boundary part;
    resistance outlets: traction = -R Q n with Q = int_outlet u . n.

Unknown layout (documented contract): velocity dofs are *blocked*, [u_x | u_y | u_z] over the
n_p2 P2 nodes, then the n_vertices P1 pressures; the returned arrays are velocity (n_p2, 3)
and pressure (n_vertices,). Dirichlet dofs are eliminated (the solved system holds only free
velocity dofs).

Resistance outlets are added as one extra unknown per outlet, the outlet pressure s = R Q
(Pa): rows  A u + B^T p + c s = f  and  c^T u - s / R = 0, with c = int_outlet phi n. This keeps
the matrix sparse and symmetric (eliminating s would give the dense rank-one term R c c^T).

Pressure null space: with Dirichlet data on the whole boundary the pressure is fixed only up
to a constant. Then (pressure_nullspace=True, or "auto" when every boundary P2 dof is
Dirichlet and there is no resistance outlet) the discrete continuity right-hand side is
projected onto the range (its mean removed; this absorbs the O(h^k) discrete flux mismatch
of interpolated boundary data), one pressure is pinned in the direct solve (the Krylov
solvers work on the consistent singular system as is), and the result is shifted to zero
volume mean.

Solvers: "direct" SuperLU; "minres" block-diagonal preconditioner blkdiag(AMG(A_aa),
mu diag(Mp)^-1, outlet Schur); "gmres" GMRES with the block upper-triangular version of
the same blocks; "auto" = direct up to DIRECT_MAX_UNKNOWNS, gmres above. The viscous
block is mu K per component (laplace form), so one Ruge-Stuben hierarchy serves all three.
The iterative settings are a `solver_options.KrylovOptions` value given to the system when it
is built; what changes from one solve to the next (the convecting velocity of PCD, whether an
unconverged iterate may be returned) is an argument of the solve.
"""
from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.sparse as sp

from foundation.errors import ComputationError, InputError
from foundation.values import positive_finite

from . import assembly as asm
from .krylov import RECYCLED_CORRECTIONS, SlowModes, gmres, restart_for
from .linear_solvers import (AMGCycle, BlockTriangularPreconditioner, LSCSchurInverse, PCDSchurInverse,
                             StokesBlockPreconditioner, direct_solve, minres)
from .solver_options import KrylovOptions
from .space import P2P1Space

DIRECT_MAX_UNKNOWNS = 3_000
"""method="auto" uses the sparse direct solver (SuperLU) up to this many unknowns and GMRES
with the block-triangular AMG / pressure-mass preconditioner above (the crossover:
benchmarks/results_solver.md, section 3)."""

METHODS = ("auto", "direct", "minres", "gmres")

DEFAULT_TOL = 1e-8
"""Default relative residual of the Krylov solves (Stokes, and each Picard / Newton correction):
the reported pressure drop and wall shear stress then agree with a much tighter solve far below
the discretisation error (benchmarks/results_solve.md, "Tolerance")."""


@dataclass
class FlowSolution:
    """velocity (n_p2, 3) m/s at the P2 nodes; pressure (n_vertices,) Pa at the vertices.

    info: method, iterations, residual_history, relative_residual, assembly_s, solve_s,
    n_dofs (3 n_p2 + n_vertices), n_unknowns (solved after Dirichlet elimination), and
    outlet_pressures_Pa / outlet_flows_m3_s for resistance outlets.
    """

    velocity: np.ndarray
    pressure: np.ndarray
    info: dict[str, Any] = field(default_factory=dict)


class SaddlePointSystem:
    """The constant parts of a Taylor-Hood flow problem after Dirichlet elimination.

    Holds the scalar P2 stiffness K, the viscous block A, the divergence B, the pressure
    mass Mp, the outlet vectors and the index maps; builds and solves reduced systems
    [[F_ff, B_f^T, C_f], [B_f, 0, 0], [C_f^T, 0, -1/R]] for any velocity block F (Stokes,
    Oseen, Newton). `krylov` sets how the iterative solves work; the AMG hierarchies built on
    the way are cached privately.
    """

    def __init__(self, space: P2P1Space, mu: float, dirichlet_dofs: np.ndarray,
                 dirichlet_values: np.ndarray, *, outlet_resistances: Sequence = (),
                 pressure_nullspace: bool | str = "auto", viscous_form: str = "laplace",
                 krylov: KrylovOptions | None = None) -> None:
        t0 = time.perf_counter()
        self.space = space
        self.krylov = KrylovOptions() if krylov is None else krylov
        self.mu = positive_finite(mu, "viscosity mu (Pa.s)")
        if viscous_form not in asm.VISCOUS_FORMS:
            raise InputError(f"viscous_form must be one of {asm.VISCOUS_FORMS}, got {viscous_form!r}")
        self.viscous_form = viscous_form
        n2 = space.n_p2
        dofs = np.asarray(dirichlet_dofs, dtype=np.int64).ravel()
        vals = np.asarray(dirichlet_values, dtype=np.float64).reshape(-1, 3)
        if len(dofs) != len(vals):
            raise InputError(f"dirichlet_dofs ({len(dofs)}) and dirichlet_values ({len(vals)}) differ in length")
        if len(dofs) and (dofs.min() < 0 or dofs.max() >= n2):
            raise InputError(f"dirichlet dofs must lie in [0, {n2}), got range [{dofs.min()}, {dofs.max()}]")
        if not np.all(np.isfinite(vals)):
            raise InputError("dirichlet values contain NaN or infinite velocities")
        uniq, first = np.unique(dofs, return_index=True)
        # the same dof may come from two faces (rim of an inlet): it must carry one value
        spread = np.zeros((len(uniq), 3))
        if len(dofs) != len(uniq):
            inv = np.searchsorted(uniq, dofs)
            for a in range(3):
                hi = np.full(len(uniq), -np.inf)
                lo = np.full(len(uniq), np.inf)
                np.maximum.at(hi, inv, vals[:, a])
                np.minimum.at(lo, inv, vals[:, a])
                spread[:, a] = hi - lo
            scale = max(float(np.abs(vals).max()), 1e-300)
            bad = np.flatnonzero(spread.max(axis=1) > 1e-12 * scale)
            if len(bad):
                raise InputError(f"{len(bad)} Dirichlet dofs are given conflicting values, first dof {uniq[bad[0]]}")
        self.fixed_nodes = uniq
        self.fixed_values = vals[first]
        free_nodes = np.setdiff1d(np.arange(n2), uniq, assume_unique=True)
        self.free_nodes = free_nodes
        self.nf = len(free_nodes)
        self.free = np.concatenate([free_nodes + a * n2 for a in range(3)])
        self.fixed = np.concatenate([uniq + a * n2 for a in range(3)])
        self.u_fixed = self.fixed_values.T.ravel()            # blocked order matching self.fixed

        self.K = asm.stiffness_p2(space)
        self.A = asm.viscous_matrix(space, self.mu, viscous_form, stiffness=self.K)
        self.B = asm.divergence_matrix(space)
        self.Mp = asm.pressure_mass(space)

        outlets_c, resist = [], []
        for entry in outlet_resistances:
            try:
                tris, r = entry
            except (TypeError, ValueError):
                raise InputError("outlet_resistances entries must be (triangles (K, 3), R Pa.s/m^3)") from None
            r = float(r)
            if not np.isfinite(r) or r < 0:
                raise InputError(f"outlet resistance must be finite and >= 0 Pa.s/m^3, got {r!r}")
            try:
                c = asm.face_normal_integrals(space, tris)
            except KeyError as err:
                raise InputError(f"outlet triangles are not boundary faces of the mesh: {err}") from None
            outlets_c.append(c.T.ravel())                     # blocked (3 n_p2,)
            resist.append(r)
        self.resistances = np.array(resist)
        self.C_full = (sp.csr_matrix(np.array(outlets_c).T) if outlets_c
                       else sp.csr_matrix((3 * n2, 0)))
        self.n_s = self.C_full.shape[1]
        # a zero resistance is a do-nothing outlet: s = 0, keep it out of the system
        self._active_s = np.flatnonzero(self.resistances > 0)

        if pressure_nullspace == "auto":
            natural = np.setdiff1d(space.boundary_p2_dofs, uniq, assume_unique=True)
            self.nullspace = len(natural) == 0 and self.n_s == 0
        elif isinstance(pressure_nullspace, (bool, np.bool_)):
            self.nullspace = bool(pressure_nullspace)
        else:
            raise InputError(f"pressure_nullspace must be True, False or 'auto', got {pressure_nullspace!r}")

        self.B_f = self.B[:, self.free].tocsr()
        self.B_D = self.B[:, self.fixed].tocsr()
        ca = self.C_full[:, self._active_s].tocsr()
        self.C_f = ca[self.free].tocsr()
        self.C_D = ca[self.fixed].tocsr()
        self.s_diag = -1.0 / self.resistances[self._active_s] if len(self._active_s) else np.zeros(0)
        self.mp_diag = self.Mp.diagonal()
        self._velocity_cycles = None
        self._lsc_cycle = None
        self._pcd_cycle = None
        self._mass_p2_diag = None
        self._outflow = None
        self.assembly_s = time.perf_counter() - t0

    @property
    def mass_p2_diag(self) -> np.ndarray:
        if self._mass_p2_diag is None:
            self._mass_p2_diag = asm.mass_p2(self.space).diagonal()
        return self._mass_p2_diag

    @property
    def outflow_vertices(self) -> np.ndarray:
        """(N,) bool: vertices of the natural-boundary triangles (those with a free P2 dof:
        do-nothing and resistance outlets), where PCD puts its Dirichlet pressure condition.
        Enclosed flow has none; then one vertex is marked, to make the PCD Laplacian regular."""
        if self._outflow is None:
            tri = self.space.boundary_triangles
            fixed = np.zeros(self.space.n_p2, dtype=bool)
            fixed[self.fixed_nodes] = True
            natural = ~fixed[self.space.face_p2(tri)].all(axis=1)
            mask = np.zeros(self.space.n_vertices, dtype=bool)
            mask[tri[natural].ravel()] = True
            if not mask.any():
                mask[0] = True
            self._outflow = mask
        return self._outflow

    def pcd_inverse(self, convecting_velocity: np.ndarray, density: float) -> PCDSchurInverse:
        """PCD Schur inverse for convection by the P2 velocity (n_p2, 3) m/s at density kg/m^3
        (the pressure Laplacian cycle is kept from one call to the next)."""
        w = np.asarray(convecting_velocity, dtype=np.float64).reshape(self.space.n_p2, 3)
        out = self.outflow_vertices
        if self._pcd_cycle is None:
            self._pcd_cycle = PCDSchurInverse.laplacian_cycle(asm.stiffness_p1(self.space), out)
        conv = asm.convection_p1(self.space, w, density) + asm.inflow_robin_p1(self.space, w, density)
        return PCDSchurInverse(self.Mp, conv, self.mu, out, self._pcd_cycle)

    # ------------------------------------------------------------------ sizes
    @property
    def n_unknowns(self) -> int:
        return len(self.free) + self.space.n_vertices + len(self._active_s)

    def choose(self, method: str, symmetric: bool) -> str:
        if method not in METHODS:
            raise InputError(f"method must be one of {METHODS}, got {method!r}")
        if method == "auto":
            # above the crossover: GMRES with the block-triangular preconditioner, also for
            # Stokes, where it needs fewer iterations than block-diagonal MINRES
            # (benchmarks/results_solver.md, section 4); MINRES stays selectable
            return "direct" if self.n_unknowns <= DIRECT_MAX_UNKNOWNS else "gmres"
        if method == "minres" and not symmetric:
            return "gmres"
        return method

    # ------------------------------------------------------------------ pieces
    def load(self, body_force: Callable | None) -> np.ndarray:
        """Blocked (3 n_p2,) load vector of a body force (N/m^3), zero when None."""
        if body_force is None:
            return np.zeros(3 * self.space.n_p2)
        try:
            f = asm.load_vector(self.space, body_force)
        except ValueError as err:
            raise InputError(str(err)) from None
        return f.T.ravel()

    def reduced_rhs(self, F: sp.spmatrix, f_full: np.ndarray) -> np.ndarray:
        """Right-hand side of the reduced system for velocity block F (3 n_p2 square) and load."""
        uD = self.u_fixed
        ru = f_full[self.free] - F[self.free][:, self.fixed] @ uD
        rp = -(self.B_D @ uD)
        if self.nullspace:
            rp = rp - rp.mean()
        rs = -(self.C_D.T @ uD)
        return np.concatenate([ru, rp, rs])

    def reduced_matrix(self, F_ff: sp.spmatrix) -> sp.csr_matrix:
        np_ = self.space.n_vertices
        ns = len(self._active_s)
        return sp.bmat([[F_ff, self.B_f.T, self.C_f],
                        [self.B_f, sp.csr_matrix((np_, np_)), None],
                        [self.C_f.T, None, sp.diags(self.s_diag) if ns else None]], format="csr")

    def expand_raw(self, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Reduced vector -> (blocked velocity (3 n_p2,), pressure (N,), active outlet pressures)."""
        nfree, np_ = len(self.free), self.space.n_vertices
        u = np.empty(3 * self.space.n_p2)
        u[self.free] = y[:nfree]
        u[self.fixed] = self.u_fixed
        return u, y[nfree:nfree + np_], y[nfree + np_:]

    def expand(self, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Reduced solution -> (velocity (n_p2, 3), pressure (N,), outlet pressures (n_s,))."""
        n2, nfree, np_ = self.space.n_p2, len(self.free), self.space.n_vertices
        u = np.empty(3 * n2)
        u[self.free] = y[:nfree]
        u[self.fixed] = self.u_fixed
        p = y[nfree:nfree + np_].copy()
        if self.nullspace:
            ones = np.ones(np_)
            p -= (ones @ (self.Mp @ p)) / (ones @ (self.Mp @ ones))
        s = np.zeros(self.n_s)
        s[self._active_s] = y[nfree + np_:]
        return u.reshape(3, n2).T.copy(), p, s

    def outlet_flows(self, velocity: np.ndarray) -> np.ndarray:
        """(n_s,) flux int u . n through each resistance outlet (m^3/s)."""
        return self.C_full.T @ velocity.T.ravel()

    # ------------------------------------------------------------------ solves
    def solve_direct(self, F_ff: sp.spmatrix, rhs: np.ndarray) -> tuple[np.ndarray, dict]:
        mat = self.reduced_matrix(F_ff)
        keep = None
        if self.nullspace:
            pin = len(self.free)                               # the first pressure unknown
            keep = np.delete(np.arange(mat.shape[0]), pin)
            mat = mat[keep][:, keep]
            rhs_k = rhs[keep]
        else:
            rhs_k = rhs
        try:
            y_k = direct_solve(mat, rhs_k)
        except RuntimeError as err:
            raise ComputationError(f"sparse direct solve failed: {err} (check the boundary "
                                   "conditions: is the pressure determined?)") from None
        if keep is not None:
            y = np.zeros(len(rhs))
            y[keep] = y_k
        else:
            y = y_k
        return y, {"iterations": 1, "residual_history": []}

    def schur_kind(self) -> str:
        """The GMRES pressure Schur approximation in use: "auto" means the least-squares
        commutator (LSC) when the pressure is determined by a natural (do-nothing) boundary and
        mu^-1 diag(Mp) for enclosed flow; behind a long, thin outlet the inf-sup constant is
        small and diag(Mp) stalls where LSC converges (benchmarks/results_solve.md)."""
        if self.krylov.schur != "auto":
            return self.krylov.schur
        return "mass" if self.nullspace else "lsc"

    def velocity_cycles(self, F_ff: sp.spmatrix, symmetric: bool, diag_blocks=None) -> list:
        """AMG V-cycles for the three diagonal component blocks (one hierarchy when they agree).

        With krylov.reuse_velocity_amg the first hierarchy built is kept for every later solve
        (the Picard / Newton steps of a low-Reynolds Navier-Stokes solve change F little)."""
        if self.krylov.reuse_velocity_amg and self._velocity_cycles is not None:
            return self._velocity_cycles
        cycles = self._build_velocity_cycles(F_ff, symmetric, diag_blocks)
        if self.krylov.reuse_velocity_amg:
            self._velocity_cycles = cycles
        return cycles

    def _build_velocity_cycles(self, F_ff: sp.spmatrix, symmetric: bool, diag_blocks=None) -> list:
        nf = self.nf
        if diag_blocks is None:
            diag_blocks = [F_ff[a * nf:(a + 1) * nf, a * nf:(a + 1) * nf] for a in range(3)]
        cycles, cache = [], {}
        for blk in diag_blocks:
            if id(blk) not in cache:
                cache[id(blk)] = AMGCycle(blk, symmetric=symmetric)
            cycles.append(cache[id(blk)])
        return cycles

    def _s_schur_inverse(self, cycles) -> np.ndarray:
        """1 / |1/R + c^T F^-1 c| for each active outlet, c^T F^-1 c from one V-cycle."""
        if not len(self._active_s):
            return np.zeros(0)
        nf = self.nf
        out = []
        for j in range(self.C_f.shape[1]):
            c = self.C_f[:, j].toarray().ravel()
            fc = np.concatenate([cycles[a](c[a * nf:(a + 1) * nf]) for a in range(3)])
            out.append(1.0 / (abs(self.s_diag[j]) + abs(c @ fc)))
        return np.array(out)

    def _pressure_schur_inverse(self, F_ff: sp.spmatrix, convecting_velocity: np.ndarray | None,
                                density: float):
        """The GMRES pressure Schur inverse (None: mu^-1 diag(Mp), applied as a diagonal)."""
        kind = self.schur_kind()
        if kind == "pcd" and convecting_velocity is None:      # no convection (Stokes step)
            kind = "mass" if self.nullspace else "lsc"
        if kind == "pcd":
            return self.pcd_inverse(convecting_velocity, density)
        if kind == "lsc":
            q = np.tile(self.mass_p2_diag[self.free_nodes], 3)
            pschur = LSCSchurInverse(self.B_f, F_ff, q, cycle=self._lsc_cycle)
            self._lsc_cycle = pschur.cycle      # B Q^-1 B^T is the same for every F
            return pschur
        return None

    def block_triangular_preconditioner(self, F_ff: sp.spmatrix, diag_blocks=None,
                                        convecting_velocity: np.ndarray | None = None,
                                        density: float = 0.0) -> BlockTriangularPreconditioner:
        """The GMRES preconditioner of the reduced system with velocity block F_ff: AMG V-cycles
        on the velocity components (on `diag_blocks`, default those of F_ff), the pressure Schur
        approximation of `schur_kind` (PCD given the convecting velocity (n_p2, 3) m/s and
        density kg/m^3), and the outlet-pressure Schur diagonal."""
        cycles = self.velocity_cycles(F_ff, False, diag_blocks)
        coupling = sp.hstack([self.B_f.T, self.C_f]).tocsr()     # the columns of p and s
        vel = StokesBlockPreconditioner(cycles, self.nf, np.zeros(0)).apply_velocity
        pschur = self._pressure_schur_inverse(F_ff, convecting_velocity, density)
        return BlockTriangularPreconditioner(vel, coupling,
                                             np.concatenate([self.mu / self.mp_diag, self._s_schur_inverse(cycles)]),
                                             pressure_schur_inverse=pschur, n_pressure=self.space.n_vertices)

    def solve_iterative(self, F_ff: sp.spmatrix, rhs: np.ndarray, method: str, tol: float, maxiter: int,
                        diag_blocks=None, *, convecting_velocity: np.ndarray | None = None, density: float = 0.0,
                        accept_partial: bool = False, slow_modes: SlowModes | None = None) -> tuple[np.ndarray, dict]:
        """MINRES (method "minres") or GMRES on the reduced system; see `solve_reduced`."""
        mat = self.reduced_matrix(F_ff)
        t0 = time.perf_counter()
        progress = self.krylov.progress
        if method == "minres":
            cycles = self.velocity_cycles(F_ff, True, diag_blocks)
            prec = StokesBlockPreconditioner(cycles, self.nf, self.mu / self.mp_diag, self._s_schur_inverse(cycles))
            setup_s = time.perf_counter() - t0
            res = minres(mat.__matmul__, rhs, prec, tol=tol, maxiter=maxiter, progress=progress)
        else:
            prec = self.block_triangular_preconditioner(F_ff, diag_blocks, convecting_velocity, density)
            setup_s = time.perf_counter() - t0
            res = gmres(mat.__matmul__, rhs, prec, tol=tol, restart=restart_for(len(rhs)), maxiter=maxiter,
                        progress=progress, recycle=RECYCLED_CORRECTIONS, slow_modes=slow_modes)
        y = res.x
        r = rhs - mat @ y
        if self.nullspace:
            nfree = len(self.free)
            rp = r[nfree:nfree + self.space.n_vertices]
            rp -= rp.mean()
        info = {"iterations": res.iterations, "residual_history": res.residuals,
                "converged": res.converged, "preconditioner_setup_s": setup_s}
        info["true_relative_residual"] = float(np.linalg.norm(r) / (np.linalg.norm(rhs) or 1.0))
        if not res.converged and not (accept_partial and info["true_relative_residual"] < 0.5):
            raise ComputationError(f"{method} did not converge in {maxiter} iterations "
                                   f"(relative residual {info['true_relative_residual']:.3e}, tol {tol:.1e})")
        return y, info

    def solve_reduced(self, F_ff: sp.spmatrix, rhs: np.ndarray, method: str, tol: float,
                      maxiter: int = 3000, diag_blocks=None, *, convecting_velocity: np.ndarray | None = None,
                      density: float = 0.0, accept_partial: bool = False,
                      slow_modes: SlowModes | None = None) -> tuple[np.ndarray, dict]:
        """Solve the reduced system with velocity block F_ff for a reduced right-hand side.

        diag_blocks: the three velocity component blocks the AMG hierarchies are built on
        (default: those of F_ff). convecting_velocity (n_p2, 3) m/s and density kg/m^3: the
        convection of this solve, for the "pcd" Schur approximation. accept_partial: a GMRES
        iterate that did not reach tol is returned when it halved the residual (else
        ComputationError). slow_modes: the slow modes GMRES starts from and updates, carried
        across a sequence of nearby systems (`krylov.SlowModes`; MINRES and SuperLU ignore it)."""
        if method == "direct":
            y, info = self.solve_direct(F_ff, rhs)
            r = rhs - self.reduced_matrix(F_ff) @ y
            if self.nullspace:
                nfree = len(self.free)
                r[nfree:nfree + self.space.n_vertices] -= r[nfree:nfree + self.space.n_vertices].mean()
            info["true_relative_residual"] = float(np.linalg.norm(r) / (np.linalg.norm(rhs) or 1.0))
            return y, info
        return self.solve_iterative(F_ff, rhs, method, tol, maxiter, diag_blocks,
                                    convecting_velocity=convecting_velocity, density=density,
                                    accept_partial=accept_partial, slow_modes=slow_modes)

    def solve(self, F: sp.spmatrix, f_full: np.ndarray, method: str, tol: float,
              symmetric: bool, maxiter: int = 3000, diag_blocks=None,
              slow_modes: SlowModes | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
        """Solve with velocity block F (3 n_p2 square, all dofs) and blocked load f_full
        (slow_modes: as `solve_reduced`)."""
        t0 = time.perf_counter()
        method = self.choose(method, symmetric)
        F_ff = F[self.free][:, self.free].tocsr()
        rhs = self.reduced_rhs(F, f_full)
        y, info = self.solve_reduced(F_ff, rhs, method, tol, maxiter, diag_blocks, slow_modes=slow_modes)
        u, p, s = self.expand(y)
        info.update(method=method, solve_s=time.perf_counter() - t0, n_unknowns=self.n_unknowns,
                    n_dofs=self.space.n_dofs, relative_residual=info["true_relative_residual"])
        return u, p, s, info

    def pack(self, u: np.ndarray, p: np.ndarray, s: np.ndarray) -> np.ndarray:
        """(velocity (n_p2, 3), pressure (N,), outlet pressures (n_s,)) -> reduced vector."""
        return np.concatenate([u.T.ravel()[self.free], p, s[self._active_s]])


def solve_stokes(space: P2P1Space, mu: float, dirichlet_dofs: np.ndarray, dirichlet_values: np.ndarray, *,
                 body_force: Callable[[np.ndarray], np.ndarray] | None = None,
                 outlet_resistances: Sequence[tuple[np.ndarray, float]] = (),
                 method: str = "auto", tol: float = DEFAULT_TOL, viscous_form: str = "laplace",
                 pressure_nullspace: bool | str = "auto", maxiter: int = 3000,
                 schur: str = "auto", progress: Callable[[str], None] | None = None) -> FlowSolution:
    """Solve steady Stokes flow (SI units) on a P2-P1 space.

    mu: dynamic viscosity (Pa.s). dirichlet_dofs (k,) P2 dof indices with velocities
    dirichlet_values (k, 3) m/s (all three components fixed). body_force: callable
    x (n, 3) m -> (n, 3) N/m^3. outlet_resistances: (triangles (K, 3) vertex ids, R Pa.s/m^3)
    pairs, traction -R Q n on each. method: "direct" (SuperLU), "minres" (block-diagonal AMG /
    pressure-mass preconditioner), "auto" (direct up to DIRECT_MAX_UNKNOWNS). tol: relative
    residual of the Krylov solver (default DEFAULT_TOL, see there). "gmres": GMRES with the
    block upper-triangular preconditioner; "auto" = direct up to DIRECT_MAX_UNKNOWNS, gmres
    above. schur: the GMRES pressure Schur approximation, "mass" (mu^-1 diag(Mp)), "lsc"
    (least-squares commutator) or "auto" (LSC when a natural boundary fixes the pressure,
    SaddlePointSystem.schur_kind). progress: optional callable(str) receiving a line every
    krylov.PROGRESS_EVERY Krylov iterations and at the end. Returns a FlowSolution;
    raises InputError on bad arguments, ComputationError when the solve fails.
    """
    krylov = KrylovOptions(schur=schur, progress=progress)
    t0 = time.perf_counter()
    system = SaddlePointSystem(space, mu, dirichlet_dofs, dirichlet_values, outlet_resistances=outlet_resistances,
                               pressure_nullspace=pressure_nullspace, viscous_form=viscous_form, krylov=krylov)
    f_full = system.load(body_force)
    assembly_s = time.perf_counter() - t0
    diag = None
    if viscous_form == "laplace":
        kf = (system.mu * system.K[system.free_nodes][:, system.free_nodes]).tocsr()
        diag = [kf, kf, kf]
    u, p, s, info = system.solve(system.A, f_full, method, tol, symmetric=True, maxiter=maxiter, diag_blocks=diag)
    info.update(assembly_s=assembly_s, pressure_nullspace=system.nullspace, viscous_form=viscous_form,
                tol=tol, schur=system.schur_kind() if info.get("method") == "gmres" else None)
    if system.n_s:
        info["outlet_pressures_Pa"] = s.tolist()
        info["outlet_flows_m3_s"] = system.outlet_flows(u).tolist()
    return FlowSolution(velocity=u, pressure=p, info=info)
