"""Error types that the command line turns into one clear message and a documented exit code.

Exit codes (documented in the README):
    0  success
    1  the input was read but is not acceptable for its purpose (e.g. `validate`: not simulation-ready)
    2  bad input: missing, unreadable, malformed or out-of-range file, argument or configuration
    3  the computation failed on valid input (solver did not converge, detection ambiguous, ...)
    4  the environment failed: output folder unwritable, disk full
"""
from __future__ import annotations

from pathlib import Path


class KidMeshError(Exception):
    """Base of every error meant for a user; `str(err)` is the whole message."""

    exit_code: int = 3

    def __init__(self, problem: str, path: str | Path | None = None) -> None:
        self.path = None if path is None else str(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}" if self.path else problem)


class InputError(KidMeshError):
    """A user's input (file, argument, configuration) is wrong; names the input and the problem."""

    exit_code = 2


class NotAcceptedError(KidMeshError):
    """The input is well formed but fails the checks for its purpose (one reason per line)."""

    exit_code = 1


class ComputationError(KidMeshError):
    """Valid input on which the computation failed (no convergence, ambiguous detection)."""

    exit_code = 3


class EnvironmentFailure(KidMeshError):
    """The machine refused: unwritable folder, disk full."""

    exit_code = 4
