"""Statistics over a cohort of patients: intervals that resample patients, not volumes.

    lo, hi = patient_bootstrap_interval({"P1": [0.91, 0.88], "P2": [0.95]}, np.median)

A patient's stages (pre and post) are resampled together, so that two volumes of one patient do
not count as two independent observations.
"""
from __future__ import annotations

from typing import Callable, Mapping, Sequence

import numpy as np


def patient_bootstrap_interval(values_by_patient: Mapping[str, Sequence[float]],
                               statistic: Callable[[np.ndarray], float], n: int = 2000, seed: int = 0,
                               level: float = 0.95) -> tuple[float, float]:
    """The `level` percentile interval of `statistic` over `n` resamples of the patients with
    replacement (each resample pools the chosen patients' values)."""
    patients = sorted(values_by_patient)
    if not patients:
        raise ValueError("no patients to resample")
    rng = np.random.default_rng(seed)
    arrays = [np.asarray(values_by_patient[p], dtype=np.float64) for p in patients]
    stats = [statistic(np.concatenate([arrays[i] for i in rng.integers(0, len(patients), len(patients))]))
             for _ in range(n)]
    tail = 100.0 * (1.0 - level) / 2.0
    return float(np.percentile(stats, tail)), float(np.percentile(stats, 100.0 - tail))
