"""The options of an uncertainty ensemble, checked before any file is read (no heavy imports)."""
from __future__ import annotations

import math

from foundation.errors import InputError

MAX_SAMPLES = 200            # a bound on the cost: each sample is one mesh and one solve
MAX_SIGMA_MM = 5.0           # beyond a few mm a normal offset no longer describes a reconstruction error
MIN_EDGE_MM, MAX_EDGE_MM = 0.05, 20.0


def check_options(samples: int, sigma_mm: float, edge_mm: float | None, seed: int,
                  names: tuple[str, str, str, str] = ("samples", "sigma_mm", "edge_mm", "seed")) -> None:
    """InputError unless `samples` is an integer in [1, MAX_SAMPLES], `sigma_mm` (the RMS normal
    displacement, mm) a finite number in [0, MAX_SIGMA_MM], `edge_mm` None or a number of mm in
    [MIN_EDGE_MM, MAX_EDGE_MM] and `seed` an integer in [0, 2^32); `names` are those the user
    typed (e.g. "--samples")."""
    n_samples, n_sigma, n_edge, n_seed = names
    if isinstance(samples, bool) or not isinstance(samples, int) or not 1 <= samples <= MAX_SAMPLES:
        raise InputError(f"{n_samples} must be a whole number of samples in 1-{MAX_SAMPLES}, got {samples!r}")
    if isinstance(sigma_mm, bool) or not isinstance(sigma_mm, (int, float)) or not math.isfinite(sigma_mm) \
            or not 0.0 <= sigma_mm <= MAX_SIGMA_MM:
        raise InputError(f"{n_sigma} must be an RMS displacement in 0-{MAX_SIGMA_MM:g} mm, got {sigma_mm!r} "
                         "(take the reconstruction's measured surface distance, e.g. its ASSD)")
    if edge_mm is not None and (isinstance(edge_mm, bool) or not isinstance(edge_mm, (int, float))
                                or not math.isfinite(edge_mm) or not MIN_EDGE_MM <= edge_mm <= MAX_EDGE_MM):
        raise InputError(f"{n_edge} must be a tetrahedron edge in {MIN_EDGE_MM:g}-{MAX_EDGE_MM:g} mm, got {edge_mm!r}")
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2 ** 32:
        raise InputError(f"{n_seed} must be a whole number in 0-{2 ** 32 - 1}, got {seed!r}")
