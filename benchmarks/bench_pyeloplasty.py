"""The virtual pyeloplasty on exact phantom surfaces: the UPJ finder against the phantom's own UPJ,
and the virtual post-operative surface's validity and volume.

    .venv/bin/python benchmarks/bench_pyeloplasty.py --cohort COHORT [--cohort COHORT2 ...] \
        [--split test] [--reduce-pelvis F] [--out DIR]

For every `pre` row of each COHORT/patients.tsv (a `kidmesh phantom` cohort) in the split, the
exact surface (`surface_true.vtp`) goes through `find_upj_narrowing` and `virtual_pyeloplasty`;
the finder's radius and centre are compared with params.json (`upj_diameter_mm` / 2,
`upj_center_world_mm`, `ureter_diameter_mm` / 2), and the virtual post is written to
DIR/<patient>_virtual_post.vtp with its record. The `post` rows (the phantom's own operated
geometry, UPJ wider than the ureter) are run through the finder too: each should be refused
with "no narrowing found". Prints a Markdown table.
"""
from __future__ import annotations

import argparse
import csv
import json
import time
from pathlib import Path

import numpy as np

from cfd.pyeloplasty.narrowing import find_upj_narrowing
from cfd.pyeloplasty.operation import virtual_pyeloplasty
from foundation.errors import KidMeshError
from foundation.surface_read import read_surface
from foundation.surface_write import write_surface


def _pre_row(case: Path, params: dict, out: Path, patient: str, fraction: float) -> str:
    v, f = read_surface(case / "surface_true.vtp")
    start = time.perf_counter()
    found = find_upj_narrowing(v, f)
    off = float(np.linalg.norm(found.centre_mm - np.asarray(params["upj_center_world_mm"])))
    new_v, new_f, record = virtual_pyeloplasty(v, f, reduce_pelvis=fraction)
    seconds = time.perf_counter() - start
    write_surface(out / f"{patient}_virtual_post.vtp", new_v, new_f)
    (out / f"{patient}_virtual_post.json").write_text(json.dumps(record, indent=1))
    checks = record["surface_checks"]
    return (f"| {patient} | {params['upj_diameter_mm'] / 2:.2f} | {found.radius_mm:.2f} | {off:.2f} | "
            f"{params['ureter_diameter_mm'] / 2:.2f} | {found.ureter_radius_mm:.2f} | {found.length_mm:.1f} | "
            f"{record['target_radius_mm']:.2f} | {record['narrowest_radius_after_mm']:.2f} | "
            f"{checks['simulation_ready']} (genus {checks['genus']}, {checks['n_self_intersecting_pairs']} "
            f"self-int.) | {record['volume_before_mL']:.3f} -> {record['volume_after_mL']:.3f} | "
            f"{record['voxel_mm']:.3f} | {seconds:.0f} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cohort", type=Path, action="append", required=True)
    ap.add_argument("--split", default="test")
    ap.add_argument("--reduce-pelvis", type=float, default=0.0)
    ap.add_argument("--out", type=Path, default=Path("/tmp/bench_pyeloplasty"))
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    pre, post = [], []
    for cohort in args.cohort:
        for r in csv.DictReader((cohort / "patients.tsv").open(), delimiter="\t"):
            if r.get("split") != args.split:
                continue
            case = cohort / r["patient"] / r["stage"]
            params = json.loads((case / "params.json").read_text())
            if r["stage"] == "pre":
                pre.append(_pre_row(case, params, args.out, r["patient"], args.reduce_pelvis))
            else:
                v, f = read_surface(case / "surface_true.vtp")
                try:
                    found = find_upj_narrowing(v, f)
                    post.append(f"| {r['patient']} post | found r {found.radius_mm:.2f} mm (not refused) |")
                except KidMeshError as err:
                    post.append(f"| {r['patient']} post | refused: {err.problem[:90]}... |")
    print("| patient | UPJ r true | found r | centre off (mm) | ureter r true | found | narrowed length (mm) "
          "| target r | narrowest r after | valid | volume (mL) | voxel (mm) | s |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    print("\n".join(pre))
    print("\n| phantom post-operative surface | finder |\n|---|---|")
    print("\n".join(post))


if __name__ == "__main__":
    main()
