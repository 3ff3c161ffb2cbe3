"""The per-patient urodynamic report: one self-contained HTML file, pre- versus post-operative.

    build_report(patient, {"pre": StageInputs(...), "post": StageInputs(...)}, sweeps, out_html)

Per stage it reads (DESIGN.md section 3): RESDIR/result.vtu (mm; point data Velocity m/s,
Pressure Pa, VelocityMagnitude), RESDIR/wall.vtp (WSS Pa, WSS_magnitude, Pressure),
RESDIR/summary.json, MESHDIR/faces.json (+ optional MESHDIR/mesh_report.json and
MESHDIR/mesh-surfaces/<face>.vtp for the caps), optionally the reconstructed surface and the
reconstruction metrics JSON. Sweeps are `SweepEntry(kind, stage, value, summary)` records:
kind 'viscosity' (value in Pa.s), 'flow' (inflow in mL/min) or 'mesh' (target edge length in
mm; optional cell count). Missing required inputs raise InputError naming the file; missing
optional parts are left out of the report with a note. The HTML embeds every image as a
base64 PNG data URI and its CSS inline: no external request, no JavaScript. Written atomically.
"""
from __future__ import annotations

import base64
import datetime as _dt
import html
import io
import json
import math
import string
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cfd import sweeps as sw
from foundation.atomic import write_text_atomic
from foundation.errors import EnvironmentFailure, InputError
from foundation.provenance import provenance

STAGES = ("pre", "post")
STAGE_TITLES = {"pre": "Pre-operative", "post": "Post-operative"}
SWEEP_KINDS = ("viscosity", "flow", "mesh")
TEMPLATE = Path(__file__).resolve().parent.parent / "workflow" / "report" / "patient_report.html"
RENDER_SIZE = (600, 450)


# ----------------------------------------------------------------------------- inputs

@dataclass(frozen=True)
class StageInputs:
    """The files of one stage: results and mesh directories, optional surface and metrics."""

    results_dir: Path
    mesh_dir: Path
    surface: Path | None = None
    metrics: Path | None = None


@dataclass(frozen=True)
class SweepEntry:
    """One case of a sensitivity study. value: Pa.s (viscosity), mL/min (flow) or mm (mesh:
    target edge length); cells: tetrahedron count of that mesh, when known."""

    kind: str
    stage: str
    value: float
    summary: Path
    cells: int | None = None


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
        raise InputError(f"sweep entry {where!r}: stage must be 'pre' or 'post'")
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
    record = _read_json(path, "sweep manifest")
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
            out[path] = _read_summary(path)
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
    record = _read_json(mesh_dir / "faces.json", "faces.json of the mesh study")
    count = (record.get("counts") or {}).get("tetrahedra") if isinstance(record, dict) else None
    if not isinstance(count, int) or count <= 0:
        raise InputError("no tetrahedron count ('counts.tetrahedra') in faces.json", mesh_dir / "faces.json")
    return count


def _read_json(path: Path, what: str) -> Any:
    try:
        return json.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(f"missing {what}", path) from None
    except IsADirectoryError:
        raise InputError(f"{what} is a folder, expected a JSON file", path) from None
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise InputError(f"{what} is not valid JSON ({err})", path) from None


def _read_summary(path: Path) -> dict:
    record = _read_json(path, "summary.json")
    if not isinstance(record, dict):
        raise InputError("summary.json must hold a JSON object", path)
    if sw.summary_value(record, "pressure_drop_Pa") is None:
        raise InputError("summary.json has no numeric 'pressure_drop_Pa'", path)
    if not isinstance(record.get("faces"), (dict, list)):
        raise InputError("summary.json has no 'faces' record", path)
    return record


def _read_vtk(path: Path, arrays: Sequence[str], what: str):
    from foundation.vtk_read import quiet_read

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


def check_stage_inputs(name: str, inputs: StageInputs) -> None:
    """Fail fast (before any reading or rendering) on a missing required or given file."""
    required = [inputs.results_dir / "result.vtu", inputs.results_dir / "wall.vtp",
                inputs.results_dir / "summary.json", inputs.mesh_dir / "faces.json"]
    for p in required:
        if not p.is_file():
            raise InputError(f"missing required input of the {name} stage", p)
    for p in (inputs.surface, inputs.metrics):
        if p is not None and not Path(p).is_file():
            raise InputError(f"given input of the {name} stage does not exist", p)


def load_stage(name: str, inputs: StageInputs) -> StageData:
    """Read and check one stage; InputError names the offending file."""
    import pyvista as pv

    check_stage_inputs(name, inputs)
    res, mesh = Path(inputs.results_dir), Path(inputs.mesh_dir)
    summary = _read_summary(res / "summary.json")
    faces_record = _read_json(mesh / "faces.json", "faces.json")
    faces = faces_record.get("faces") if isinstance(faces_record, dict) else None
    if not isinstance(faces, list) or not all(isinstance(f, dict) and "name" in f and "role" in f for f in faces):
        raise InputError("faces.json must hold a 'faces' list of {name, role, ...}", mesh / "faces.json")
    for needed in ("inlet", "outlet"):
        if not any(f["role"] == needed for f in faces):
            raise InputError(f"faces.json has no face with role '{needed}'", mesh / "faces.json")
    for f in faces:
        if f["role"] != "wall" and not all(isinstance(f.get(k), (list, int, float)) for k in ("centroid", "normal",
                                                                                            "radius_mm")):
            raise InputError(f"cap {f['name']!r} in faces.json lacks its centroid, normal or radius_mm",
                             mesh / "faces.json")
    report_path = mesh / "mesh_report.json"
    mesh_report = _read_json(report_path, "mesh_report.json") if report_path.is_file() else None
    volume = _read_vtk(res / "result.vtu", ["Velocity", "Pressure"], "result.vtu")
    if "VelocityMagnitude" not in volume.point_data:
        volume.point_data["VelocityMagnitude"] = np.linalg.norm(np.asarray(volume.point_data["Velocity"]), axis=1)
    volume.set_active_vectors("Velocity")
    wall = _read_vtk(res / "wall.vtp", ["Pressure"], "wall.vtp")
    if "WSS_magnitude" not in wall.point_data:
        if "WSS" not in wall.point_data:
            raise InputError("wall.vtp lacks the point data WSS_magnitude (and WSS)", res / "wall.vtp")
        wall.point_data["WSS_magnitude"] = np.linalg.norm(np.asarray(wall.point_data["WSS"]), axis=1)
    surface = None
    if inputs.surface is not None:
        surface = _read_vtk(Path(inputs.surface), [], "reconstructed surface")
        if not isinstance(surface, pv.PolyData):
            surface = surface.extract_surface(algorithm="dataset_surface")
    caps = {}
    for f in faces:
        cap_path = mesh / "mesh-surfaces" / f"{f['name']}.vtp"
        if f["role"] != "wall" and cap_path.is_file():
            caps[f["name"]] = (f["role"], _read_vtk(cap_path, [], f"cap surface {f['name']}"))
    metrics = None
    if inputs.metrics is not None:
        metrics = _read_json(Path(inputs.metrics), "reconstruction metrics")
        if not isinstance(metrics, dict):
            raise InputError("reconstruction metrics must be a JSON object", inputs.metrics)
    files = {f"{name}.summary": res / "summary.json", f"{name}.result": res / "result.vtu",
             f"{name}.wall": res / "wall.vtp", f"{name}.faces": mesh / "faces.json"}
    if inputs.surface is not None:
        files[f"{name}.surface"] = Path(inputs.surface)
    if inputs.metrics is not None:
        files[f"{name}.metrics"] = Path(inputs.metrics)
    detail = None
    if (res / "result_p2.vtu").is_file():
        detail = _read_vtk(res / "result_p2.vtu", ["Velocity", "Pressure"], "result_p2.vtu")
        if detail.n_cells == 0 or not np.all(np.asarray(detail.celltypes) == pv.CellType.QUADRATIC_TETRA):
            raise InputError("result_p2.vtu must hold quadratic tetrahedra only", res / "result_p2.vtu")
        files[f"{name}.result_p2"] = res / "result_p2.vtu"
    return StageData(name, inputs, summary, faces, mesh_report, volume, wall, surface, caps, metrics, files,
                     detail)


