"""What the base mesh directory and the base solve give the ensemble: the landmarks of the inlets
and the outlet (their tube ends' tips in mesh_report.json), the meshing options of `kidmesh mesh`
(single inlet, flow extensions, clip depth, fTetWild's energy and seed), the inflow, viscosity and
density of the solve and its numbers. Checked against each other: the results must come from
that mesh and the mesh from the given surface (their SHA-256 in the provenance records).
Lengths in mm, viscosity Pa.s, inflow mL/min.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cfd import sweeps as sw
from cfd.meshdir import VOLUME_FILE
from cfd.uncertainty.band import QUANTITIES
from foundation.errors import InputError
from foundation.json_file import read_json
from foundation.provenance import sha256_of

MESH_REPORT = "mesh_report.json"
SUMMARY = "summary.json"
CAP_SHIFT_MM = 3.0      # a sample's cap farther than this (or two cap radii) from the base's caps another end


@dataclass(frozen=True)
class BaseCase:
    """The base stage: landmarks (world mm), `kidmesh mesh` options, physics and numbers."""

    outlets: list[np.ndarray]
    inlets: list[np.ndarray]
    single_inlet: bool
    extension_radii: float
    clip_radii: float
    stop_energy: float
    mesh_seed: int
    edge_mm: float | None
    viscosity_Pa_s: float
    density_kg_m3: float
    flow_rate_mL_min: float
    model: str
    values: dict[str, float]
    wall_time_s: float | None
    caps: dict[str, tuple[np.ndarray, float]] = field(default_factory=dict)
    """{cap name: (centroid (3,) mm, radius mm)} of the base mesh's inlets and outlets."""

    def moved_cap(self, faces: list) -> str | None:
        """A sentence naming the first cap of `faces` (FaceInfo records of a sample's mesh) whose
        centroid lies more than max(CAP_SHIFT_MM, 2 radii) from the base cap of its name, or that
        the base lacks; None when every cap is where the base put it."""
        for face in faces:
            if face.role == "wall":
                continue
            if face.name not in self.caps:
                return f"cap {face.name} is not a cap of the base mesh"
            centre, radius = self.caps[face.name]
            shift = float(np.linalg.norm(np.asarray(face.centroid) - centre))
            if shift > max(CAP_SHIFT_MM, 2.0 * radius):
                return f"cap {face.name} lies {shift:.1f} mm from the base mesh's"
        return None

    def record(self) -> dict[str, Any]:
        return {"outlets_mm": [p.tolist() for p in self.outlets], "inlets_mm": [p.tolist() for p in self.inlets],
                "single_inlet": self.single_inlet, "extension_radii": self.extension_radii,
                "clip_radii": self.clip_radii, "edge_mm": self.edge_mm, "model": self.model,
                "viscosity_Pa_s": self.viscosity_Pa_s, "flow_rate_mL_min": self.flow_rate_mL_min,
                "values": self.values, "mesh_and_solve_wall_time_s": self.wall_time_s}


