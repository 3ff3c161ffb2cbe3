# Helpers shared by every rule: configuration and patients-sheet validation, paths, targets.
import json
import subprocess
from pathlib import Path

import pandas as pd
from snakemake.exceptions import WorkflowError
from snakemake.utils import Paramspace, min_version, validate

from foundation.config_check import check_finite
from foundation.errors import KidMeshError
from foundation.patients import read_patients
from foundation.run_status import stage_failures

min_version("9.0")

validate(config, schema="../schemas/config.schema.yaml")
try:
    check_finite(config)
except KidMeshError as err:
    raise WorkflowError(str(err)) from None

RESULTS = config["results"].rstrip("/")
DEMO = not config["patients"]
LOGS = f"{RESULTS}/logs"
ENV = "../envs/kidmesh.yaml"  # only used with --software-deployment-method conda
BENCH = f"{RESULTS}/benchmarks"


def _demo_rows():
    n = config["demo"]["patients"]
    out = config["demo"]["out"].rstrip("/")
    rows = {}
    for k in range(1, n + 1):
        pid = f"syn{k:04d}"
        for stage in ("pre", "post"):
            folder = f"{out}/{pid}/{stage}"
            rows[(pid, stage)] = {"image": f"{folder}/image.nii.gz", "mask": f"{folder}/mask.nii.gz",
                                  "surface_true": f"{folder}/surface_true.vtp",
                                  "center": None, "outlet": None, "inlets": ()}
    return rows


def _sheet_rows():
    try:
        sheet = read_patients(config["patients"])
    except KidMeshError as err:
        raise WorkflowError(f"patients sheet: {err}") from None
    rows = {}
    for r in sheet:
        rows[(r.patient, r.stage)] = {
            "image": str(r.image), "mask": str(r.mask) if r.mask else None,
            "surface_true": str(r.surface_true) if r.surface_true else None,
            "center": r.center_mm, "outlet": r.outlet_mm, "inlets": r.inlets_mm}
    return rows


ROWS = _demo_rows() if DEMO else _sheet_rows()
# A stage whose image is missing cannot start; the others go on, and the cohort summary says why.
SKIPPED = {} if DEMO else {key: f"image not found: {r['image']}" for key, r in ROWS.items()
                           if not Path(r["image"]).is_file()}
for (_p, _s), _why in sorted(SKIPPED.items()):
    logger.warning(f"patient {_p} stage {_s} skipped: {_why}")
PATIENTS = sorted({p for p, _ in ROWS})
STAGES_OF = {p: [s for s in ("pre", "post") if (p, s) in ROWS and (p, s) not in SKIPPED] for p in PATIENTS}

wildcard_constraints:
    patient="[A-Za-z0-9][A-Za-z0-9_-]{0,63}",
    stage="pre|post",
    edge="[0-9.]+",


def _fmt(value):
    """Number -> the string used in paths: shortest form, no trailing zeros (0.002, 10)."""
    return format(float(value), "g")


BASE_EDGE = _fmt(config["mesh"]["edge_mm"])
BASE_MU = _fmt(config["physics"]["viscosity_Pa_s"])
BASE_Q = _fmt(config["physics"]["flow_rate_mL_min"])
MESH_EDGES = sorted({_fmt(h) for h in config["sweeps"]["mesh_edge_mm"]} | {BASE_EDGE}, key=float, reverse=True)
_physics = {(BASE_MU, BASE_Q)}
_physics |= {(_fmt(mu), BASE_Q) for mu in config["sweeps"]["viscosity_Pa_s"]}
_physics |= {(BASE_MU, _fmt(q)) for q in config["sweeps"]["flow_rate_mL_min"]}
PHYSICS = Paramspace(pd.DataFrame(sorted(_physics), columns=["viscosity", "flow"]), filename_params="*")


def row(wc):
    return ROWS[(wc.patient, wc.stage)]


def stage_dir(patient="{patient}", stage="{stage}"):
    return f"{RESULTS}/{patient}/{stage}"


def flow_dir(patient="{patient}", stage="{stage}", edge="{edge}", physics=None):
    physics = PHYSICS.wildcard_pattern if physics is None else physics
    return f"{RESULTS}/{patient}/{stage}/flow/edge~{edge}/{physics}"


def physics_instance(mu, q):
    return f"viscosity~{mu}_flow~{q}"


def has_truth(patient, stage):
    r = ROWS[(patient, stage)]
    return bool(r["surface_true"]) and (DEMO or Path(r["surface_true"]).is_file())


def point_arg(flag, point):
    # '=' keeps a leading minus from being read as an option.
    return f"{flag}={point[0]:.6g},{point[1]:.6g},{point[2]:.6g}" if point else ""


# ---- targets of the per-patient reports and of `rule all` -------------------------------


def base_flow(patient, stage):
    return flow_dir(patient, stage, BASE_EDGE, physics_instance(BASE_MU, BASE_Q))


def base_mesh(patient, stage):
    return f"{stage_dir(patient, stage)}/mesh/edge~{BASE_EDGE}"


