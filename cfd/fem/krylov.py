"""Restarted GMRES for the non-symmetric saddle-point systems, and what it carries between solves.

* `gmres`: GMRES with fixed right preconditioning that keeps the corrections of earlier cycles
  across restarts (GCRO, de Sturler 1999) and, given a `SlowModes`, starts from the slow modes
  that earlier solves of nearby systems found (recycling, Parks et al. 2006).
* `SlowModes`: those modes, approximate eigenvectors of the preconditioned operator with the
  smallest eigenvalues (harmonic Ritz vectors), carried from one Picard / Newton correction to
  the next of a Navier-Stokes solve.
* `KrylovResult`, `report_progress`: what the Krylov solvers of this package return and how
  they report progress.
"""
from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from foundation.errors import ComputationError


@dataclass
class KrylovResult:
    x: np.ndarray
    iterations: int
    converged: bool
    residuals: list[float] = field(default_factory=list)   # relative, per iteration


PROGRESS_EVERY = 100
"""Krylov solvers report (progress callback) every this many iterations and at the end."""


def report_progress(progress, name: str, it: int, rel: float, t0: float, done: bool = False) -> None:
    """Send one progress line to `progress` (a callable(str) or None) every PROGRESS_EVERY
    iterations and at the end (`done`); t0: the solve's start (time.perf_counter)."""
    if progress is not None and (done or it % PROGRESS_EVERY == 0):
        progress(f"{name} it {it}: relative residual {rel:.2e}{' (done)' if done else ''}, "
                 f"{time.perf_counter() - t0:.1f} s")


# GMRES basis rows allocated first; doubled when a cycle needs more (up to `restart`)
GMRES_FIRST_BLOCK = 64
# Memory the GMRES basis V may take when the restart length is chosen by size (the recycled
# C and U rows come on top: 2 x RECYCLED_CORRECTIONS rows, allocated at the first restart, and
# 2 x SlowModes.size rows when slow modes are carried; the basis grows by doubling, so for a
# moment it holds up to 1.5 x its final rows)
RESTART_MEMORY_BYTES = 2 * 2**30
MIN_RESTART, MAX_RESTART = 100, 500
REORTHOGONALIZE_BELOW = 2 ** -0.5
"""A GMRES step orthogonalises its new vector a second time when the first pass left less than
this fraction of its norm ("twice is enough", Giraud, Langou and Rozloznik 2005)."""
RECYCLED_CORRECTIONS = 10
"""Corrections of earlier cycles that a restarted `gmres` keeps (GCRO with truncation): restarts
without them stall on systems whose Krylov space outgrows the restart length, as the 1.15 M- and
1.49 M-unknown phantom Stokes systems did under the earlier flexible GMRES (restarts of 116 and 100)
(benchmarks/results_solve.md, "Restarts that keep their corrections")."""


def restart_for(n_unknowns: int) -> int:
    """GMRES restart length for a system of `n_unknowns`: as long as RESTART_MEMORY_BYTES allow
    for the basis V, within [MIN_RESTART, MAX_RESTART]. Why long: a restart throws away the
    slow modes that the Krylov space had almost resolved, and short restarts stalled the Stokes
    solve of thin phantom meshes (benchmarks/results_solve.md, "FGMRES restart" and "Restarts
    that keep their corrections")."""
    fit = RESTART_MEMORY_BYTES // (8 * max(int(n_unknowns), 1))
    return int(np.clip(fit, MIN_RESTART, MAX_RESTART))


@dataclass
class SlowModes:
    """Slow modes carried from one `gmres` solve to the next of a sequence of nearby systems.

    vectors: (k, n) solution-space vectors u (k <= size, unit norm), or None before the first
    solve. Each solve re-images them under its own operator (k products A u, not counted as
    iterations), starts from the part of its residual they resolve and searches its Krylov
    space orthogonally to their images (GCRO), then adds up to `per_solve` harmonic Ritz
    vectors of its longest cycle (per_solve more preconditioner applications): approximate
    eigenvectors of the deflated preconditioned operator with the smallest |eigenvalue|, the
    modes that Krylov iterations resolve last. Beyond `size`, the carried vectors give way to
    the new ones. Recycling as in GCRO-DR (Parks, de Sturler, Mackey, Johnson and Maiti, SIAM
    J. Sci. Comput. 28, 2006), with the new vectors chosen from one cycle alone.
    """

    size: int = 10
    per_solve: int = 5
    vectors: np.ndarray | None = None

    def __post_init__(self) -> None:
        if not 1 <= self.per_solve <= self.size:
            raise ValueError(f"SlowModes needs 1 <= per_solve <= size, got {self.per_solve} and {self.size}")


