"""The virtual post-operative stage (`kidmesh pyeloplasty`) in the per-patient report and in the
cohort summary, on the analytic fixture patient (tests/cfd/report_fixtures.py: `virtual_case`)."""
from html.parser import HTMLParser
from unittest import mock

import pytest

from cfd import cohort
from cfd.report import StageInputs, build_report, format_change, format_value, parse_sweep_spec
from cfd.report import build as report_build
from foundation.errors import InputError
from kidmesh.cli import main
from report_fixtures import PYELOPLASTY_RECORD, virtual_case


class _Cells(HTMLParser):
    """Every element's data- attributes and its text (for td and span elements)."""

    def __init__(self):
        super().__init__()
        self.marks: list[dict] = []
        self._open: list[dict] = []

    def handle_starttag(self, tag, attrs):
        marks = {k: v for k, v in attrs if k.startswith("data-")}
        if marks:
            marks["text"] = ""
            self.marks.append(marks)
            if tag == "td":
                self._open.append(marks)

    def handle_endtag(self, tag):
        if tag == "td" and self._open:
            self._open.pop()

    def handle_data(self, data):
        if self._open:
            self._open[-1]["text"] += data

    def one(self, **attrs) -> dict:
        found = [m for m in self.marks if all(m.get(f"data-{k}") == v for k, v in attrs.items())]
        assert len(found) == 1, (attrs, len(found))
        return found[0]


def _no_renderings(stages, size):
    """The renderings are those of any stage (tests/cfd/test_report.py renders): left out here."""
    return {}, {"view_height_mm": 1.0, "wss_range_Pa": (1.0, 2.0), "pressure_range_Pa": (0.0, 1.0),
                "speed_range_m_s": (1.0, 2.0), "sections": {}, "section_error": {}}


def _stages(case, names=("pre", "virtual", "post")):
    return {s: StageInputs(case.results[s], case.meshes[s], case.surfaces[s], case.metrics.get(s),
                           case.pyeloplasty if s == "virtual" else None) for s in names}


def _sweeps(case, names=("pre", "virtual", "post")):
    return [parse_sweep_spec(f"kind={e['kind']},stage={e['stage']},value={e['value']},summary={e['summary']}")
            for e in case.sweeps if e["stage"] in names]


@pytest.fixture(scope="module")
def page(tmp_path_factory):
    case = virtual_case()
    out = tmp_path_factory.mktemp("virtual") / "report.html"
    with mock.patch.object(report_build, "render_stage_images", _no_renderings):
        build_report("P001", _stages(case), _sweeps(case), out)
    text = out.read_text(encoding="utf-8")
    parsed = _Cells()
    parsed.feed(text)
    return text, parsed


def test_the_virtual_column_holds_its_summary_and_its_change_against_pre(page):
    text, parsed = page
    s = virtual_case().summaries
    assert '<th class="stage-virtual">Virtual post (pyeloplasty)</th>' in text
    assert "<th>Change virtual post vs pre</th>" in text and "<th>Change post vs pre</th>" in text
    for key in ("pressure_drop_Pa", "resistance_Pa_s_per_mL", "wss_p99_Pa", "wss_mean_Pa"):
        cell = parsed.one(stage="virtual", key=key)
        assert float(cell["data-value"]) == s["virtual"][key] and cell["text"] == format_value(s["virtual"][key])
        for of in ("virtual", "post"):
            expected = 100 * (s[of][key] - s["pre"][key]) / s["pre"][key]
            change = parsed.one(key=key, **{"change-of": of})
            assert float(change["data-change"]) == pytest.approx(expected, rel=1e-12), (key, of)
            assert change["text"] == format_change(expected)
    # the widened UPJ lowers the pressure drop, and less than the real operation on this fixture
    assert s["post"]["pressure_drop_Pa"] < s["virtual"]["pressure_drop_Pa"] < s["pre"]["pressure_drop_Pa"]
    assert "The virtual pyeloplasty (the pre-operative geometry with its UPJ narrowing widened) predicts" in text


