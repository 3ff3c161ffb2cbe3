"""fTetWild's own input simplification on against off, on the same surfaces, through the whole
of `kidmesh mesh` (`cfd.volume_mesh.mesh_from_surface`; the constant
`cfd.volume_mesh.TETWILD_SIMPLIFY` switched per run). Per (surface, setting): pass or the
failure, fTetWild's seconds, tetrahedra, the smallest dihedral angle, the largest cap-area and
the volume error. The summary gives the per-surface time ratio (off / on) with its median.
Both settings of one surface run back to back, so that the VM's load hits both alike. A
surface may carry its outlet landmark (world mm) as `PATH@X,Y,Z`, as `kidmesh mesh --outlet`.

    .venv/bin/python benchmarks/bench_tetwild_simplify.py --edge-mm 0.6 --threads 1 --out rows.jsonl -- S1.vtp@X,Y,Z S2.vtp ...
    .venv/bin/python benchmarks/bench_tetwild_simplify.py --table rows.jsonl [more.jsonl ...]
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import cfd.volume_mesh as vm  # noqa: E402
from cfd.surface import read_surface  # noqa: E402
from foundation.errors import KidMeshError  # noqa: E402


def mesh_row(spec: str, edge_mm: float, threads: int, simplify: bool) -> dict:
    """One run of the meshing pipeline on `spec` (PATH or PATH@X,Y,Z with the outlet landmark)
    with fTetWild's simplification on or off."""
    vm.TETWILD_SIMPLIFY = simplify
    path, _, outlet = spec.partition("@")
    outlets = [np.array([float(x) for x in outlet.split(",")])] if outlet else []
    v, f = read_surface(path)
    row = {"surface": Path(path).name, "edge_mm": edge_mm, "simplify": simplify}
    options = vm.PipelineOptions(outlets=outlets, edge_mm=edge_mm, mesh=vm.MeshOptions(num_threads=threads))
    try:
        result, _ = vm.mesh_from_surface(v, f, options)
    except KidMeshError as err:
        return {**row, "passed": False, "failure": str(err)[:300]}
    report = result.report
    caps = report["checks"]["caps"]
    return {**row, "passed": True, "tetwild_s": report["tetrahedralization"]["tetwild_seconds"],
            "tetrahedra": report["counts"]["tetrahedra"],
            "min_dihedral_deg": round(report["quality"]["dihedral_deg"]["min"], 2),
            "max_cap_area_error": max(abs(c["relative_error"]) for c in caps.values()),
            "volume_error": report["checks"]["volume_relative_error"]}


def summary(rows: list[dict]) -> dict:
    """Time ratio off / on per surface meshed both ways, and the pass counts."""
    by = {}
    for r in rows:
        by.setdefault(r["surface"], {})[r["simplify"]] = r
    ratios = [pair[False]["tetwild_s"] / pair[True]["tetwild_s"] for pair in by.values()
              if len(pair) == 2 and pair[False]["passed"] and pair[True]["passed"]]
    return {"surfaces": len(by), "passed_on": sum(p.get(True, {}).get("passed", False) for p in by.values()),
            "passed_off": sum(p.get(False, {}).get("passed", False) for p in by.values()),
            "time_ratio_off_over_on": [round(x, 3) for x in ratios],
            "median_ratio": round(statistics.median(ratios), 3) if ratios else None}


def markdown(rows: list[dict]) -> str:
    """A table of the surfaces meshed both ways (on / off per column), then the summary."""
    by = {}
    for r in rows:
        by.setdefault(r["surface"], {})[r["simplify"]] = r
    lines = ["| surface | fTetWild s on / off | off / on | tetrahedra on / off | min dihedral deg on / off "
             "| largest cap-area error % on / off |", "|---|---|---|---|---|---|"]
    for name, pair in by.items():
        on, off = pair.get(True), pair.get(False)
        if not (on and off and on["passed"] and off["passed"]):
            why = next((r["failure"][:80] for r in (on, off) if r and not r["passed"]), "one setting missing")
            lines.append(f"| {name} | not meshed: {why} | | | | |")
            continue
        lines.append(f"| {name} | {on['tetwild_s']:.1f} / {off['tetwild_s']:.1f} | "
                     f"{off['tetwild_s'] / on['tetwild_s']:.2f} | {on['tetrahedra']} / {off['tetrahedra']} | "
                     f"{on['min_dihedral_deg']:.2f} / {off['min_dihedral_deg']:.2f} | "
                     f"{100 * on['max_cap_area_error']:.2f} / {100 * off['max_cap_area_error']:.2f} |")
    return "\n".join(lines) + "\n\n" + json.dumps(summary(rows)) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--edge-mm", type=float, default=0.6)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", type=Path, help="JSON lines, appended per run")
    ap.add_argument("--table", type=Path, nargs="+", metavar="ROWS",
                    help="print the markdown table of earlier runs' JSON lines instead of meshing")
    ap.add_argument("surfaces", nargs="*")
    args = ap.parse_args()
    if args.table:
        rows = [json.loads(line) for path in args.table for line in path.read_text().splitlines() if line]
        print(markdown(rows), end="")
        return 0
    if args.out is None or not args.surfaces:
        ap.error("--out and at least one surface are needed (or --table ROWS ...)")
    rows = []
    for path in args.surfaces:
        for simplify in (True, False):
            row = mesh_row(path, args.edge_mm, args.threads, simplify)
            rows.append(row)
            print(json.dumps(row), flush=True)
            with args.out.open("a", encoding="utf-8") as handle:
                handle.write(json.dumps(row) + "\n")
    print(json.dumps(summary(rows)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
