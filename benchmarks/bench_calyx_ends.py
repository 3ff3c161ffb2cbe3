"""Every calyx an inlet (issue 20): the mesher's automatic boundaries against the phantom's own
calyx tips, and against the major calyces of the HuBMAP female lumens.

For each exact surface of a cohort split (`surface_true.vtp`, with the phantom's record of every
minor calyx's tip in `params.json`) it runs what `kidmesh mesh` runs before fTetWild: the
centerline and its end candidates (`cfd.end_detection`), the anatomy rule's boundaries and the
cuts and caps (`cfd.capping.clip_and_cap`). A calyx is served when an inlet cap's centroid lies
within --within-mm of its tip; an extra inlet is one within that distance of no tip. Also per
surface: the outlet's distance to the ureter's end, the volume the cuts remove (fraction of the
closed volume) and the worst angle between a cap's normal and its tube's axis.

    .venv/bin/python benchmarks/bench_calyx_ends.py --cohort data/phantom_cohort_1mm --split test
    .venv/bin/python benchmarks/bench_calyx_ends.py --hubmap ../shared/data/hubmap-ccf

With --hubmap the left ureter model of the Visible Human Female is united into one closed lumen
(papillae left out, 50 mm of ureter kept, 0.4 mm voxels, closing 1.2 mm: as the tests build it);
the outlet is
given as a landmark at the lumen's ureter end (`ureter_end`: the superior calyx chain is as long as
that stretch of ureter, so the automatic rule refuses it as ambiguous), and a major calyx is served when an inlet
cap lies within --within-mm of any of its minor calyces' model vertices.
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
from cfd.surface import read_surface  # noqa: E402
from foundation.geometry import signed_volume  # noqa: E402
from kidmesh.cohort_statistics import patient_bootstrap_interval  # noqa: E402


def boundaries(v: np.ndarray, f: np.ndarray, outlets: list[np.ndarray] | None = None) -> dict:
    """Automatic boundaries, cuts and caps of a closed surface (mm): the caps' centroids by role."""
    cl = extract_centerline(v, f)
    specs = assign_boundaries(cl, outlets=outlets)
    capped, cuts = clip_and_cap(v, f, specs, 1.0, 0.0, cl.pelvis_centre, cl.pelvis_radius_mm)
    closed = float(signed_volume(v, f))
    angles = [c["axis_angle_deg"] for c in cuts if c.get("axis_angle_deg") is not None]
    return {"inlets": [c.centroid for c in capped.caps if c.role == "inlet"],
            "outlets": [c.centroid for c in capped.caps if c.role == "outlet"],
            "n_candidates": len(cl.ends), "n_tube_ends": len(cl.tube_ends),
            "cut_fraction": float(sum(c["removed_volume_mm3"] for c in cuts) / closed),
            "max_axis_angle_deg": max(angles) if angles else None,
            "caps_over_10_deg": int(sum(a > 10.0 for a in angles)),
            "spacing_mm": round(cl.spacing_mm, 4), "first_spacing_mm": cl.diagnostics.get("first_spacing_mm")}


def served(inlets: list[np.ndarray], targets: list[np.ndarray], within: float) -> tuple[int, int]:
    """(targets with an inlet within `within` mm, inlets within `within` mm of no target); each
    target is a point (3,) or a point set (k, 3)."""
    def dist(p, t):
        return float(np.min(np.linalg.norm(np.atleast_2d(t) - p, axis=1)))
    hit = sum(any(dist(p, t) <= within for p in inlets) for t in targets)
    extra = sum(all(dist(p, t) > within for t in targets) for p in inlets)
    return hit, extra


