"""The per-patient HTML report and the cohort summary, on the analytic fixture patient."""
import base64
import json
import math
import re
import shutil
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest
import pyvista as pv

import cfd.report
from cfd import cohort
from cfd.report import (SweepEntry, StageInputs, build_report, format_change, format_value, metric_value,
                        parse_sweep_spec, read_sweep_manifest, relative_change_pct)
from cfd.sweeps import CMH2O_PA
from kidmesh.cli import main
from foundation.errors import InputError
from foundation.geometry import tet_dihedral_angles_deg
from foundation.provenance import sha256_of
from report_fixtures import MESH_EDGES_MM, POST, PRE, cli_arguments, shared_case, shared_report


class _Page(HTMLParser):
    """Collects images, value cells (with data- attributes and text), scripts and URLs."""

    def __init__(self):
        super().__init__()
        self.images, self.cells, self.urls, self.tags, self.script_sources = [], [], [], [], []
        self._cell = None

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        self.tags.append(tag)
        if tag == "img":
            self.images.append(a)
        if tag == "script" and "src" in a:
            self.script_sources.append(a["src"])
        for key in ("src", "href"):
            if key in a:
                self.urls.append(a[key])
        if tag == "td":
            self._cell = dict(a, text="")
            self.cells.append(self._cell)

    def handle_endtag(self, tag):
        if tag == "td":
            self._cell = None

    def handle_data(self, data):
        if self._cell is not None:
            self._cell["text"] += data


@pytest.fixture(scope="module")
def page():
    path = shared_report()
    text = path.read_text(encoding="utf-8")
    parsed = _Page()
    parsed.feed(text)
    return path, text, parsed


def _cell(parsed, **attrs):
    found = [c for c in parsed.cells if all(c.get(f"data-{k}") == v for k, v in attrs.items())]
    assert len(found) == 1, (attrs, len(found))
    return found[0]


# ----------------------------------------------------------------------------- pure helpers

def test_format_value_by_hand():
    assert format_value(None) == "n/a"
    assert format_value(0.96962) == "0.9696"
    assert format_value(12345.678) == "12346"
    assert format_value(0.0098866) == "0.009887"
    assert format_value(1.0) == "1"  # trailing zeros dropped
    assert format_value(-58.184) == "-58.18"
    assert format_value(6.87e-4) == "6.870 \u00d7 10\u207b\u2074"
    assert format_value(9.9996e-4) == "1.000 \u00d7 10\u207b\u00b3"  # mantissa rounding carries over
    assert format_value(28800) == "28800"
    assert format_value(float("nan")) == "n/a"


def test_relative_change_by_hand():
    assert relative_change_pct(2.0, 1.5) == pytest.approx(-25.0, rel=1e-12)
    assert relative_change_pct(-2.0, -1.0) == pytest.approx(50.0, rel=1e-12)
    assert relative_change_pct(0.0, 1.0) is None
    assert relative_change_pct(None, 1.0) is None
    assert format_change(-25.0) == "\u221225.0 %"
    assert format_change(3.04, points=True) == "+3.0 pp"


def test_dihedral_angles_of_a_regular_and_a_right_tetrahedron():
    regular = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], float)
    ang = tet_dihedral_angles_deg(regular, np.array([[0, 1, 2, 3]]))
    assert np.allclose(ang, np.degrees(np.arccos(1 / 3)), atol=1e-9)  # 70.53 deg
    corner = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float)
    ang = np.sort(tet_dihedral_angles_deg(corner, np.array([[0, 2, 1, 3]]))[0])  # either orientation
    assert np.allclose(ang[3:], 90.0, atol=1e-9)
    assert np.allclose(ang[:3], np.degrees(np.arccos(1 / math.sqrt(3))), atol=1e-9)  # 54.74 deg


def test_metric_value_reads_the_evaluate_record():
    record = {"assd_mesh": 0.5, "assd": 9.0, "fraction_vertices_beyond_3.2mm": 0.125, "watertight": True,
              "metrics": {"dice": 0.9}}
    assert metric_value(record, ("assd_mesh", "assd")) == 0.5  # first key wins
    assert metric_value(record, ("fraction_vertices_beyond_3.2mm",), 100.0) == 12.5
    assert metric_value(record, ("watertight",)) == "yes"
    assert metric_value(record, ("dice",)) == 0.9  # nested under 'metrics'
    assert metric_value(record, ("jaccard",)) is None


