# Helpers shared by every rule: configuration and patients-sheet checks, paths, targets, and the
# records of the cohort summary.
import json
import os
import shlex
import subprocess
from pathlib import Path

import pandas as pd
from snakemake.exceptions import WorkflowError
from snakemake.utils import Paramspace, min_version, validate

from foundation.atomic import write_text_atomic
from foundation.config_check import check_config, check_landmarks
from foundation.errors import KidMeshError
from foundation.ids import PATIENT_ID, STAGES
from foundation.patients import read_patients
from foundation.run_status import rule_failure, stage_failures

min_version("9.0")

validate(config, schema="../schemas/config.schema.yaml")
try:
    check_config(config, workdir=Path.cwd())
except KidMeshError as err:
    raise WorkflowError(str(err)) from None

RESULTS = config["results"].rstrip("/")
DEMO = not config["patients"]
LOGS = f"{RESULTS}/logs"
ENV = "../envs/kidmesh.yaml"  # only used with --software-deployment-method conda
BENCH = f"{RESULTS}/benchmarks"


DEMO_SHEET = f"{config['demo']['out'].rstrip('/')}/patients.tsv"


def _demo_rows():
    n = config["demo"]["patients"]
    out = config["demo"]["out"].rstrip("/")
    rows = {}
    for k in range(1, n + 1):
        pid = f"syn{k:04d}"
        for stage in STAGES:
            folder = f"{out}/{pid}/{stage}"
            rows[(pid, stage)] = {"image": f"{folder}/image.nii.gz", "mask": f"{folder}/mask.nii.gz",
                                  "surface_true": f"{folder}/surface_true.vtp",
                                  "center": None, "outlet": None, "inlets": (), "segmentation": None,
                                  "series": None, "side": None}
    return rows


def _sheet_rows():
    try:
        sheet = read_patients(config["patients"])
    except KidMeshError as err:
        raise WorkflowError(f"patients sheet: {err}") from None
    try:
        check_landmarks(config, sheet)
    except KidMeshError as err:
        raise WorkflowError(str(err)) from None
    rows = {}
    for r in sheet:
        rows[(r.patient, r.stage)] = {
            "image": str(r.image), "mask": str(r.mask) if r.mask else None,
            "surface_true": str(r.surface_true) if r.surface_true else None,
            "center": r.center_mm, "outlet": r.outlet_mm, "inlets": r.inlets_mm,
            "segmentation": str(r.segmentation) if r.segmentation else None, "series": r.series,
            "side": r.side}
    return rows


def _missing_input(r):
    """Why a row cannot start (its image, a file or a DICOM folder, or its segmentation is
    missing), or None."""
    if not Path(r["image"]).exists():
        return f"image not found: {r['image']}"
    if r["segmentation"] and not Path(r["segmentation"]).is_file():
        return f"segmentation not found: {r['segmentation']}"
    return None


ROWS = _demo_rows() if DEMO else _sheet_rows()
# A stage whose image is missing cannot start; the others go on, and the cohort summary says why.
SKIPPED = {} if DEMO else {key: _missing_input(r) for key, r in ROWS.items() if _missing_input(r)}
for (_p, _s), _why in sorted(SKIPPED.items()):
    logger.warning(f"patient {_p} stage {_s} skipped: {_why}")
PATIENTS = sorted({p for p, _ in ROWS})
STAGES_OF = {p: [s for s in STAGES if (p, s) in ROWS and (p, s) not in SKIPPED] for p in PATIENTS}
# The virtual post-operative stage (config pyeloplasty): made from the pre-operative surface, never a
# stage of the patients sheet, shown between measured pre and post.
VIRTUAL = config["pyeloplasty"]["virtual"]
VIRTUAL_STAGE = "virtual"
ALL_STAGES = (STAGES[0], VIRTUAL_STAGE, *STAGES[1:]) if VIRTUAL else STAGES
if VIRTUAL:
    for _p in PATIENTS:
        if STAGES[0] in STAGES_OF[_p]:
            STAGES_OF[_p].insert(1, VIRTUAL_STAGE)

# The one patient-id rule (foundation.ids), unanchored as Snakemake wants a wildcard's pattern.
wildcard_constraints:
    patient=PATIENT_ID.pattern.removeprefix("^").removesuffix("$"),
    stage="|".join(ALL_STAGES),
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
if config["sweeps"]["flow_model"] != config["physics"]["model"] and len({q for _, q in _physics}) == 1:
    logger.warning(f"sweeps.flow_model {config['sweeps']['flow_model']} is used by no solve: the flow-rate sweep "
                   f"holds only the base inflow, which physics.model {config['physics']['model']} solves")


