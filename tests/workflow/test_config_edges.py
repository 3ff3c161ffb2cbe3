"""Every configuration the schema accepts runs to a report, or is refused at start.

Hypothesis draws configurations that workflow/schemas/config.schema.yaml accepts, at the edges it
allows: sweeps of no, one or two values, with or without the base value; one, two or three mesh
edges; either flow model for the base and for the flow sweep; one inlet; flow extensions; a
patients sheet with one-stage patients, missing images and inlet landmarks. For each:

- the DAG builds (a dry run through Snakemake's API, in this process) and every job's command
  formats, or the configuration is refused at start with its key named;
- the report rule's own arguments, pointed at recorded results (tests/cfd/report_fixtures.py,
  built once per session: nothing is solved), give a report without a traceback in which every
  sensitivity section is either present or says why it is absent (rendering, which depends on
  the stages and not on the sweeps, is left out here: tests/cfd/test_report.py renders);
- the cohort summary calls a patient 'ok' only when its stages and its report exist, and names
  the rule and the message of whatever failed.
"""
from __future__ import annotations

import copy
import json
import re
import shlex
import shutil
import sys
import tempfile
from html.parser import HTMLParser
from pathlib import Path
from unittest import mock

import jsonschema
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from snakemake_interface_common.exceptions import WorkflowError

from cfd import cohort
from cfd.report import StageInputs, build_report, parse_sweep_spec
from cfd.report import build as report_build
from kidmesh.cli import build_parser
from tiny import ROOT, dag_in_process

sys.path.insert(0, str(ROOT / "tests" / "cfd"))
from report_fixtures import shared_case  # noqa: E402  (the recorded results of tests/cfd)

SCHEMA = jsonschema.Draft202012Validator(yaml.safe_load((ROOT / "workflow" / "schemas" / "config.schema.yaml")
                                                        .read_text(encoding="utf-8")))
SHIPPED = yaml.safe_load((ROOT / "config.yaml").read_text(encoding="utf-8"))
# Few examples: each builds a DAG, and each of the report property also builds reports.
DRY_RUNS = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
REPORTS = settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])

# ----------------------------------------------------------------------------- configurations

FOLDERS = st.sampled_from(["results", "out/run-1", "res.v2/", "a_b@c+d"])
NUMBER_LISTS = {"viscosity_Pa_s": st.floats(1e-6, 10.0), "flow_rate_mL_min": st.floats(1e-3, 1000.0),
                "mesh_edge_mm": st.floats(0.01, 20.0)}
# The recorded results hold these sweeps (base: 0.002 Pa.s, 1 mL/min), so the report can be built.
RECORDED = {"viscosity_Pa_s": (0.0018, 0.002, 0.0022), "flow_rate_mL_min": (1.0, 5.0, 10.0),
            "mesh_edge_mm": (0.8, 1.2, 1.8)}


@st.composite
def sheets(draw) -> list[dict]:
    """Rows of a patients sheet: P1..P3, each with one or both stages, some image missing, 0-2 inlets."""
    rows = []
    for patient in draw(st.lists(st.sampled_from(["P1", "P2", "P3"]), min_size=1, max_size=3, unique=True)):
        for stage in draw(st.sampled_from([("pre", "post"), ("pre",), ("post",)])):
            rows.append({"patient": patient, "stage": stage, "image_exists": draw(st.booleans() | st.just(True)),
                         "inlets": draw(st.integers(0, 2))})
    return rows