def test_parse_sweep_spec_and_manifest(tmp_path):
    e = parse_sweep_spec("kind=viscosity,stage=pre,value=0.0018,summary=a/summary.json", base=tmp_path)
    assert e == SweepEntry("viscosity", "pre", 0.0018, tmp_path / "a/summary.json", None)
    (tmp_path / "m").mkdir()
    (tmp_path / "m" / "faces.json").write_text(json.dumps({"faces": [], "counts": {"tetrahedra": 1234}}))
    assert parse_sweep_spec(f"kind=mesh,stage=post,value=0.6,summary=s.json,mesh={tmp_path / 'm'}").cells == 1234
    for bad, message in [("kind=viscosity,stage=pre,value=x,summary=s", "not a number"),
                         ("kind=heat,stage=pre,value=1,summary=s", "kind must be"),
                         ("kind=flow,stage=mid,value=1,summary=s", "stage must be"),
                         ("kind=flow,stage=pre,value=-1,summary=s", "positive"),
                         ("kind=flow,stage=pre,value=1", "missing 'summary'"),
                         ("kind=flow,stage=pre,value=1,summary=s,colour=red", "unknown key"),
                         ("kind flow", "key=value")]:
        with pytest.raises(InputError, match=message):
            parse_sweep_spec(bad)
    manifest = tmp_path / "sweeps.json"
    manifest.write_text(json.dumps({"sweeps": [{"kind": "flow", "stage": "pre", "value": 5, "summary": "q5.json"}]}))
    assert read_sweep_manifest(manifest) == [SweepEntry("flow", "pre", 5.0, tmp_path / "q5.json", None)]
    manifest.write_text("{not json")
    with pytest.raises(InputError, match="not valid JSON") as err:
        read_sweep_manifest(manifest)
    assert str(manifest) in str(err.value)


# ----------------------------------------------------------------------------- the full report

def test_every_image_is_an_embedded_png(page):
    _, text, parsed = page
    # per stage: geometry, streamlines, WSS, wall pressure, section speed, section pressure; + 2 plots
    assert len(parsed.images) == 2 * 6 + 2
    for img in parsed.images:
        src = img["src"]
        assert src.startswith("data:image/png;base64,")
        png = base64.b64decode(src.split(",", 1)[1], validate=True)
        assert png[:8] == b"\x89PNG\r\n\x1a\n"
        assert (int(img["width"]), int(img["height"])) == (int.from_bytes(png[16:20], "big"),
                                                           int.from_bytes(png[20:24], "big"))
        assert img["alt"]
    # self-contained: scripts only inline (the 3-D viewer and its data), no stylesheet links, no
    # external URL anywhere
    assert "link" not in parsed.tags and not parsed.script_sources
    assert parsed.tags.count("script") == 3                # the two stages' data and the viewer
    assert all(u.startswith("data:") for u in parsed.urls)
    assert "http://" not in text and "https://" not in text


def test_the_3d_views_hold_each_stage_wall_with_its_colours(page):
    import re

    _, text, _ = page
    case = shared_case()
    for stage in ("pre", "post"):
        blob = re.search(rf'<script type="application/json" id="view3d-data-{stage}">(.*?)</script>', text).group(1)
        record = json.loads(blob)
        positions = np.frombuffer(base64.b64decode(record["positions"]), dtype=np.float32).reshape(-1, 3)
        triangles = np.frombuffer(base64.b64decode(record["triangles"]), dtype=np.uint32).reshape(-1, 3)
        assert len(positions) == record["vertices"] and len(triangles) == record["count"]
        assert triangles.max() < len(positions)
        for field in ("wss", "pressure"):
            assert len(base64.b64decode(record["colours"][field])) == 3 * len(positions)
        wall = pv.read(case.results[stage] / "wall.vtp")
        assert record["count"] == wall.n_cells                         # small walls are kept whole
        extent = np.ptp(np.asarray(wall.points), axis=0)
        np.testing.assert_allclose(np.ptp(positions, axis=0), extent, rtol=1e-5)
        assert f'<canvas class="view3d" id="view3d-{stage}"' in text


