"""Steady incompressible Navier-Stokes with Taylor-Hood P2-P1 elements.

    -div(mu grad u) + rho (u . grad) u + grad p = f,   div u = 0,

convective form, with the boundary conditions of `cfd.fem.stokes`. The nonlinear solve
starts from the Stokes solution (or a given initial guess, then with Newton at once), takes
Picard (Oseen) steps  F(u_k) u_{k+1} = f  until the relative velocity update
||du|| / ||u|| < picard_tol (`_picard_phase`), then Newton steps
J(u_k) du = r(u_k) with J = A + rho C(u_k) + rho W(u_k) (C: convection by u_k, W: the Newton
term (du . grad) u_k) until the relative nonlinear residual < newton_tol (`_newton_phase`).
Both are written as corrections y_{k+1} = y_k + K^-1 r(y_k) of the reduced unknowns (free
velocity, pressure, outlet pressures), which for Picard is exactly the Oseen fixed point. The
settings are a `solver_options.NonlinearOptions` value.

The nonlinear residual r is the Euclidean norm of the discrete residual vector (momentum rows
in N, continuity rows in m^3/s) over the unknowns; the relative residual divides it by the
norm of the Stokes right-hand side. Linear solves: SuperLU, or GMRES with the block upper-
triangular preconditioner: a Ruge-Stuben AMG V-cycle per velocity component, rebuilt every
step on mu K + rho C(u_k) plus streamline diffusion (velocity_amg="streamline"), and the
pressure Schur approximation of `SaddlePointSystem.schur_kind` (LSC behind a natural boundary).

Inexact corrections (with the iterative solver): each Picard / Newton correction is solved only
to eta times the current nonlinear residual, eta = eta_max (`solver_options.ETA_MAX`), looser
where 0.5 newton_tol / r_k suffices to finish (at most FINAL_ETA_CAP), never below tol, and the Stokes
initial guess only to STOKES_GUESS_TOL. The stopping rule is unchanged (relative nonlinear
residual <= newton_tol). Why eta_max is small and the velocity AMG carries streamline
diffusion: benchmarks/results_solve.md ("Navier-Stokes at 5 and 10 mL/min"). The GMRES solves
of one nonlinear solve hand their slow modes on, from the Stokes guess to the last Newton
correction (`krylov.SlowModes`).
"""
from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import NoReturn

import numpy as np
import scipy.sparse as sp

from foundation.errors import ComputationError, InputError
from foundation.values import positive_finite

from . import assembly as asm
from .krylov import SlowModes
from .solver_options import KrylovOptions, NonlinearOptions
from .space import P2P1Space
from .stokes import DEFAULT_TOL, FlowSolution, SaddlePointSystem

STOKES_GUESS_TOL = 1e-3
"""Krylov tolerance of the Stokes initial guess when the corrections are inexact."""
PICARD_STALL_STEPS = 3
"""Picard hands over to Newton after this many steps without a 10 % residual reduction."""
NEWTON_DAMPING = (1.0, 0.5, 0.25, 0.125)
"""Step lengths tried by the Newton backtracking, longest first."""
FINAL_ETA_CAP = 0.1
"""Loosest linear tolerance of a correction that only has to finish the solve: near the solution
a Newton step leaves about eta r_k plus a term quadratic in r_k, so from r_k the step needs only
eta = 0.5 newton_tol / r_k (benchmarks/results_solve.md, DFG 3D-1Z)."""


