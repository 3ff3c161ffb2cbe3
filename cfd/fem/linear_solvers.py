"""Linear solvers for the Taylor-Hood saddle-point systems.

* `direct_solve`: SuperLU (scipy.sparse.linalg.splu) in symmetric mode (MMD on A^T + A,
  diagonal pivots), checked and, should a pivot vanish (the pressure block has a zero
  diagonal), redone with COLAMD and threshold partial pivoting. SuperLU's fill grows fast for
  3-D P2 problems, so it is only the method of choice below a few thousand unknowns (see
  stokes.DIRECT_MAX_UNKNOWNS).
* `minres`: preconditioned MINRES (Paige-Saunders recurrences as in Elman, Silvester and
  Wathen, "Finite Elements and Fast Iterative Solvers", Alg. 2.4) for symmetric indefinite
  systems with an SPD preconditioner; the recorded residual is the preconditioned residual
  norm ||r||_{P^-1}, available at no extra cost.

GMRES, for the non-symmetric Oseen / Newton systems and the block-triangular Stokes solve,
lives in `krylov`; the preconditioners below are what it is given:
* `AMGCycle`: one algebraic-multigrid V-cycle (pyamg Ruge-Stuben, smoothed aggregation as the
  fall-back) as an operator.
* `StokesBlockPreconditioner` (block diagonal, SPD) and `BlockTriangularPreconditioner`
  (upper block triangular) for [velocity | pressure | outlet pressures] unknowns.
"""
from __future__ import annotations

import time
import warnings

import numpy as np
import pyamg
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from foundation.errors import ComputationError

from .krylov import KrylovResult, report_progress


def direct_solve(matrix: sp.spmatrix, rhs: np.ndarray, permc_spec: str = "MMD_AT_PLUS_A",
                 symmetric: bool = True) -> np.ndarray:
    """Solve matrix @ x = rhs with SuperLU; raises RuntimeError when the matrix is singular.

    symmetric=True (the Stokes / Oseen saddle-point matrices are structurally symmetric):
    symmetric-mode SuperLU, diagonal pivots (diag_pivot_thresh=0) in the MMD(A^T + A) order,
    faster and with less fill than threshold partial pivoting (benchmarks/results_solve.md,
    "Why the direct solve is slow"). Because the pressure block has a zero diagonal a
    diagonal pivot can in principle vanish: the result is checked (finite, relative residual
    <= 1e-8) and the factorisation redone with partial pivoting (COLAMD, threshold 1) if not.
    """
    a = sp.csc_matrix(matrix)
    if symmetric:
        try:
            lu = spla.splu(a, permc_spec=permc_spec, diag_pivot_thresh=0.0,
                           options={"SymmetricMode": True})
            x = lu.solve(rhs)
            bn = float(np.linalg.norm(rhs)) or 1.0
            if np.all(np.isfinite(x)) and np.linalg.norm(a @ x - rhs) <= 1e-8 * bn:
                return x
        except RuntimeError:
            pass
    lu = spla.splu(a, permc_spec="COLAMD", diag_pivot_thresh=1.0)
    x = lu.solve(rhs)
    if not np.all(np.isfinite(x)):
        raise RuntimeError("direct solve produced non-finite values (singular system)")
    return x