def test_table_values_equal_the_summaries(page):
    _, _, parsed = page
    case = shared_case()
    for stage in ("pre", "post"):
        s = case.summaries[stage]
        for key in ("pressure_drop_Pa", "pressure_drop_cmH2O", "resistance_Pa_s_per_mL", "wss_mean_Pa",
                    "wss_p99_Pa", "wss_max_Pa", "reynolds", "velocity_max_m_s", "velocity_mean_m_s",
                    "dissipation_W"):
            cell = _cell(parsed, stage=stage, key=key)
            assert float(cell["data-value"]) == s[key], key  # exact, not re-computed
            assert cell["text"] == format_value(s[key]), key
        # mean outlet velocity = Q / A by hand: (1 mL/min = 1e-6/60 m^3/s) / (A mm^2 * 1e-6)
        a = s["faces"]["outlet"]["area_mm2"]
        v = float(_cell(parsed, stage=stage, key="outlet_velocity_mean_m_s")["data-value"])
        assert v == pytest.approx(1e-6 / 60 / (a * 1e-6), rel=1e-12)
        # peak near the outlet: the Poiseuille centreline speed 2Q/(pi R^2) held by the axis nodes
        shape = PRE if stage == "pre" else POST
        peak = float(_cell(parsed, stage=stage, key="outlet_velocity_peak_m_s")["data-value"])
        assert peak == pytest.approx(2 * 1e-6 / 60 / (np.pi * (shape.upj_radius * 1e-3) ** 2), rel=1e-9)
        # flow split: inlet_a carries its area share of the inflow
        share = float(_cell(parsed, stage=stage, key="split:inlet_a")["data-value"])
        inlet_area = s["faces"]["inlet_a"]["area_mm2"] + s["faces"]["inlet_b"]["area_mm2"]
        assert share == pytest.approx(100 * s["faces"]["inlet_a"]["area_mm2"] / inlet_area, rel=1e-12)
        assert int(_cell(parsed, stage=stage, key="tetrahedra")["data-value"]) == 28800


def test_relative_change_column(page):
    _, _, parsed = page
    s = shared_case().summaries
    for key in ("pressure_drop_Pa", "wss_p99_Pa", "resistance_Pa_s_per_mL"):
        expected = 100 * (s["post"][key] - s["pre"][key]) / s["pre"][key]
        cells = [c for c in parsed.cells if c.get("data-key") == key and "data-change" in c]
        assert len(cells) == 1
        assert float(cells[0]["data-change"]) == pytest.approx(expected, rel=1e-12)
        assert cells[0]["text"] == format_change(expected)
    assert expected < 0  # surgery lowered the resistance of the fixture


def test_in_short_sentence(page):
    _, text, _ = page
    s = shared_case().summaries
    pct = 100 * (s["post"]["pressure_drop_Pa"] - s["pre"]["pressure_drop_Pa"]) / s["pre"]["pressure_drop_Pa"]
    expected = (f"After surgery, the pressure needed to drain 1 mL/min fell from "
                f"{format_value(s['pre']['pressure_drop_Pa'])} to {format_value(s['post']['pressure_drop_Pa'])} Pa "
                f"({format_change(pct)})")
    assert expected in text
    assert "both in Whitaker&#x27;s unobstructed band" in text


def test_volume_of_the_collecting_system(page):
    _, _, parsed = page
    for stage, shape in (("pre", PRE), ("post", POST)):
        z = np.linspace(0, shape.length, 20001)
        analytic_ml = np.trapezoid(np.pi * shape.radius(z) ** 2, z) / 1000
        v = float(_cell(parsed, stage=stage, key="volume_mL")["data-value"])
        # the structured mesh inscribes each circular section by a 40-gon-like polygon: 2 % below
        assert v == pytest.approx(analytic_ml, rel=0.02)
        assert v < analytic_ml