def tet_dihedral_angles_deg(points: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """(M, 6) interior dihedral angles (degrees) of tetrahedra (M, 4) on points (N, 3)."""
    p = points[tets]
    opposite = [(1, 2, 3), (0, 3, 2), (0, 1, 3), (0, 2, 1)]
    normals = np.stack([np.cross(p[:, b] - p[:, a], p[:, c] - p[:, a]) for a, b, c in opposite], axis=1)
    vol = np.einsum("ij,ij->i", np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), p[:, 3] - p[:, 0])
    normals *= np.sign(vol)[:, None, None]  # outward for either orientation
    normals /= np.linalg.norm(normals, axis=2, keepdims=True)
    pairs = [(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)]
    cos = np.stack([np.einsum("ij,ij->i", normals[:, a], normals[:, b]) for a, b in pairs], axis=1)
    return 180.0 - np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def _outlet_face(data: StageData) -> dict:
    outlets = [f for f in data.faces if f["role"] == "outlet"]
    return max(outlets, key=lambda f: float(f.get("area_mm2") or 0.0))


def peak_velocity_near_outlet(volume, outlet: Mapping[str, Any]) -> float | None:
    """Largest |u| (m/s) at mesh points within one outlet radius upstream of the outlet cap
    (signed distance to the cap plane in [-R, 0]) and within 1.5 R of the cap's axis."""
    c = np.asarray(outlet["centroid"], dtype=float)
    n = np.asarray(outlet["normal"], dtype=float)
    r = float(outlet.get("radius_mm") or 0.0)
    if r <= 0 or np.linalg.norm(n) == 0:
        return None
    n = n / np.linalg.norm(n)
    rel = np.asarray(volume.points) - c
    d = rel @ n
    radial = np.linalg.norm(rel - d[:, None] * n, axis=1)
    near = (d >= -r) & (d <= 1e-6 * r) & (radial <= 1.5 * r)
    if not near.any():
        return None
    return float(np.asarray(volume.point_data["VelocityMagnitude"])[near].max())


def stage_quantities(data: StageData) -> dict[str, Any]:
    """Every number of the summary table for one stage (None where not available)."""
    s = data.summary
    q: dict[str, Any] = {}
    dp = sw.summary_value(s, "pressure_drop_Pa")
    q["pressure_drop_Pa"] = dp
    cm = sw.summary_value(s, "pressure_drop_cmH2O")
    q["pressure_drop_cmH2O"] = cm if cm is not None else (dp / sw.CMH2O_PA if dp is not None else None)
    inflow = sw.inflow_ml_min(s)
    q["inflow_mL_min"] = inflow
    res = sw.summary_value(s, "resistance_Pa_s_per_mL")
    if res is None and dp is not None and inflow:
        res = dp / (inflow / 60.0)
    q["resistance_Pa_s_per_mL"] = res
    q["resistance_cmH2O_per_mL_min"] = (q["pressure_drop_cmH2O"] / inflow
                                        if q["pressure_drop_cmH2O"] is not None and inflow else None)
    inlets = sw.faces_with_role(s, "inlet")
    for name, face in sorted(inlets.items()):
        flow = sw.summary_value(face, "flow_mL_min")
        q[f"split:{name}"] = 100.0 * abs(flow) / abs(inflow) if flow is not None and inflow else None
    areas = {f["name"]: float(f["area_mm2"]) for f in data.faces if "area_mm2" in f}
    q["outlet_velocity_mean_m_s"] = sw.outlet_mean_velocity_m_s(s, areas)
    q["outlet_velocity_peak_m_s"] = peak_velocity_near_outlet(data.volume, _outlet_face(data))
    q["velocity_mean_m_s"] = sw.summary_value(s, "velocity_mean_m_s")
    vmax = sw.summary_value(s, "velocity_max_m_s", "velocity_max")
    q["velocity_max_m_s"] = vmax if vmax is not None else float(np.max(data.volume.point_data["VelocityMagnitude"]))
    q["reynolds"] = sw.summary_value(s, "reynolds", "reynolds_outlet")
    if isinstance(s.get("reynolds"), dict):  # {outlet: .., max: ..} from some solver versions
        q["reynolds"] = sw.summary_value(s["reynolds"], "outlet", "value", "max")
    q["dissipation_W"] = sw.summary_value(s, "dissipation_W")
    mbe = sw.summary_value(s, "mass_balance_error")
    q["mass_balance_pct"] = 100.0 * mbe if mbe is not None else None
    for key in ("wss_mean_Pa", "wss_p99_Pa", "wss_max_Pa"):
        q[key] = sw.summary_value(s, key)
    sizes = data.volume.compute_cell_sizes(length=False, area=False, volume=True)
    q["volume_mL"] = float(np.abs(np.asarray(sizes.cell_data["Volume"])).sum()) / 1000.0
    q["outlet_area_mm2"] = float(_outlet_face(data).get("area_mm2") or 0.0) or None
    import pyvista as pv

    n_cells = int(data.volume.n_cells)
    q["tetrahedra"] = n_cells
    q["points"] = int(data.volume.n_points)
    q["dofs"] = int(s["dofs"]) if isinstance(s.get("dofs"), int) else None
    q["min_dihedral_deg"] = q["p1_dihedral_deg"] = None
    if n_cells and np.all(np.asarray(data.volume.celltypes) == pv.CellType.TETRA):
        tets = np.asarray(data.volume.cells).reshape(-1, 5)[:, 1:]
        angles = tet_dihedral_angles_deg(np.asarray(data.volume.points, dtype=float), tets)
        q["min_dihedral_deg"] = float(angles.min())
        q["p1_dihedral_deg"] = float(np.percentile(angles.min(axis=1), 1))
    q["model"] = str(s.get("model", "n/a"))
    q["iterations"] = s.get("iterations") if isinstance(s.get("iterations"), (int, float)) else None
    q["wall_time_s"] = sw.summary_value(s, "wall_time_s")
    q["viscosity_Pa_s"] = viscosity_of(s)
    return q


def viscosity_of(summary: Mapping[str, Any]) -> float | None:
    """The viscosity (Pa.s) a summary was computed with (top level or its inputs record)."""
    value = sw.summary_value(summary, "viscosity_Pa_s", "viscosity")
    for key in ("inputs", "parameters", "physics"):
        if value is None and isinstance(summary.get(key), dict):
            value = sw.summary_value(summary[key], "viscosity_Pa_s", "viscosity")
    return value


def relative_change_pct(pre: float | None, post: float | None) -> float | None:
    """100 (post - pre) / |pre|, None when either is missing or pre is 0."""
    d = sw.relative_deviation(post, pre)
    return None if d is None else 100.0 * d


# ----------------------------------------------------------------------------- formatting

_SUPERSCRIPT = str.maketrans("-0123456789", "\u207b\u2070\u00b9\u00b2\u00b3\u2074\u2075\u2076\u2077\u2078\u2079")