@st.composite
def configurations(draw, sweeps_from_recorded: bool) -> tuple[dict, list[dict] | None]:
    """(config, patients-sheet rows or None for the demo cohort): a config the schema accepts."""
    cfg = copy.deepcopy(SHIPPED)
    cfg["results"] = draw(FOLDERS)
    cfg["demo"].update(out=draw(st.sampled_from(["demo_data", cfg["results"].rstrip("/") + "/demo", "cohort"])),
                       patients=draw(st.integers(1, 3)), seed=draw(st.integers(0, 2**31)),
                       size=draw(st.integers(32, 512)), voxel_mm=draw(st.floats(0.1, 10.0)),
                       snr=draw(st.floats(0.5, 100.0)))
    cfg["preprocess"].update(spacing_mm=draw(st.floats(0.1, 10.0)), size=draw(st.integers(16, 512)))
    cfg["reconstruct"].update(method=draw(st.sampled_from(["kidmesh", "classical"])),
                              weights=draw(st.sampled_from(["", "missing.pt"])),
                              device=draw(st.sampled_from(["auto", "cpu", "cuda"])))
    cfg["mesh"].update(single_inlet=draw(st.booleans()),
                       extension_radii=draw(st.sampled_from([0.0, 20.0]) | st.floats(0.0, 20.0)))
    cfg["physics"].update(model=draw(st.sampled_from(["stokes", "navier-stokes"])),
                          density_kg_m3=draw(st.floats(1.0, 5000.0)))
    cfg["sweeps"]["flow_model"] = draw(st.sampled_from(["stokes", "navier-stokes"]))
    if sweeps_from_recorded:
        cfg["physics"].update(viscosity_Pa_s=0.002, flow_rate_mL_min=1.0)
        cfg["mesh"]["edge_mm"] = draw(st.sampled_from(RECORDED["mesh_edge_mm"]))
        for key, values in RECORDED.items():
            cfg["sweeps"][key] = draw(st.lists(st.sampled_from(values), max_size=3, unique=True))
    else:
        # the virtual stage (its report is tests/cfd/test_report_virtual.py's): here its DAG
        cfg["pyeloplasty"].update(virtual=draw(st.booleans()), radius_mm=draw(st.just(0.0) | st.floats(0.0, 50.0)),
                                  reduce_pelvis=draw(st.floats(0.0, 0.5)))
        cfg["physics"].update(viscosity_Pa_s=draw(st.floats(1e-6, 10.0)), flow_rate_mL_min=draw(st.floats(1e-3, 1000.0)))
        cfg["mesh"]["edge_mm"] = draw(st.floats(0.01, 20.0))
        for key, values in NUMBER_LISTS.items():
            base = {"viscosity_Pa_s": cfg["physics"]["viscosity_Pa_s"],
                    "flow_rate_mL_min": cfg["physics"]["flow_rate_mL_min"], "mesh_edge_mm": cfg["mesh"]["edge_mm"]}[key]
            cfg["sweeps"][key] = draw(st.lists(values | st.just(base), max_size=4, unique=True))
    rows = draw(st.none() | sheets())
    cfg["patients"] = "" if rows is None else "sheet/patients.tsv"
    assert SCHEMA.is_valid(cfg), list(SCHEMA.iter_errors(cfg))
    return cfg, rows


def lay_out(folder: Path, cfg: dict, rows: list[dict] | None) -> None:
    """config.yaml (and the patients sheet with its images) in `folder`."""
    (folder / "config.yaml").write_text(yaml.safe_dump(cfg), encoding="utf-8")
    if rows is None:
        return
    sheet = folder / "sheet"
    sheet.mkdir()
    lines = ["patient\tstage\timage\tinlets"]
    for r in rows:
        image = f"{r['patient']}_{r['stage']}.nii.gz"
        if r["image_exists"]:
            (sheet / image).write_bytes(b"")
        lines.append(f"{r['patient']}\t{r['stage']}\t{image}\t" + ";".join(f"{k},0,0" for k in range(r["inlets"])))
    (sheet / "patients.tsv").write_text("\n".join(lines) + "\n", encoding="utf-8")


def refusal(cfg: dict, rows: list[dict] | None) -> str | None:
    """The key that config_check must name when it refuses the configuration, else None."""
    if cfg["reconstruct"]["method"] == "kidmesh" and cfg["reconstruct"]["weights"]:
        return "reconstruct.weights"
    if rows and cfg["mesh"]["single_inlet"] and any(r["inlets"] > 1 for r in rows):
        return "mesh.single_inlet"
    return None


def reported_patients(rows: list[dict] | None, cfg: dict) -> list[str]:
    if rows is None:
        return [f"syn{k:04d}" for k in range(1, cfg["demo"]["patients"] + 1)]
    return sorted({r["patient"] for r in rows if r["image_exists"]})


# ----------------------------------------------------------------------------- the DAG

def _check_dag(folder: Path, cfg: dict, rows: list[dict] | None) -> dict[str, str]:
    """Dry-run the DAG; every job's command formats. Returns {patient: report command}."""
    key = refusal(cfg, rows)
    if key is not None:
        with pytest.raises(WorkflowError, match=re.escape(key)):
            with dag_in_process(folder):
                pass
        assert not (folder / cfg["results"]).exists()
        return {}
    with dag_in_process(folder) as workflow:
        jobs = list(workflow.dag.jobs)
        commands = {job: job.shellcmd for job in jobs}   # formats every job's params
    by_rule = {}
    for job in jobs:
        by_rule.setdefault(job.rule.name, []).append(job)
    assert len(by_rule["cohort_summary"]) == 1
    reports = {job.wildcards["patient"]: commands[job] for job in by_rule.get("report", [])}
    assert sorted(reports) == reported_patients(rows, cfg)
    operated = sorted(job.wildcards["patient"] for job in by_rule.get("pyeloplasty", []))
    with_pre = (reported_patients(None, cfg) if rows is None else
                sorted({r["patient"] for r in rows if r["stage"] == "pre" and r["image_exists"]}))
    assert operated == (with_pre if cfg["pyeloplasty"]["virtual"] else [])
    for patient in operated:
        assert ("--virtual-results" in reports[patient]) and "--virtual-pyeloplasty" in reports[patient]
    for job in by_rule.get("mesh", []):
        assert ("--single-inlet" in commands[job]) == cfg["mesh"]["single_inlet"]
        assert f"--extension-radii {cfg['mesh']['extension_radii']}" in commands[job]
    return reports