def _residual(system: SaddlePointSystem, F: sp.spmatrix, f_full: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Reduced residual b - K(y) y for the velocity block F(u) (3 n_p2 square, all dofs)."""
    u, p, s = system.expand_raw(y)
    mom = F @ u + system.B.T @ p + system.C_full[:, system._active_s] @ s - f_full
    r_u = -mom[system.free]
    r_p = -(system.B @ u)
    if system.nullspace:
        r_p -= r_p.mean()
    r_s = -(system.C_full[:, system._active_s].T @ u + system.s_diag * s)
    return np.concatenate([r_u, r_p, r_s])


@dataclass
class _Iterate:
    """The current reduced unknowns y, the Oseen operator A + rho C(u(y)) (3 n_p2 square), the
    velocity blocks its AMG is built on (a callable building them, or None) and the relative
    nonlinear residual."""

    y: np.ndarray
    oseen: sp.csr_matrix
    diag: Callable[[], list] | None
    rel: float


class _NonlinearSolve:
    """What the Picard and Newton phases share: the system and its load, the nonlinear settings,
    the reference norm and the history of the iteration."""

    def __init__(self, system: SaddlePointSystem, f_full: np.ndarray, rho: float, options: NonlinearOptions,
                 lin_method: str, tol: float, maxiter: int, progress: Callable[[str], None] | None) -> None:
        self.system, self.f_full, self.rho, self.options = system, f_full, rho, options
        self.lin_method, self.tol, self.maxiter, self.progress = lin_method, tol, maxiter, progress
        self.kf = (system.mu * system.K[system.free_nodes][:, system.free_nodes]).tocsr()
        # the Stokes field is only the initial guess: with inexact corrections it need not be
        # solved to the final tolerance (the corrections remove its error along with the convection)
        self.inexact = lin_method != "direct"
        self.stokes_tol = max(tol, STOKES_GUESS_TOL) if self.inexact else tol
        # the slow modes of one correction's preconditioned operator are those of the next
        self.slow_modes = SlowModes()
        self.history: list[dict] = []
        self.linear_iterations: list[int] = []
        self.ref = 1.0

    def operators(self, y: np.ndarray) -> tuple[sp.csr_matrix, Callable[[], list] | None]:
        """The Oseen operator at the velocity of y and the builder of its AMG velocity blocks."""
        system, rho = self.system, self.rho
        w = system.expand_raw(y)[0].reshape(3, -1).T
        c = asm.convection_matrix(system.space, w, rho)
        oseen = system.A + sp.block_diag([c, c, c], format="csr")
        streamline = self.options.velocity_amg == "streamline"
        if system.viscous_form != "laplace" and not streamline:
            return oseen, None

        def diag() -> list:       # built only when a step needs it (not for the backtracking trials)
            blk = self.kf + c[system.free_nodes][:, system.free_nodes]
            if streamline:
                sd = asm.streamline_diffusion_p2(system.space, w, system.mu, rho)
                blk = blk + sd[system.free_nodes][:, system.free_nodes]
            blk = blk.tocsr()
            return [blk, blk, blk]
        return oseen, diag

    def relative_residual(self, F: sp.spmatrix, y: np.ndarray) -> float:
        return float(np.linalg.norm(_residual(self.system, F, self.f_full, y))) / self.ref

    def record(self, kind: str, state: _Iterate, update: float, lin: dict, t_iter: float) -> None:
        """Set state.rel and append the step to the history (and the progress lines)."""
        r = float(np.linalg.norm(_residual(self.system, state.oseen, self.f_full, state.y)))
        state.rel = r / self.ref
        self.history.append({"kind": kind, "residual": r, "relative_residual": r / self.ref, "update": update,
                             "linear_iterations": int(lin.get("iterations", 1)), "eta": lin.get("eta", self.tol),
                             "seconds": time.perf_counter() - t_iter})
        self.linear_iterations.append(lin.get("iterations", 1))
        if self.progress is not None:
            last = self.history[-1]
            self.progress(f"Navier-Stokes {kind} step {len(self.history) - 1}: relative residual "
                          f"{r / self.ref:.2e}, update {update:.1e}, {last['linear_iterations']} linear "
                          f"iterations (tol {last['eta']:.0e})")

    def fail(self, reason: str) -> NoReturn:
        lines = "; ".join(f"{h['kind']} r={h['relative_residual']:.3e} du={h['update']:.2e}" for h in self.history)
        raise ComputationError(f"Navier-Stokes did not converge: {reason} (mu={self.system.mu:g} Pa.s, "
                               f"rho={self.rho:g} kg/m^3). History: {lines}")

    def forcing(self, rel_cur: float) -> float:
        """Linear tolerance of the next correction, relative to the current nonlinear residual:
        eta_max, or looser where half of newton_tol / rel_cur suffices to finish (in practice the
        last Newton step), at most FINAL_ETA_CAP or eta_max if that is looser; never below tol."""
        if not self.inexact:
            return self.tol
        needed = 0.5 * self.options.newton_tol / max(rel_cur, 1e-300)
        return float(min(max(self.options.eta_max, needed, self.tol), max(self.options.eta_max, FINAL_ETA_CAP)))

    def correction(self, y: np.ndarray, F_lin: sp.spmatrix, diag, F_res: sp.spmatrix
                   ) -> tuple[np.ndarray, float, dict, float]:
        """y + K^-1 r(y) for the linearised operator F_lin and the residual of F_res; returns
        (the new y, the relative velocity update, the linear solve's info, the start time)."""
        system = self.system
        t_it = time.perf_counter()
        r = _residual(system, F_res, self.f_full, y)
        F_ff = F_lin[system.free][:, system.free].tocsr()
        eta = self.forcing(float(np.linalg.norm(r)) / self.ref)
        convecting = system.expand_raw(y)[0].reshape(3, -1).T
        dy, lin = system.solve_reduced(F_ff, r, self.lin_method, eta, self.maxiter,
                                       diag() if callable(diag) else diag, convecting_velocity=convecting,
                                       density=self.rho, accept_partial=self.inexact,
                                       slow_modes=self.slow_modes)
        lin["eta"] = eta
        y_new = y + dy
        nf3 = len(system.free)
        un = float(np.linalg.norm(y_new[:nf3])) or 1.0
        return y_new, float(np.linalg.norm(dy[:nf3])) / un, lin, t_it


def _picard_phase(run: _NonlinearSolve, state: _Iterate) -> bool:
    """Picard (Oseen) steps on `state` until the update is below picard_tol (True), the residual
    stalls, newton_tol is reached or max_picard steps are taken (False)."""
    options = run.options
    best, stalled = state.rel, 0
    for _ in range(options.max_picard):
        if state.rel <= options.newton_tol:
            break
        y, update, lin, t_it = run.correction(state.y, state.oseen, state.diag, state.oseen)
        if not np.all(np.isfinite(y)):
            run.fail("Picard iterate is not finite")
        state.y = y
        state.oseen, state.diag = run.operators(y)
        run.record("picard", state, update, lin, t_it)
        if update < options.picard_tol:
            return True
        # Picard contracts only at low Reynolds number; when the residual stops improving,
        # hand over to (damped) Newton rather than spend the remaining Picard steps
        stalled = stalled + 1 if state.rel > 0.9 * best else 0
        best = min(best, state.rel)
        if stalled >= PICARD_STALL_STEPS:
            break
    return False


def _newton_phase(run: _NonlinearSolve, state: _Iterate, converged_picard: bool) -> int:
    """Damped Newton steps on `state` until the relative residual is at most newton_tol; returns
    the number of steps. Raises ComputationError after max_newton steps or a non-finite iterate."""
    options, system = run.options, run.system
    newton_steps = 0
    while state.rel > options.newton_tol:
        if newton_steps >= options.max_newton:
            run.fail(f"relative residual {state.rel:.3e} > newton_tol {options.newton_tol:.1e} after "
                     f"{options.max_newton} Newton steps"
                     + ("" if converged_picard else f" (Picard did not reach {options.picard_tol:g} first)"))
        u_full = system.expand_raw(state.y)[0]
        jac = state.oseen + asm.newton_matrix(system.space, u_full.reshape(3, -1).T, run.rho)
        y_full, update, lin, t_it = run.correction(state.y, jac, state.diag, state.oseen)
        # backtracking on the residual norm: full steps near the solution (quadratic
        # convergence), halved steps while a full one would increase the residual
        dy = y_full - state.y
        for damping in NEWTON_DAMPING:
            y_try = state.y + damping * dy
            if not np.all(np.isfinite(y_try)):
                continue
            oseen_try, diag_try = run.operators(y_try)
            if run.relative_residual(oseen_try, y_try) < state.rel or damping == NEWTON_DAMPING[-1]:
                break
        if not np.all(np.isfinite(y_try)):
            run.fail("Newton iterate is not finite")
        state.y, state.oseen, state.diag = y_try, oseen_try, diag_try
        run.record("newton", state, damping * update, lin, t_it)
        run.history[-1]["damping"] = damping
        newton_steps += 1
    return newton_steps


def solve_navier_stokes(space: P2P1Space, mu: float, rho: float, dirichlet_dofs: np.ndarray,
                        dirichlet_values: np.ndarray, *,
                        body_force: Callable[[np.ndarray], np.ndarray] | None = None,
                        outlet_resistances: Sequence[tuple[np.ndarray, float]] = (),
                        method: str = "auto", tol: float = DEFAULT_TOL, viscous_form: str = "laplace",
                        pressure_nullspace: bool | str = "auto", maxiter: int = 3000, schur: str = "auto",
                        nonlinear: NonlinearOptions | None = None,
                        progress: Callable[[str], None] | None = None,
                        initial_guess: FlowSolution | None = None) -> FlowSolution:
    """Solve steady Navier-Stokes (SI: mu Pa.s, rho kg/m^3, velocities m/s, body force N/m^3).

    Arguments as `solve_stokes`, plus the density rho (0 allowed) and the settings of the
    Picard / Newton iteration, `nonlinear` (default NonlinearOptions()). schur: pressure Schur
    complement approximation of the iterative solves (`solver_options.KrylovOptions`; "pcd" for
    the Oseen / Newton steps, the Stokes guess then uses LSC). progress: optional callable(str),
    one line per nonlinear step plus the Krylov progress lines. initial_guess: a FlowSolution
    (velocity (n_p2, 3) m/s, pressure (n_vertices,) Pa, info["outlet_pressures_Pa"] if any) to
    start from in place of the Stokes solution, with Newton steps at once (continuation in the
    flow rate: an earlier solution scaled to this inflow); its Dirichlet values are replaced by
    this solve's. info["history"] lists each iteration: kind ("stokes" or "guess", "picard",
    "newton"), residual (absolute), relative_residual, update (relative velocity
    update), linear_iterations, eta (linear tolerance), seconds, and damping for Newton steps.
    Raises InputError on bad arguments, ComputationError (with the history in its message) when
    the Newton phase does not reach newton_tol in max_newton steps or the iteration breaks down.
    """
    t_start = time.perf_counter()
    nonlinear = NonlinearOptions() if nonlinear is None else nonlinear
    rho = float(rho)
    if rho != 0.0:             # rho = 0 is Stokes flow, solved the nonlinear way
        positive_finite(rho, "density rho (kg/m^3)")
    krylov = KrylovOptions(schur=schur, progress=progress,
                           reuse_velocity_amg=nonlinear.reuse_amg and nonlinear.velocity_amg != "streamline")
    system = SaddlePointSystem(space, mu, dirichlet_dofs, dirichlet_values, outlet_resistances=outlet_resistances,
                               pressure_nullspace=pressure_nullspace, viscous_form=viscous_form, krylov=krylov)
    f_full = system.load(body_force)
    assembly_s = time.perf_counter() - t_start
    run = _NonlinearSolve(system, f_full, rho, nonlinear, system.choose(method, symmetric=False), tol, maxiter,
                          progress)

    t0 = time.perf_counter()
    if initial_guess is None:
        stokes_diag = [run.kf, run.kf, run.kf] if viscous_form == "laplace" else None
        u, p, s, info = system.solve(system.A, f_full, system.choose(method, symmetric=True), run.stokes_tol,
                                     symmetric=True, maxiter=maxiter, diag_blocks=stokes_diag,
                                     slow_modes=run.slow_modes)
        info["eta"] = run.stokes_tol
    else:
        u, p = np.asarray(initial_guess.velocity, float), np.asarray(initial_guess.pressure, float)
        if u.shape != (space.n_p2, 3) or p.shape != (space.n_vertices,):
            raise InputError(f"initial guess: velocity {u.shape} and pressure {p.shape} do not fit this space "
                             f"(({space.n_p2}, 3) and ({space.n_vertices},))")
        s = np.asarray(initial_guess.info.get("outlet_pressures_Pa", np.zeros(system.n_s)), float)
        if s.shape != (system.n_s,):        # outlets of another kind: start them from zero
            s = np.zeros(system.n_s)
        info = {"iterations": 0, "eta": float("nan")}
    y = system.pack(u, p, s)
    run.ref = float(np.linalg.norm(system.reduced_rhs(system.A, f_full))) or 1.0
    state = _Iterate(y, *run.operators(y), rel=float("nan"))
    run.record("stokes" if initial_guess is None else "guess", state, float("nan"), info, t0)

    # from a guess (an earlier solution), Newton at once: there Picard steps cost more than they
    # save (benchmarks/results_solve.md, "Slow modes carried between corrections, and
    # continuation in the flow rate")
    converged_picard = True if initial_guess is not None else _picard_phase(run, state)
    newton_steps = _newton_phase(run, state, converged_picard)

    u, p, s = system.expand(state.y)
    history = run.history
    out = {"method": run.lin_method, "history": history, "iterations": int(sum(run.linear_iterations)),
           "picard_iterations": sum(h["kind"] == "picard" for h in history),
           "newton_iterations": newton_steps, "relative_residual": state.rel,
           "residual_history": [h["relative_residual"] for h in history],
           "assembly_s": assembly_s, "solve_s": time.perf_counter() - t0,
           "n_dofs": space.n_dofs, "n_unknowns": system.n_unknowns,
           "pressure_nullspace": system.nullspace, "viscous_form": viscous_form, "tol": tol,
           "schur": system.schur_kind() if run.lin_method == "gmres" else None,
           "reuse_amg": bool(nonlinear.reuse_amg)}
    if system.n_s:
        out["outlet_pressures_Pa"] = s.tolist()
        out["outlet_flows_m3_s"] = system.outlet_flows(u).tolist()
    return FlowSolution(velocity=u, pressure=p, info=out)