def format_value(value: Any, digits: int = 4) -> str:
    """A number for a clinician: `digits` significant digits (trailing zeros dropped), plain in
    [1e-3, 1e5), scientific as 'm × 10ⁿ' outside; integers as they are; None as 'n/a'."""
    if value is None:
        return "n/a"
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        return str(value)
    if isinstance(value, (int, np.integer)):
        return f"{int(value):d}"
    x = float(value)
    if not math.isfinite(x):
        return "n/a"
    if x == 0:
        return "0"
    if 1e-3 <= abs(x) < 1e5:
        decimals = max(0, digits - 1 - int(math.floor(math.log10(abs(x)))))
        text = f"{x:.{decimals}f}"
        return text.rstrip("0").rstrip(".") if "." in text else text
    exponent = int(math.floor(math.log10(abs(x))))
    mantissa = x / 10 ** exponent
    if round(abs(mantissa), digits - 1) >= 10:
        mantissa, exponent = mantissa / 10, exponent + 1
    return f"{mantissa:.{digits - 1}f} \u00d7 10{str(exponent).translate(_SUPERSCRIPT)}"


def format_change(pct: float | None, points: bool = False) -> str:
    """'+12.3 %', '−4.5 %' (or percentage points), 'n/a'."""
    if pct is None or not math.isfinite(pct):
        return "n/a"
    sign = "+" if pct > 0 else ("\u2212" if pct < 0 else "\u00b1")
    return f"{sign}{abs(pct):.1f} {'pp' if points else '%'}"


def _esc(text: Any) -> str:
    return html.escape(str(text), quote=True)


def _img(png: bytes, alt: str, width: int | None = None, height: int | None = None) -> str:
    size = f' width="{width}" height="{height}"' if width and height else ""
    return (f'<img src="data:image/png;base64,{base64.b64encode(png).decode("ascii")}" '
            f'alt="{_esc(alt)}"{size}>')


def _png_size(png: bytes) -> tuple[int, int]:
    return int.from_bytes(png[16:20], "big"), int.from_bytes(png[20:24], "big")


def _figure(png: bytes, alt: str, caption: str = "", cls: str = "") -> str:
    w, h = _png_size(png)
    cap = f"<figcaption>{caption}</figcaption>" if caption else ""
    return f'<figure class="{cls}">{_img(png, alt, w, h)}{cap}</figure>'


# ----------------------------------------------------------------------------- summary table

# (key, label, unit, change mode: 'rel' relative %, 'pp' difference in percentage points, None)
# Rows whose decrease after surgery is the hoped-for outcome get a green/red change colour.
_LOWER_IS_BETTER = {"pressure_drop_Pa", "pressure_drop_cmH2O", "resistance_Pa_s_per_mL",
                    "resistance_cmH2O_per_mL_min", "dissipation_W"}
_ROWS: list[tuple[str, str, str, str | None]] = [
    ("#Pressure and resistance", "", "", None),
    ("pressure_drop_Pa", "Pressure drop, inlets to outlet", "Pa", "rel"),
    ("pressure_drop_cmH2O", "Pressure drop, inlets to outlet", "cmH\u2082O", "rel"),
    ("resistance_Pa_s_per_mL", "Hydraulic resistance", "Pa\u00b7s/mL", "rel"),
    ("resistance_cmH2O_per_mL_min", "Hydraulic resistance", "cmH\u2082O per mL/min", "rel"),
    ("#Flow", "", "", None),
    ("inflow_mL_min", "Total inflow (urine production)", "mL/min", None),
    ("split:*", "Share of the inflow through {name}", "%", "pp"),
    ("outlet_velocity_mean_m_s", "Mean velocity at the outlet (UPJ): flow / area", "m/s", "rel"),
    ("outlet_velocity_peak_m_s", "Peak velocity near the outlet (within one outlet radius)", "m/s", "rel"),
    ("velocity_mean_m_s", "Mean speed in the collecting system (volume average)", "m/s", "rel"),
    ("velocity_max_m_s", "Peak velocity anywhere", "m/s", "rel"),
    ("reynolds", "Reynolds number (inertia / viscosity)", "\u2013", "rel"),
    ("dissipation_W", "Viscous dissipation (energy lost to friction)", "W", "rel"),
    ("#Wall shear stress (friction of the urine on the wall)", "", "", None),
    ("wss_mean_Pa", "Mean WSS (area-weighted)", "Pa", "rel"),
    ("wss_p99_Pa", "99th-percentile WSS", "Pa", "rel"),
    ("wss_max_Pa", "Peak WSS", "Pa", "rel"),
    ("#Geometry and mesh", "", "", None),
    ("volume_mL", "Volume of the meshed collecting system", "mL", "rel"),
    ("outlet_area_mm2", "Outlet (UPJ) cross-section area", "mm\u00b2", "rel"),
    ("tetrahedra", "Tetrahedra", "\u2013", None),
    ("points", "Mesh vertices", "\u2013", None),
    ("dofs", "Unknowns of the flow problem", "\u2013", None),
    ("min_dihedral_deg", "Smallest dihedral angle", "\u00b0", None),
    ("p1_dihedral_deg", "1st percentile of the per-tetrahedron smallest dihedral angle", "\u00b0", None),
    ("#Solution quality", "", "", None),
    ("model", "Flow model", "", None),
    ("viscosity_Pa_s", "Urine viscosity", "Pa\u00b7s", None),
    ("mass_balance_pct", "Mass-balance error (inflow vs outflow)", "%", None),
    ("iterations", "Solver iterations", "\u2013", None),
    ("wall_time_s", "Solver wall time", "s", None),
]


def summary_table(quantities: Mapping[str, Mapping[str, Any]]) -> str:
    """The pre / post / change table; each value cell carries data-key and data-value."""
    stages = [s for s in STAGES if s in quantities]
    both = len(stages) == 2
    head = "".join(f'<th class="stage-{s}">{STAGE_TITLES[s]}</th>' for s in stages)
    head += "<th>Change post vs pre</th>" if both else ""
    rows = [f"<table class=\"summary\"><thead><tr><th>Quantity</th><th class=\"unit\">Unit</th>{head}</tr></thead><tbody>"]
    ncol = 2 + len(stages) + (1 if both else 0)
    for key, label, unit, mode in _ROWS:
        if key.startswith("#"):
            rows.append(f'<tr class="group"><td colspan="{ncol}">{_esc(key[1:])}</td></tr>')
            continue
        keys = [key]
        if key.endswith("*"):
            prefix = key[:-1]
            keys = sorted({k for s in stages for k in quantities[s] if k.startswith(prefix)})
        for k in keys:
            name = k.split(":", 1)[1] if ":" in k else ""
            cells = []
            for s in stages:
                v = quantities[s].get(k)
                data_value = "" if v is None else _esc(repr(float(v)) if isinstance(v, float) else v)
                cells.append(f'<td data-stage="{s}" data-key="{_esc(k)}" data-value="{data_value}">'
                             f"{_esc(format_value(v))}</td>")
            if both:
                a, b = quantities["pre"].get(k), quantities["post"].get(k)
                numeric = all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in (a, b))
                if mode == "rel" and numeric:
                    pct = relative_change_pct(a, b)
                    cls = "" if pct is None or pct == 0 or k not in _LOWER_IS_BETTER else (
                        " change-down" if pct < 0 else " change-up")
                    cells.append(f'<td class="change{cls}" data-key="{_esc(k)}" '
                                 f'data-change="{"" if pct is None else repr(pct)}">{format_change(pct)}</td>')
                elif mode == "pp" and numeric:
                    cells.append(f'<td class="change" data-key="{_esc(k)}">{format_change(b - a, points=True)}</td>')
                else:
                    cells.append("<td></td>")
            rows.append(f"<tr><td>{_esc(label.format(name=name))}</td><td class=\"unit\">{_esc(unit)}</td>"
                        f"{''.join(cells)}</tr>")
    rows.append("</tbody></table>")
    return "\n".join(rows)


# ----------------------------------------------------------------------------- renderings

