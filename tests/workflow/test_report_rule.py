"""The report and cohort-summary rules through Snakemake, on recorded results (nothing is solved):
the tiny configuration with no viscosity sweep (`sweeps.viscosity_Pa_s: [0.002]`) reports, and a
patient whose report fails is listed as failed with the rule and its message."""
from __future__ import annotations

import csv
import json
import os
import shutil
import sys
from pathlib import Path

from tiny import ROOT, run_snakemake, tiny_config

sys.path.insert(0, str(ROOT / "tests" / "cfd"))
from report_fixtures import shared_case  # noqa: E402  (the recorded results of tests/cfd)

SUMMARY = "results/cohort_summary.tsv"


def _recorded_tiny_patient(folder: Path) -> None:
    """The outputs of the tiny DAG for patient syn0001 (edge 1 mm, 0.002 Pa.s, 1 mL/min), taken
    from the recorded results; the files no report reads are empty."""
    case = shared_case()
    for stage in ("pre", "post"):
        base = folder / "results" / "syn0001" / stage
        shutil.copytree(case.results[stage], base / "flow" / "edge~1" / "viscosity~0.002_flow~1")
        shutil.copytree(case.meshes[stage], base / "mesh" / "edge~1")
        shutil.copy(case.surfaces[stage], base / "surface.vtp")
        shutil.copy(case.metrics[stage], base / "metrics.json")
        for name in ("validate.json", "preprocess/transform.json"):
            (base / name).parent.mkdir(parents=True, exist_ok=True)
            (base / name).write_text("{}")
    (folder / "demo_data").mkdir()
    (folder / "demo_data" / "patients.tsv").write_text("patient\tstage\timage\n")


def _cohort(folder: Path) -> dict:
    with open(folder / SUMMARY, encoding="utf-8") as fh:
        return {row["patient"]: row for row in csv.DictReader(fh, delimiter="\t")}


def test_single_viscosity_reports_and_a_failed_report_is_not_ok(tmp_path):
    tiny_config(tmp_path, **{"sweeps.viscosity_Pa_s": [0.002]})
    _recorded_tiny_patient(tmp_path)
    rules = ("--allowed-rules", "report", "cohort_summary")
    done = run_snakemake(tmp_path, *rules, "--cores", "1", SUMMARY)
    assert done.returncode == 0, done.stdout[-6000:]
    page = (tmp_path / "results" / "syn0001" / "report.html").read_text(encoding="utf-8")
    for stage in ("Pre-operative", "Post-operative"):
        assert f"{stage}: only the reference viscosity (0.002 Pa\u00b7s) was computed" in page
    assert "One mesh only (target edge 1 mm)" in page and "one inflow only (1 mL/min)" in page
    assert _cohort(tmp_path)["syn0001"]["status"] == "ok"

    # a summary the report cannot read: the report rule fails, and the summary says so
    broken = tmp_path / "results" / "syn0001" / "pre" / "flow" / "edge~1" / "viscosity~0.002_flow~1" / "summary.json"
    broken.write_text(json.dumps({"faces": {}}))
    failed = run_snakemake(tmp_path, *rules, "--forcerun", "report", "--cores", "1", SUMMARY)
    assert failed.returncode != 0
    row = _cohort(tmp_path)["syn0001"]
    assert row["status"] == "failed"
    assert row["reason"].startswith("report: ") and "has no numeric 'pressure_drop_Pa'" in row["reason"]
    records = json.loads((tmp_path / "results" / "failures.json").read_text())
    assert [r["rule"] for r in records] == ["report"]
    # written by the error handler, not by the rule: dated so that the next run rebuilds it
    assert os.stat(tmp_path / SUMMARY).st_mtime == 0
    again = run_snakemake(tmp_path, *rules, "-n", "--cores", "1", SUMMARY)
    assert again.returncode == 0 and "cohort_summary" in again.stdout