def test_the_virtual_whitaker_reading_and_the_sweeps_on_one_mesh(page):
    text, parsed = page
    readings = {m["data-stage"]: float(m["data-whitaker"]) for m in parsed.marks if "data-whitaker" in m}
    assert set(readings) == {"pre", "virtual", "post"}
    assert readings["post"] < readings["virtual"] < readings["pre"]
    assert "The virtual post&#x27;s Whitaker reading is" in text or "The virtual post's Whitaker reading is" in text
    assert parsed.one(stage="virtual", absent="gci")                 # one mesh: no GCI, and it says so
    assert parsed.one(stage="pre", gci="fine") and parsed.one(stage="post", gci="fine")
    assert any(m.get("data-stage") == "virtual" and m.get("data-sweep") == "viscosity" for m in parsed.marks)


def test_the_narrowing_record_is_shown(page):
    text, parsed = page
    assert "Virtual pyeloplasty: the narrowing and the funnel" in text
    before = PYELOPLASTY_RECORD["narrowing_before"]
    for key, value in (("radius_mm", before["radius_mm"]), ("length_mm", before["length_mm"]),
                       ("target_radius_mm", PYELOPLASTY_RECORD["target_radius_mm"]),
                       ("funnel_length_mm", PYELOPLASTY_RECORD["funnel_length_mm"])):
        cell = parsed.one(pyeloplasty=key)
        assert float(cell["data-value"]) == value and cell["text"] == format_value(value)
    assert "The target radius is the ureter below the narrowing." in text


def test_without_a_virtual_stage_the_report_has_no_virtual_part(tmp_path):
    case = virtual_case()
    out = tmp_path / "report.html"
    with mock.patch.object(report_build, "render_stage_images", _no_renderings):
        build_report("P001", _stages(case, ("pre", "post")), _sweeps(case, ("pre", "post")), out)
    text = out.read_text(encoding="utf-8")
    assert "irtual post" not in text and "data-change-of=\"virtual\"" not in text
    assert "pyeloplasty" not in text.split("<h2>Provenance</h2>")[0]


def test_a_bad_pyeloplasty_record_is_an_input_error(tmp_path):
    case = virtual_case()
    bad = tmp_path / "pyeloplasty.json"
    bad.write_text('{"target_radius_mm": 1.6}')
    stages = _stages(case)
    stages["virtual"] = StageInputs(case.results["virtual"], case.meshes["virtual"], pyeloplasty=bad)
    with pytest.raises(InputError, match="narrowing_before"):
        build_report("P001", stages, (), tmp_path / "r.html")
    assert not (tmp_path / "r.html").exists()


def test_the_cli_takes_the_virtual_stage_and_refuses_a_record_alone(tmp_path, capsys):
    case = virtual_case()
    code = main(["report", "--patient", "P001", "--pre-results", str(case.results["pre"]), "--pre-mesh",
                 str(case.meshes["pre"]), "--virtual-pyeloplasty", str(case.pyeloplasty), "-o",
                 str(tmp_path / "r.html")])
    assert code == 2 and "--virtual-results and --virtual-mesh go together" in capsys.readouterr().err
    assert not (tmp_path / "r.html").exists()


def test_the_cohort_summary_adds_virtual_columns_only_when_there_is_a_virtual_stage(tmp_path):
    case = virtual_case()
    s = case.summaries
    summaries = [("P1", st, case.results[st] / "summary.json") for st in ("pre", "virtual", "post")]
    summaries += [("P2", st, case.results[st] / "summary.json") for st in ("pre", "post")]
    with_virtual = cohort.cohort_rows(summaries)
    assert [r.status for r in with_virtual] == ["ok", "ok"]
    tsv = cohort.to_tsv(with_virtual).splitlines()
    head, p1, p2 = (line.split("\t") for line in tsv)
    row1, row2 = dict(zip(head, p1)), dict(zip(head, p2))
    expected = 100 * (s["virtual"]["pressure_drop_Pa"] - s["pre"]["pressure_drop_Pa"]) / s["pre"]["pressure_drop_Pa"]
    assert float(row1["pressure_drop_virtual_Pa"]) == pytest.approx(s["virtual"]["pressure_drop_Pa"], rel=1e-5)
    assert float(row1["pressure_drop_virtual_change_pct"]) == pytest.approx(expected, rel=1e-5)
    assert row2["pressure_drop_virtual_Pa"] == "" and row2["status"] == "ok"
    assert "virtual post" in cohort.to_html(with_virtual)
    measured = cohort.cohort_rows([("P2", st, case.results[st] / "summary.json") for st in ("pre", "post")])
    assert "virtual" not in cohort.to_tsv(measured) and "virtual" not in cohort.to_html(measured)
