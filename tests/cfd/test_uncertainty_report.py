"""The uncertainty band in the per-patient report (`cfd.report.uncertainty_section`), on the
analytic fixture patient (tests/cfd/report_fixtures.py) with a band.json written beside it."""
from __future__ import annotations

import json
from unittest import mock

import pytest
from report_fixtures import shared_case
from test_report_virtual import _Cells, _no_renderings

from cfd.report import StageInputs, build_report, parse_sweep_spec
from cfd.report import build as report_build
from cfd.uncertainty.band import band_record
from foundation.errors import InputError


def _band(summary: dict, factors: list[float], edge_mm: float | None = 1.2) -> dict:
    keys = ("pressure_drop_Pa", "pressure_drop_cmH2O", "resistance_Pa_s_per_mL", "wss_mean_Pa", "wss_p99_Pa",
            "wss_max_Pa")
    base = {k: summary[k] for k in keys}
    samples = [{k: v * f for k, v in base.items()} for f in factors]
    return {"band": band_record(base, base, samples, 1.0), "options": {"samples": len(factors), "sigma_mm": 0.31,
                                                                       "edge_mm": edge_mm}}


def _page(tmp_path_factory, edge_mm: float | None):
    case = shared_case()
    folder = tmp_path_factory.mktemp("band")
    band = folder / "pre_band.json"
    band.write_text(json.dumps(_band(case.summaries["pre"], [0.8, 0.9, 1.0, 1.1, 1.3], edge_mm)))
    stages = {s: StageInputs(case.results[s], case.meshes[s], case.surfaces[s], case.metrics.get(s),
                             uncertainty=band if s == "pre" else None) for s in ("pre", "post")}
    sweeps = [parse_sweep_spec(f"kind={e['kind']},stage={e['stage']},value={e['value']},summary={e['summary']}")
              for e in case.sweeps if e["stage"] in stages]
    out = folder / "report.html"
    with mock.patch.object(report_build, "render_stage_images", _no_renderings):
        build_report("P001", stages, sweeps, out)
    parsed = _Cells()
    parsed.feed(out.read_text(encoding="utf-8"))
    return out.read_text(encoding="utf-8"), parsed, json.loads(band.read_text())


@pytest.fixture(scope="module")
def page(tmp_path_factory):
    return _page(tmp_path_factory, 1.2)


def test_the_band_says_how_its_samples_were_meshed(page, tmp_path_factory):
    assert "meshed at 1.2 mm" in page[0] and "moving its nodes" not in page[0]
    moved = _page(tmp_path_factory, None)[0]
    assert "moving its nodes" in moved and "coarse mesh" not in moved


def test_the_report_shows_each_number_as_median_and_interval_beside_the_base(page):
    text, parsed, band = page
    assert "Uncertainty band (geometry)" in text and "grid convergence index" in text
    for key in ("pressure_drop_Pa", "resistance_Pa_s_per_mL", "wss_p99_Pa"):
        q = band["band"]["quantities"][key]
        cell = next(m for m in parsed.marks if m.get("data-band") and m.get("data-key") == key)
        median, p5, p95 = map(float, cell["data-band"].split(","))
        assert (median, p5, p95) == (q["median"], q["p5"], q["p95"]) and p5 < median < p95
        assert "[" in cell["text"] and cell["data-stage"] == "pre"
    assert not any(m.get("data-band") and m.get("data-stage") == "post" for m in parsed.marks)


def test_the_whitaker_class_is_a_count_of_the_samples(page):
    _, parsed, _ = page
    cell = next(m for m in parsed.marks if "data-whitaker-of" in m)
    assert cell["data-whitaker-of"] == "5" and "of 5" in cell["text"]
    assert int(cell["data-whitaker-obstructed"]) <= 5


def test_a_malformed_band_is_refused_naming_it(tmp_path):
    case = shared_case()
    bad = tmp_path / "band.json"
    bad.write_text(json.dumps({"quantities": {}}))
    stages = {"pre": StageInputs(case.results["pre"], case.meshes["pre"], uncertainty=bad)}
    with mock.patch.object(report_build, "render_stage_images", _no_renderings), \
            pytest.raises(InputError, match="band.json of `kidmesh uncertainty`") as err:
        build_report("P001", stages, [], tmp_path / "r.html")
    assert str(err.value.path) == str(bad) and not (tmp_path / "r.html").exists()

