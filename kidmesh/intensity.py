"""Intensity scaling of network inputs: percentile clip, then z-score."""
from __future__ import annotations

import numpy as np

from foundation.errors import ComputationError

#: Intensity percentiles clipped before z-scoring (robust to a few hot voxels).
CLIP_PERCENTILES = (0.5, 99.5)


def zscore(array: np.ndarray, percentiles: tuple[float, float] = CLIP_PERCENTILES) -> tuple[np.ndarray, dict[str, float]]:
    """Clip at the given percentiles, then z-score -> (float32 array, record of the constants)."""
    lo, hi = (float(v) for v in np.percentile(array, percentiles))
    clipped = np.clip(array, lo, hi, dtype=np.float64) if hi > lo else array.astype(np.float64)
    mean, std = float(clipped.mean()), float(clipped.std())
    if not std > 0:
        raise ComputationError("the crop has a constant intensity (it lies in an empty part of the image?)")
    return ((clipped - mean) / std).astype(np.float32), {"clip_low": lo, "clip_high": hi,
                                                         "mean": mean, "std": std}
