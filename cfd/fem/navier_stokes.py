"""Steady incompressible Navier-Stokes with Taylor-Hood P2-P1 elements.

    -div(mu grad u) + rho (u . grad) u + grad p = f,   div u = 0,

convective form, with the boundary conditions of `cfd.fem.stokes`. The nonlinear solve
starts from the Stokes solution, takes Picard (Oseen) steps  F(u_k) u_{k+1} = f  until the
relative velocity update ||du|| / ||u|| < picard_tol, then Newton steps
J(u_k) du = r(u_k) with J = A + rho C(u_k) + rho W(u_k) (C: convection by u_k, W: the Newton
term (du . grad) u_k) until the relative nonlinear residual < newton_tol. Both are written
as corrections y_{k+1} = y_k + K^-1 r(y_k) of the reduced unknowns (free velocity, pressure,
outlet pressures), which for Picard is exactly the Oseen fixed point.

The nonlinear residual r is the Euclidean norm of the discrete residual vector (momentum rows
in N, continuity rows in m^3/s) over the unknowns; the relative residual divides it by the
norm of the Stokes right-hand side. Linear solves: SuperLU, or FGMRES with the block upper-
triangular preconditioner (Ruge-Stuben AMG V-cycle on the convection-diffusion block
mu K + rho C(u_k) per velocity component; pressure Schur complement approximated by
diag(Mp) / mu, which is good for the low Reynolds numbers of urine flow, Re <~ 100).

Inexact corrections (inexact=True, the default for the iterative solver): each Picard / Newton
correction is solved only to eta times the current nonlinear residual (forcing "constant":
eta = eta_max; "relative": min(eta_max, 0.1 r_k / r_0)), never tighter than needed to
reach newton_tol (0.5 newton_tol / r_k) nor than tol, and the Stokes initial guess only to
STOKES_GUESS_TOL. The stopping rule is unchanged (relative nonlinear residual <= newton_tol).

Why eta_max is 1e-5 and the velocity AMG carries streamline diffusion (measured on the demo's
pre-operative meshes, benchmarks/results_solve.md, 2026-12-13): at 5 and 10 mL/min the flow
through the narrow UPJ is a jet (pressure jump ~75 Pa across it at 10 mL/min, 40 % of the
whole drop) which the Euclidean residual barely sees: an iterate with relative residual 1.6e-2
was 30 % off in pressure drop. The Newton (and Picard) corrections carry this near-null mode;
FGMRES finds it only after ~300 iterations, near a linear residual of 1e-5, so corrections
solved to 1e-2 missed it and the Newton iteration crept (the earlier "stall"). Solved to 1e-5
with the AMG hierarchy rebuilt every step on mu K + rho C + streamline diffusion
(velocity_amg="streamline"; the Stokes hierarchy needs many more iterations), Newton converges
quadratically: 10 mL/min on the 46.5k-tet mesh in 5 Picard + 3 Newton steps. Pressure
convection-diffusion (schur="pcd") is available; on these meshes LSC needed fewer iterations.
"""
from __future__ import annotations

import time
from typing import Callable, Sequence

import numpy as np
import scipy.sparse as sp

from foundation.errors import ComputationError, InputError

from . import assembly as asm
from .space import P2P1Space
from .stokes import DEFAULT_TOL, SCHUR_KINDS, FlowSolution, SaddlePointSystem, _check_positive


ETA_MAX = 1e-5
"""Loosest linear tolerance of an inexact Picard / Newton correction (relative to the current
nonlinear residual). Was 1e-2: fine at 1 mL/min, but at 5-10 mL/min such corrections miss the
UPJ-jet mode (module docstring) and Newton stagnated."""
FORCING_KINDS = ("constant", "relative")
STOKES_GUESS_TOL = 1e-3
"""Krylov tolerance of the Stokes initial guess when the corrections are inexact."""
PICARD_STALL_STEPS = 3
"""Picard hands over to Newton after this many steps without a 10 % residual reduction."""
NEWTON_DAMPING = (1.0, 0.5, 0.25, 0.125)
VELOCITY_AMG_KINDS = ("stokes", "streamline")
"""Velocity-block AMG of the Oseen / Newton corrections: "stokes" reuses the hierarchy of mu K
(with reuse_amg), "streamline" rebuilds it every step on mu K + rho C(u_k) plus a streamline-
diffusion term (preconditioner only; assembly.streamline_diffusion_p2)."""
"""Step lengths tried by the Newton backtracking, longest first."""