@DRY_RUNS
@given(drawn=configurations(sweeps_from_recorded=False))
def test_every_accepted_configuration_builds_its_dag_or_is_refused_at_start(drawn):
    cfg, rows = drawn
    with tempfile.TemporaryDirectory() as tmp:
        lay_out(Path(tmp), cfg, rows)
        _check_dag(Path(tmp), cfg, rows)


# ----------------------------------------------------------------------------- the report

class _Notes(HTMLParser):
    """Every element's data- attributes, to read the report's sections back."""

    def __init__(self):
        super().__init__()
        self.marks: list[dict] = []

    def handle_starttag(self, tag, attrs):
        marks = {k: v for k, v in attrs if k.startswith("data-")}
        if marks:
            self.marks.append(marks)


def _no_renderings(stages, size):
    """The renderings depend on the stages alone, not on the sweeps: left out of this property."""
    return {}, {"view_height_mm": 1.0, "wss_range_Pa": (1.0, 2.0), "pressure_range_Pa": (0.0, 1.0),
                "speed_range_m_s": (1.0, 2.0), "sections": {}, "section_error": {}}


def _recorded_summary(case, kind: str, stage: str, value: float) -> Path:
    if (kind, value) in (("viscosity", 0.002), ("flow", 1.0)):
        return case.results[stage] / "summary.json"
    return Path(next(e["summary"] for e in case.sweeps if (e["kind"], e["stage"], e["value"]) == (kind, stage, value)))


def report_on_recorded_results(command: str, out: Path) -> Path:
    """Run what the report rule's command asks for on the recorded results: its stages and
    sweep entries, each file swapped for the recorded one (mesh cell counts left out: the
    recorded meshes are one mesh, the target edges stand for the cell sizes)."""
    case = shared_case()
    argv = shlex.split(command.split(" > ", 1)[0])[1:]
    args = build_parser().parse_args(argv)
    stages = {s: StageInputs(case.results[s], case.meshes[s], case.surfaces[s], case.metrics[s])
              for s in ("pre", "post") if getattr(args, f"{s}_results") is not None}
    sweeps = []
    for spec in args.sweep:
        entry = parse_sweep_spec(re.sub(r",mesh=[^,]*", "", spec))
        recorded = _recorded_summary(case, entry.kind, entry.stage, entry.value)
        sweeps.append(parse_sweep_spec(f"kind={entry.kind},stage={entry.stage},value={entry.value!r},"
                                       f"summary={recorded}"))
    return build_report(args.patient, stages, sweeps, out)


def _check_sections(page: Path, cfg: dict, stages: list[str]) -> None:
    parsed = _Notes()
    parsed.feed(page.read_text(encoding="utf-8"))
    marks = parsed.marks

    def has(**attrs):
        return any(all(m.get(f"data-{k}") == v for k, v in attrs.items()) for m in marks)

    n_visc = len({*cfg["sweeps"]["viscosity_Pa_s"], 0.002})
    n_flow = len({*cfg["sweeps"]["flow_rate_mL_min"], 1.0})
    n_mesh = len({*cfg["sweeps"]["mesh_edge_mm"], cfg["mesh"]["edge_mm"]})
    for s in stages:
        assert has(stage=s, sweep="viscosity") == (n_visc > 1) != has(stage=s, absent="viscosity"), s
        assert any(m.get("data-stage") == s and "data-whitaker" in m for m in marks)
        assert has(stage=s, **{"flow-points": str(n_flow)}) == (n_flow <= 2)
        if n_mesh >= 3:
            assert has(stage=s, gci="fine")
        else:
            assert has(stage=s, absent="gci") and any("data-mesh-change" in m for m in marks) == (n_mesh == 2)
    assert has(**{"single-stage": stages[0]}) == (len(stages) == 1)