def render_stage_images(stages: Mapping[str, StageData], size: tuple[int, int] = RENDER_SIZE
                        ) -> tuple[dict[str, dict[str, bytes]], dict[str, Any]]:
    """All renderings per stage with shared cameras and colour ranges. Returns
    ({stage: {image key: png}}, notes) where notes holds the ranges and sections used."""
    from cfd import render as R

    names = list(stages)
    geometry = {s: (stages[s].surface if stages[s].surface is not None else stages[s].wall) for s in names}
    view = R.common_view([np.asarray(stages[s].wall.points) for s in names], size=size)
    oblique = R.common_view([np.asarray(geometry[s].points) for s in names], *R.OBLIQUE, size=size)
    sections: dict[str, list] = {}
    section_error: dict[str, str] = {}
    for s in names:
        outlet = _outlet_face(stages[s])
        try:
            sections[s] = R.choose_sections(stages[s].volume, outlet["centroid"], float(outlet.get("radius_mm") or 0))
        except ValueError as err:
            section_error[s] = str(err)
    wss = R.positive_range([stages[s].wall.point_data["WSS_magnitude"] for s in names])
    pres = R.linear_range([stages[s].wall.point_data["Pressure"] for s in names])
    speed = R.positive_range([stages[s].volume.point_data["VelocityMagnitude"] for s in names],
                             upper_percentile=100.0)
    images: dict[str, dict[str, bytes]] = {s: {} for s in names}
    for s in names:
        d, title = stages[s], STAGE_TITLES[s]
        images[s]["geometry"] = R.render_geometry(geometry[s], d.caps, oblique, sections.get(s, ()),
                                                  title=title, size=size)
        images[s]["streamlines"] = R.render_streamlines(d.volume, d.wall, R.inlet_seeds(d.caps, d.faces, volume=d.volume), speed,
                                                        view, title, size=size)
        images[s]["wss"] = R.render_wall_scalar(d.wall, "WSS_magnitude", wss, view, title, "WSS (Pa)",
                                                cmap="magma", log_scale=True, size=size)
        images[s]["pressure"] = R.render_wall_scalar(d.wall, "Pressure", pres, view, title, "pressure (Pa)",
                                                     cmap="plasma", size=size)
    labelled = [s for s in names if s in sections]
    if labelled:
        for field_name, key, bar in (("VelocityMagnitude", "sections_velocity", "speed (m/s)"),
                                     ("Pressure", "sections_pressure", "pressure (Pa)")):
            values = {s: R.section_values(stages[s].volume, sections[s], field_name, stages[s].detail)
                      for s in labelled}
            clims = {lab: R.linear_range([values[s][lab] for s in labelled]) for lab in ("small", "medium", "large")}
            scales = {lab: max(next(x for x in sections[s] if x.label == lab).equivalent_radius_mm for s in labelled)
                      for lab in clims}
            for s in labelled:
                images[s][key] = R.render_sections(stages[s].volume, sections[s], field_name, clims, scales, bar,
                                                   "", cmap="viridis" if key == "sections_velocity" else "plasma",
                                                   size=(int(size[0] * 1.5), int(size[1] * 0.76)),
                                                   detail=stages[s].detail)
    notes = {"view_height_mm": 2 * view.parallel_scale, "wss_range_Pa": wss, "pressure_range_Pa": pres,
             "speed_range_m_s": speed, "sections": sections, "section_error": section_error}
    return images, notes


# ----------------------------------------------------------------------------- sweeps