def test_sweeps_in_the_report(page):
    _, text, parsed = page
    s = shared_case().summaries
    # viscosity +10 %: pressure drop +10 % exactly, velocity unchanged
    for stage in ("pre", "post"):
        cells = [c for c in parsed.cells if c.get("data-stage") == stage and c.get("data-sweep") == "viscosity"
                 and c.get("data-quantity") == "pressure drop"]
        assert sorted(float(c["data-value"]) for c in cells) == pytest.approx([-10.0, 10.0], abs=1e-9)
        cells = [c for c in parsed.cells if c.get("data-stage") == stage and c.get("data-sweep") == "viscosity"
                 and c.get("data-quantity") == "max velocity"]
        assert [float(c["data-value"]) for c in cells] == pytest.approx([0.0, 0.0], abs=1e-12)
        # flow sweep: dp(10 mL/min) = dp(1) * (10 + 0.02 * 100) in the fixture -> in cmH2O
        whitaker = float(_cell(parsed, stage=stage, whitaker=next(
            c["data-whitaker"] for c in parsed.cells if c.get("data-stage") == stage and "data-whitaker" in c))
            ["data-whitaker"])
        assert whitaker == pytest.approx(s[stage]["pressure_drop_Pa"] * 12.0 / CMH2O_PA, rel=1e-12)
        # mesh study: dp_h = dp (1 + 0.05 h^2) -> observed order 2, GCI_fine = 1.25 e21 / (r^2 - 1)
        assert float(_cell(parsed, stage=stage, gci="order")["text"]) == pytest.approx(2.0, abs=1e-3)
        h1, h2 = MESH_EDGES_MM[:2]
        f1, f2 = 1 + 0.05 * h1 ** 2, 1 + 0.05 * h2 ** 2
        gci = 1.25 * abs((f1 - f2) / f1) / ((h2 / h1) ** 2 - 1)
        assert float(_cell(parsed, stage=stage, gci="fine")["data-value"]) == pytest.approx(100 * gci, rel=1e-9)
    assert "unobstructed" in text and "Whitaker RH" in text
    assert "These runs used the Stokes model" in text  # the fixture sweeps are Stokes
    card = text[text.index("Virtual Whitaker test (10 mL/min)"):]
    assert re.search(r"Pre-operative: [0-9.]+ cmH₂O \(Stokes\)", card[:card.index("</div></div>")])
    assert "velocity field does not depend on viscosity" in text


def test_metrics_and_provenance(page):
    _, text, parsed = page
    case = shared_case()
    assert _cell(parsed, stage="pre", metric="assd_mesh")["text"] == "0.41"
    assert _cell(parsed, stage="post", metric="dice")["text"] == "0.93"
    assert _cell(parsed, stage="post", metric="fraction_vertices_beyond_3.2mm")["text"] == "1.5"  # in %
    assert _cell(parsed, stage="pre", metric="watertight")["text"] == "yes"
    assert "seconds" not in text.split("All reconstruction metrics")[0]  # bookkeeping only in the raw record
    assert "Pre-operative: fixture: analytic lubrication flow, no inertia." in text  # the solver's note
    assert "<details>" in text
    assert sha256_of(case.results["pre"] / "summary.json") in text
    assert sha256_of(case.meshes["post"] / "faces.json") in text


# ----------------------------------------------------------------------------- failures and omissions

def _copy_stage(case, stage, root: Path) -> StageInputs:
    res, mesh = root / stage / "results", root / stage / "mesh"
    shutil.copytree(case.results[stage], res)
    shutil.copytree(case.meshes[stage], mesh)
    return StageInputs(res, mesh)


@pytest.mark.parametrize("victim", ["wall.vtp", "summary.json", "result.vtu", "faces.json"])
def test_missing_required_input_names_it_and_writes_nothing(tmp_path, victim):
    case = shared_case()
    stages = {s: _copy_stage(case, s, tmp_path) for s in ("pre", "post")}
    target = (stages["post"].mesh_dir if victim == "faces.json" else stages["post"].results_dir) / victim
    target.unlink()
    out = tmp_path / "out" / "report.html"
    with pytest.raises(InputError) as err:
        build_report("P001", stages, (), out)
    assert str(target) in str(err.value)
    assert not out.exists()
    assert not list((tmp_path / "out").glob("*")) if (tmp_path / "out").exists() else True