def phantom_rows(cohort: Path, split: str, within: float) -> list[dict]:
    with (cohort / "patients.tsv").open() as fh:
        sheet = [r for r in csv.DictReader(fh, delimiter="\t") if r.get("split", split) == split]
    rows = []
    for r in sheet:
        surface = cohort / r["surface_true"]
        params = json.loads((surface.parent / "params.json").read_text())
        # a phantom cohort records its calyces at the top level, a scene cohort's images under
        # scene.target (scenes made before 2026-12-18 evening record none: counts and cuts only)
        calyces = params.get("calyces", params.get("scene", {}).get("target", {}).get("calyces"))
        tips = None if calyces is None else [np.array(c["tip_world_mm"]) for c in calyces]
        row = {"case": f"{r['patient']} {r['stage']}", "calyces": None if tips is None else len(tips)}
        t0 = time.perf_counter()
        try:
            b = boundaries(*read_surface(surface))
        except Exception as err:  # noqa: BLE001 - the table records every outcome
            row.update(ok=False, error=str(err)[:300])
        else:
            hit, extra = served(b["inlets"], tips, within) if tips is not None else (None, None)
            outlet_off = (float(np.linalg.norm(b["outlets"][0] - np.array(params["ureter_end_world_mm"])))
                          if "ureter_end_world_mm" in params else None)
            row.update(ok=True, inlets=len(b["inlets"]), served=hit, extra=extra,
                       outlet_off_mm=None if outlet_off is None else round(outlet_off, 2),
                       cut_fraction=round(b["cut_fraction"], 5),
                       max_axis_angle_deg=b["max_axis_angle_deg"], caps_over_10_deg=b["caps_over_10_deg"],
                       n_candidates=b["n_candidates"], n_tube_ends=b["n_tube_ends"],
                       spacing_mm=b["spacing_mm"], first_spacing_mm=b["first_spacing_mm"])
        row["wall_s"] = round(time.perf_counter() - t0, 1)
        print(json.dumps(row), flush=True)
        rows.append(row)
    return rows


