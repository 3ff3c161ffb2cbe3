"""The DAG's shape, lint and start-up validation, without running any stage."""
from __future__ import annotations

import json
import os
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from cfd import cohort
from kidmesh.cli import build_parser
from tiny import dag_in_process, edited_config

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "tests" / "cfd"))
from report_fixtures import shared_case  # noqa: E402  (the recorded results of tests/cfd)
SNAKEMAKE = [sys.executable, "-m", "snakemake"]


def _run(args, cwd=ROOT, config_file=None):
    cmd = SNAKEMAKE + ["--snakefile", str(ROOT / "Snakefile"), "--directory", str(cwd)] + args
    if config_file:
        cmd += ["--configfile", str(config_file)]
    env = dict(os.environ, PATH=f"{Path(sys.executable).parent}:{os.environ['PATH']}")
    return subprocess.run(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env,
                          timeout=300)


def _config(tmp_path, **changes):
    return edited_config(tmp_path, **changes)


def test_lint_is_clean():
    out = _run(["--lint"])
    assert out.returncode == 0, out.stdout
    assert "Congratulations" in out.stdout


def test_demo_dag_counts(tmp_path):
    out = _run(["-n", "--cores", "1", "--quiet", "rules"], cwd=tmp_path,
               config_file=_config(tmp_path, **{"demo.patients": 2}))
    assert out.returncode == 0, out.stdout
    counts = {}
    for line in out.stdout.splitlines():
        parts = line.split()
        if len(parts) == 2 and parts[1].isdigit():
            counts[parts[0]] = int(parts[1])
    # 2 patients x 2 stages; physics instances: 3 viscosities + 3 flow rates sharing the base = 5,
    # on the base mesh, plus 2 more meshes of the convergence study at base physics.
    assert counts["phantom"] == 1
    assert counts["reconstruct"] == 4 and counts["evaluate"] == 4
    assert counts["mesh"] == 4 * 3
    assert counts["solve"] == 4 * (5 + 2)


def test_bad_config_is_refused_at_start(tmp_path):
    out = _run(["-n"], cwd=tmp_path, config_file=_config(tmp_path, **{"physics.viscosity_Pa_s": -1}))
    assert out.returncode != 0
    assert "viscosity_Pa_s" in out.stdout


@pytest.mark.parametrize("patient", ["../escape", "a;rm -rf x", "has space"])
def test_unsafe_patient_id_is_refused_at_start(tmp_path, patient):
    sheet = tmp_path / "patients.tsv"
    sheet.write_text(f"patient\tstage\timage\n{patient}\tpre\timg.nii.gz\n")
    out = _run(["-n"], cwd=tmp_path, config_file=_config(tmp_path, patients=str(sheet)))
    assert out.returncode != 0
    assert "unsafe or empty patient id" in out.stdout
    assert not (tmp_path / "results").exists()


def test_a_sheet_with_a_dicom_series_and_an_own_segmentation(tmp_path):
    """A DICOM folder (with the series to read), the kidney's side and a row's own segmentation
    reach the commands: preprocess and reconstruct read that series and locate on that side, the
    segmented row reconstructs from its mask on the image's grid, and every reconstruction also
    writes its mask."""
    dicom = tmp_path / "scans" / "P001_pre"
    dicom.mkdir(parents=True)
    (dicom / "IM0001.dcm").write_bytes(b"")           # a dry run reads no voxel
    (tmp_path / "P001_post.nii.gz").write_bytes(b"")
    (tmp_path / "P001_post_seg.nii.gz").write_bytes(b"")
    sheet = tmp_path / "patients.tsv"
    sheet.write_text("patient\tstage\timage\tseries\tsegmentation\tside\n"
                     "P001\tpre\tscans/P001_pre\t1.2.826.0.1.7\t\tleft\n"
                     "P001\tpost\tP001_post.nii.gz\t\tP001_post_seg.nii.gz\t\n")
    out = _run(["-n", "-p", "--cores", "1", "results/P001/pre/surface.vtp", "results/P001/post/surface.vtp",
                "results/P001/pre/preprocess/transform.json"], cwd=tmp_path,
               config_file=_config(tmp_path, patients=str(sheet)))
    assert out.returncode == 0, out.stdout
    commands = [line.split("Shell command:", 1)[-1].strip() for line in out.stdout.splitlines()]
    commands = [c for c in commands if c.startswith("kidmesh ")]
    pre = next(c for c in commands if c.startswith("kidmesh reconstruct") and "P001/pre/" in c)
    post = next(c for c in commands if c.startswith("kidmesh reconstruct") and "P001/post/" in c)
    preprocess = next(c for c in commands if c.startswith("kidmesh preprocess"))
    assert f"-i {tmp_path}/scans/P001_pre --series 1.2.826.0.1.7 --method kidmesh" in pre
    assert "--mask-out results/P001/pre/reconstruction_mask.nii.gz" in pre
    assert (f"--method mask -i {tmp_path}/P001_post_seg.nii.gz --image {tmp_path}/P001_post.nii.gz" in post
            and "--weights" not in post and "--mask-out results/P001/post/reconstruction_mask.nii.gz" in post)
    assert "--series 1.2.826.0.1.7" in preprocess
    assert "--side left" in pre and "--side left" in preprocess and "--side" not in post