class AMGCycle:
    """One algebraic-multigrid V-cycle for a scalar sparse matrix, as x = cycle(b).

    Classical Ruge-Stuben AMG (pyamg.ruge_stuben_solver, strength theta 0.25, symmetric
    Gauss-Seidel pre/post smoothing, so the cycle is a fixed SPD operator for an SPD matrix and
    can precondition MINRES); on the P2 Laplacian its iteration counts do not grow with the mesh
    (benchmarks/results_solver.md, "Velocity-block AMG"). Works unchanged for the non-symmetric
    convection-diffusion blocks of Oseen / Newton.
    """

    def __init__(self, matrix: sp.spmatrix, symmetric: bool = True, scale: float = 1.0) -> None:
        t0 = time.perf_counter()
        a = sp.csr_matrix(matrix)
        # rescaling to unit mean diagonal keeps the coarse solver's thresholds meaningful
        self._s = float(abs(a.diagonal()).mean()) or 1.0
        smoother = ("gauss_seidel", {"sweep": "symmetric"})
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            self.ml = pyamg.ruge_stuben_solver(a / self._s, strength=("classical", {"theta": 0.25}),
                                               presmoother=smoother, postsmoother=smoother,
                                               max_coarse=500, keep=False)
        self.kind = "ruge_stuben"
        if not _hierarchy_finite(self.ml):
            # Ruge-Stuben's direct interpolation divides by (diagonal + weak connections), which
            # can vanish for a matrix with positive off-diagonals such as the LSC pressure
            # operator B Q^-1 B^T (NaN coarse levels); smoothed aggregation has no such division
            self.ml = pyamg.smoothed_aggregation_solver(a / self._s, presmoother=smoother, postsmoother=smoother,
                                                        max_coarse=500, keep=False)
            self.kind = "smoothed_aggregation"
            if not _hierarchy_finite(self.ml):
                raise ComputationError("the algebraic multigrid hierarchy has non-finite entries (is the "
                                       "matrix singular or not finite?)")
        self.symmetric = symmetric
        self.setup_s = time.perf_counter() - t0
        self.scale = scale
        self.shape = a.shape

    def __call__(self, b: np.ndarray) -> np.ndarray:
        x = self.ml.solve(b, maxiter=1, cycle="V", tol=1e-300, accel=None)
        return x * (self.scale / self._s)


def _hierarchy_finite(ml) -> bool:
    """Every level matrix and interpolation of a pyamg hierarchy is finite."""
    for level in ml.levels:
        for name in ("A", "P", "R"):
            m = getattr(level, name, None)
            if m is not None and not np.all(np.isfinite(m.data)):
                return False
    return True


class ChebyshevMassInverse:
    """x ~ scale * M^-1 r for a P1 mass matrix M by Chebyshev-accelerated Jacobi.

    For linear tetrahedra the spectrum of diag(M)^-1 M lies in [1/2, 5/2] (Wathen 1987),
    so a fixed number of Chebyshev steps on that interval is a fixed SPD polynomial
    preconditioner (usable inside MINRES); steps = 0 is plain diagonal scaling.
    """

    def __init__(self, mass: sp.spmatrix, scale: float = 1.0, steps: int = 3,
                 bounds: tuple[float, float] = (0.5, 2.5)) -> None:
        self.m = sp.csr_matrix(mass)
        self.dinv = 1.0 / self.m.diagonal()
        self.scale = scale
        self.steps = steps
        self.theta = 0.5 * (bounds[1] + bounds[0])
        self.delta = 0.5 * (bounds[1] - bounds[0])

    def __call__(self, r: np.ndarray) -> np.ndarray:
        if self.steps == 0:
            return self.scale * self.dinv * r
        # Saad, Iterative Methods, Alg. 12.1 (Chebyshev acceleration), x0 = 0
        sigma = self.theta / self.delta
        rho = 1.0 / sigma
        res = r.copy()
        d = (self.dinv * res) / self.theta
        x = np.zeros_like(r)
        for _ in range(self.steps):
            x += d
            res -= self.m @ d
            rho_new = 1.0 / (2.0 * sigma - rho)
            d = rho_new * rho * d + (2.0 * rho_new / self.delta) * (self.dinv * res)
            rho = rho_new
        x += d
        return self.scale * x