def _reimaged(matvec, vectors: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(U, C) with span(U) = span(vectors), A U = C and C orthonormal (rows); directions whose
    images are numerically dependent are dropped (an SVD of the images)."""
    images = np.array([matvec(u) for u in vectors])
    if not np.all(np.isfinite(images)):
        raise ComputationError("GMRES: the operator returned non-finite values on the carried slow modes")
    w, s, zt = np.linalg.svd(images.T, full_matrices=False)
    keep = s > 1e-10 * (s[0] if len(s) else 1.0)
    c = w[:, keep].T
    u = (zt[keep] / s[keep, None]) @ vectors
    return u, c


def _harmonic_ritz(h_bar: np.ndarray, count: int) -> np.ndarray:
    """(k, j) orthonormal real coefficients of the `count` harmonic Ritz vectors with the smallest
    |theta| of an Arnoldi relation A V_k = V_{k+1} h_bar (h_bar (k + 1, k)); a complex pair gives
    its real and imaginary parts (once). Empty when h_bar's square part is singular."""
    k = h_bar.shape[1]
    square = h_bar[:k, :k]
    e_k = np.zeros(k)
    e_k[-1] = 1.0
    try:
        f = np.linalg.solve(square.T, e_k)
    except np.linalg.LinAlgError:
        return np.zeros((k, 0))
    theta, vecs = np.linalg.eig(square + h_bar[k, k - 1] ** 2 * np.outer(f, e_k))
    cols: list[np.ndarray] = []
    for i in np.argsort(np.abs(theta)):
        if theta[i].imag < 0:          # the conjugate of a pair: its partner gave both parts
            continue
        cols.append(vecs[:, i].real)
        if theta[i].imag > 0:
            cols.append(vecs[:, i].imag)
        if len(cols) >= count:
            break
    if not cols:
        return np.zeros((k, 0))
    q, r = np.linalg.qr(np.array(cols[:count]).T)
    return q[:, np.abs(np.diag(r)) > 1e-12 * np.abs(r).max()]


@dataclass
class _Candidates:
    """Slow-mode candidates of one cycle of k steps, before their preconditioner application:
    u_i = M^-1 y_i - w_i with y = G^T V_k (j, n) and w = (C^T A M^-1 V_k G)^T U (j, n) or None,
    G the harmonic Ritz coefficients: the cycle's search direction for coefficients g is
    M^-1 V g - U (C^T A M^-1 V) g."""

    k: int
    y: np.ndarray
    w: np.ndarray | None


def _candidates(h_bar: np.ndarray, vs: np.ndarray, b_c: np.ndarray, kept_u: np.ndarray,
                count: int) -> _Candidates | None:
    """The candidates of a cycle with Hessenberg h_bar (k + 1, k), basis vs (>= k rows),
    C^T A M^-1 V (c, k) and kept U (c, n); a few rows of n, so the cycle's basis can go."""
    k = h_bar.shape[1]
    coef = _harmonic_ritz(h_bar, count)
    if coef.shape[1] == 0:
        return None
    w = (b_c @ coef).T @ kept_u if len(kept_u) else None
    return _Candidates(k, coef.T @ vs[:k], w)


def _add_slow_modes(slow: SlowModes, cand: _Candidates | None, carried_u: np.ndarray, precond) -> None:
    """Carry forward the solve's slow modes: the vectors it was given (carried_u) and the new
    ones of its longest cycle, at most slow.size, the new ones kept first."""
    new = []
    if cand is not None:
        for i, y in enumerate(cand.y):
            u = precond(y)
            if cand.w is not None:
                u = u - cand.w[i]
            norm = float(np.linalg.norm(u))
            if norm > 0 and np.isfinite(norm):
                new.append(u / norm)
    carried = [u / (float(np.linalg.norm(u)) or 1.0) for u in carried_u]
    kept = carried + new
    slow.vectors = np.array(kept[-slow.size:]) if kept else None


@dataclass
class _CycleResult:
    """One cycle's correction, its image A correction (None unless asked for), its number of
    steps, and what the slow modes need: the Hessenberg matrix before the rotations (k + 1, k),
    the basis V (>= k + 1 rows) and C^T A M^-1 V (c, k)."""

    step: np.ndarray
    image: np.ndarray | None
    k: int
    h_bar: np.ndarray
    basis: np.ndarray
    b_c: np.ndarray


def gmres(matvec, b: np.ndarray, precond, tol: float = 1e-8, restart: int = 100,
          maxiter: int = 1000, progress=None, recycle: int = 0,
          augment: Sequence[np.ndarray] = (), slow_modes: SlowModes | None = None) -> KrylovResult:
    """Right-preconditioned restarted GMRES from x0 = 0; stops when the true residual
    ||b - A x|| <= tol ||b||, computed at the start of every cycle (the recurrence's estimate
    only ends a cycle early).

    precond must be a fixed linear operator (as every preconditioner of linear_solvers is): the
    search directions M^-1 v_k are not stored but recovered as M^-1 (V y), one more application
    per cycle, which halves the memory of a cycle against flexible GMRES (Saad 1993) and so
    doubles the restart length the memory allows.
    recycle: how many corrections of earlier cycles a restart keeps (GCRO with truncation,
    de Sturler, SIAM J. Numer. Anal. 1999, keeping the newest, as scipy's gcrotmk does by
    default). Each finished cycle's correction u and its image c = A u (from the Arnoldi
    relation, no extra product) are kept, the c orthonormal; later cycles build their Krylov
    space for (I - C C^T) A M^-1 and minimise the residual over span(U) as well, so a restart
    no longer throws away the slow modes that earlier cycles resolved. The first cycle is plain
    GMRES(restart) unless slow_modes brings vectors: then they are kept from the start (on top
    of the `recycle` corrections) and the solve updates them for the next one (`SlowModes`).
    progress: optional callable(str), called every PROGRESS_EVERY iterations and at the end.
    augment: vectors used, in the first cycle, as the first search directions in place of
    M^-1 v_k (each costs one matvec and counts as an iteration; they are stored). No solver
    passes any; a research comparison (benchmarks/results_solve.md).
    """
    t_start = time.perf_counter()
    n = len(b)
    x = np.zeros(n)
    bnorm = float(np.linalg.norm(b)) or 1.0
    history: list[float] = []
    total = 0
    kept_c = np.zeros((0, n))         # orthonormal images A u of the kept corrections
    kept_u = np.zeros((0, n))
    if slow_modes is not None and slow_modes.vectors is not None and slow_modes.vectors.shape[1] == n:
        kept_u, kept_c = _reimaged(matvec, slow_modes.vectors)
    n_carried = len(kept_u)
    best: _Candidates | None = None
    converged = projected = False
    while True:
        # the true residual decides: the recurrence's estimate can be below tol while b - A x,
        # with the rounding of M^-1 (V y), is not (then the next cycle starts from it)
        r = b - matvec(x) if total or projected else b.copy()
        beta = float(np.linalg.norm(r))
        if beta <= tol * bnorm:
            converged = True
            break
        if total >= maxiter:
            break
        if len(kept_c):               # the residual is orthogonal to C in exact arithmetic; make it so
            coef = kept_c @ r
            x += coef @ kept_u
            r -= coef @ kept_c
            beta = float(np.linalg.norm(r))
            if beta <= tol * bnorm and not projected:
                projected = True      # the kept vectors may have solved it: check the true residual
                continue
        projected = True
        m = min(restart, maxiter - total)
        aug = augment if total == 0 else ()
        cycle = _cycle(matvec, precond, r, beta, m, tol, bnorm, kept_c, kept_u, aug,
                       history, progress, t_start, total, want_image=recycle > 0)
        total += cycle.k
        if cycle.k == 0:              # breakdown before any step (a useless augmentation vector)
            break
        x += cycle.step
        # slow modes from the longest cycle (the latest of equal ones), not from a short last one
        if slow_modes is not None and not len(aug) and cycle.k >= 2 * slow_modes.per_solve \
                and (best is None or cycle.k >= best.k):
            best = _candidates(cycle.h_bar, cycle.basis, cycle.b_c, kept_u, slow_modes.per_solve) or best
        scale = 0.0 if cycle.image is None else float(np.linalg.norm(cycle.image))
        if recycle > 0 and scale > 0:
            tail = slice(n_carried, None)
            kept_c = np.concatenate([kept_c[:n_carried],
                                     np.concatenate([kept_c[tail], (cycle.image / scale)[None]])[-recycle:]])
            kept_u = np.concatenate([kept_u[:n_carried],
                                     np.concatenate([kept_u[tail], (cycle.step / scale)[None]])[-recycle:]])
        cycle = None                  # let the basis go before the next cycle allocates its own
    report_progress(progress, "GMRES", total, beta / bnorm, t_start, done=True)
    if slow_modes is not None and (best is not None or n_carried):
        _add_slow_modes(slow_modes, best, kept_u[:n_carried], precond)
    return KrylovResult(x, total, converged, history or [beta / bnorm])


def _cycle(matvec, precond, r: np.ndarray, beta: float, m: int, tol: float, bnorm: float,
           kept_c: np.ndarray, kept_u: np.ndarray, augment: Sequence[np.ndarray], history: list[float],
           progress, t_start: float, done_before: int, want_image: bool) -> _CycleResult:
    """One GMRES cycle of at most m steps from residual r (norm beta) for (I - C C^T) A M^-1;
    appends each step's estimated relative residual to history. want_image: also return the
    correction's image A correction (from the Arnoldi relation)."""
    n = len(r)
    # the basis grows as it is used: a long restart costs memory only when it is needed
    cap = min(m, GMRES_FIRST_BLOCK)
    vs = np.zeros((cap + 1, n))
    n_aug = min(len(augment), m)
    zs_aug = np.zeros((n_aug, n))
    h = np.zeros((m + 1, m))
    h_raw = np.zeros((m + 1, m))       # the Hessenberg matrix before the Givens rotations
    b_c = np.zeros((len(kept_c), m))   # C^T A z_k
    cs, sn = np.zeros(m), np.zeros(m)
    g = np.zeros(m + 1)
    g[0] = beta
    vs[0] = r / beta
    k_done = 0
    for k in range(m):
        if k == cap:
            cap = min(m, 2 * cap)
            vs = np.concatenate([vs, np.zeros((cap + 1 - len(vs), n))])
        if k < n_aug:
            za = np.asarray(augment[k], dtype=np.float64)
            zs_aug[k] = za / (float(np.linalg.norm(za)) or 1.0)
            w = matvec(zs_aug[k])
        else:
            w = matvec(precond(vs[k]))
        norm_in = float(np.linalg.norm(w))
        for _ in range(2):
            # classical Gram-Schmidt, a second pass only where the first cancelled most of w
            # (the criterion of Daniel, Gragg, Kaufman and Stewart 1976): each pass reads the
            # whole basis twice, which for long cycles costs as much as the preconditioner
            if len(kept_c):
                coef = kept_c @ w
                w -= coef @ kept_c
                b_c[:, k] += coef
            coef = vs[:k + 1] @ w
            w -= coef @ vs[:k + 1]
            h[:k + 1, k] += coef
            norm_out = float(np.linalg.norm(w))
            if norm_out > REORTHOGONALIZE_BELOW * norm_in:
                break
            norm_in = norm_out
        h[k + 1, k] = norm_out
        if not np.isfinite(h[k + 1, k]):
            raise ComputationError("GMRES: the operator or the preconditioner returned non-finite values")
        h_raw[:k + 2, k] = h[:k + 2, k]
        if h[k + 1, k] > 0:
            vs[k + 1] = w / h[k + 1, k]
        if not _givens_step(h, cs, sn, g, k):   # A z_k = 0 (a useless augmentation vector)
            break
        k_done = k + 1
        history.append(abs(g[k + 1]) / bnorm)
        if history[-1] <= tol:
            break
        report_progress(progress, "GMRES", done_before + k_done, history[-1], t_start)
    if k_done == 0:
        return _CycleResult(np.zeros(n), None, 0, h_raw[:1, :0], vs, b_c[:, :0])
    y = np.linalg.solve(np.triu(h[:k_done, :k_done]), g[:k_done])
    # the correction Z y - U B y, with Z y = [augmentation | M^-1 V] y; its image is V H y
    n_a = min(n_aug, k_done)
    step = y[:n_a] @ zs_aug[:n_a] if n_a else np.zeros(n)
    if k_done > n_a:
        step += precond(y[n_a:] @ vs[n_a:k_done])
    if len(kept_c):
        step -= (b_c[:, :k_done] @ y) @ kept_u
    image = (h_raw[:k_done + 1, :k_done] @ y) @ vs[:k_done + 1] if want_image else None
    return _CycleResult(step, image, k_done, h_raw[:k_done + 1, :k_done], vs, b_c[:, :k_done])


def _givens_step(h: np.ndarray, cs: np.ndarray, sn: np.ndarray, g: np.ndarray, k: int) -> bool:
    """Apply the earlier rotations to column k of the Hessenberg matrix h, then the new one that
    zeroes h[k + 1, k], updating the rotated right-hand side g; False when the column is zero."""
    for i in range(k):
        t = cs[i] * h[i, k] + sn[i] * h[i + 1, k]
        h[i + 1, k] = -sn[i] * h[i, k] + cs[i] * h[i + 1, k]
        h[i, k] = t
    den = np.hypot(h[k, k], h[k + 1, k])
    if den == 0.0:
        return False
    cs[k], sn[k] = h[k, k] / den, h[k + 1, k] / den
    h[k, k] = den
    h[k + 1, k] = 0.0
    g[k + 1] = -sn[k] * g[k]
    g[k] = cs[k] * g[k]
    return True
