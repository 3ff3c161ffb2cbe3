"""End cuts and caps on phantom surfaces: what each cut takes, and whether meshing fails for a
cap-size reason (issue 20).

For every surface: the centerline, the anatomy rule's boundaries, the cuts and caps
(`cfd.capping.clip_and_cap`: removed volume per cut as a fraction of the closed volume, the
cap normal's angle to the tube axis below it, rim planarity), then, per --edge-mm, the whole of
`kidmesh mesh` (`cfd.volume_mesh.mesh_from_surface`): pass, or the failure and whether it is a
cap-size one (a cap's area check). One JSON line per (surface, edge) on stdout and in --out.

    .venv/bin/python benchmarks/bench_caps.py --out caps.jsonl --edge-mm 1.0 0.6 -- S1.vtp S2.vtp ...
    .venv/bin/python benchmarks/bench_caps.py --cuts-only -- S1.vtp ...
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from cfd.capping import clip_and_cap
from cfd.end_detection import assign_boundaries, extract_centerline
from cfd.surface import read_surface
from cfd.volume_mesh import MeshOptions, PipelineOptions, mesh_from_surface
from foundation.geometry import signed_volume
from timing import cpu_seconds


def cut_row(path: str) -> dict:
    v, f = read_surface(path)
    cl = extract_centerline(v, f)
    capped, cuts = clip_and_cap(v, f, assign_boundaries(cl), 1.0, 0.0, cl.pelvis_centre, cl.pelvis_radius_mm)
    angles = [c.get("axis_angle_deg") for c in cuts]
    return {"caps": len(capped.caps), "closed_mm3": signed_volume(v, f),
            "cut_fraction": float(sum(c["removed_volume_mm3"] for c in cuts) / signed_volume(v, f)),
            "cut_fractions": [round(c["removed_volume_fraction"], 5) for c in cuts],
            "axis_angle_deg": [None if a is None else round(a, 2) for a in angles],
            "max_rim_off_plane_mm": max(c.planarity_mm for c in capped.caps),
            "min_cap_radius_mm": min(c.radius_mm for c in capped.caps)}


def mesh_row(path: str, edge: float) -> dict:
    v, f = read_surface(path)
    t0, c0 = time.perf_counter(), cpu_seconds()
    try:
        result, capped = mesh_from_surface(v, f, PipelineOptions(edge_mm=edge, mesh=MeshOptions()), source=path)
    except Exception as err:  # noqa: BLE001 - the table records every outcome
        text = str(err)
        return {"ok": False, "cap_size_failure": " area " in text and "cap " in text, "error": text[:400],
                "wall_s": round(time.perf_counter() - t0, 1), "cpu_s": round(cpu_seconds() - c0, 1)}
    caps = result.report["checks"]["caps"]
    return {"ok": True, "cap_size_failure": False, "caps": len(capped.caps),
            "min_cap_radius_mm": min(c.radius_mm for c in capped.caps),
            "max_cap_area_error": max(c["relative_error"] for c in caps.values()),
            "tetrahedra": result.report["counts"]["tetrahedra"],
            "failed_attempts": len(result.report["tetrahedralization"]["failed_attempts"]),
            "min_dihedral_deg": result.report["quality"]["dihedral_deg"]["min"],
            "repair": result.report["tetrahedralization"].get("repair"),
            "wall_s": round(time.perf_counter() - t0, 1), "cpu_s": round(cpu_seconds() - c0, 1)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("surfaces", nargs="+")
    parser.add_argument("--edge-mm", type=float, nargs="*", default=[1.0])
    parser.add_argument("--cuts-only", action="store_true")
    parser.add_argument("--out", type=Path)
    args = parser.parse_args()
    out = args.out.open("a") if args.out else None
    for edge in [None] if args.cuts_only else args.edge_mm:
        for path in args.surfaces:
            row = {"surface": path, "edge_mm": edge}
            try:
                row.update(cut_row(path) if edge is None else mesh_row(path, edge))
            except Exception as err:  # noqa: BLE001
                row.update(ok=False, error=str(err)[:400])
            line = json.dumps(row)
            print(line, flush=True)
            if out:
                out.write(line + "\n")
                out.flush()


if __name__ == "__main__":
    main()