def source_stage(stage):
    """The sheet's stage a stage's row comes from: the virtual stage keeps the pre-operative
    landmarks (the operation changes the UPJ, not the calyces or the ureter's end)."""
    return STAGES[0] if stage == VIRTUAL_STAGE else stage


def row(wc):
    return ROWS[(wc.patient, source_stage(wc.stage))]


def stage_dir(patient="{patient}", stage="{stage}"):
    return f"{RESULTS}/{patient}/{stage}"


# The uncertainty band (config uncertainty): `kidmesh uncertainty` on every stage when samples > 0.
UNCERTAINTY = config["uncertainty"]["samples"] > 0


def uncertainty_dir(patient="{patient}", stage="{stage}"):
    return f"{RESULTS}/{patient}/{stage}/uncertainty"


def flow_dir(patient="{patient}", stage="{stage}", edge="{edge}", physics=None):
    physics = PHYSICS.wildcard_pattern if physics is None else physics
    return f"{RESULTS}/{patient}/{stage}/flow/edge~{edge}/{physics}"


def physics_instance(mu, q):
    return f"viscosity~{mu}_flow~{q}"


def _model_of_flow(q):
    """The flow model of a solve at inflow q: the flow-rate sweep's inflows use sweeps.flow_model,
    the base inflow physics.model."""
    return config["physics"]["model"] if q == BASE_Q else config["sweeps"]["flow_model"]


def solve_model(wc):
    return _model_of_flow(wc.flow)


# The Navier-Stokes inflows of the flow-rate sweep (base viscosity, base mesh), lowest first:
# each starts from the one below it (a Stokes base inflow is no guess: the solve makes its own).
NS_SWEEP_FLOWS = sorted((q for mu, q in _physics if mu == BASE_MU and _model_of_flow(q) == "navier-stokes"),
                        key=float)


def continuation_guess(wc):
    """The results folder a Navier-Stokes solve of the flow-rate sweep starts from: the next lower
    Navier-Stokes inflow's, on the same (base) mesh (continuation in the flow rate, `kidmesh solve
    --initial-guess`); none for the lowest, for Stokes, off the base mesh and viscosity. The
    sweep's solves then run one after the other, and a failed one stops those above it."""
    if wc.viscosity != BASE_MU or wc.edge != BASE_EDGE or wc.flow not in NS_SWEEP_FLOWS:
        return []
    i = NS_SWEEP_FLOWS.index(wc.flow)
    return [flow_dir(wc.patient, wc.stage, wc.edge, physics_instance(BASE_MU, NS_SWEEP_FLOWS[i - 1]))] if i else []


def has_truth(patient, stage):
    if stage == VIRTUAL_STAGE:
        return False
    r = ROWS[(patient, stage)]
    return bool(r["surface_true"]) and (DEMO or Path(r["surface_true"]).is_file())


def point_arg(flag, point):
    # '=' keeps a leading minus from being read as an option.
    return f"{flag}={point[0]:.6g},{point[1]:.6g},{point[2]:.6g}" if point else ""


def path_arg(flag, path):
    """`flag PATH` shell-quoted (paths from the patients sheet or config.yaml), '' without a path."""
    return f"{flag} {shlex.quote(str(path))}" if path else ""


def reconstruct_inputs(wc):
    """The image (a file or a DICOM folder) and, when the sheet gives one, the segmentation."""
    r = row(wc)
    return {"image": r["image"], **({"segmentation": r["segmentation"]} if r["segmentation"] else {})}


def reconstruct_source(wc):
    """What `kidmesh reconstruct` reconstructs from: the row's own segmentation (`--method mask`, on
    the image's grid) when the sheet has one, else the image by config's method with its crop."""
    r = row(wc)
    series = path_arg("--series", r["series"])
    if r["segmentation"]:
        return f"--method mask {path_arg('-i', r['segmentation'])} {path_arg('--image', r['image'])} {series}"
    rc = config["reconstruct"]
    # The network's crop comes with its weights; only the classical method takes one here.
    crop = (f"--spacing {rc['classical_spacing_mm']} --size {rc['classical_size']}" if rc["method"] == "classical"
            else "")
    return (f"{path_arg('-i', r['image'])} {series} --method {rc['method']} {path_arg('--weights', rc['weights'])} "
            f"--device {rc['device']} {crop} {point_arg('--center', r['center'])} {locator_args(r)}")


def locator_args(r):
    """`--locator NAME [--locator-weights W] [--side S]`: config's reconstruct section (the same for
    both crops) and the row's side (checked by read_patients to be left or right)."""
    rc = config["reconstruct"]
    side = f"--side {r['side']}" if r["side"] else ""
    return f"--locator {rc['locator']} {path_arg('--locator-weights', rc['locator_weights'])} {side}"


# ---- targets of the per-patient reports and of `rule all` -------------------------------