class StokesBlockPreconditioner:
    """Block-diagonal SPD preconditioner diag(F^-1, S^-1, T^-1) for [u_x | u_y | u_z | p | s].

    velocity_cycles: three callables approximating the inverse of each velocity component
    block (AMG V-cycles); pressure_inverse_diag (n_p,): the inverse of the Schur complement
    approximation diag(Mp) / mu, i.e. mu / diag(Mp); extra_inverse_diag (n_s,) for outlet
    pressures.
    """

    def __init__(self, velocity_cycles, n_component: int, pressure_inverse_diag: np.ndarray,
                 extra_inverse_diag: np.ndarray | None = None) -> None:
        self.cycles = velocity_cycles
        self.nc = n_component
        self.pinv = pressure_inverse_diag
        self.sinv = np.zeros(0) if extra_inverse_diag is None else extra_inverse_diag
        n = 3 * n_component + len(self.pinv) + len(self.sinv)
        self.shape = (n, n)

    def apply_velocity(self, r: np.ndarray) -> np.ndarray:
        nc = self.nc
        return np.concatenate([self.cycles[a](r[a * nc:(a + 1) * nc]) for a in range(3)])

    def __call__(self, r: np.ndarray) -> np.ndarray:
        nv, npr = 3 * self.nc, len(self.pinv)
        return np.concatenate([self.apply_velocity(r[:nv]), self.pinv * r[nv:nv + npr],
                               self.sinv * r[nv + npr:]])


class LSCSchurInverse:
    """Least-squares commutator approximation of the Oseen Schur complement inverse
    (Elman, Howle, Shadid, Shuttleworth, Tuminaro 2006):

        S^-1 ~ L^-1 (B Q^-1 F Q^-1 B^T) L^-1,   L = B Q^-1 B^T,  Q = diag(velocity mass)

    with L^-1 applied by one Ruge-Stuben V-cycle. Unlike mu^-1 Mp it follows the convection,
    so the outer iteration count stays moderate at Reynolds numbers ~ 100 where mu^-1 Mp stalls.
    """

    def __init__(self, B: sp.spmatrix, F: sp.spmatrix, q_diag: np.ndarray, cycle=None) -> None:
        self.B = sp.csr_matrix(B)
        self.Bt = self.B.T.tocsr()
        self.F = F
        self.qinv = 1.0 / q_diag
        if cycle is None:    # L does not depend on F: callers may pass the cycle of an earlier solve
            self.L = (self.B @ sp.diags(self.qinv) @ self.Bt).tocsr()
            cycle = AMGCycle(self.L, symmetric=True)
        self.cycle = cycle

    def __call__(self, r: np.ndarray) -> np.ndarray:
        t = self.cycle(r)
        t = self.B @ (self.qinv * (self.F @ (self.qinv * (self.Bt @ t))))
        return self.cycle(t)


class PCDSchurInverse:
    """Pressure convection-diffusion approximation of the Oseen Schur complement inverse,
    in the form with the Laplacian on the left (Elman, Silvester and Wathen 2014, section 9.2.2;
    the "BRM2" variant of FENaPack, Blechta and Rehor):

        S^-1 ~ Ap^-1 Fp Mp^-1 = mu Mp^-1 + Ap^-1 (rho Np + R_in) Mp^-1

    S = B F^-1 B^T for F = mu K + rho C(w); Mp the pressure mass (inverted by a few Chebyshev-
    Jacobi steps), Ap the P1 pressure Laplacian with a zero Dirichlet condition on the outflow
    (natural-boundary) vertices, Np the P1 convection by w and R_in the Robin term
    -rho int_in (w . n) psi psi on the inflow boundary; Fp = mu Ap + rho Np + R_in. The pressure
    Laplacian is applied by one Ruge-Stuben V-cycle (`ap_cycle`), which callers keep from one
    Oseen / Newton step to the next (Ap does not depend on w). The Stokes limit (rho -> 0) is
    exactly mu Mp^-1. `convection` is rho Np + R_in (N, N); `outflow` a boolean mask (N,).
    """

    def __init__(self, mass: sp.spmatrix, convection: sp.spmatrix, mu: float, outflow: np.ndarray,
                 ap_cycle, mass_steps: int = 4) -> None:
        self.minv = ChebyshevMassInverse(mass, 1.0, mass_steps)
        self.np_ = sp.csr_matrix(convection)
        self.mu = float(mu)
        self.keep = ~np.asarray(outflow, dtype=bool)
        self.cycle = ap_cycle

    @staticmethod
    def laplacian_cycle(laplacian: sp.spmatrix, outflow: np.ndarray) -> "AMGCycle":
        """AMG V-cycle for the pressure Laplacian with zero Dirichlet rows on the outflow."""
        out = np.asarray(outflow, dtype=bool)
        a = sp.csr_matrix(laplacian)
        scale = float(np.abs(a.diagonal()).mean()) or 1.0
        keep = sp.diags((~out).astype(float))
        a = (keep @ a @ keep + sp.diags(out * scale)).tocsr()
        a.eliminate_zeros()
        return AMGCycle(a, symmetric=True)

    def __call__(self, r: np.ndarray) -> np.ndarray:
        z = self.minv(r)
        t = self.np_ @ z
        t[~self.keep] = 0.0
        return self.mu * z + self.cycle(t)


