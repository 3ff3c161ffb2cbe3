# Helpers shared by every rule: configuration and patients-sheet validation, paths, targets.
import json
from pathlib import Path

import pandas as pd
from snakemake.exceptions import WorkflowError
from snakemake.utils import Paramspace, min_version, validate

from kmcommon.errors import KidMeshError
from kmcommon.patients import read_patients

min_version("9.0")

validate(config, schema="../schemas/config.schema.yaml")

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
PATIENTS = sorted({p for p, _ in ROWS})
STAGES_OF = {p: [s for s in ("pre", "post") if (p, s) in ROWS] for p in PATIENTS}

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
    return f"{flag} {point[0]:.6g},{point[1]:.6g},{point[2]:.6g}" if point else ""