def base_flow(patient, stage):
    return flow_dir(patient, stage, BASE_EDGE, physics_instance(BASE_MU, BASE_Q))


def base_mesh(patient, stage):
    return f"{stage_dir(patient, stage)}/mesh/edge~{BASE_EDGE}"


def mesh_inputs(wc):
    """The mesh rule's inputs: the stage's surface and its validation; the virtual stage also
    takes the pre-operative mesh at the same edge, whose caps are its landmarks, so that both
    stages have the same inlets and outlet (the operation changes the UPJ, not the calyces)."""
    inputs = {"surface": f"{stage_dir(wc.patient, wc.stage)}/surface.vtp",
              "validated": f"{stage_dir(wc.patient, wc.stage)}/validate.json"}
    if wc.stage == VIRTUAL_STAGE:
        inputs["landmarks"] = f"{stage_dir(wc.patient, STAGES[0])}/mesh/edge~{wc.edge}"
    return inputs


def sweep_cases(patient, stage):
    """(kind, value, flow dir, mesh dir) of every sweep run of one stage; each sweep holds the base
    value too, so one value (or none) gives the base case alone, and the report says so. The
    virtual stage has its sweeps on the base mesh alone (no mesh study: its finer meshes cost most)."""
    cases = [("viscosity", mu, flow_dir(patient, stage, BASE_EDGE, physics_instance(mu, BASE_Q)), None)
             for mu in sorted({_fmt(v) for v in config["sweeps"]["viscosity_Pa_s"]} | {BASE_MU}, key=float)]
    cases += [("flow", q, flow_dir(patient, stage, BASE_EDGE, physics_instance(BASE_MU, q)), None)
              for q in sorted({_fmt(v) for v in config["sweeps"]["flow_rate_mL_min"]} | {BASE_Q}, key=float)]
    cases += [("mesh", h, flow_dir(patient, stage, h, physics_instance(BASE_MU, BASE_Q)),
               f"{stage_dir(patient, stage)}/mesh/edge~{h}")
              for h in (MESH_EDGES if stage != VIRTUAL_STAGE else [BASE_EDGE])]
    return cases


def stage_targets(patient, stage):
    # the preprocess outputs (the network input and its crop transform) are for the user: no rule reads them
    first = "pyeloplasty.json" if stage == VIRTUAL_STAGE else "preprocess/transform.json"
    targets = [f"{stage_dir(patient, stage)}/{first}", f"{stage_dir(patient, stage)}/validate.json",
               base_flow(patient, stage)]
    targets += [c[2] for c in sweep_cases(patient, stage)]
    if has_truth(patient, stage):
        targets.append(f"{stage_dir(patient, stage)}/metrics.json")
    if UNCERTAINTY:
        targets.append(uncertainty_dir(patient, stage))
    return targets


def report_path(patient):
    return f"{RESULTS}/{patient}/report.html"


def report_inputs(wc):
    inputs = {}
    for stage in STAGES_OF[wc.patient]:
        inputs[f"{stage}_results"] = base_flow(wc.patient, stage)
        inputs[f"{stage}_mesh"] = base_mesh(wc.patient, stage)
        inputs[f"{stage}_surface"] = f"{stage_dir(wc.patient, stage)}/surface.vtp"
        if has_truth(wc.patient, stage):
            inputs[f"{stage}_metrics"] = f"{stage_dir(wc.patient, stage)}/metrics.json"
        if stage == VIRTUAL_STAGE:
            inputs[f"{stage}_pyeloplasty"] = f"{stage_dir(wc.patient, stage)}/pyeloplasty.json"
        if UNCERTAINTY:
            inputs[f"{stage}_uncertainty_dir"] = uncertainty_dir(wc.patient, stage)
        for i, (_, _, flow, mesh) in enumerate(sweep_cases(wc.patient, stage)):
            inputs[f"{stage}_sweep_{i}"] = flow
            if mesh:
                inputs[f"{stage}_sweep_mesh_{i}"] = mesh
    return inputs


def report_args(wc, input):
    args = []
    for stage in STAGES_OF[wc.patient]:
        for key in ("results", "mesh", "surface", "metrics", "pyeloplasty"):
            name = f"{stage}_{key}"
            if name in input.keys():
                args.append(f"--{stage}-{key} {input[name]}")
        if f"{stage}_uncertainty_dir" in input.keys():
            args.append(f"--{stage}-uncertainty {input[f'{stage}_uncertainty_dir']}/band.json")
        for kind, value, flow, mesh in sweep_cases(wc.patient, stage):
            spec = f"kind={kind},stage={stage},value={value},summary={flow}/summary.json"
            args.append(f"--sweep {spec}" + (f",mesh={mesh}" if mesh else ""))
    return " ".join(args)