class BlockTriangularPreconditioner:
    """Upper block-triangular preconditioner [F  G; 0  -S]^-1 for [velocity | constraints].

    G (n_u, n_c) couples the velocity to the constraint unknowns (B^T and outlet columns);
    S^-1 is applied as the diagonal `schur_inverse_diag`, or for the first n_p constraint
    unknowns by the operator `pressure_schur_inverse` when given; F^-1 by `velocity_solve`.
    y_c = -S^-1 r_c, y_u = F^-1 (r_u - G y_c).
    """

    def __init__(self, velocity_solve, coupling: sp.spmatrix, schur_inverse_diag: np.ndarray,
                 pressure_schur_inverse=None, n_pressure: int = 0) -> None:
        self.fsolve = velocity_solve
        self.g = sp.csr_matrix(coupling)
        self.sinv = schur_inverse_diag
        self.nu = self.g.shape[0]
        self.pschur = pressure_schur_inverse
        self.np = n_pressure

    def __call__(self, r: np.ndarray) -> np.ndarray:
        rc = r[self.nu:]
        yc = -self.sinv * rc
        if self.pschur is not None:
            yc[:self.np] = -self.pschur(rc[:self.np])
        yu = self.fsolve(r[:self.nu] - self.g @ yc)
        return np.concatenate([yu, yc])


def minres(matvec, b: np.ndarray, precond, tol: float = 1e-8, maxiter: int = 2000,
           progress=None) -> KrylovResult:
    """Preconditioned MINRES for symmetric A (matvec) and SPD P^-1 (precond), x0 = 0.

    Stops when ||r_k||_{P^-1} <= tol ||b||_{P^-1}. progress: optional callable(str), called
    every PROGRESS_EVERY iterations and at the end.
    """
    t_start = time.perf_counter()
    n = len(b)
    x = np.zeros(n)
    v_old = np.zeros(n)
    v = b.copy()
    z = precond(v)
    gamma = np.sqrt(max(float(z @ v), 0.0))
    if gamma == 0.0:
        return KrylovResult(x, 0, True, [0.0])
    gamma_old, eta, gamma0 = 1.0, gamma, gamma
    s_old = s = 0.0
    c_old = c = 1.0
    w_old = np.zeros(n)
    w = np.zeros(n)
    history = []
    for it in range(1, maxiter + 1):
        z = z / gamma
        az = matvec(z)
        delta = float(az @ z)
        v_new = az - (delta / gamma) * v - (gamma / gamma_old) * v_old
        z_new = precond(v_new)
        gamma_new = np.sqrt(max(float(z_new @ v_new), 0.0))
        alpha0 = c * delta - c_old * s * gamma
        alpha1 = np.hypot(alpha0, gamma_new)
        alpha2 = s * delta + c_old * c * gamma
        alpha3 = s_old * gamma
        c_old, s_old = c, s
        c, s = alpha0 / alpha1, gamma_new / alpha1
        w_new = (z - alpha3 * w_old - alpha2 * w) / alpha1
        x += c * eta * w_new
        eta = -s * eta
        w_old, w = w, w_new
        v_old, v = v, v_new
        z = z_new
        gamma_old, gamma = gamma, gamma_new
        history.append(abs(eta) / gamma0)
        if history[-1] <= tol or gamma == 0.0:
            report_progress(progress, "MINRES", it, history[-1], t_start, done=True)
            return KrylovResult(x, it, True, history)
        report_progress(progress, "MINRES", it, history[-1], t_start)
    report_progress(progress, "MINRES", maxiter, history[-1], t_start, done=True)
    return KrylovResult(x, maxiter, False, history)