def test_malformed_inputs_are_input_errors(tmp_path):
    case = shared_case()
    stages = {s: _copy_stage(case, s, tmp_path) for s in ("pre", "post")}
    summary = stages["pre"].results_dir / "summary.json"
    summary.write_text(json.dumps({"faces": {}}))
    with pytest.raises(InputError, match="pressure_drop_Pa") as err:
        build_report("P001", stages, (), tmp_path / "r.html")
    assert str(summary) in str(err.value)
    summary.write_text("{")
    with pytest.raises(InputError, match="not valid JSON"):
        build_report("P001", stages, (), tmp_path / "r.html")
    shutil.copy(case.results["pre"] / "summary.json", summary)
    (stages["pre"].results_dir / "wall.vtp").write_text("not a vtk file")
    with pytest.raises(InputError, match="not a valid VTK file") as err:
        build_report("P001", stages, (), tmp_path / "r.html")
    assert "wall.vtp" in str(err.value)
    shutil.copy(case.results["pre"] / "wall.vtp", stages["pre"].results_dir / "wall.vtp")
    faces_path = stages["post"].mesh_dir / "faces.json"
    record = json.loads(faces_path.read_text())
    del record["faces"][3]["normal"]
    faces_path.write_text(json.dumps(record))
    with pytest.raises(InputError, match="cap 'outlet' in faces.json lacks") as err:
        build_report("P001", stages, (), tmp_path / "r.html")
    assert str(faces_path) in str(err.value)
    missing_sweep = SweepEntry("flow", "pre", 5.0, tmp_path / "nope.json")
    with pytest.raises(InputError, match="flow sweep"):
        build_report("P001", {"pre": StageInputs(case.results["pre"], case.meshes["pre"])}, [missing_sweep],
                     tmp_path / "r.html")
    swapped = SweepEntry("viscosity", "pre", 0.0022, Path(next(e["summary"] for e in case.sweeps
                                                             if e["kind"] == "viscosity" and e["value"] == 0.0018)))
    with pytest.raises(InputError, match="records 0.0018 Pa.s") as err:
        build_report("P001", {"pre": StageInputs(case.results["pre"], case.meshes["pre"])}, [swapped],
                     tmp_path / "r.html")
    assert str(swapped.summary) in str(err.value)
    wrong_flow = SweepEntry("flow", "pre", 10.0, Path(next(e["summary"] for e in case.sweeps
                                                           if e["kind"] == "flow" and e["value"] == 5.0)))
    with pytest.raises(InputError, match="carries 5 mL/min"):
        build_report("P001", {"pre": StageInputs(case.results["pre"], case.meshes["pre"])}, [wrong_flow],
                     tmp_path / "r.html")
    with pytest.raises(InputError, match="unsafe"):
        build_report("../x", stages, (), tmp_path / "r.html")
    assert not (tmp_path / "r.html").exists()


def test_optional_parts_are_omitted_with_a_note(tmp_path):
    """One stage, no surface, no metrics, no sweeps: a smaller report that says what is missing."""
    case = shared_case()
    out = build_report("P002", {"pre": StageInputs(case.results["pre"], case.meshes["pre"])}, (),
                       tmp_path / "r.html", render_size=(300, 225))
    text = out.read_text(encoding="utf-8")
    parsed = _Page()
    parsed.feed(text)
    assert len(parsed.images) == 6  # no sweep plots
    assert "This report shows the pre-operative stage alone" in text and "No post-operative results were given" in text
    assert "No viscosity sweep was given" in text and "No flow-rate sweep was given" in text
    assert "No mesh-convergence study was given" in text and "No ground truth was available" in text
    assert "Change post vs pre" not in text
    assert not [p for p in tmp_path.iterdir() if p.name != "r.html"]  # no temporary file left


def test_cli_errors(tmp_path, capsys):
    case = shared_case()
    args = cli_arguments(case, tmp_path / "r.html")
    i = args.index("--post-results")
    bad = args[:i + 1] + [str(tmp_path / "missing")] + args[i + 2:]
    assert main(bad) == 2
    assert "missing required input of the post stage" in capsys.readouterr().err
    assert main(["report", "-o", str(tmp_path / "r.html")]) == 2
    assert "--patient is required" in capsys.readouterr().err
    assert main(["report", "--patient", "P1", "-o", str(tmp_path / "r.html")]) == 2
    assert "give --pre-results and --pre-mesh, --post-results and --post-mesh, or both" in capsys.readouterr().err
    half = ["report", "--patient", "P1", "--post-results", str(case.results["post"]), "-o", str(tmp_path / "r.html")]
    assert main(half) == 2
    assert "--post-results and --post-mesh go together" in capsys.readouterr().err
    assert not (tmp_path / "r.html").exists()


def test_cli_reports_one_stage_alone(tmp_path, monkeypatch):
    """A patient with one stage: the CLI hands that stage alone to the report (rendered in
    test_optional_parts_are_omitted_with_a_note)."""
    asked = {}
    monkeypatch.setattr(cfd.report, "build_report",
                        lambda patient, stages, sweeps, out: asked.update(stages=stages) or Path(out))
    case = shared_case()
    assert main(["report", "--patient", "P1", "--post-results", str(case.results["post"]), "--post-mesh",
                 str(case.meshes["post"]), "-o", str(tmp_path / "r.html")]) == 0
    assert list(asked["stages"]) == ["post"]