def _virtual_sheet(tmp_path, stage_rows):
    for name in ("P1_pre.nii.gz", "P1_post.nii.gz", "P2_post.nii.gz"):
        (tmp_path / name).write_bytes(b"")              # a dry run reads no voxel
    sheet = tmp_path / "patients.tsv"
    sheet.write_text("patient\tstage\timage\toutlet\tinlets\n" + "".join(stage_rows))
    return sheet


_SHEET_ROWS = ["P1\tpre\tP1_pre.nii.gz\t1,-2,3\t4,5,6;7,8,9\n", "P1\tpost\tP1_post.nii.gz\t\t\n",
               "P2\tpost\tP2_post.nii.gz\t\t\n"]


@pytest.mark.parametrize("virtual", [False, True])
def test_the_virtual_stage_is_in_the_dag_only_when_asked_for(tmp_path, virtual):
    """pyeloplasty.virtual adds, for the patient with a pre-operative stage only, the pyeloplasty
    rule, then validation, one mesh and the base solve with the sweeps on that mesh, and the
    report's virtual column; off, the DAG has no trace of it."""
    sheet = _virtual_sheet(tmp_path, _SHEET_ROWS)
    _config(tmp_path, patients=str(sheet), **{"pyeloplasty.virtual": virtual, "pyeloplasty.radius_mm": 1.4,
                                              "pyeloplasty.reduce_pelvis": 0.2})
    with dag_in_process(tmp_path) as workflow:
        jobs = [(job.rule.name, dict(job.wildcards), job.shellcmd) for job in workflow.dag.jobs]
    by_stage = {}
    for rule, wildcards, _ in jobs:
        by_stage.setdefault(wildcards.get("stage", rule), []).append(rule)
    virtual_jobs = [j for j in jobs if j[1].get("stage") == "virtual" or j[0] == "pyeloplasty"]
    reports = {w["patient"]: cmd for rule, w, cmd in jobs if rule == "report"}
    if not virtual:
        commands = " ".join(cmd or "" for _, _, cmd in jobs)
        assert virtual_jobs == [] and "/virtual/" not in commands and "--virtual" not in commands
        return
    pyelo = [cmd for rule, _, cmd in jobs if rule == "pyeloplasty"]
    assert len(pyelo) == 1                                   # P1 only: P2 has no pre-operative stage
    assert pyelo[0].startswith("kidmesh pyeloplasty -i results/P1/pre/surface.vtp -o results/P1/virtual/surface.vtp "
                               "--json results/P1/virtual/pyeloplasty.json --radius-mm 1.4 --reduce-pelvis 0.2 "
                               "--outlet=1,-2,3 ")
    rules = sorted(rule for rule, w, _ in virtual_jobs if rule != "pyeloplasty")
    # base mesh only; physics: 3 viscosities + 3 flow rates sharing the base = 5 solves on it
    assert rules == ["mesh"] + ["solve"] * 5 + ["validate"]
    mesh = next(cmd for rule, w, cmd in virtual_jobs if rule == "mesh")
    # the virtual stage's boundaries are the pre-operative mesh's caps (which used the sheet's landmarks)
    assert "-i results/P1/virtual/surface.vtp" in mesh and "--landmarks-from results/P1/pre/mesh/edge~0.6" in mesh
    assert "--outlet" not in mesh and "--inlet" not in mesh
    pre_mesh = next(cmd for rule, w, cmd in jobs if rule == "mesh" and w.get("stage") == "pre" and w.get("edge") == "0.6")
    assert "--outlet=1,-2,3 --inlet=4,5,6 --inlet=7,8,9" in pre_mesh
    assert {w["edge"] for rule, w, _ in virtual_jobs if rule == "solve"} == {"0.6"}
    args = build_parser().parse_args(shlex.split(reports["P1"].split(" > ", 1)[0])[1:])
    assert str(args.virtual_results) == "results/P1/virtual/flow/edge~0.6/viscosity~0.002_flow~1"
    assert str(args.virtual_pyeloplasty) == "results/P1/virtual/pyeloplasty.json" and args.virtual_metrics is None
    virtual_sweeps = [s for s in args.sweep if "stage=virtual" in s]
    assert sorted(s.split(",")[0] for s in virtual_sweeps) == ["kind=flow"] * 3 + ["kind=mesh"] + ["kind=viscosity"] * 3
    assert "--virtual-results" not in reports["P2"]