def _plot_png(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    import matplotlib.pyplot as plt

    plt.close(fig)
    return buf.getvalue()


def _pyplot():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


_STAGE_COLOURS = {"pre": "#b4531e", "post": "#1f6fd1"}


def viscosity_section(stages: Mapping[str, StageData], entries: Sequence[SweepEntry],
                      summaries: Mapping[Path, dict]) -> str:
    chosen = [e for e in entries if e.kind == "viscosity"]
    intro = ("<p>Urine viscosity varies between patients and with temperature and composition. Each "
             "simulation was repeated with the viscosity changed (here by the amounts in the table) at the "
             "same inflow. For Stokes flow with a prescribed inflow, the velocity field does not depend on "
             "viscosity at all, while pressure and wall shear stress are exactly proportional to it: a +10 % "
             "viscosity gives +10 % pressure drop and WSS and 0 % velocity change. The dashed lines show this "
             "prediction; departures from it come from inertia (Navier-Stokes) or numerical error. (The paper "
             "reports an average deviation below 3.5 % for &plusmn;10 %; with the physics above that can only "
             "describe the velocity field, not the pressure.)</p>")
    if not chosen:
        return "<h3>Viscosity sweep</h3><p class=\"note\">No viscosity sweep was given: section omitted.</p>"
    rows_by_stage = {}
    for s in STAGES:
        cases = [(e.value, summaries[Path(e.summary)]) for e in chosen if e.stage == s]
        if not cases or s not in stages:
            continue
        ref_mu = viscosity_of(stages[s].summary)
        if ref_mu is None:
            continue
        if not any(math.isclose(mu, ref_mu, rel_tol=1e-9) for mu, _ in cases):
            cases.append((ref_mu, stages[s].summary))
        rows_by_stage[s] = (ref_mu, sw.viscosity_sweep(cases, ref_mu))
    if not rows_by_stage:
        return ("<h3>Viscosity sweep</h3><p class=\"note\">The viscosity sweep could not be evaluated: the "
                "reference viscosity is not recorded in summary.json.</p>")
    names = list(sw.SWEEP_QUANTITIES)
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7.6, 4.0))
    markers = dict(zip(names, "osD^v"))
    colours = dict(zip(names, ["#17324d", "#2a9d8f", "#8ab17d", "#e76f51", "#b42318"]))
    for s, (_, rows) in rows_by_stage.items():
        x = [100 * r.relative_change_viscosity for r in rows]
        for name in names:
            y = [100 * r.deviation[name] if r.deviation[name] is not None else np.nan for r in rows]
            ax.plot(x, y, marker=markers[name], color=colours[name], linestyle="-" if s == "pre" else ":",
                    label=f"{name} ({s})", markersize=6, fillstyle="full" if s == "pre" else "none")
    lim = max(abs(100 * r.relative_change_viscosity) for _, rows in rows_by_stage.values() for r in rows) * 1.2
    ax.plot([-lim, lim], [-lim, lim], "--", color="grey", lw=1, label="Stokes: pressure, WSS \u221d \u03bc")
    ax.plot([-lim, lim], [0, 0], "-.", color="grey", lw=1, label="Stokes: velocity unchanged")
    ax.set_xlabel("viscosity change (%)")
    ax.set_ylabel("deviation from the reference (%)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=2, loc="upper left")
    fig.tight_layout()
    plot = _plot_png(fig)
    head = "".join(f"<th>{_esc(n)}</th>" for n in names)
    body = []
    for s, (ref, rows) in rows_by_stage.items():
        for r in rows:
            cells = "".join(f'<td data-stage="{s}" data-sweep="viscosity" data-quantity="{_esc(n)}" '
                            f'data-value="{"" if r.deviation[n] is None else repr(100 * r.deviation[n])}">'
                            f"{format_change(None if r.deviation[n] is None else 100 * r.deviation[n])}"
                            f"<br><span class=\"note\">Stokes {format_change(100 * r.stokes_prediction[n])}</span></td>"
                            for n in names)
            body.append(f'<tr><td class="stage-{s}">{STAGE_TITLES[s]}</td><td>{format_value(r.viscosity_Pa_s)} '
                        f"({format_change(100 * r.relative_change_viscosity)} vs {format_value(ref)})</td>{cells}</tr>")
    table = (f"<table><thead><tr><th>Stage</th><th>Viscosity (Pa\u00b7s)</th>{head}</tr></thead>"
             f"<tbody>{''.join(body)}</tbody></table>")
    return ("<h3>Viscosity sweep</h3>" + intro
            + _figure(plot, "deviation versus viscosity change", "Relative deviation of each quantity versus "
                      "the reference viscosity; solid: pre-operative, dotted: post-operative.", "plot") + table)


def flow_section(stages: Mapping[str, StageData], entries: Sequence[SweepEntry],
                 summaries: Mapping[Path, dict]) -> tuple[str, dict]:
    """The pressure-flow curve (a virtual Whitaker test). Returns (html, {stage: curve})."""
    chosen = [e for e in entries if e.kind == "flow"]
    if not chosen:
        return ("<h3>Pressure-flow curve (virtual Whitaker test)</h3><p class=\"note\">No flow-rate sweep was "
                "given: section omitted.</p>", {})
    curves: dict[str, sw.PressureFlowCurve] = {}
    for s in STAGES:
        cases = {e.value: sw.summary_value(summaries[Path(e.summary)], "pressure_drop_Pa")
                 for e in chosen if e.stage == s}
        if s in stages:
            base_q = sw.inflow_ml_min(stages[s].summary)
            if base_q is not None and not any(math.isclose(base_q, q, rel_tol=1e-6) for q in cases):
                cases[base_q] = sw.summary_value(stages[s].summary, "pressure_drop_Pa")
        if cases:
            curves[s] = sw.pressure_flow_curve(sorted(cases.items()))
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7.6, 4.2))
    all_dp = [p for c in curves.values() for p in c.dp_cmH2O if p > 0] + \
             [c.dp_at_whitaker_cmH2O for c in curves.values() if c.dp_at_whitaker_cmH2O > 0]
    y_lo = min(min(all_dp) / 3.0, 1.0) if all_dp else 0.01
    y_hi = max(max(all_dp) * 2.0, 40.0) if all_dp else 40.0
    ax.axhspan(y_lo, sw.WHITAKER_UNOBSTRUCTED_CMH2O, color="#1a7f37", alpha=0.10)
    ax.axhspan(sw.WHITAKER_UNOBSTRUCTED_CMH2O, sw.WHITAKER_OBSTRUCTED_CMH2O, color="#b7791f", alpha=0.15)
    ax.axhspan(sw.WHITAKER_OBSTRUCTED_CMH2O, y_hi, color="#b42318", alpha=0.10)
    q_max = max(max(c.flow_ml_min) for c in curves.values())
    x_hi = max(q_max, sw.WHITAKER_FLOW_ML_MIN) * 1.08
    for y, text in ((math.sqrt(y_lo * sw.WHITAKER_UNOBSTRUCTED_CMH2O), "unobstructed (< 15 cmH\u2082O)"),
                    (18.2, "equivocal"), (min(30.0, y_hi / 1.2), "obstructed (> 22 cmH\u2082O)")):
        ax.text(0.02 * x_hi, y, text, fontsize=8, va="center", color="#333")
    ax.axvline(sw.WHITAKER_FLOW_ML_MIN, color="grey", ls=":", lw=1)
    qq = np.linspace(0.0, x_hi, 100)[1:]
    for s, c in curves.items():
        ax.plot(c.flow_ml_min, c.dp_cmH2O, "o", color=_STAGE_COLOURS[s], label=f"{STAGE_TITLES[s]} (computed)")
        ax.plot(qq, [c.predict(x) for x in qq], "-", color=_STAGE_COLOURS[s], lw=1.2,
                label=f"{STAGE_TITLES[s]}: fit a\u00b7Q + b\u00b7Q\u00b2")
    ax.set_yscale("log")
    ax.set_ylim(y_lo, y_hi)
    ax.set_xlim(0, x_hi)
    ax.set_xlabel("inflow Q (mL/min)")
    ax.set_ylabel("pressure drop (cmH\u2082O, log scale)")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    plot = _plot_png(fig)
    rows = []
    for s, c in curves.items():
        cls = sw.whitaker_class(c.dp_at_whitaker_cmH2O)
        for q, p in zip(c.flow_ml_min, c.dp_cmH2O):
            rows.append(f'<tr><td class="stage-{s}">{STAGE_TITLES[s]}</td><td>{format_value(q)}</td>'
                        f'<td data-stage="{s}" data-sweep="flow" data-flow="{q!r}" data-value="{p * sw.CMH2O_PA!r}">'
                        f"{format_value(p * sw.CMH2O_PA)}</td><td>{format_value(p)}</td><td></td></tr>")
        how = "computed" if any(math.isclose(q, sw.WHITAKER_FLOW_ML_MIN) for q in c.flow_ml_min) else (
            "interpolated from the fit" if c.whitaker_interpolated else "extrapolated from the fit")
        rows.append(f'<tr><td class="stage-{s}"><b>{STAGE_TITLES[s]}</b></td><td><b>10 (Whitaker)</b></td>'
                    f"<td>{format_value(c.dp_at_whitaker_cmH2O * sw.CMH2O_PA)}</td>"
                    f'<td data-stage="{s}" data-whitaker="{c.dp_at_whitaker_cmH2O!r}"><b>'
                    f"{format_value(c.dp_at_whitaker_cmH2O)}</b></td>"
                    f'<td><span class="badge {cls}">{cls}</span> <span class="note">{how}</span></td></tr>')
    table = ("<table><thead><tr><th>Stage</th><th>Inflow (mL/min)</th><th>Pressure drop (Pa)</th>"
             "<th>Pressure drop (cmH\u2082O)</th><th>Whitaker reading</th></tr></thead>"
             f"<tbody>{''.join(rows)}</tbody></table>")
    text = ("<p>The Whitaker test perfuses the renal pelvis at 10 mL/min and reads the pressure in the pelvis "
            "relative to the bladder: below 15 cmH\u2082O is classically read as unobstructed, above 22 "
            "cmH\u2082O as obstructed, in between as equivocal (Whitaker RH, Br J Urol 1973;45:15-22). The "
            "simulated pressure drop at 10 mL/min is the model's analogue. It is a relative pressure between "
            "the inlets and the outlet of the meshed geometry only: it excludes the bladder pressure, the "
            "ureter below the outlet, the compliance and peristalsis of the wall, so it is lower than a "
            "measured Whitaker pressure and the bands are shown for orientation, not diagnosis. At 10 mL/min "
            "the flow in a narrow UPJ is no longer purely viscous (Reynolds number above 1), so the curve is "
            "fitted as a viscous term a\u00b7Q plus an inertial term b\u00b7Q\u00b2.")
    models = {str(summaries[Path(e.summary)].get("model", "")).lower() for e in chosen}
    if models == {"stokes"}:
        text += (" <b>These runs used the Stokes model</b>, which has no inertia: the curve is then a straight "
                 "line (b = 0) and underestimates the pressure drop at high flow where the Reynolds number "
                 "exceeds 1; run the flow sweep with Navier-Stokes for a quantitative Whitaker analogue.")
    text += "</p>"
    return ("<h3>Pressure-flow curve (virtual Whitaker test)</h3>" + text
            + _figure(plot, "pressure drop versus inflow with Whitaker bands", "Pressure drop versus inflow; "
                      "shaded: Whitaker's bands at 10 mL/min (dotted line).", "plot") + table, curves)


