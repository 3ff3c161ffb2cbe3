"""Settings of the finite-element flow solvers, as frozen values.

`KrylovOptions`: how a `stokes.SaddlePointSystem` solves its linear systems iteratively; given
when the system is built and never changed afterwards. `NonlinearOptions`: the Picard / Newton
iteration of `navier_stokes.solve_navier_stokes`. Both check their fields when built (InputError).
Why the defaults are what they are: benchmarks/results_solve.md.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from foundation.errors import InputError

SCHUR_KINDS = ("auto", "mass", "lsc", "pcd")
VELOCITY_AMG_KINDS = ("stokes", "streamline")

ETA_MAX = 1e-5
"""Linear tolerance of an inexact Picard / Newton correction, relative to the current nonlinear
residual, except where finishing needs less (`navier_stokes.FINAL_ETA_CAP`): looser corrections
miss the slowly resolved pressure mode of a jet through a narrow junction, and Newton stagnates
(benchmarks/results_solve.md)."""


@dataclass(frozen=True)
class KrylovOptions:
    """Iterative solves of a saddle-point system.

    schur: the GMRES pressure Schur approximation, "mass" (mu^-1 diag(Mp)), "lsc" (least-squares
    commutator), "pcd" (pressure convection-diffusion, for solves given a convecting velocity;
    the others fall back to "auto") or "auto" (LSC when a natural boundary fixes the pressure,
    mass for enclosed flow; `SaddlePointSystem.schur_kind`). reuse_velocity_amg: keep the first
    velocity AMG hierarchy built for every later solve. progress: optional callable(str)
    receiving a line every krylov.PROGRESS_EVERY Krylov iterations and at the end.
    """

    schur: str = "auto"
    reuse_velocity_amg: bool = False
    progress: Callable[[str], None] | None = None

    def __post_init__(self) -> None:
        if self.schur not in SCHUR_KINDS:
            raise InputError(f"schur must be one of {SCHUR_KINDS}, got {self.schur!r}")


@dataclass(frozen=True)
class NonlinearOptions:
    """The Picard / Newton iteration of a steady Navier-Stokes solve.

    Picard steps run until the relative velocity update is below picard_tol (at most
    max_picard steps), then Newton steps until the relative nonlinear residual is at most
    newton_tol (at most max_newton steps). eta_max: the relative tolerance of an inexact
    correction (ETA_MAX), looser only where finishing needs less (`navier_stokes.FINAL_ETA_CAP`).
    velocity_amg: the velocity-block AMG of the corrections, "streamline"
    (rebuilt every step on mu K + rho C(u_k) plus a streamline-diffusion term, a preconditioner
    only: assembly.streamline_diffusion_p2) or "stokes" (with reuse_amg the hierarchy of mu K,
    built once; without, rebuilt every step on mu K + rho C(u_k)).
    """

    picard_tol: float = 1e-3
    newton_tol: float = 1e-9
    max_picard: int = 30
    max_newton: int = 15
    eta_max: float = ETA_MAX
    velocity_amg: str = "streamline"
    reuse_amg: bool = True

    def __post_init__(self) -> None:
        if not (0 < self.eta_max < 1):
            raise InputError(f"eta_max must lie in (0, 1), got {self.eta_max!r}")
        if self.velocity_amg not in VELOCITY_AMG_KINDS:
            raise InputError(f"velocity_amg must be one of {VELOCITY_AMG_KINDS}, got {self.velocity_amg!r}")