@pytest.mark.parametrize("samples, edge", [(0, 1.5), (7, 1.5), (7, 0)])
def test_the_uncertainty_rule_is_in_the_dag_only_with_samples(tmp_path, samples, edge):
    """uncertainty.samples > 0 adds `kidmesh uncertainty` to every stage, the virtual post included,
    on its base mesh and base solve, and its band to the report; 0 (the default) leaves no trace.
    edge_mm > 0 meshes every sample at that edge, 0 moves the base mesh."""
    sheet = _virtual_sheet(tmp_path, _SHEET_ROWS)
    _config(tmp_path, patients=str(sheet), **{"pyeloplasty.virtual": True, "uncertainty.samples": samples,
                                              "uncertainty.sigma_mm": 0.4, "uncertainty.edge_mm": edge})
    with dag_in_process(tmp_path) as workflow:
        jobs = [(job.rule.name, dict(job.wildcards), job.shellcmd) for job in workflow.dag.jobs]
    runs = {(w["patient"], w["stage"]): cmd for rule, w, cmd in jobs if rule == "uncertainty"}
    reports = {w["patient"]: cmd for rule, w, cmd in jobs if rule == "report"}
    if not samples:
        assert runs == {} and all("--pre-uncertainty" not in cmd for cmd in reports.values())
        return
    assert set(runs) == {("P1", "pre"), ("P1", "virtual"), ("P1", "post"), ("P2", "post")}
    assert runs[("P1", "virtual")].startswith(
        "kidmesh uncertainty -i results/P1/virtual/surface.vtp --mesh-dir results/P1/virtual/mesh/edge~0.6 "
        "--results results/P1/virtual/flow/edge~0.6/viscosity~0.002_flow~1 -o results/P1/virtual/uncertainty "
        "--samples 7 --sigma-mm 0.4 " + ("--edge-mm 1.5 " if edge else "--move-base-mesh ") + "--seed 0 ")
    args = build_parser().parse_args(shlex.split(reports["P1"].split(" > ", 1)[0])[1:])
    assert str(args.pre_uncertainty) == "results/P1/pre/uncertainty/band.json"
    assert str(args.virtual_uncertainty) == "results/P1/virtual/uncertainty/band.json"


def test_virtual_is_not_a_stage_of_the_patients_sheet(tmp_path):
    sheet = _virtual_sheet(tmp_path, ["P1\tvirtual\tP1_pre.nii.gz\t\t\n"])
    out = _run(["-n"], cwd=tmp_path, config_file=_config(tmp_path, patients=str(sheet),
                                                         **{"pyeloplasty.virtual": True}))
    assert out.returncode != 0
    assert "stage must be one of pre, post, found 'virtual'" in out.stdout


