"""What the report reads: the files of each stage and the sensitivity-study (sweep) entries.

A stage is `StageInputs(results_dir, mesh_dir, surface, metrics, pyeloplasty)` (the last only for the
virtual post-operative stage: the record of `kidmesh pyeloplasty`); `load_stage` reads and checks it
into a `StageData` (pyvista datasets in mm). A sweep is `SweepEntry(kind, stage, value, summary)`,
parsed from a command-line spec (`parse_sweep_spec`) or a JSON manifest (`read_sweep_manifest`).
Every problem raises InputError naming the offending file.
"""
from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cfd import sweeps as sw
from foundation.errors import InputError
from foundation.json_file import read_json
from foundation.vtk_read import quiet_read

# measured pre, the virtual post of a planned pyeloplasty (made from pre), measured post: report order
STAGES = ("pre", "virtual", "post")
MEASURED = ("pre", "post")
STAGE_TITLES = {"pre": "Pre-operative", "virtual": "Virtual post (pyeloplasty)", "post": "Post-operative"}
SWEEP_KINDS = ("viscosity", "flow", "mesh")


@dataclass(frozen=True)
class StageInputs:
    """The files of one stage: results and mesh directories, optional surface and metrics, for
    the virtual stage the optional pyeloplasty.json of `kidmesh pyeloplasty`, and the optional
    band.json of `kidmesh uncertainty`."""

    results_dir: Path
    mesh_dir: Path
    surface: Path | None = None
    metrics: Path | None = None
    pyeloplasty: Path | None = None
    uncertainty: Path | None = None


@dataclass(frozen=True)
class SweepEntry:
    """One case of a sensitivity study. value: Pa.s (viscosity), mL/min (flow) or mm (mesh:
    target edge length); cells: tetrahedron count of that mesh, when known."""

    kind: str
    stage: str
    value: float
    summary: Path
    cells: int | None = None


# ----------------------------------------------------------------------------- sweep entries

def parse_sweep_spec(text: str, base: Path | None = None) -> SweepEntry:
    """Parse 'kind=viscosity,stage=pre,value=0.0018,summary=PATH[,cells=N][,mesh=MESHDIR]'.

    `mesh=MESHDIR` takes the cell count from MESHDIR/faces.json; relative paths are relative to
    `base` when given. Raises InputError on anything malformed."""
    fields: dict[str, str] = {}
    for part in text.split(","):
        key, sep, value = part.partition("=")
        if not sep or not key.strip() or not value.strip():
            raise InputError(f"sweep entry {text!r}: expected comma-separated key=value pairs")
        fields[key.strip()] = value.strip()
    return _sweep_from_fields(fields, text, base)


def _resolve(path: str, base: Path | None) -> Path:
    p = Path(path)
    return p if p.is_absolute() or base is None else base / p


def _sweep_from_fields(fields: Mapping[str, Any], where: str, base: Path | None) -> SweepEntry:
    unknown = set(fields) - {"kind", "stage", "value", "summary", "cells", "mesh"}
    if unknown:
        raise InputError(f"sweep entry {where!r}: unknown key(s) {', '.join(sorted(unknown))}")
    for key in ("kind", "stage", "value", "summary"):
        if key not in fields:
            raise InputError(f"sweep entry {where!r}: missing '{key}'")
    kind, stage = str(fields["kind"]), str(fields["stage"])
    if kind not in SWEEP_KINDS:
        raise InputError(f"sweep entry {where!r}: kind must be one of {', '.join(SWEEP_KINDS)}")
    if stage not in STAGES:
        raise InputError(f"sweep entry {where!r}: stage must be one of {', '.join(STAGES)}")
    try:
        value = float(fields["value"])
    except (TypeError, ValueError):
        raise InputError(f"sweep entry {where!r}: value {fields['value']!r} is not a number") from None
    if not math.isfinite(value) or value <= 0:
        raise InputError(f"sweep entry {where!r}: value must be a positive number")
    cells = None
    if "cells" in fields:
        try:
            cells = int(fields["cells"])
        except (TypeError, ValueError):
            raise InputError(f"sweep entry {where!r}: cells must be an integer") from None
    elif "mesh" in fields:
        cells = _mesh_cell_count(_resolve(str(fields["mesh"]), base))
    return SweepEntry(kind, stage, value, _resolve(str(fields["summary"]), base), cells)