def mesh_section(stages: Mapping[str, StageData], entries: Sequence[SweepEntry],
                 summaries: Mapping[Path, dict]) -> str:
    chosen = [e for e in entries if e.kind == "mesh"]
    title = "<h3>Mesh convergence (grid convergence index)</h3>"
    if not chosen:
        return title + "<p class=\"note\">No mesh-convergence study was given: section omitted.</p>"
    text = ("<p>The pressure drop was computed on three meshes of decreasing cell size. Roache's grid "
            "convergence index (GCI, safety factor 1.25; the procedure of Celik et al., J Fluids Eng 2008) "
            "estimates the remaining discretisation error of the finest mesh from the observed order of "
            "convergence p; a GCI of a few percent means the reported numbers do not depend on the mesh. The "
            "cell size is the target edge length, or N<sup>-1/3</sup> from the tetrahedron count N when known."
            "</p>")
    parts = [title, text]
    for s in STAGES:
        cases = sorted((e for e in chosen if e.stage == s), key=lambda e: e.value)
        if not cases:
            continue
        values = [sw.summary_value(summaries[Path(e.summary)], "pressure_drop_Pa") for e in cases]
        use_cells = all(e.cells for e in cases)
        h = list(sw.representative_h_from_cells([e.cells for e in cases])) if use_cells else [e.value for e in cases]
        rows = "".join(f"<tr><td>{format_value(e.value)}</td><td>{format_value(e.cells)}</td>"
                       f"<td>{format_value(v)}</td></tr>" for e, v in zip(cases, values))
        parts.append(f'<h4 class="stage-{s}">{STAGE_TITLES[s]}</h4><table><thead><tr><th>Target edge (mm)</th>'
                     f"<th>Tetrahedra</th><th>Pressure drop (Pa)</th></tr></thead><tbody>{rows}</tbody></table>")
        if len(cases) < 3:
            parts.append(f'<p class="note">The GCI needs three meshes; {len(cases)} given.</p>')
            continue
        finest = sorted(range(len(cases)), key=lambda i: h[i])[:3]
        if len(cases) > 3:
            parts.append(f'<p class="note">{len(cases)} meshes given: the GCI uses the three finest.</p>')
        try:
            g = sw.grid_convergence_index([h[i] for i in finest], [values[i] for i in finest])
        except ValueError as err:
            parts.append(f'<p class="note">GCI not defined: {_esc(err)}.</p>')
            continue
        warn = "" if g.convergence == "monotonic" else (
            f' <span class="badge equivocal">{g.convergence}</span> the GCI is not a reliable error bound here.')
        parts.append(
            f'<table><tbody><tr><td>Refinement ratios r21, r32</td><td>{format_value(g.r21)}, {format_value(g.r32)}'
            f'</td></tr><tr><td>Observed order p</td><td data-stage="{s}" data-gci="order">{format_value(g.order)}'
            f"</td></tr><tr><td>Richardson-extrapolated pressure drop (Pa)</td><td>{format_value(g.extrapolated)}"
            f'</td></tr><tr><td>GCI of the finest mesh</td><td data-stage="{s}" data-gci="fine" '
            f'data-value="{100 * g.gci_fine!r}">{100 * g.gci_fine:.2f} %</td></tr>'
            f"<tr><td>Asymptotic-range check GCI32 / (r21<sup>p</sup> GCI21) (about 1)</td>"
            f"<td>{format_value(g.asymptotic_ratio)}</td></tr>"
            f"<tr><td>Convergence</td><td>{g.convergence}{warn}</td></tr></tbody></table>")
    return "".join(parts)


# ----------------------------------------------------------------------------- metrics, provenance

# (label, unit, scale, keys tried in order): the metrics of `kidmesh evaluate` (kidmesh/metrics.py)
_METRICS: list[tuple[str, str, float, tuple[str, ...]]] = [
    ("Average symmetric surface distance (ASSD)", "mm", 1.0, ("assd_mesh", "assd")),
    ("95th-percentile Hausdorff distance (HD95)", "mm", 1.0, ("hd95_mesh", "hd95")),
    ("Hausdorff distance (largest error)", "mm", 1.0, ("hd_mesh", "hd")),
    ("Mean distance of the reconstructed vertices to the truth (P2SD)", "mm", 1.0, ("p2sd",)),
    ("ASSD to the mask boundary (voxel level)", "mm", 1.0, ("assd_outer",)),
    ("HD95 to the mask boundary (voxel level)", "mm", 1.0, ("hd95_outer",)),
    ("Vertices farther than 3.2 mm from the truth", "%", 100.0, ("fraction_vertices_beyond_3.2mm",)),
    ("Vertices farther than 6.4 mm from the truth", "%", 100.0, ("fraction_vertices_beyond_6.4mm",)),
    ("Dice overlap of the enclosed volumes", "0-1", 1.0, ("dice",)),
    ("Jaccard overlap of the enclosed volumes", "0-1", 1.0, ("jaccard",)),
    ("Self-intersecting face pairs", "\u2013", 1.0, ("n_self_intersecting_pairs",)),
    ("Watertight", "", 1.0, ("watertight",)),
    ("Simulation-ready (all surface checks passed)", "", 1.0, ("simulation_ready",)),
]


def metric_value(record: Mapping[str, Any], keys: Sequence[str], scale: float = 1.0) -> Any:
    """The first of `keys` in `record` (top level, then its 'metrics' object): a number times
    `scale`, 'yes'/'no' for a boolean, None when absent."""
    for where in (record, record.get("metrics") if isinstance(record.get("metrics"), Mapping) else {}):
        for key in keys:
            value = where.get(key)
            if isinstance(value, bool):
                return "yes" if value else "no"
            if isinstance(value, (int, float)) and math.isfinite(value):
                return value * scale if scale != 1.0 else value
    return None


def metrics_section(stages: Mapping[str, StageData]) -> str:
    title = "<h2>Reconstruction accuracy</h2>"
    have = {s: d.metrics for s, d in stages.items() if d.metrics is not None}
    if not have:
        return title + ("<p class=\"note\">No ground truth was available for this patient, so the accuracy of "
                        "the reconstructed surface is not reported.</p>")
    stages_with = [s for s in STAGES if s in have]
    head = "".join(f'<th class="stage-{s}">{STAGE_TITLES[s]}</th>' for s in stages_with)
    rows = []
    for label, unit, scale, keys in _METRICS:
        values = {s: metric_value(have[s], keys, scale) for s in stages_with}
        if all(v is None for v in values.values()):
            continue
        cells = "".join(f'<td data-stage="{s}" data-metric="{_esc(keys[0])}">{_esc(format_value(values[s]))}</td>'
                        for s in stages_with)
        rows.append(f"<tr><td>{_esc(label)}</td><td class=\"unit\">{unit}</td>{cells}</tr>")
    raw = {s: {k: v for k, v in have[s].items() if k != "provenance"} for s in stages_with}
    table = (f"<table><thead><tr><th>Metric</th><th class=\"unit\">Unit</th>{head}</tr></thead><tbody>"
             f"{''.join(rows)}</tbody></table>" if rows else
             "<p class=\"note\">The metrics file holds none of the known metrics; see the full record below.</p>")
    return (title + "<p>Agreement of the reconstructed surface with the reference (ground-truth) surface: "
            "distances in mm (lower is better), overlaps between 0 and 1 (higher is better).</p>" + table
            + "<details><summary>All reconstruction metrics</summary>"
            f"<pre>{_esc(json.dumps(raw, indent=2, default=str))}</pre></details>")