def sweep_cases(patient, stage):
    """(kind, value, flow dir, mesh dir) of every sweep run of one stage."""
    cases = [("viscosity", mu, flow_dir(patient, stage, BASE_EDGE, physics_instance(mu, BASE_Q)), None)
             for mu in sorted({_fmt(v) for v in config["sweeps"]["viscosity_Pa_s"]} | {BASE_MU}, key=float)]
    cases += [("flow", q, flow_dir(patient, stage, BASE_EDGE, physics_instance(BASE_MU, q)), None)
              for q in sorted({_fmt(v) for v in config["sweeps"]["flow_rate_mL_min"]} | {BASE_Q}, key=float)]
    if len(MESH_EDGES) >= 3:
        cases += [("mesh", h, flow_dir(patient, stage, h, physics_instance(BASE_MU, BASE_Q)),
                   f"{stage_dir(patient, stage)}/mesh/edge~{h}") for h in MESH_EDGES]
    return cases


def stage_targets(patient, stage):
    targets = [f"{stage_dir(patient, stage)}/validate.json", base_flow(patient, stage)]
    targets += [c[2] for c in sweep_cases(patient, stage)]
    if has_truth(patient, stage):
        targets.append(f"{stage_dir(patient, stage)}/metrics.json")
    return targets


def report_inputs(wc):
    inputs = {}
    for stage in ("pre", "post"):
        inputs[f"{stage}_results"] = base_flow(wc.patient, stage)
        inputs[f"{stage}_mesh"] = base_mesh(wc.patient, stage)
        inputs[f"{stage}_surface"] = f"{stage_dir(wc.patient, stage)}/surface.vtp"
        if has_truth(wc.patient, stage):
            inputs[f"{stage}_metrics"] = f"{stage_dir(wc.patient, stage)}/metrics.json"
        for i, (_, _, flow, mesh) in enumerate(sweep_cases(wc.patient, stage)):
            inputs[f"{stage}_sweep_{i}"] = flow
            if mesh:
                inputs[f"{stage}_sweep_mesh_{i}"] = mesh
    return inputs


def report_args(wc, input):
    args = []
    for stage in ("pre", "post"):
        for key in ("results", "mesh", "surface", "metrics"):
            name = f"{stage}_{key}"
            if name in input.keys():
                args.append(f"--{stage}-{key} {input[name]}")
        for kind, value, flow, mesh in sweep_cases(wc.patient, stage):
            spec = f"kind={kind},stage={stage},value={value},summary={flow}/summary.json"
            args.append(f"--sweep {spec}" + (f",mesh={mesh}" if mesh else ""))
    return " ".join(args)


def complete_patients():
    return [p for p in PATIENTS if len(STAGES_OF[p]) == 2]


def all_targets():
    targets = [t for p in PATIENTS for s in STAGES_OF[p] for t in stage_targets(p, s)]
    return targets + [f"{RESULTS}/{p}/report.html" for p in complete_patients()]


def _stage_failure_records(patient, stage):
    if (patient, stage) in SKIPPED:
        return [{"patient": patient, "stage": stage, "rule": "input", "reason": SKIPPED[(patient, stage)]}]
    if (patient, stage) not in ROWS:
        return [{"patient": patient, "stage": stage, "rule": "input",
                 "reason": f"the patients sheet has no {stage}-operative row"}]
    sd = stage_dir(patient, stage)
    missing = {"preprocess": not Path(f"{sd}/preprocess/transform.json").exists(),
               "reconstruct": not Path(f"{sd}/surface.vtp").exists(),
               "evaluate": not Path(f"{sd}/metrics.json").exists(),
               "validate": not Path(f"{sd}/validate.json").exists(),
               "mesh": not Path(base_mesh(patient, stage)).exists(),
               "solve": not Path(f"{base_flow(patient, stage)}/summary.json").exists()}
    return stage_failures(LOGS, patient, stage, missing)


def write_cohort_summary():
    """Cohort table of every patient: numbers where the base solve finished, else the reason."""
    summaries, failures, links = [], [], []
    for patient in PATIENTS:
        for stage in ("pre", "post"):
            summary = f"{base_flow(patient, stage)}/summary.json"
            if Path(summary).is_file():
                summaries += ["--summary", f"{patient}:{stage}:{summary}"]
            else:
                failures += _stage_failure_records(patient, stage)
        if Path(f"{RESULTS}/{patient}/report.html").is_file():
            links += ["--link", f"{patient}:{patient}/report.html"]
    failure_file = Path(f"{RESULTS}/failures.json")
    failure_file.parent.mkdir(parents=True, exist_ok=True)
    failure_file.write_text(json.dumps(failures, indent=2))
    cmd = (["kidmesh", "report", "--cohort", *summaries, "--failure", str(failure_file), *links,
            "-o", f"{RESULTS}/cohort_summary.tsv", "--html", f"{RESULTS}/cohort_summary.html"])
    done = subprocess.run(cmd, capture_output=True, text=True)
    if done.returncode != 0:
        logger.error(f"cohort summary failed: {done.stderr.strip()}")
    else:
        logger.info(f"cohort summary: {RESULTS}/cohort_summary.html ({len(failures)} failed stage(s))")
