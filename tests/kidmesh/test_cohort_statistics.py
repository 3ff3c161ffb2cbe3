"""Patient-bootstrap intervals: patients are resampled, a patient's stages stay together."""
from __future__ import annotations

import numpy as np
import pytest

from kidmesh.cohort_statistics import patient_bootstrap_interval


def test_one_patient_has_no_spread_whatever_its_stages():
    # resampling volumes would spread 0.2 and 0.9; resampling the one patient cannot
    assert patient_bootstrap_interval({"P1": [0.2, 0.9]}, np.mean) == (pytest.approx(0.55), pytest.approx(0.55))


def test_the_interval_holds_the_estimate_and_narrows_with_more_patients():
    rng = np.random.default_rng(4)
    few = {f"P{k}": list(rng.normal(0.9, 0.05, 2)) for k in range(8)}
    many = {f"P{k}": list(rng.normal(0.9, 0.05, 2)) for k in range(128)}
    lo, hi = patient_bootstrap_interval(few, np.mean)
    assert lo < np.mean(np.concatenate(list(few.values()))) < hi
    lo2, hi2 = patient_bootstrap_interval(many, np.mean)
    assert hi2 - lo2 < 0.6 * (hi - lo)


def test_no_patients_is_an_error():
    with pytest.raises(ValueError, match="no patients"):
        patient_bootstrap_interval({}, np.mean)