def provenance_section(stages: Mapping[str, StageData], record: Mapping[str, Any]) -> str:
    rows = "".join(f"<tr><td>{_esc(role)}</td><td><code>{_esc(info['path'])}</code></td>"
                   f"<td><code>{_esc(info['sha256'])}</code></td></tr>"
                   for role, info in record.get("inputs", {}).items())
    upstream = {s: {"summary": d.summary.get("provenance"), "mesh": None, "mesh_report": d.mesh_report}
                for s, d in stages.items()}
    for s, d in stages.items():
        faces_record = _read_json(d.inputs.mesh_dir / "faces.json", "faces.json")
        upstream[s]["mesh"] = faces_record.get("provenance") if isinstance(faces_record, dict) else None
    meta = (f"kidmesh {_esc(record.get('version'))}, commit <code>{_esc(record.get('commit') or 'unknown')}</code>, "
            f"created {_esc(record.get('created_utc'))}, Python {_esc(record.get('python'))}")
    return ("<h2>Provenance</h2><details><summary>Tool version, inputs and their SHA-256 checksums, "
            "parameters</summary>"
            f"<p>{meta}</p><table><thead><tr><th>Input</th><th>Path</th><th>SHA-256</th></tr></thead>"
            f"<tbody>{rows}</tbody></table><h4>Parameters of this report</h4>"
            f"<pre>{_esc(json.dumps(record.get('parameters', {}), indent=2))}</pre>"
            f"<h4>Libraries</h4><pre>{_esc(json.dumps(record.get('libraries', {}), indent=2))}</pre>"
            f"<h4>Provenance of the upstream stages (solver and mesher)</h4>"
            f"<pre>{_esc(json.dumps(upstream, indent=2, default=str))}</pre></details>")


# ----------------------------------------------------------------------------- assembly

def _pair(images: Mapping[str, Mapping[str, bytes]], key: str, alt: str, caption: str, wide: bool = False) -> str:
    stages = [s for s in STAGES if s in images and key in images[s]]
    if not stages:
        return ""
    figs = "".join(_figure(images[s][key], f"{alt}, {STAGE_TITLES[s].lower()}",
                           f'<span class="stage-{s}">{STAGE_TITLES[s]}</span>', "wide" if wide else "")
                   for s in stages)
    cls = "pair" if len(stages) == 2 and not wide else "pair single"
    return f'<div class="{cls}">{figs}</div><p class="note">{caption}</p>'


def _card(label: str, value: str, detail: str = "") -> str:
    return (f'<div class="card"><div class="label">{label}</div><div class="value">{value}</div>'
            f'<div class="detail">{detail}</div></div>')


def _findings(q: Mapping[str, Mapping[str, Any]], curves: Mapping[str, sw.PressureFlowCurve]) -> str:
    stages = [s for s in STAGES if s in q]

    def trend(key: str, unit: str) -> tuple[str, str]:
        values = " \u2192 ".join(format_value(q[s].get(key)) for s in stages) + f" {unit}"
        detail = (f"{format_change(relative_change_pct(q['pre'].get(key), q['post'].get(key)))} after surgery"
                  if len(stages) == 2 else STAGE_TITLES[stages[0]])
        return values, detail

    dp_value, dp_detail = trend("pressure_drop_Pa", "Pa")
    dp_detail = (" \u2192 ".join(format_value(q[s].get("pressure_drop_cmH2O")) for s in stages)
                 + f" cmH\u2082O<br>{dp_detail}")
    cards = [_card("Pressure drop (pelvis to UPJ)", dp_value, dp_detail),
             _card("Hydraulic resistance", *trend("resistance_Pa_s_per_mL", "Pa\u00b7s/mL")),
             _card("99th-percentile wall shear stress", *trend("wss_p99_Pa", "Pa")),
             _card("Mean velocity at the UPJ", *trend("outlet_velocity_mean_m_s", "m/s"))]
    if curves:
        parts = []
        for s, c in curves.items():
            cls = sw.whitaker_class(c.dp_at_whitaker_cmH2O)
            parts.append(f'{STAGE_TITLES[s]}: {format_value(c.dp_at_whitaker_cmH2O)} cmH\u2082O '
                         f'<span class="badge {cls}">{cls}</span>')
        cards.append(_card("Virtual Whitaker test (10 mL/min)", "", "<br>".join(parts)))
    return f'<div class="findings">{"".join(cards)}</div>' + _in_short(q, curves)


def in_short_sentence(q: Mapping[str, Mapping[str, Any]]) -> str | None:
    """One plain-language sentence on the change after surgery (None without both stages)."""
    if not all(s in q for s in STAGES):
        return None
    pre, post = q["pre"], q["post"]
    change = relative_change_pct(pre.get("pressure_drop_Pa"), post.get("pressure_drop_Pa"))
    if change is None:
        return None
    verb = "fell" if change < 0 else "rose" if change > 0 else "did not change"
    text = (f"After surgery, the pressure needed to drain {format_value(pre.get('inflow_mL_min'))} mL/min "
            f"{verb} from {format_value(pre['pressure_drop_Pa'])} to {format_value(post['pressure_drop_Pa'])} Pa "
            f"({format_change(change)})")
    wss = relative_change_pct(pre.get("wss_p99_Pa"), post.get("wss_p99_Pa"))
    if wss is not None:
        text += f", and the high (99th-percentile) wall shear stress changed by {format_change(wss)}"
    return text + "."


def _in_short(q: Mapping[str, Mapping[str, Any]], curves: Mapping[str, sw.PressureFlowCurve]) -> str:
    sentence = in_short_sentence(q)
    if sentence is None:
        return ""
    if all(s in curves for s in STAGES):
        a, b = (curves[s].dp_at_whitaker_cmH2O for s in STAGES)
        ca, cb = sw.whitaker_class(a), sw.whitaker_class(b)
        bands = f"both in Whitaker's {ca} band" if ca == cb else f"Whitaker's {ca} and {cb} bands"
        sentence += (f" At the Whitaker perfusion of 10 mL/min the model gives {format_value(a)} cmH\u2082O before "
                     f"and {format_value(b)} cmH\u2082O after surgery ({bands}; see the caveats below).")
    return f"<p><b>In short:</b> {_esc(sentence)}</p>"


def _lead(q: Mapping[str, Mapping[str, Any]]) -> str:
    inflow = next((q[s]["inflow_mL_min"] for s in STAGES if s in q and q[s].get("inflow_mL_min")), None)
    flow_text = f"{format_value(inflow)} mL/min" if inflow else "the prescribed inflow"
    return ("<p class=\"lead\">This report compares the computed flow of urine through the collecting system "
            "(calyces and renal pelvis down to the ureteropelvic junction, UPJ) reconstructed from the MR "
            "urograms before and after surgery. The key number is the <b>pressure drop</b>: how much higher the "
            "pressure in the renal pelvis must be than at the UPJ outlet to drain the urine produced, here "
            f"{flow_text} (a physiological urine output of one kidney). The <b>hydraulic resistance</b> is that "
            "pressure per unit flow. Lower values after surgery mean the kidney drains more easily. Wall shear "
            "stress (WSS) is the friction of the flowing urine on the lining; it is highest where the channel is "
            "narrow. The numbers come from a computer model of a rigid, reconstructed geometry: they exclude "
            "bladder pressure, the ureter below the outlet, peristalsis and the compliance of the wall, and are "
            "meant for comparing pre- with post-operative anatomy rather than as absolute clinical "
            "measurements.</p>")


