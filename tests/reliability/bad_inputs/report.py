"""Bad inputs of `kidmesh report`: broken results folders (summary.json, wall and result files),
bad options, manifests and outputs."""
from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

from .common import (CANNOT_CREATE, RNG_BYTES, Env, Setup, Stage, args_case, deleted, output_below_a_file,
                     overwritten_with, valid_mesh_dir, valid_results, write_file)

STAGE = Stage("report")


def report_argv(e: Env, pre_res: Path, pre_mesh: Path, *extra: str, out: Path | None = None) -> list[str]:
    return ["report", "--patient", "P001", "--pre-results", str(pre_res), "--pre-mesh", str(pre_mesh),
            "--post-results", str(pre_res), "--post-mesh", str(pre_mesh), "-o", str(out or e.p("report.html")),
            *extra]


def _valid_inputs(e: Env) -> tuple[Path, Path]:
    """(results folder, mesh directory): copies of the valid ones."""
    mesh = valid_mesh_dir(e)
    return valid_results(e), mesh


def _broken_result(filename: str, damage: Callable[[Path], object]):
    """The valid results folder with its file `filename` passed to `damage`."""
    def build(e: Env) -> Setup:
        res, mesh = _valid_inputs(e)
        damage(res / filename)
        return Setup(report_argv(e, res, mesh), filename)
    return build


def _summary_case(change: Callable[[dict], object]):
    """summary.json rewritten: as `change(record)` where that is text, else as the changed record."""
    def build(e: Env) -> Setup:
        res, mesh = _valid_inputs(e)
        record = json.loads((res / "summary.json").read_text())
        new = change(record)
        write_file(res / "summary.json", new if isinstance(new, str) else json.dumps(record))
        return Setup(report_argv(e, res, mesh), "summary.json")
    return build


STAGE.add("report-results-missing", "results folder does not exist",
          args_case(lambda e: report_argv(e, e.p("no_results"), valid_mesh_dir(e)), "no_results"), 2,
          r"missing required input")
STAGE.add("report-summary-no-pressure", "summary.json without pressure_drop_Pa",
          _summary_case(lambda r: r.pop("pressure_drop_Pa")), 2, r"pressure_drop_Pa")
STAGE.add("report-summary-no-faces", "summary.json without faces", _summary_case(lambda r: r.pop("faces")), 2,
          r"'faces'")
STAGE.add("report-summary-not-json", "summary.json truncated mid-way",
          _summary_case(lambda r: '{"pressure_drop_Pa": 0.2, "fa'), 2, r"not valid JSON")
STAGE.add("report-summary-list", "summary.json holds a list", _summary_case(lambda r: "[1, 2, 3]"), 2,
          r"JSON object")
STAGE.add("report-wall-missing", "results folder without wall.vtp", _broken_result("wall.vtp", deleted), 2,
          r"missing required input")
STAGE.add("report-result-garbage", "result.vtu is random bytes",
          _broken_result("result.vtu", overwritten_with(RNG_BYTES)), 2, r"cannot read")


@STAGE.case("report-no-patient", "no --patient and no --cohort", 2, r"--patient is required")
def _(e):
    res, mesh = _valid_inputs(e)
    return Setup(["report", "--pre-results", str(res), "--pre-mesh", str(mesh), "-o", str(e.p("r.html"))],
                 "--patient")


STAGE.add("report-sweep-malformed", "--sweep without key=value pairs",
          args_case(lambda e: report_argv(e, *_valid_inputs(e), "--sweep", "viscosity0.0018"), "viscosity0.0018"),
          2, r"key=value")
STAGE.add("report-cohort-summary-missing", "--cohort with a summary that does not exist",
          args_case(lambda e: ["report", "--cohort", "--summary", f"P001:pre:{e.p('gone/summary.json')}", "-o",
                               str(e.p("cohort.tsv"))], "summary.json"), 2, r"missing|not found|does not exist")
STAGE.add("report-surface-missing", "--pre-surface that does not exist",
          args_case(lambda e: report_argv(e, *_valid_inputs(e), "--pre-surface", str(e.p("recon.vtp"))),
                    "recon.vtp"), 2, r"does not exist")


@STAGE.case("report-sweeps-not-json", "--sweeps manifest that is not JSON", 2, r"not valid JSON")
def _(e):
    manifest = write_file(e.p("sweeps.json"), "[{kind: viscosity}]")
    return Setup(report_argv(e, *_valid_inputs(e), "--sweeps", str(manifest)), "sweeps.json")


STAGE.add("report-output-uncreatable", "-o below a regular file",
          output_below_a_file("report.html", lambda e, out: report_argv(e, *_valid_inputs(e), out=out)), 4,
          CANNOT_CREATE, slow=True)
