"""The virtual post-operative surface's inlets against the pre-operative ones (issue 22): found on
their own, and taken from the pre-operative caps as `kidmesh mesh --landmarks-from` does.

    .venv/bin/python benchmarks/bench_virtual_inlets.py --cohort data/phantom_cohort_1mm --split test

For every `pre` row of the split: the exact surface's automatic boundaries, cuts and caps (what
`kidmesh mesh` runs before fTetWild), then `virtual_pyeloplasty` on it, and the virtual surface's
boundaries twice: automatic, and with the pre-operative cap centroids as outlet and inlet
landmarks. Per patient: the inlet counts, and the largest distance from a pre-operative inlet cap
to the nearest virtual one (mm). One JSON line per patient, then a summary.
"""
from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from cfd.capping import clip_and_cap  # noqa: E402
from cfd.end_detection import assign_boundaries, extract_centerline  # noqa: E402
from cfd.pyeloplasty.operation import virtual_pyeloplasty  # noqa: E402
from cfd.surface import read_surface  # noqa: E402


def caps(v: np.ndarray, f: np.ndarray, outlets=None, inlets=None) -> dict[str, list[np.ndarray]]:
    """Cap centroids (mm) by role after the automatic rule, or after snapping the landmarks."""
    cl = extract_centerline(v, f)
    capped, _ = clip_and_cap(v, f, assign_boundaries(cl, outlets=outlets, inlets=inlets), 1.0, 0.0,
                             cl.pelvis_centre, cl.pelvis_radius_mm)
    return {role: [c.centroid for c in capped.caps if c.role == role] for role in ("outlet", "inlet")}


def farthest(from_caps: list[np.ndarray], to_caps: list[np.ndarray]) -> float:
    return max(float(np.min(np.linalg.norm(np.array(to_caps) - p, axis=1))) for p in from_caps)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cohort", type=Path, required=True)
    parser.add_argument("--split", default="test")
    args = parser.parse_args()
    with (args.cohort / "patients.tsv").open() as fh:
        rows = [r for r in csv.DictReader(fh, delimiter="\t") if r.get("split", args.split) == args.split
                and r["stage"] == "pre"]
    out = []
    for r in rows:
        t0 = time.perf_counter()
        row = {"patient": r["patient"]}
        try:
            v, f = read_surface(args.cohort / r["surface_true"])
            pre = caps(v, f)
            vv, vf, _ = virtual_pyeloplasty(v, f)
            auto = caps(vv, vf)
            kept = caps(vv, vf, outlets=pre["outlet"], inlets=pre["inlet"])
        except Exception as err:  # noqa: BLE001 - the table records every outcome
            row.update(ok=False, error=str(err)[:300])
        else:
            row.update(ok=True, pre_inlets=len(pre["inlet"]), virtual_auto_inlets=len(auto["inlet"]),
                       virtual_landmarked_inlets=len(kept["inlet"]),
                       auto_farthest_mm=round(farthest(pre["inlet"], auto["inlet"]), 2),
                       landmarked_farthest_mm=round(farthest(pre["inlet"], kept["inlet"]), 2))
        row["wall_s"] = round(time.perf_counter() - t0, 1)
        print(json.dumps(row), flush=True)
        out.append(row)
    ok = [r for r in out if r.get("ok")]
    print(f"{len(ok)} of {len(out)} patients; same inlet count as pre: automatic "
          f"{sum(r['virtual_auto_inlets'] == r['pre_inlets'] for r in ok)}, landmarked "
          f"{sum(r['virtual_landmarked_inlets'] == r['pre_inlets'] for r in ok)}; farthest pre inlet from a "
          f"virtual one, median: automatic {np.median([r['auto_farthest_mm'] for r in ok]):.2f} mm, landmarked "
          f"{np.median([r['landmarked_farthest_mm'] for r in ok]):.2f} mm; worst: automatic "
          f"{max(r['auto_farthest_mm'] for r in ok):.2f}, landmarked {max(r['landmarked_farthest_mm'] for r in ok):.2f} mm")


if __name__ == "__main__":
    main()