def _methods(stages: Mapping[str, StageData], q: Mapping[str, Mapping[str, Any]], notes: Mapping[str, Any]) -> str:
    models = sorted({str(q[s].get("model")) for s in q})
    res = [q[s].get("reynolds") for s in q if q[s].get("reynolds") is not None]
    regime = (f"The Reynolds number is at most {format_value(max(res))}: viscous forces dominate and Stokes flow "
              "is the appropriate model (the k-epsilon turbulence model of the paper does not fit this regime)."
              if res and max(res) <= 1 else
              "The Reynolds number exceeds 1 somewhere, so inertia matters (a Navier-Stokes solve is advisable "
              "where the summary says Stokes)." if res else "")
    solver_notes = [f"{STAGE_TITLES[s]}: {_esc(d.summary['regime_note'])}" for s, d in stages.items()
                    if isinstance(d.summary.get("regime_note"), str)]
    if solver_notes:
        regime += " The solver noted: " + " ".join(solver_notes)
    sec = notes.get("section_error") or {}
    sec_text = "" if not sec else " Sections could not be chosen for: " + "; ".join(
        f"{s} ({_esc(m)})" for s, m in sec.items()) + "."
    return ("<h2>Methods and limitations</h2><ul>"
            f"<li>Steady incompressible flow ({_esc(', '.join(models))}), Taylor-Hood P2-P1 finite elements. "
            "Inflow through the inlets (calyceal openings) split by area with a parabolic profile; zero pressure "
            "at the outlet; no slip on a rigid wall.</li>"
            f"<li>{regime} For Stokes flow with a prescribed inflow the velocity does not depend on the viscosity, "
            "and pressure and wall shear stress are proportional to it (see the viscosity sweep).</li>"
            "<li>Images: anterior view (the patient's right on the left of the image), the same scale and colour "
            "range for pre- and post-operative images so they can be compared directly; wall shear stress and "
            "speed on logarithmic colour scales because they vary by orders of magnitude between pelvis and UPJ. "
            f"Image height {format_value(notes.get('view_height_mm'))} mm.</li>"
            "<li>Cross-sections (the paper's small, medium and large planes): candidate planes follow the urine "
            "from the inlets to the outlet, each fitted to a surface of equal computed pressure (in slow viscous "
            "flow such a surface crosses the channel at right angles, so the planes stay perpendicular to a bent "
            "ureter or a junction on the side of the pelvis). <i>Large</i> is the widest section, <i>small</i> "
            "the narrowest one between it and the outlet (the UPJ), <i>medium</i> the section between them "
            "closest to the geometric mean of their areas. Only planes the urine crosses count: a plane must "
            "carry at least half the largest flow of any candidate, and the flow through it must be mostly "
            "normal to it (a plane running along a tube is left out). In each plane the piece nearest the "
            "plane's centre is shown, looking downstream, with the solver's quadratic (P2) velocity and its "
            f"pressure evaluated at a few thousand points of each section.{sec_text}</li>"
            "<li>Peak velocity near the outlet: the largest speed within one outlet radius upstream of the outlet "
            "cap. Mean velocity at the outlet: outlet flow divided by outlet area.</li>"
            "</ul>")


def build_report(patient: str, stages: Mapping[str, StageInputs], sweeps: Sequence[SweepEntry] = (),
                 out_html: str | Path = "report.html", *, render_size: tuple[int, int] = RENDER_SIZE,
                 template: str | Path | None = None) -> Path:
    """Write the self-contained HTML report of one patient atomically; returns its path.

    stages: {'pre': StageInputs, 'post': StageInputs} (one stage alone gives a one-column
    report). Every required file is checked before any work; InputError names what is wrong."""
    if not patient or any(c in patient for c in "/\\<>&\"'"):
        raise InputError(f"patient id {patient!r} is empty or contains unsafe characters")
    unknown = set(stages) - set(STAGES)
    if unknown or not stages:
        raise InputError(f"stages must be among {', '.join(STAGES)}; got {', '.join(sorted(stages)) or 'none'}")
    for name in STAGES:
        if name in stages:
            check_stage_inputs(name, stages[name])
    for entry in sweeps:
        if not Path(entry.summary).is_file():
            raise InputError(f"missing summary of the {entry.kind} sweep ({entry.stage}, value {entry.value})",
                             entry.summary)
        if entry.stage not in stages:
            raise InputError(f"{entry.kind} sweep entry for stage '{entry.stage}', which has no results",
                             entry.summary)
    sweep_summaries = read_sweep_summaries(sweeps)
    template_path = Path(template) if template is not None else TEMPLATE
    if not template_path.is_file():
        raise EnvironmentFailure("the report template is missing from the installation", template_path)
    data = {name: load_stage(name, stages[name]) for name in STAGES if name in stages}
    quantities = {name: stage_quantities(d) for name, d in data.items()}
    images, notes = render_stage_images(data, render_size)
    visc = viscosity_section(data, sweeps, sweep_summaries)
    flow_html, curves = flow_section(data, sweeps, sweep_summaries)
    mesh_html = mesh_section(data, sweeps, sweep_summaries)
    inputs = {role: path for d in data.values() for role, path in d.files.items()}
    inputs.update({f"sweep.{e.kind}.{e.stage}.{e.value:g}": e.summary for e in sweeps})
    record = provenance(inputs=inputs, parameters={
        "patient": patient, "stages": {s: {k: (str(v) if v is not None else None) for k, v in vars(i).items()}
                                       for s, i in stages.items()},
        "sweeps": [{"kind": e.kind, "stage": e.stage, "value": e.value, "summary": str(e.summary),
                    "cells": e.cells} for e in sweeps],
        "render_size": list(render_size)})
    sections_caption = ""
    if notes["sections"]:
        sections_caption = "Sections: " + "; ".join(
            f"{STAGE_TITLES[s]}: " + ", ".join(f"{x.label} {format_value(x.area_mm2)} mm\u00b2" for x in secs)
            for s, secs in notes["sections"].items()) + "."
    body = [
        _lead(quantities), _findings(quantities, curves),
        "<h2>Summary</h2>", summary_table(quantities),
        "<h2>Geometry</h2>",
        _pair(images, "geometry", "reconstructed collecting system",
              "Reconstructed surface; blue: inlets (calyceal openings), green: outlet (UPJ / ureter); the discs "
              "mark the small, medium and large cross-sections. Oblique anterior view from above. "
              + sections_caption),
        "<h2>Flow: streamlines</h2>",
        _pair(images, "streamlines", "velocity streamlines",
              "Paths of urine particles released at the inlets, coloured by speed (log scale, same range "
              f"{format_value(notes['speed_range_m_s'][0])} to {format_value(notes['speed_range_m_s'][1])} m/s "
              "in both images)."),
        "<h2>Wall shear stress</h2>",
        _pair(images, "wss", "wall shear stress magnitude",
              f"WSS magnitude on the wall, log colour scale {format_value(notes['wss_range_Pa'][0])} to "
              f"{format_value(notes['wss_range_Pa'][1])} Pa (99th percentile) in both images."),
        "<h2>Wall pressure</h2>",
        _pair(images, "pressure", "pressure on the wall",
              f"Pressure relative to the outlet, {format_value(notes['pressure_range_Pa'][0])} to "
              f"{format_value(notes['pressure_range_Pa'][1])} Pa in both images."),
        "<h2>Cross-sections: small (UPJ), medium, large</h2>",
        _pair(images, "sections_velocity", "speed on the three cross-sections",
              "Speed on each section, looking downstream; each section type has the same scale and colour range "
              "before and after surgery.", wide=True),
        _pair(images, "sections_pressure", "pressure on the three cross-sections",
              "Pressure on each section (Pa, relative to the outlet).", wide=True),
        "<h2>Sensitivity and verification</h2>", visc, flow_html, mesh_html,
        metrics_section(data), _methods(data, quantities, notes), provenance_section(data, record),
    ]
    model = ", ".join(sorted({str(q.get("model")) for q in quantities.values()}))
    created = _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    subtitle = (f"{' vs '.join(STAGE_TITLES[s] for s in data)} &middot; model: {_esc(model)} &middot; "
                f"generated {created} by kidmesh {_esc(record.get('version'))}")
    footer = ("Research software (KidMesh). Not a medical device: the figures support, and do not replace, "
              "clinical judgement.")
    try:
        page = string.Template(template_path.read_text(encoding="utf-8")).substitute(
            patient=_esc(patient), subtitle=subtitle, body="\n".join(body), footer=footer)
    except (KeyError, ValueError) as err:
        raise EnvironmentFailure(f"the report template is malformed ({err})", template_path) from None
    out_html = Path(out_html)
    write_text_atomic(out_html, page)
    return out_html