# ----------------------------------------------------------------------------- cohort

def test_cohort_summary(tmp_path):
    case = shared_case()
    failed = tmp_path / "failed.json"
    failed.write_text(json.dumps([{"patient": "P003", "stage": "post", "rule": "mesh",
                                   "reason": "no outlet could be detected"}]))
    summaries = [("P001", "pre", case.results["pre"] / "summary.json"),
                 ("P001", "post", case.results["post"] / "summary.json"),
                 ("P003", "pre", case.results["pre"] / "summary.json"),
                 ("P002", "pre", case.results["pre"] / "summary.json")]
    rows = cohort.cohort_rows(summaries, cohort.read_failures([failed]))
    assert [(r.patient, r.status) for r in rows] == [("P001", "ok"), ("P002", "incomplete"), ("P003", "failed")]
    assert rows[2].reasons == ["post/mesh: no outlet could be detected"]
    pre, post = case.summaries["pre"], case.summaries["post"]
    expected = 100 * (post["pressure_drop_Pa"] - pre["pressure_drop_Pa"]) / pre["pressure_drop_Pa"]
    assert rows[0].change_pct("pressure_drop_Pa") == pytest.approx(expected, rel=1e-12)
    tsv, page_path = tmp_path / "cohort.tsv", tmp_path / "cohort.html"
    code = main(["report", "--cohort", "-o", str(tsv), "--html", str(page_path), "--failure", str(failed),
                 "--link", "P001:P001/report.html"]
                + [a for p, s, path in summaries for a in ("--summary", f"{p}:{s}:{path}")])
    assert code == 0
    lines = tsv.read_text().splitlines()
    header = lines[0].split("\t")
    assert len(lines) == 4 and header[:3] == ["patient", "status", "reason"]
    first = dict(zip(header, lines[1].split("\t")))
    assert float(first["pressure_drop_pre_Pa"]) == pytest.approx(pre["pressure_drop_Pa"], rel=1e-5)
    assert float(first["pressure_drop_change_pct"]) == pytest.approx(expected, rel=1e-5)
    third = dict(zip(header, lines[3].split("\t")))
    assert third["status"] == "failed" and "no outlet" in third["reason"] and third["pressure_drop_post_Pa"] == ""
    html_text = page_path.read_text()
    assert 'href="P001/report.html"' in html_text and "1 failed" in html_text


def test_cohort_incomplete_records(tmp_path):
    """A record with status 'incomplete' (a patient with one stage only) is listed without making
    the patient 'failed'; a 'failed' record beside it wins."""
    case = shared_case()
    records = tmp_path / "records.json"
    records.write_text(json.dumps([
        {"patient": "P1", "stage": "post", "rule": "input", "status": "incomplete",
         "reason": "the patients sheet has no post-operative row"},
        {"patient": "P2", "stage": "post", "rule": "input", "status": "incomplete", "reason": "no post row"},
        {"patient": "P2", "stage": None, "rule": "report", "reason": "internal error (a bug): ValueError: x"}]))
    pre = case.results["pre"] / "summary.json"
    rows = cohort.cohort_rows([("P1", "pre", pre), ("P2", "pre", pre)], cohort.read_failures([records]))
    assert [(r.patient, r.status) for r in rows] == [("P1", "incomplete"), ("P2", "failed")]
    assert rows[0].reasons == ["post/input: the patients sheet has no post-operative row"]
    assert rows[1].reasons[1] == "report: internal error (a bug): ValueError: x"
    records.write_text(json.dumps([{"patient": "P1", "reason": "x", "status": "fine"}]))
    with pytest.raises(InputError, match="status must be one of failed, incomplete"):
        cohort.read_failures([records])


def test_cohort_bad_inputs(tmp_path):
    bad = tmp_path / "f.json"
    bad.write_text(json.dumps({"stage": "pre"}))
    with pytest.raises(InputError, match="patient") as err:
        cohort.read_failures([bad])
    assert str(bad) in str(err.value)
    with pytest.raises(InputError, match="stage must be"):
        cohort.cohort_rows([("P1", "mid", bad)])
    assert main(["report", "--cohort", "-o", str(tmp_path / "c.tsv"), "--summary", "P1-pre-x"]) == 2
    assert not (tmp_path / "c.tsv").exists()