def read_sweep_manifest(path: str | Path) -> list[SweepEntry]:
    """A JSON manifest: a list (or {"sweeps": [...]}) of objects with the keys of
    `parse_sweep_spec`; relative paths are relative to the manifest's folder."""
    path = Path(path)
    record = read_json(path, "sweep manifest")
    items = record.get("sweeps") if isinstance(record, dict) else record
    if not isinstance(items, list):
        raise InputError("expected a list of sweep entries (or an object with a 'sweeps' list)", path)
    entries = []
    for i, item in enumerate(items):
        if not isinstance(item, dict):
            raise InputError(f"sweep entry {i} is not an object", path)
        entries.append(_sweep_from_fields(item, f"{path}[{i}]", path.parent))
    return entries


def read_sweep_summaries(entries: Sequence[SweepEntry]) -> dict[Path, dict]:
    """Read every sweep summary once and check it against its entry: a viscosity case must
    record the swept viscosity and a flow case must carry the swept inflow (0.1 % relative),
    so that mixed-up files fail loudly instead of bending a curve."""
    out: dict[Path, dict] = {}
    for e in entries:
        path = Path(e.summary)
        if path not in out:
            out[path] = read_summary(path)
        summary = out[path]
        if e.kind == "viscosity":
            mu = viscosity_of(summary)
            if mu is not None and not math.isclose(mu, e.value, rel_tol=1e-3):
                raise InputError(f"the viscosity sweep entry says {e.value:g} Pa.s but the summary records "
                                 f"{mu:g} Pa.s", path)
        elif e.kind == "flow":
            q = sw.inflow_ml_min(summary)
            if q is not None and not math.isclose(q, e.value, rel_tol=1e-3):
                raise InputError(f"the flow sweep entry says {e.value:g} mL/min but the summary carries "
                                 f"{q:g} mL/min", path)
    return out


def _mesh_cell_count(mesh_dir: Path) -> int:
    record = read_json(mesh_dir / "faces.json", "faces.json of the mesh study")
    count = (record.get("counts") or {}).get("tetrahedra") if isinstance(record, dict) else None
    if not isinstance(count, int) or count <= 0:
        raise InputError("no tetrahedron count ('counts.tetrahedra') in faces.json", mesh_dir / "faces.json")
    return count


# ----------------------------------------------------------------------------- files

def read_summary(path: Path) -> dict:
    """A solver's summary.json, checked to hold a numeric pressure drop and a 'faces' record."""
    record = read_json(path, "summary.json")
    if not isinstance(record, dict):
        raise InputError("summary.json must hold a JSON object", path)
    if sw.summary_value(record, "pressure_drop_Pa") is None:
        raise InputError("summary.json has no numeric 'pressure_drop_Pa'", path)
    if not isinstance(record.get("faces"), (dict, list)):
        raise InputError("summary.json has no 'faces' record", path)
    return record


def viscosity_of(summary: Mapping[str, Any]) -> float | None:
    """The viscosity (Pa.s) a summary was computed with (top level or its inputs record)."""
    value = sw.summary_value(summary, "viscosity_Pa_s", "viscosity")
    for key in ("inputs", "parameters", "physics"):
        if value is None and isinstance(summary.get(key), dict):
            value = sw.summary_value(summary[key], "viscosity_Pa_s", "viscosity")
    return value


def faces_path(inputs: StageInputs) -> Path:
    """MESHDIR/faces.json, or for a mesh folder without one (SimVascular's) the RESDIR/faces.json
    that `kidmesh solve` wrote with the frames it computed."""
    mesh_faces = Path(inputs.mesh_dir) / "faces.json"
    solved_faces = Path(inputs.results_dir) / "faces.json"
    return solved_faces if not mesh_faces.is_file() and solved_faces.is_file() else mesh_faces