def test_a_failed_virtual_stage_fails_the_patient_with_its_message_and_keeps_the_measured_stages(tmp_path):
    """No narrowing on the pre-operative surface: the pyeloplasty rule's message is the patient's
    reason in the cohort summary; pre and post keep their numbers."""
    sheet = _virtual_sheet(tmp_path, _SHEET_ROWS[:2])
    _config(tmp_path, patients=str(sheet), **{"pyeloplasty.virtual": True, "sweeps.mesh_edge_mm": [],
                                              "sweeps.viscosity_Pa_s": [], "sweeps.flow_rate_mL_min": []})
    with dag_in_process(tmp_path) as workflow:
        g = workflow.globals
        for stage in ("pre", "post"):
            for target in g["stage_targets"]("P1", stage) + [f"{g['stage_dir']('P1', stage)}/surface.vtp"]:
                path = Path(target)
                if "/flow/" in target:
                    path.mkdir(parents=True, exist_ok=True)
                    shutil.copy(shared_case().results[stage] / "summary.json", path / "summary.json")
                else:
                    path.parent.mkdir(parents=True, exist_ok=True)
                    path.write_text("{}")
            Path(g["base_mesh"]("P1", stage)).mkdir(parents=True)
        log = Path(g["LOGS"]) / "P1" / "virtual" / "pyeloplasty.log"
        log.parent.mkdir(parents=True)
        log.write_text("kidmesh pyeloplasty: error: results/P1/pre/surface.vtp: no narrowing found below the "
                       "pelvis\n")
        summaries, records, _ = g["cohort_records"]()
    assert sorted(s for _, s, _ in summaries) == ["post", "pre"]
    assert records == [{"patient": "P1", "stage": "virtual", "rule": "pyeloplasty",
                        "reason": "results/P1/pre/surface.vtp: no narrowing found below the pelvis"}]
    failures = tmp_path / "failures.json"
    failures.write_text(json.dumps(records))
    (row,) = cohort.cohort_rows([(p, s, tmp_path / f) for p, s, f in summaries], cohort.read_failures([failures]))
    assert row.status == "failed"
    assert row.reasons == ["virtual/pyeloplasty: results/P1/pre/surface.vtp: no narrowing found below the pelvis"]
    assert row.values["pre"]["pressure_drop_Pa"] == shared_case().summaries["pre"]["pressure_drop_Pa"]


@pytest.mark.parametrize("base_model, flow_model, chain", [
    ("stokes", "stokes", []),
    ("stokes", "navier-stokes", [("5", "10")]),                 # the Stokes base inflow is no guess
    ("navier-stokes", "navier-stokes", [("1", "5"), ("5", "10")]),
])
def test_a_navier_stokes_flow_sweep_continues_from_the_next_lower_inflow(tmp_path, base_model, flow_model, chain):
    """Each Navier-Stokes inflow of the flow-rate sweep above the lowest starts from the next lower
    Navier-Stokes inflow's results on the base mesh (`--initial-guess`, so that job waits for that
    one); the viscosity sweep, the mesh study and every Stokes solve start cold, and no solve is
    added to the DAG for a guess."""
    _config(tmp_path, **{"physics.model": base_model, "sweeps.flow_model": flow_model,
                         "sweeps.flow_rate_mL_min": [10.0, 5.0, 1.0]})
    with dag_in_process(tmp_path) as workflow:
        solves = [(dict(job.wildcards), job.shellcmd) for job in workflow.dag.jobs if job.rule.name == "solve"]
    assert len(solves) == 2 * (5 + 2)       # per stage: 3 viscosities + 3 inflows sharing the base, 2 meshes more
    with_guess = {}
    for wildcards, cmd in solves:
        args = build_parser().parse_args(shlex.split(cmd.split(" > ", 1)[0])[1:])
        if args.initial_guess is not None:
            assert args.model == "navier-stokes"
            with_guess[(wildcards["stage"], wildcards["edge"], wildcards["viscosity"], wildcards["flow"])] = \
                str(args.initial_guess)
    flow_dir = "results/syn0001/{}/flow/edge~0.6/viscosity~0.002_flow~{}"
    assert with_guess == {(stage, "0.6", "0.002", high): flow_dir.format(stage, low)
                          for stage in ("pre", "post") for low, high in chain}