def ureter_end(v: np.ndarray, pieces: dict[str, tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """(3,) mm: the lumen vertex on the ureter model (within 1.5 mm of its vertices) farthest
    from the renal pelvis model's centroid: where the lumen's ureter ends (the thin ureter
    leaves the largest component of the voxel union a few cm below the pelvis)."""
    from scipy.spatial import cKDTree

    ureter = next(p[0] for n, p in pieces.items() if n.endswith("ureter"))
    pelvis = next(p[0] for n, p in pieces.items() if "pelvis" in n).mean(axis=0)
    near, _ = cKDTree(ureter).query(v, distance_upper_bound=1.5)
    on = v[np.isfinite(near)]
    return on[np.argmax(np.linalg.norm(on - pelvis, axis=1))]


def hubmap_rows(folder: Path, within: float) -> list[dict]:
    import trimesh

    from cfd.lumen import lumen_from_meshes

    rows = []
    # the right model's pieces leave gaps that a 1.2 mm closing does not bridge (the union's
    # largest part is one 0.2 mL calyx); a 2.0 mm closing gives a 1.4 mL blob without the
    # superior calyces or the ureter below the pelvis: no lumen to score
    for side, closing in (("L", 1.2),):
        scene = trimesh.load(folder / f"VH_F_Ureter_{side}.glb")
        pieces = {n: (np.asarray(g.vertices) * 1000.0, np.asarray(g.faces))  # m -> mm
                  for n, g in scene.geometry.items() if "papilla" not in n}
        allpts = np.vstack([p[0] for p in pieces.values()])
        pelvis_low = min(p[0][:, 1].min() for n, p in pieces.items() if "pelvis" in n)
        crop_min = np.array([allpts[:, 0].min() - 5, pelvis_low - 50.0, allpts[:, 2].min() - 5])
        v, f = lumen_from_meshes(list(pieces.values()), spacing_mm=0.4, closing_mm=closing, crop_min=crop_min)
        majors = {n: p[0] for n, p in pieces.items() if "major_calyx" in n}
        minors = {n: p[0] for n, p in pieces.items() if "minor_calyx" in n}
        # each minor calyx drains into the major calyx whose model is nearest
        groups: dict[str, list[np.ndarray]] = {m: [] for m in majors}
        for pts in minors.values():
            near = min(majors, key=lambda m: np.min(np.linalg.norm(majors[m][::7, None] - pts[None, ::7], axis=2)))
            groups[near].append(pts)
        targets = [np.vstack(g) for g in groups.values() if g]
        row = {"case": f"HuBMAP VH-F {side}", "major_calyces": len(targets), "minor_calyces": len(minors),
               "lumen_mL": round(float(signed_volume(v, f)) / 1000.0, 3)}
        t0 = time.perf_counter()
        try:
            b = boundaries(v, f, outlets=[ureter_end(v, pieces)])
        except Exception as err:  # noqa: BLE001
            row.update(ok=False, error=str(err)[:300])
        else:
            hit, extra = served(b["inlets"], targets, within)
            minor_hit, _ = served(b["inlets"], list(minors.values()), within)
            row.update(ok=True, inlets=len(b["inlets"]), major_served=hit, minor_served=minor_hit,
                       extra=extra, cut_fraction=round(b["cut_fraction"], 5),
                       max_axis_angle_deg=b["max_axis_angle_deg"])
        row["wall_s"] = round(time.perf_counter() - t0, 1)
        print(json.dumps(row), flush=True)
        rows.append(row)
    return rows


def summary(rows: list[dict]) -> str:
    lines = [f"{sum(bool(r.get('ok')) for r in rows)} of {len(rows)} surfaces cut and capped"]
    for r in rows:
        if "major_calyces" in r:
            lines.append(f"{r['case']}: " + (f"major calyces served {r['major_served']} of {r['major_calyces']}, "
                                            f"minor {r['minor_served']} of {r['minor_calyces']}, "
                                            f"{r['inlets']} inlets, {r['extra']} extra" if r.get("ok") else r["error"]))
    ok = [r for r in rows if r.get("ok") and "calyces" in r]
    if ok:
        lines.append(f"inlets per surface: median {np.median([r['inlets'] for r in ok]):g}, "
                     f"range {min(r['inlets'] for r in ok)}-{max(r['inlets'] for r in ok)}")
    known = [r for r in ok if r["calyces"] is not None]
    if known:
        calyces = sum(r["calyces"] for r in known)
        lines.append(f"calyces served {sum(r['served'] for r in known)} of {calyces}; "
                     f"surfaces with every calyx served {sum(r['served'] == r['calyces'] for r in known)} of "
                     f"{len(known)}; extra inlets {sum(r['extra'] for r in known)}")
    if ok:
        frac = np.array([r["cut_fraction"] for r in ok])
        by_patient: dict[str, list[float]] = {}
        for r in ok:
            by_patient.setdefault(r["case"].split()[0], []).append(r["cut_fraction"])
        low, high = patient_bootstrap_interval(by_patient, np.median)
        lines.append(f"volume removed by the cuts: median {100 * np.median(frac):.2f} % "
                     f"[{100 * low:.2f}, {100 * high:.2f}], max {100 * frac.max():.2f} %")
        lines.append(f"caps over 10 degrees from the axis: {sum(r['caps_over_10_deg'] for r in ok)} of "
                     f"{sum(r['inlets'] + 1 for r in ok)}")
        lines.append(f"centerline extracted again at a finer spacing: "
                     f"{sum(r.get('first_spacing_mm') is not None for r in ok)} of {len(ok)}")
    located = [r for r in ok if r["outlet_off_mm"] is not None]
    if located:
        lines.append(f"outlet within 5 mm of the ureter's end {sum(r['outlet_off_mm'] <= 5.0 for r in located)} "
                     f"of {len(located)}")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cohort", type=Path)
    parser.add_argument("--split", default="test")
    parser.add_argument("--hubmap", type=Path)
    parser.add_argument("--within-mm", type=float, default=5.0)
    parser.add_argument("--out", type=Path, help="write the rows as JSON lines")
    args = parser.parse_args()
    rows = []
    if args.cohort:
        rows += phantom_rows(args.cohort, args.split, args.within_mm)
    if args.hubmap:
        rows += hubmap_rows(args.hubmap, args.within_mm)
    if args.out:
        args.out.write_text("".join(json.dumps(r) + "\n" for r in rows))
    print(summary(rows))


if __name__ == "__main__":
    main()
