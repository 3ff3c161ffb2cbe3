"""TetGen (the `tetgen` package, the mesher SimVascular and VMTK use) as a peer of fTetWild on the
same validated, capped surfaces (issue 19). Per surface: the whole of `kidmesh mesh` with fTetWild
(`cfd.volume_mesh.mesh_from_surface`: fTetWild's seconds, tetrahedra, the smallest dihedral angle),
then TetGen on the capped surface that run made, with the same target edge (maximum volume of the
regular tetrahedron of that edge), radius-edge ratio 1.5 and a 10-degree dihedral target:
(a) the surface kept as it is (`nobisect`, TetGen's -Y: the boundary tags are the surface's own)
and (b) Steiner points allowed on it. Quality is `cfd.volume_mesh.mesh_quality` for both meshers;
the volume error is against the capped surface's volume. One JSON line per surface.

TetGen is AGPL-licensed; it is not a dependency of KidMesh. To run this benchmark:
    .venv/bin/pip install tetgen==0.8.4
    .venv/bin/python benchmarks/bench_tetgen_peer.py --edge-mm 0.6 --out rows.jsonl -- S1.vtp[@X,Y,Z] ...
(`@X,Y,Z`: the outlet landmark in world mm, as `kidmesh mesh --outlet`.)
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import cfd.volume_mesh as vm  # noqa: E402
from cfd.surface import read_surface  # noqa: E402
from foundation.errors import KidMeshError  # noqa: E402
from foundation.geometry import signed_volume, tet_signed_volumes  # noqa: E402


def tetgen_row(vertices: np.ndarray, faces: np.ndarray, edge_mm: float, keep_surface: bool) -> dict:
    """TetGen on a closed surface (mm): seconds, tetrahedra, quality, volume error; or its failure."""
    import tetgen
    t0 = time.perf_counter()
    try:
        nodes, elems, *_ = tetgen.TetGen(vertices, faces).tetrahedralize(
            plc=True, quality=True, minratio=1.5, mindihedral=10.0, maxvolume=edge_mm ** 3 / (6 * np.sqrt(2)),
            nobisect=keep_surface, steinerleft=-1, quiet=True)
    except RuntimeError as err:
        return {"passed": False, "failure": str(err)[:200], "seconds": round(time.perf_counter() - t0, 2)}
    seconds = time.perf_counter() - t0
    points, tets = np.asarray(nodes, np.float64), np.asarray(elems, np.int64)
    quality = vm.mesh_quality(points, tets)
    volume = float(np.abs(tet_signed_volumes(points, tets)).sum())
    return {"passed": True, "seconds": round(seconds, 2), "tetrahedra": int(len(tets)),
            "min_dihedral_deg": round(quality["dihedral_deg"]["min"], 2),
            "p01_dihedral_deg": round(quality["dihedral_deg"]["p01"], 2),
            "volume_error": abs(volume - signed_volume(vertices, faces)) / signed_volume(vertices, faces)}


def surface_row(spec: str, edge_mm: float, threads: int) -> dict:
    path, _, outlet = spec.partition("@")
    outlets = [np.array([float(x) for x in outlet.split(",")])] if outlet else []
    v, f = read_surface(path)
    row = {"surface": Path(path).name, "edge_mm": edge_mm}
    options = vm.PipelineOptions(outlets=outlets, edge_mm=edge_mm, mesh=vm.MeshOptions(num_threads=threads))
    try:
        result, capped = vm.mesh_from_surface(v, f, options)
    except KidMeshError as err:
        return {**row, "ftetwild": {"passed": False, "failure": str(err)[:200]}}
    report = result.report
    row["ftetwild"] = {"passed": True, "seconds": report["tetrahedralization"]["tetwild_seconds"],
                       "tetrahedra": report["counts"]["tetrahedra"],
                       "min_dihedral_deg": round(report["quality"]["dihedral_deg"]["min"], 2),
                       "p01_dihedral_deg": round(report["quality"]["dihedral_deg"]["p01"], 2),
                       "volume_error": report["checks"]["volume_relative_error"]}
    row["tetgen_surface_kept"] = tetgen_row(capped.vertices, capped.faces, edge_mm, True)
    row["tetgen_steiner"] = tetgen_row(capped.vertices, capped.faces, edge_mm, False)
    return row


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--edge-mm", type=float, default=0.6)
    ap.add_argument("--threads", type=int, default=1, help="fTetWild threads (TetGen has one)")
    ap.add_argument("--out", type=Path, required=True, help="JSON lines, appended per surface")
    ap.add_argument("surfaces", nargs="+")
    args = ap.parse_args()
    try:
        import tetgen  # noqa: F401
    except ImportError:
        print("bench_tetgen_peer: the tetgen package is not installed: .venv/bin/pip install tetgen==0.8.4",
              file=sys.stderr)
        return 2
    for spec in args.surfaces:
        row = surface_row(spec, args.edge_mm, args.threads)
        print(json.dumps(row), flush=True)
        with args.out.open("a", encoding="utf-8") as handle:
            handle.write(json.dumps(row) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