def read_faces(mesh_dir: Path, path: Path | None = None) -> list[dict]:
    """The 'faces' list of MESHDIR/faces.json (or of `path`), checked: an inlet and an outlet,
    and every cap with its centroid, normal and radius_mm."""
    path = mesh_dir / "faces.json" if path is None else path
    faces_record = read_json(path, "faces.json")
    faces = faces_record.get("faces") if isinstance(faces_record, dict) else None
    if not isinstance(faces, list) or not all(isinstance(f, dict) and "name" in f and "role" in f for f in faces):
        raise InputError("faces.json must hold a 'faces' list of {name, role, ...}", path)
    for needed in ("inlet", "outlet"):
        if not any(f["role"] == needed for f in faces):
            raise InputError(f"faces.json has no face with role '{needed}'", path)
    for f in faces:
        if f["role"] != "wall" and not all(isinstance(f.get(k), (list, int, float)) for k in ("centroid", "normal",
                                                                                            "radius_mm")):
            raise InputError(f"cap {f['name']!r} in faces.json lacks its centroid, normal or radius_mm", path)
    return faces


def read_vtk(path: Path, arrays: Sequence[str], what: str):
    """The dataset in `path` (a pyvista object) with the point data `arrays`; InputError naming the
    file when it is missing, unreadable, empty or lacks one of them."""
    if not path.is_file():
        raise InputError(f"missing {what}", path)
    try:
        # VTK's console errors off: a corrupt file reads as empty (or raises) and is reported here
        data = quiet_read(path)
    except Exception as err:  # VTK readers raise bare exceptions on corrupt files
        first = str(err).strip().splitlines()
        raise InputError(f"cannot read {what} ({first[0][:200] if first else type(err).__name__})", path) from None
    if data is None or data.n_points == 0:  # a corrupt file reads as an empty dataset
        raise InputError(f"cannot read {what}: not a valid VTK file, or one with no points", path)
    missing = [a for a in arrays if a not in data.point_data]
    if missing:
        raise InputError(f"{what} lacks the point data {', '.join(missing)}", path)
    return data


# ----------------------------------------------------------------------------- one stage

@dataclass
class StageData:
    """Everything read for one stage (pyvista datasets in mm)."""

    name: str
    inputs: StageInputs
    summary: dict
    faces: list[dict]
    mesh_report: dict | None
    volume: Any
    wall: Any
    surface: Any
    caps: dict[str, tuple[str, Any]]
    metrics: dict | None
    files: dict[str, Path] = field(default_factory=dict)
    # the P2 solution (result_p2.vtu, quadratic tetrahedra) when the solve wrote one: the
    # cross-sections are drawn from it (`cfd.render.fine_section`)
    detail: Any = None
    # the virtual stage's record of `kidmesh pyeloplasty` (narrowing before, target, funnel), if given
    pyeloplasty: dict | None = None
    # the record of `kidmesh uncertainty` (band.json: its "band"), if given
    uncertainty: dict | None = None


def check_stage_inputs(name: str, inputs: StageInputs) -> None:
    """Fail fast (before any reading or rendering) on a missing required or given file."""
    required = [inputs.results_dir / "result.vtu", inputs.results_dir / "wall.vtp",
                inputs.results_dir / "summary.json", faces_path(inputs)]
    for p in required:
        if not p.is_file():
            raise InputError(f"missing required input of the {name} stage", p)
    for p in (inputs.surface, inputs.metrics, inputs.pyeloplasty, inputs.uncertainty):
        if p is not None and not Path(p).is_file():
            raise InputError(f"given input of the {name} stage does not exist", p)


