"""The uncertainty ensemble's samples and the band's statistics (`cfd.uncertainty`), without a solve."""
from __future__ import annotations

import numpy as np
import pytest

from cfd.lumen import lumen_from_tubes
from cfd.uncertainty.arguments import check_options
from cfd.uncertainty.band import band_record, interval, ratios
from cfd.uncertainty.ensemble import BaseSurface, draw_sample
from cfd.uncertainty.field import vertex_areas, weighted_rms
from foundation.errors import ComputationError, InputError
from foundation.surface_validity import check_surface
from tests.cfd.tube import two_end_kidney_tubes


@pytest.fixture(scope="module")
def kidney():
    v, f = lumen_from_tubes(two_end_kidney_tubes(), spacing_mm=0.35)
    return v, f, BaseSurface.of(v, f)


def test_samples_are_valid_and_their_rms_normal_offset_is_sigma(kidney):
    v, f, base = kidney
    sigma = 0.3
    areas = vertex_areas(v, f)
    seen = []
    for i in range(3):
        s = draw_sample(base, sigma, seed=4, index=i)
        report = check_surface(s.vertices, f)
        assert report.simulation_ready and report.genus == 0 and report.n_self_intersecting_pairs == 0
        offset = np.einsum("ij,ij->i", s.vertices - v, base.normals)
        # the wide tubes (radius 2.5-5 mm) leave the limit to half the lumen radius nearly idle
        assert weighted_rms(offset, areas) == pytest.approx(sigma, rel=0.05)
        assert np.linalg.norm(s.vertices - v - offset[:, None] * base.normals, axis=1).max() < 0.05 * sigma
        seen.append(s.vertices)
    assert not np.allclose(seen[0], seen[1])
    again = draw_sample(base, sigma, seed=4, index=1)
    assert np.array_equal(again.vertices, seen[1])        # a sample depends on (seed, index) only


def test_sigma_zero_gives_the_surface_itself(kidney):
    v, _, base = kidney
    s = draw_sample(base, 0.0, seed=0, index=0)
    assert np.array_equal(s.vertices, v) and s.rms_mm == 0.0


def test_inward_offsets_never_close_a_tube(kidney):
    v, f, base = kidney
    s = draw_sample(base, 0.0, seed=0, index=0, displacement=lambda rng: np.full(len(v), -10.0))
    offset = np.einsum("ij,ij->i", s.vertices - v, base.normals)
    assert check_surface(s.vertices, f).simulation_ready
    # half the local radius at most (the relaxation of pinched creases adds a little)
    assert np.all(-offset <= 0.55 * base.radius_mm) and np.median(-offset / base.radius_mm) > 0.45


def test_a_sample_that_cannot_be_made_valid_is_refused_after_its_draws(kidney):
    v, _, base = kidney

    def rough(rng):             # vertex noise of 3 mm: folds everywhere, no smooth offset
        return rng.normal(0.0, 3.0, size=len(v))

    with pytest.raises(ComputationError, match="all 2 draws"):
        draw_sample(base, 1.0, seed=0, index=0, max_draws=2, displacement=rough)


def test_the_band_collapses_on_samples_equal_to_the_reference():
    base = {"pressure_drop_Pa": 40.0, "pressure_drop_cmH2O": 40.0 / 98.0665, "wss_mean_Pa": 0.3}
    reference = {"pressure_drop_Pa": 37.0, "pressure_drop_cmH2O": 37.0 / 98.0665, "wss_mean_Pa": 0.28}
    band = band_record(base, reference, [dict(reference)] * 5, inflow_mL_min=1.0)
    for key, q in band["quantities"].items():
        assert q["median"] == q["p5"] == q["p95"] == base[key]
    assert ratios(band) == [1.0] * 5


def test_the_band_scales_by_the_ratio_and_counts_whitaker_classes():
    base = {"pressure_drop_Pa": 100.0, "pressure_drop_cmH2O": 1.0}
    reference = {"pressure_drop_Pa": 50.0, "pressure_drop_cmH2O": 0.5}
    dps = [25.0, 50.0, 75.0, 100.0, 125.0]                      # ratios 0.5 .. 2.5
    samples = [{"pressure_drop_Pa": d, "pressure_drop_cmH2O": d / 100.0} for d in dps]
    band = band_record(base, reference, samples, inflow_mL_min=1.0)
    q = band["quantities"]["pressure_drop_Pa"]
    assert q["samples"] == [50.0, 100.0, 150.0, 200.0, 250.0] and q["median"] == 150.0
    assert q["p5"] == pytest.approx(60.0) and q["p95"] == pytest.approx(240.0)
    # at 10 mL/min: 5, 10, 15, 20, 25 cmH2O -> unobstructed < 15 <= equivocal <= 22 < obstructed
    assert band["whitaker"]["counts"] == {"unobstructed": 2, "equivocal": 2, "obstructed": 1}
    assert band["whitaker"]["base_class"] == "unobstructed" and band["whitaker"]["of"] == 5
    assert interval([3.0])["p5"] == 3.0


@pytest.mark.parametrize("args, match", [((0, 0.3, None, 0), "samples"), ((3, -1.0, None, 0), "sigma"),
                                         ((3, float("nan"), None, 0), "sigma"), ((3, 0.3, 0.0, 0), "edge"),
                                         ((3, 0.3, None, -1), "seed"), ((True, 0.3, None, 0), "samples")])
def test_bad_options_are_refused(args, match):
    with pytest.raises(InputError, match=match):
        check_options(*args)