@REPORTS
@given(drawn=configurations(sweeps_from_recorded=True))
def test_every_sweep_combination_gives_a_report_whose_sections_say_why_they_are_absent(drawn):
    cfg, rows = drawn
    with tempfile.TemporaryDirectory() as tmp, mock.patch.object(report_build, "render_stage_images", _no_renderings):
        lay_out(Path(tmp), cfg, rows)
        commands = _check_dag(Path(tmp), cfg, rows)
        for patient, command in sorted(commands.items())[:2]:
            page = report_on_recorded_results(command, Path(tmp) / f"{patient}.html")
            stages = [s for s in ("pre", "post") if f"--{s}-results" in command]
            _check_sections(page, cfg, stages)


# ----------------------------------------------------------------------------- the cohort summary

OUTCOMES = st.sampled_from(["done", "report error", "report traceback", "report not run", "solve error"])


def _write_outcome(workflow, patient: str, stages: list[str], outcome: str) -> None:
    """The files a run leaves for one patient: every stage target, then the outcome's logs."""
    g = workflow.globals
    summary = shared_case().results["pre"] / "summary.json"
    for stage in stages:
        for target in g["stage_targets"](patient, stage) + [f"{g['stage_dir'](patient, stage)}/surface.vtp"]:
            path = Path(target)
            if outcome == "solve error" and stage == stages[-1] and "/flow/" in target:
                continue
            if "/flow/" in target or "/mesh/" in target:
                path.mkdir(parents=True, exist_ok=True)
                if "/flow/" in target:
                    shutil.copy(summary, path / "summary.json")
            else:
                path.parent.mkdir(parents=True, exist_ok=True)
                path.write_text("{}")
        for mesh in [g["base_mesh"](patient, stage)] + [c[3] for c in g["sweep_cases"](patient, stage) if c[3]]:
            Path(mesh).mkdir(parents=True, exist_ok=True)
    logs = Path(g["LOGS"])
    if outcome == "solve error":
        log = logs / patient / stages[-1] / "solve_edge~1_viscosity~0.002_flow~1.log"
        log.parent.mkdir(parents=True, exist_ok=True)
        log.write_text("kidmesh solve: error: no convergence after 50 Newton steps\n")
    elif outcome == "done":
        Path(g["report_path"](patient)).write_text("<html></html>")
    elif outcome != "report not run":
        log = logs / patient / "report.log"
        log.parent.mkdir(parents=True, exist_ok=True)
        log.write_text("kidmesh report: error: summary.json has no numeric 'pressure_drop_Pa'\n"
                       if outcome == "report error" else
                       "Traceback (most recent call last):\n  File \"x.py\", line 1\nValueError: max() arg is an "
                       "empty sequence\n")


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(patients=st.dictionaries(st.sampled_from(["P1", "P2", "P3"]),
                                st.tuples(st.sampled_from([("pre", "post"), ("pre",), ("post",)]), OUTCOMES),
                                min_size=1, max_size=3))
def test_the_cohort_summary_tells_the_truth(patients):
    cfg = copy.deepcopy(SHIPPED)
    cfg["mesh"]["edge_mm"] = 1.0
    cfg["sweeps"].update(viscosity_Pa_s=[0.0022], flow_rate_mL_min=[], mesh_edge_mm=[])
    cfg["patients"] = "sheet/patients.tsv"
    rows = [{"patient": p, "stage": s, "image_exists": True, "inlets": 0} for p, (st_, _) in patients.items() for s in st_]
    with tempfile.TemporaryDirectory() as tmp:
        lay_out(Path(tmp), cfg, rows)
        with dag_in_process(Path(tmp)) as workflow:
            for patient, (stages, outcome) in patients.items():
                _write_outcome(workflow, patient, list(stages), outcome)
            summaries, records, _ = workflow.globals["cohort_records"]()
            failure_file = Path(tmp) / "failures.json"
            failure_file.write_text(json.dumps(records))
            found = {r.patient: r for r in cohort.cohort_rows([(p, s, Path(tmp) / f) for p, s, f in summaries],
                                                              cohort.read_failures([failure_file]))}
    for patient, (stages, outcome) in patients.items():
        row, why = found[patient], "; ".join(found[patient].reasons)
        if outcome == "done":
            assert row.status == ("ok" if len(stages) == 2 else "incomplete"), (row.status, why)
            assert len(stages) == 2 or "the report shows the other stage alone" in why
        else:
            assert row.status == "failed", (outcome, row.status, why)
        if outcome == "report error":
            assert "report: summary.json has no numeric 'pressure_drop_Pa'" in why
        elif outcome == "report traceback":
            assert "report: internal error (a bug): ValueError: max() arg is an empty sequence" in why
        elif outcome == "report not run":
            assert "report: not finished: it did not run" in why
        elif outcome == "solve error":
            assert f"{stages[-1]}/solve: no convergence after 50 Newton steps" in why and "report:" not in why