def load_stage(name: str, inputs: StageInputs) -> StageData:
    """Read and check one stage; InputError names the offending file."""
    import pyvista as pv  # heavy (VTK): loaded only when a report is built

    check_stage_inputs(name, inputs)
    res, mesh = Path(inputs.results_dir), Path(inputs.mesh_dir)
    summary = read_summary(res / "summary.json")
    faces = read_faces(mesh, faces_path(inputs))
    report_path = mesh / "mesh_report.json"
    mesh_report = read_json(report_path, "mesh_report.json") if report_path.is_file() else None
    volume = read_vtk(res / "result.vtu", ["Velocity", "Pressure"], "result.vtu")
    if "VelocityMagnitude" not in volume.point_data:
        volume.point_data["VelocityMagnitude"] = np.linalg.norm(np.asarray(volume.point_data["Velocity"]), axis=1)
    volume.set_active_vectors("Velocity")
    wall = read_vtk(res / "wall.vtp", ["Pressure"], "wall.vtp")
    if "WSS_magnitude" not in wall.point_data:
        if "WSS" not in wall.point_data:
            raise InputError("wall.vtp lacks the point data WSS_magnitude (and WSS)", res / "wall.vtp")
        wall.point_data["WSS_magnitude"] = np.linalg.norm(np.asarray(wall.point_data["WSS"]), axis=1)
    surface = None
    if inputs.surface is not None:
        surface = read_vtk(Path(inputs.surface), [], "reconstructed surface")
        if not isinstance(surface, pv.PolyData):
            surface = surface.extract_surface(algorithm="dataset_surface")
    caps = {}
    for f in faces:
        cap_path = mesh / "mesh-surfaces" / f"{f['name']}.vtp"
        if f["role"] != "wall" and cap_path.is_file():
            caps[f["name"]] = (f["role"], read_vtk(cap_path, [], f"cap surface {f['name']}"))
    metrics = None
    if inputs.metrics is not None:
        metrics = read_json(Path(inputs.metrics), "reconstruction metrics")
        if not isinstance(metrics, dict):
            raise InputError("reconstruction metrics must be a JSON object", inputs.metrics)
    files = {f"{name}.summary": res / "summary.json", f"{name}.result": res / "result.vtu",
             f"{name}.wall": res / "wall.vtp", f"{name}.faces": faces_path(inputs)}
    if inputs.surface is not None:
        files[f"{name}.surface"] = Path(inputs.surface)
    if inputs.metrics is not None:
        files[f"{name}.metrics"] = Path(inputs.metrics)
    pyeloplasty = None
    if inputs.pyeloplasty is not None:
        pyeloplasty = read_json(Path(inputs.pyeloplasty), "pyeloplasty record")
        if not isinstance(pyeloplasty, dict) or not isinstance(pyeloplasty.get("narrowing_before"), dict):
            raise InputError("the pyeloplasty record must be a JSON object with 'narrowing_before' "
                             "(written by `kidmesh pyeloplasty --json`)", inputs.pyeloplasty)
        files[f"{name}.pyeloplasty"] = Path(inputs.pyeloplasty)
    uncertainty = None
    if inputs.uncertainty is not None:
        uncertainty = read_json(Path(inputs.uncertainty), "uncertainty band")
        band = uncertainty.get("band") if isinstance(uncertainty, dict) else None
        if not isinstance(band, dict) or not isinstance(band.get("quantities"), dict):
            raise InputError("the uncertainty band must be a JSON object with 'band': {'quantities': ...} "
                             "(band.json of `kidmesh uncertainty`)", inputs.uncertainty)
        files[f"{name}.uncertainty"] = Path(inputs.uncertainty)
    detail = None
    if (res / "result_p2.vtu").is_file():
        detail = read_vtk(res / "result_p2.vtu", ["Velocity", "Pressure"], "result_p2.vtu")
        if detail.n_cells == 0 or not np.all(np.asarray(detail.celltypes) == pv.CellType.QUADRATIC_TETRA):
            raise InputError("result_p2.vtu must hold quadratic tetrahedra only", res / "result_p2.vtu")
        files[f"{name}.result_p2"] = res / "result_p2.vtu"
    return StageData(name, inputs, summary, faces, mesh_report, volume, wall, surface, caps, metrics, files,
                     detail, pyeloplasty, uncertainty)


def outlet_face(data: StageData) -> dict:
    """The faces.json record of the stage's outlet (the largest by area when there are several)."""
    outlets = [f for f in data.faces if f["role"] == "outlet"]
    return max(outlets, key=lambda f: float(f.get("area_mm2") or 0.0))