def _convection_blocks(system: SaddlePointSystem, u: np.ndarray, rho: float) -> sp.csr_matrix:
    c = asm.convection_matrix(system.space, u, rho)
    return sp.block_diag([c, c, c], format="csr"), c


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


def solve_navier_stokes(space: P2P1Space, mu: float, rho: float, dirichlet_dofs: np.ndarray,
                        dirichlet_values: np.ndarray, *,
                        body_force: Callable[[np.ndarray], np.ndarray] | None = None,
                        outlet_resistances: Sequence[tuple[np.ndarray, float]] = (),
                        picard_tol: float = 1e-3, newton_tol: float = 1e-9, max_picard: int = 30,
                        max_newton: int = 15, method: str = "auto", tol: float = DEFAULT_TOL,
                        viscous_form: str = "laplace", pressure_nullspace: bool | str = "auto",
                        maxiter: int = 3000, schur: str = "auto", reuse_amg: bool = True,
                        inexact: bool = True, forcing: str = "constant", eta_max: float = ETA_MAX, restart: int | None = None,
                        inner_iterations: int = 0, lsc_oseen: bool = False, step_maxiter: int | None = None,
                        velocity_amg: str = "streamline", augment: int = 0,
                        iterate_callback: Callable[[dict, np.ndarray, np.ndarray], None] | None = None,
                        progress: Callable[[str], None] | None = None) -> FlowSolution:
    """Solve steady Navier-Stokes (SI: mu Pa.s, rho kg/m^3, velocities m/s, body force N/m^3).

    Arguments as `solve_stokes`, plus the density rho and the nonlinear tolerances.
    info["history"] lists each iteration: kind ("stokes", "picard", "newton"), residual
    (absolute), relative_residual, update (relative velocity update), linear_iterations,
    seconds. schur: pressure Schur complement approximation of the iterative Oseen/Newton
    solves, "mass" (diag(Mp) / mu), "lsc" (least-squares commutator; follows the convection and
    the geometry) or "auto" (LSC when a natural boundary fixes the pressure, mass for enclosed
    flow; see SaddlePointSystem.schur_kind). reuse_amg: build the velocity AMG hierarchy once,
    on the Stokes block mu K, and reuse it for every Picard / Newton step (the LSC
    pressure hierarchy is always reused: it does not depend on u); velocity_amg: "streamline"
    (default: rebuild the velocity hierarchy each step on mu K + rho C(u_k) + streamline
    diffusion) or "stokes" (the reuse_amg behaviour). schur="pcd": pressure convection-diffusion
    (linear_solvers.PCDSchurInverse) for the Oseen / Newton steps, LSC for the Stokes guess.
    augment: pass the last `augment` corrections to FGMRES as extra search directions
    (experimental, default 0: it made Picard erratic on the patient mesh). progress: optional
    callable(str), one line per nonlinear step plus the Krylov progress lines. Raises ComputationError (with the history in its message) when the Newton
    phase does not reach newton_tol in max_newton steps or the iteration breaks down.
    """
    t_start = time.perf_counter()
    rho = float(rho)
    if not (0 < eta_max < 1):
        raise InputError(f"eta_max must lie in (0, 1), got {eta_max!r}")
    if not np.isfinite(rho) or rho < 0:
        _check_positive("density rho (kg/m^3)", rho)
    system = SaddlePointSystem(space, mu, dirichlet_dofs, dirichlet_values, outlet_resistances=outlet_resistances,
                               pressure_nullspace=pressure_nullspace, viscous_form=viscous_form)
    if schur not in SCHUR_KINDS:
        raise InputError(f"schur must be one of {SCHUR_KINDS}, got {schur!r}")
    if velocity_amg not in VELOCITY_AMG_KINDS:
        raise InputError(f"velocity_amg must be one of {VELOCITY_AMG_KINDS}, got {velocity_amg!r}")
    system.schur, system.progress = schur, progress
    system.pcd_rho = rho
    system.restart = None if restart is None else int(restart)
    if inner_iterations:
        system.inner_tol, system.inner_maxiter = 1e-12, int(inner_iterations)
    f_full = system.load(body_force)
    assembly_s = time.perf_counter() - t_start
    lin_method = system.choose(method, symmetric=False)
    stokes_method = system.choose(method, symmetric=True)
    kf = (system.mu * system.K[system.free_nodes][:, system.free_nodes]).tocsr()
    stokes_diag = [kf, kf, kf] if viscous_form == "laplace" else None

    history: list[dict] = []
    t0 = time.perf_counter()
    # the Stokes hierarchy serves every later step, unless rebuilt with streamline diffusion
    system.reuse_velocity_amg = bool(reuse_amg) and not (velocity_amg == "streamline")
    iterative = lin_method != "direct"
    inexact = bool(inexact) and iterative
    # the Stokes field is only the initial guess: with inexact corrections it need not be solved
    # to the final tolerance (the corrections remove its error along with the convection)
    stokes_tol = max(tol, STOKES_GUESS_TOL) if inexact else tol
    u, p, s, info = system.solve(system.A, f_full, stokes_method, stokes_tol, symmetric=True,
                                 maxiter=maxiter, diag_blocks=stokes_diag)
    y = system.pack(u, p, s)
    ref = float(np.linalg.norm(system.reduced_rhs(system.A, f_full))) or 1.0

    def record(kind: str, y_new: np.ndarray, update: float, lin: dict, t_iter: float, F: sp.spmatrix) -> float:
        r = float(np.linalg.norm(_residual(system, F, f_full, y_new)))
        history.append({"kind": kind, "residual": r, "relative_residual": r / ref, "update": update,
                        "linear_iterations": int(lin.get("iterations", 1)), "eta": lin.get("eta", tol),
                        "seconds": time.perf_counter() - t_iter})
        if iterate_callback is not None:
            uu, pp, _ = system.expand(y_new)
            iterate_callback(history[-1], uu, pp)
        if progress is not None:
            progress(f"Navier-Stokes {kind} step {len(history) - 1}: relative residual {r / ref:.2e}, "
                     f"update {update:.1e}, {history[-1]['linear_iterations']} linear iterations "
                     f"(tol {history[-1]['eta']:.0e})")
        return r / ref

    streamline = velocity_amg == "streamline"

    def operators(u_blocked: np.ndarray):
        w = u_blocked.reshape(3, -1).T
        cvec, c = _convection_blocks(system, w, rho)
        oseen = system.A + cvec
        diag = None
        if viscous_form == "laplace" or streamline:
            def diag():       # built only when a step needs it (not for the backtracking trials)
                blk = kf + c[system.free_nodes][:, system.free_nodes]
                if streamline:
                    sd = asm.streamline_diffusion_p2(system.space, w, system.mu, rho)
                    blk = blk + sd[system.free_nodes][:, system.free_nodes]
                blk = blk.tocsr()
                return [blk, blk, blk]
        return oseen, diag

    def fail(reason: str):
        lines = "; ".join(f"{h['kind']} r={h['relative_residual']:.3e} du={h['update']:.2e}" for h in history)
        raise ComputationError(f"Navier-Stokes did not converge: {reason} (mu={system.mu:g} Pa.s, "
                               f"rho={rho:g} kg/m^3). History: {lines}")

    oseen, diag = operators(system.expand_raw(y)[0])
    info["eta"] = stokes_tol
    rel = record("stokes", y, float("nan"), info, t0, oseen)
    lin_iters = [info.get("iterations", 1)]

    rel0 = rel
    system.accept_partial = inexact

    if forcing not in FORCING_KINDS:
        raise InputError(f"forcing must be one of {FORCING_KINDS}, got {forcing!r}")
    forcing_kind = forcing

    def forcing(rel_cur: float) -> float:
        """Linear tolerance of the next correction, relative to the current nonlinear residual
        (Eisenstat-Walker style: loose far from the solution, tighter as the residual falls,
        never tighter than needed to reach newton_tol, never below tol)."""
        if not inexact:
            return tol
        eta = eta_max if forcing_kind == "constant" else min(eta_max, 0.1 * rel_cur / rel0)
        eta = max(eta, 0.5 * newton_tol / max(rel_cur, 1e-300))
        return float(min(max(eta, tol), eta_max))

    def step(kind: str, y_cur: np.ndarray, F_lin: sp.spmatrix, diag_blocks, F_res: sp.spmatrix):
        t_it = time.perf_counter()
        r = _residual(system, F_res, f_full, y_cur)
        F_ff = F_lin[system.free][:, system.free].tocsr()
        eta = forcing(float(np.linalg.norm(r)) / ref)
        if lsc_oseen and kind == "newton":
            system.schur_velocity_block = F_res[system.free][:, system.free].tocsr()
        system.pcd_velocity = system.expand_raw(y_cur)[0].reshape(3, -1).T
        if callable(diag_blocks):
            diag_blocks = diag_blocks()
        system.krylov_augment = tuple(directions[-augment:]) if augment > 0 else ()
        try:
            dy, lin = system.solve_reduced(F_ff, r, lin_method, eta, step_maxiter or maxiter, diag_blocks)
        finally:
            system.schur_velocity_block = None
            system.krylov_augment = ()
        if augment > 0:
            directions.append(dy)
            del directions[:-augment]
        lin["eta"] = eta
        y_new = y_cur + dy
        nf3 = len(system.free)
        un = float(np.linalg.norm(y_new[:nf3])) or 1.0
        update = float(np.linalg.norm(dy[:nf3])) / un
        return y_new, update, lin, t_it

    directions: list[np.ndarray] = []   # previous corrections (FGMRES augmentation)
    converged_picard = False
    best, stalled = rel, 0
    for _ in range(max_picard):
        if rel <= newton_tol:
            break
        y, update, lin, t_it = step("picard", y, oseen, diag, oseen)
        if not np.all(np.isfinite(y)):
            fail("Picard iterate is not finite")
        oseen, diag = operators(system.expand_raw(y)[0])
        rel = record("picard", y, update, lin, t_it, oseen)
        lin_iters.append(lin.get("iterations", 1))
        if update < picard_tol:
            converged_picard = True
            break
        # Picard contracts only at low Reynolds number; when the residual stops improving,
        # hand over to (damped) Newton rather than spend the remaining Picard steps
        stalled = stalled + 1 if rel > 0.9 * best else 0
        best = min(best, rel)
        if stalled >= PICARD_STALL_STEPS:
            break

    newton_steps = 0
    while rel > newton_tol:
        if newton_steps >= max_newton:
            fail(f"relative residual {rel:.3e} > newton_tol {newton_tol:.1e} after {max_newton} Newton steps"
                 + ("" if converged_picard else f" (Picard did not reach {picard_tol:g} first)"))
        u_full = system.expand_raw(y)[0]
        jac = oseen + asm.newton_matrix(system.space, u_full.reshape(3, -1).T, rho)
        y_full, update, lin, t_it = step("newton", y, jac, diag, oseen)
        # backtracking on the residual norm: full steps near the solution (quadratic
        # convergence), halved steps while a full one would increase the residual
        dy = y_full - y
        for damping in NEWTON_DAMPING:
            y_try = y + damping * dy
            if not np.all(np.isfinite(y_try)):
                continue
            oseen_try, diag_try = operators(system.expand_raw(y_try)[0])
            r_try = float(np.linalg.norm(_residual(system, oseen_try, f_full, y_try))) / ref
            if r_try < rel or damping == NEWTON_DAMPING[-1]:
                break
        if not np.all(np.isfinite(y_try)):
            fail("Newton iterate is not finite")
        y, oseen, diag = y_try, oseen_try, diag_try
        rel = record("newton", y, damping * update, lin, t_it, oseen)
        history[-1]["damping"] = damping
        lin_iters.append(lin.get("iterations", 1))
        newton_steps += 1

    u, p, s = system.expand(y)
    out = {"method": lin_method, "history": history, "iterations": int(sum(lin_iters)),
           "picard_iterations": sum(h["kind"] == "picard" for h in history),
           "newton_iterations": newton_steps, "relative_residual": rel,
           "residual_history": [h["relative_residual"] for h in history],
           "assembly_s": assembly_s, "solve_s": time.perf_counter() - t0,
           "n_dofs": space.n_dofs, "n_unknowns": system.n_unknowns,
           "pressure_nullspace": system.nullspace, "viscous_form": viscous_form, "tol": tol,
           "schur": system.schur_kind() if lin_method == "gmres" else None, "reuse_amg": bool(reuse_amg)}
    if system.n_s:
        out["outlet_pressures_Pa"] = s.tolist()
        out["outlet_flows_m3_s"] = system.outlet_flows(u).tolist()
    return FlowSolution(velocity=u, pressure=p, info=out)