def _landmarks(report: dict, path: Path) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Tips of the outlet and inlet tube ends; an inlet cut through the pelvis has none (the
    single-inlet option then places it again)."""
    boundaries = report.get("boundaries")
    if not isinstance(boundaries, list) or not boundaries:
        raise InputError("mesh_report.json has no 'boundaries' (the inlets and the outlet): rewrite the mesh "
                         "directory with `kidmesh mesh`", path)
    tips = {"outlet": [], "inlet": []}
    for b in boundaries:
        tip = b.get("tip_mm") if isinstance(b, dict) else None
        if isinstance(b, dict) and b.get("role") in tips and isinstance(tip, list) and len(tip) == 3:
            tips[b["role"]].append(np.asarray(tip, dtype=float))
    if not tips["outlet"]:
        raise InputError("mesh_report.json gives no outlet tube end", path)
    n_inlets = sum(isinstance(b, dict) and b.get("role") == "inlet" for b in boundaries)
    return tips["outlet"], tips["inlet"] if len(tips["inlet"]) == n_inlets else []


def _sha(record: Any, *keys: str) -> str | None:
    for key in keys:
        record = record.get(key) if isinstance(record, dict) else None
    return record if isinstance(record, str) else None


def read_base_case(surface: Path, mesh_dir: Path, results_dir: Path) -> BaseCase:
    """The base case of `surface` from its mesh directory and results folder (module
    docstring); InputError naming the file for anything missing or inconsistent."""
    report_path, summary_path = mesh_dir / MESH_REPORT, results_dir / SUMMARY
    for path, what in ((report_path, "the mesh report of `kidmesh mesh`"), (mesh_dir / VOLUME_FILE, "the volume mesh"),
                       (summary_path, "the summary of `kidmesh solve`")):
        if not path.is_file():
            raise InputError(f"missing {what}: --mesh-dir must name the base mesh directory and --results its "
                             "base solve", path)
    report, summary = read_json(report_path, "mesh report"), read_json(summary_path, "solve summary")
    if not isinstance(report, dict) or not isinstance(summary, dict):
        raise InputError("expected a JSON object", report_path if not isinstance(report, dict) else summary_path)
    surface_sha = _sha(report, "provenance", "inputs", "surface", "sha256")
    if surface_sha is not None and surface_sha != sha256_of(surface):
        raise InputError(f"the base mesh was not made from this surface (mesh_report.json names "
                         f"{_sha(report, 'provenance', 'inputs', 'surface', 'path')}): give the surface the mesh "
                         "was made from, or mesh this one first", surface)
    if _sha(summary, "inputs", "volume_mesh_sha256") != sha256_of(mesh_dir / VOLUME_FILE):
        raise InputError("these results were not solved on the mesh of --mesh-dir (their volume-mesh SHA-256 "
                         "differs): give the base solve of that mesh", summary_path)
    inputs = _dict(summary.get("inputs"))
    inflow = (inputs.get("inflow") or {}).get("flow_rate_mL_min")
    mu = inputs.get("viscosity_Pa_s")
    if not isinstance(mu, (int, float)) or not isinstance(inflow, (int, float)) or inflow <= 0:
        raise InputError("the summary gives no viscosity or no inflow in mL/min (a solve with --inlet-velocity has "
                         "no flow rate to repeat)", summary_path)
    params = _dict(_dict(report.get("provenance")).get("parameters"))
    outlets, inlets = _landmarks(report, report_path)
    values = {k: float(v) for k in QUANTITIES if (v := sw.summary_value(summary, k)) is not None}
    mesh_time = sum(float(v) for v in (report.get("timing_s") or {}).values() if isinstance(v, (int, float)))
    solve_time = sw.summary_value(summary, "wall_time_s")
    faces = read_json(mesh_dir / "faces.json", "faces.json") if (mesh_dir / "faces.json").is_file() else {}
    caps = {f["name"]: (np.asarray(f["centroid"], dtype=float), float(f.get("radius_mm") or 0.0))
            for f in _dict(faces).get("faces", []) if isinstance(f, dict) and f.get("role") in ("inlet", "outlet")
            and isinstance(f.get("centroid"), list)}
    return BaseCase(outlets, inlets, bool(params.get("single_inlet", False)),
                    float(params.get("extension_radii") or 0.0), float(params.get("clip_radii") or 1.0),
                    float(params.get("stop_energy") or 10.0), int(params.get("seed") or 0),
                    params.get("edge_mm"), float(mu), float(inputs.get("density_kg_m3") or 1050.0), float(inflow),
                    str(summary.get("model", "stokes")), values,
                    mesh_time + solve_time if mesh_time and solve_time is not None else None, caps)


def _dict(value: Any) -> dict[str, Any]:
    return value if isinstance(value, dict) else {}
