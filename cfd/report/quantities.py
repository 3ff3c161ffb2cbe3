"""The numbers of the report: per-stage quantities, sweep evaluations, and their formatting.

`stage_quantities` gives every value of the summary table for one stage (SI or clinical units as
named by each key); `viscosity_sweep_rows` and `pressure_flow_curves` evaluate the sensitivity
studies; `format_value` / `format_change` write numbers for a clinician.
"""
from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from cfd import sweeps as sw
from cfd.report.inputs import STAGES, StageData, SweepEntry, outlet_face, viscosity_of
from foundation.geometry import tet_dihedral_angles_deg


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
    q["outlet_velocity_peak_m_s"] = peak_velocity_near_outlet(data.volume, outlet_face(data))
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
    q.update(_mesh_quantities(data))
    q["model"] = str(s.get("model", "n/a"))
    q["iterations"] = s.get("iterations") if isinstance(s.get("iterations"), (int, float)) else None
    q["wall_time_s"] = sw.summary_value(s, "wall_time_s")
    q["viscosity_Pa_s"] = viscosity_of(s)
    return q


def _mesh_quantities(data: StageData) -> dict[str, Any]:
    """Volume (mL), outlet area (mm2), cell, point and unknown counts, dihedral angles (degrees)."""
    import pyvista as pv  # heavy (VTK): loaded only when a report is built

    q: dict[str, Any] = {}
    sizes = data.volume.compute_cell_sizes(length=False, area=False, volume=True)
    q["volume_mL"] = float(np.abs(np.asarray(sizes.cell_data["Volume"])).sum()) / 1000.0
    q["outlet_area_mm2"] = float(outlet_face(data).get("area_mm2") or 0.0) or None
    n_cells = int(data.volume.n_cells)
    q["tetrahedra"] = n_cells
    q["points"] = int(data.volume.n_points)
    q["dofs"] = int(data.summary["dofs"]) if isinstance(data.summary.get("dofs"), int) else None
    q["min_dihedral_deg"] = q["p1_dihedral_deg"] = None
    if n_cells and np.all(np.asarray(data.volume.celltypes) == pv.CellType.TETRA):
        tets = np.asarray(data.volume.cells).reshape(-1, 5)[:, 1:]
        angles = tet_dihedral_angles_deg(np.asarray(data.volume.points, dtype=float), tets)
        q["min_dihedral_deg"] = float(angles.min())
        q["p1_dihedral_deg"] = float(np.percentile(angles.min(axis=1), 1))
    return q


def relative_change_pct(pre: float | None, post: float | None) -> float | None:
    """100 (post - pre) / |pre|, None when either is missing or pre is 0."""
    d = sw.relative_deviation(post, pre)
    return None if d is None else 100.0 * d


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


# ----------------------------------------------------------------------------- sweeps

def viscosity_sweep_rows(stages: Mapping[str, StageData], chosen: Sequence[SweepEntry],
                         summaries: Mapping[Path, dict]) -> dict[str, tuple[float, list[sw.SweepRow]]]:
    """{stage: (reference viscosity Pa.s, `sw.viscosity_sweep` rows)} for the stages whose
    reference viscosity is recorded; the reference case is added when the sweep lacks it."""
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
    return rows_by_stage


def pressure_flow_curves(stages: Mapping[str, StageData], chosen: Sequence[SweepEntry],
                         summaries: Mapping[Path, dict]) -> dict[str, sw.PressureFlowCurve]:
    """{stage: pressure-flow curve} of the flow sweep (inflow mL/min, pressure drop), the stage's
    own result added as one more point when the sweep lacks its inflow."""
    curves: dict[str, sw.PressureFlowCurve] = {}
    for s in STAGES:
        entries = [e for e in chosen if e.stage == s]
        used = [summaries[Path(e.summary)] for e in entries]
        cases = {e.value: sw.summary_value(u, "pressure_drop_Pa") for e, u in zip(entries, used)}
        if s in stages:
            base_q = sw.inflow_ml_min(stages[s].summary)
            if base_q is not None and not any(math.isclose(base_q, q, rel_tol=1e-6) for q in cases):
                cases[base_q] = sw.summary_value(stages[s].summary, "pressure_drop_Pa")
                used.append(stages[s].summary)
        if cases:
            curve = sw.pressure_flow_curve(sorted(cases.items()))
            curves[s] = replace(curve, flow_model=sw.model_label([u.get("model") for u in used]))
    return curves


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