def patient_targets():
    """Every stage's outputs, and the report of every patient with a stage to show (one stage
    alone gives a one-stage report)."""
    targets = [t for p in PATIENTS for s in STAGES_OF[p] for t in stage_targets(p, s)]
    return targets + [report_path(p) for p in PATIENTS if STAGES_OF[p]]


COHORT_SUMMARY = {"tsv": f"{RESULTS}/cohort_summary.tsv", "html": f"{RESULTS}/cohort_summary.html"}
FAILURES = f"{RESULTS}/failures.json"


def all_targets():
    return patient_targets() + list(COHORT_SUMMARY.values())


# ---- the cohort summary: what exists now, and why the rest does not -------------------------


def _missing_outputs(patient, stage):
    """{rule: True when one of its outputs for this stage is missing} (run_status.stage_failures)."""
    sd = stage_dir(patient, stage)
    cases = sweep_cases(patient, stage)
    meshes = {base_mesh(patient, stage)} | {c[3] for c in cases if c[3]}
    flows = {base_flow(patient, stage)} | {c[2] for c in cases}
    if stage == VIRTUAL_STAGE:
        first = {"pyeloplasty": not (Path(f"{sd}/surface.vtp").exists() and Path(f"{sd}/pyeloplasty.json").exists())}
    else:
        first = {"preprocess": not Path(f"{sd}/preprocess/transform.json").exists(),
                 "reconstruct": not Path(f"{sd}/surface.vtp").exists(),
                 "evaluate": has_truth(patient, stage) and not Path(f"{sd}/metrics.json").exists()}
    return {**first, "validate": not Path(f"{sd}/validate.json").exists(),
            "mesh": not all(Path(m).is_dir() for m in meshes),
            "solve": not all(Path(f"{f}/summary.json").is_file() for f in flows),
            "uncertainty": UNCERTAINTY and not Path(f"{uncertainty_dir(patient, stage)}/band.json").is_file()}


def _stage_records(patient, stage):
    if stage == VIRTUAL_STAGE and stage not in STAGES_OF[patient]:
        return []       # no pre-operative stage to operate on: its record says why
    if (patient, stage) in SKIPPED:
        return [{"patient": patient, "stage": stage, "rule": "input", "reason": SKIPPED[(patient, stage)]}]
    if stage != VIRTUAL_STAGE and (patient, stage) not in ROWS:
        return [{"patient": patient, "stage": stage, "rule": "input", "status": "incomplete",
                 "reason": f"the patients sheet has no {stage}-operative row: the report shows the other stage alone"}]
    missing = _missing_outputs(patient, stage)
    return stage_failures(LOGS, patient, stage, missing) if any(missing.values()) else []


def cohort_records():
    """(summaries [(patient, stage, summary.json)], failure records, links [(patient, report)]) of
    the cohort summary, read from what exists now: a stage's base solve gives its numbers; every
    missing output, and a report that failed, gives a record naming the rule and its message."""
    summaries, records, links = [], [], []
    for patient in PATIENTS:
        for stage in ALL_STAGES:
            summary = f"{base_flow(patient, stage)}/summary.json"
            if stage in STAGES_OF[patient] and Path(summary).is_file():
                summaries.append((patient, stage, summary))
        found = [r for stage in ALL_STAGES for r in _stage_records(patient, stage)]
        records += found
        if Path(report_path(patient)).is_file():
            links.append((patient, f"{patient}/report.html"))
        elif STAGES_OF[patient] and not any(r["stage"] in STAGES_OF[patient] and r.get("status", "failed") == "failed"
                                            for r in found):
            # the reported stages are done: the report itself failed, or did not run
            records.append(rule_failure(f"{LOGS}/{patient}/report.log", patient, None, "report"))
    return summaries, records, links


def write_cohort_summary(tsv, html, failures, log, stale=False):
    """The cohort summary (TSV, HTML) and its failure records (JSON) from `cohort_records`; the
    messages of `kidmesh report --cohort` go to `log`. Returns its exit code. `stale`: dated to
    the epoch, so that the next run rebuilds them through the rule."""
    summaries, records, links = cohort_records()
    write_text_atomic(failures, json.dumps(records, indent=2))
    cmd = ["kidmesh", "report", "--cohort", "--failure", str(failures), "-o", str(tsv), "--html", str(html)]
    cmd += [arg for p, stage, path in summaries for arg in ("--summary", f"{p}:{stage}:{path}")]
    cmd += [arg for p, link in links for arg in ("--link", f"{p}:{link}")]
    Path(log).parent.mkdir(parents=True, exist_ok=True)
    with open(log, "w", encoding="utf-8") as out:
        code = subprocess.run(cmd, stdout=out, stderr=subprocess.STDOUT).returncode
    for path in (tsv, html, failures) if stale and code == 0 else ():
        os.utime(path, (0, 0))
    return code
