"""Score the network and the classical method on a cohort: with the automatic locator and with the
true centres, medians and means with patient-bootstrap 95 % intervals.

    .venv/bin/python benchmarks/bench_stress.py --cohort data/stress_images [--split test] \
        [--weights kidmesh/assets/kidmesh_cpu64.pt] [--out /tmp/bench_stress] [--samples 20000] \
        [--locator rules|learned [--locator-weights W]]

For every row of the split (both stages of each patient) it runs
  * kidmesh, located:   `reconstruct_kidmesh(image)` (the automatic locator, `--locator`, chooses
                        the crop; both methods use the same one);
  * kidmesh, centred:   the same with `center_mm` at the true system's centre (its surface's
                        bounding-box centre), so that localisation and reconstruction are told apart;
  * classical, located / centred: `classical_reconstruct_with_info` likewise;
and scores each surface against `surface_true.vtp` and `mask.nii.gz` (`kidmesh.metrics.surface_report`:
Dice on the mask's grid, ASSD / HD95 between the surfaces), with its checks (closed, genus 0, free
of self-intersections). A failed reconstruction counts as Dice 0 and ASSD 50 mm (so that a
method cannot look better by failing). Intervals: 2000 bootstrap resamples of the patients (a
patient's stages stay together). Writes cases.csv and summary.md under --out and prints the summary.
"""
from __future__ import annotations

import argparse
import csv
import platform
import time
from pathlib import Path

import numpy as np

from foundation.errors import KidMeshError
from kidmesh import metrics
from kidmesh.classical import classical_reconstruct_with_info
from kidmesh.cohort_statistics import patient_bootstrap_interval as bootstrap
from kidmesh.infer import reconstruct_kidmesh
from kidmesh.locator_choice import LOCATORS, LocatorChoice
from kidmesh.surface_io import read_surface
from kidmesh.volume_io import read_mask, read_volume

FAILED = {"dice": 0.0, "assd_mesh": 50.0, "hd95_mesh": 50.0}
METHODS = ("kidmesh located", "kidmesh centred", "classical located", "classical centred")


def _rows(cohort: Path, split: str) -> list[dict[str, str]]:
    with (cohort / "patients.tsv").open() as fh:
        return [r for r in csv.DictReader(fh, delimiter="\t") if r.get("split", split) == split]


def _reconstruct(method: str, volume, centre, weights, locator: LocatorChoice):
    if method.startswith("kidmesh"):
        v, f, info = reconstruct_kidmesh(volume, weights, "cpu", centre, log=lambda m: None, locator=locator)
    else:
        v, f, info = classical_reconstruct_with_info(volume, 1.0, 128, centre, locator=locator)
    return v, f, info


def score_case(cohort: Path, row: dict[str, str], weights, n_samples: int,
               locator: LocatorChoice = LocatorChoice()) -> list[dict]:
    volume = read_volume(cohort / row["image"])
    truth = read_surface(cohort / row["surface_true"])
    mask = read_mask(cohort / row["mask"], like=None)
    centre = 0.5 * (truth.vertices.min(axis=0) + truth.vertices.max(axis=0))
    out = []
    for method in METHODS:
        t0 = time.perf_counter()
        record = {"patient": row["patient"], "stage": row["stage"], "method": method}
        try:
            v, f, info = _reconstruct(method, volume, centre if method.endswith("centred") else None, weights, locator)
            rep = metrics.surface_report((v, f), (truth.vertices, truth.faces), mask.data, mask.affine,
                                         n_samples=n_samples)
            check = rep["validity"]
            record.update({k: (FAILED[k] if rep[k] is None else rep[k]) for k in ("dice", "assd_mesh", "hd95_mesh")})
            record.update({"closed": check["watertight"], "genus0": check["genus"] == 0,
                           "self_intersections": check["n_self_intersecting_pairs"], "failed": ""})
        except KidMeshError as err:
            record.update({**FAILED, "closed": False, "genus0": False, "self_intersections": -1,
                           "failed": str(err).splitlines()[0][:160]})
        record["seconds"] = round(time.perf_counter() - t0, 2)
        out.append(record)
        print(f"{row['patient']} {row['stage']} {method}: Dice {record['dice']:.3f}, ASSD {record['assd_mesh']:.2f} mm"
              + (f" ({record['failed']})" if record["failed"] else ""), flush=True)
    return out


def summary(cases: list[dict]) -> str:
    lines = ["| method | Dice median [95 % CI] | Dice mean [95 % CI] | volumes < 0.5 | ASSD mean mm [95 % CI] | "
             "HD95 median mm | closed, genus 0, no self-intersection | failed |",
             "|---|---|---|---|---|---|---|---|"]
    for method in METHODS:
        rows = [c for c in cases if c["method"] == method]
        if not rows:
            continue
        by_patient: dict[str, dict[str, list[float]]] = {}
        for r in rows:
            for key in ("dice", "assd_mesh"):
                by_patient.setdefault(key, {}).setdefault(r["patient"], []).append(float(r[key]))
        dice = np.array([float(r["dice"]) for r in rows])
        assd = np.array([float(r["assd_mesh"]) for r in rows])
        med = bootstrap(by_patient["dice"], np.median)
        mean = bootstrap(by_patient["dice"], np.mean)
        assd_ci = bootstrap(by_patient["assd_mesh"], np.mean)
        good = sum(bool(r["closed"]) and bool(r["genus0"]) and int(r["self_intersections"]) == 0 for r in rows)
        lines.append(f"| {method} | {np.median(dice):.3f} [{med[0]:.3f}, {med[1]:.3f}] | {dice.mean():.3f} "
                     f"[{mean[0]:.3f}, {mean[1]:.3f}] | {int((dice < 0.5).sum())}/{len(rows)} | {assd.mean():.2f} "
                     f"[{assd_ci[0]:.2f}, {assd_ci[1]:.2f}] | {np.median([float(r['hd95_mesh']) for r in rows]):.2f} | "
                     f"{good}/{len(rows)} | {sum(bool(r['failed']) for r in rows)} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cohort", type=Path, required=True)
    ap.add_argument("--split", default="test")
    ap.add_argument("--weights", type=Path, default=None, help="network weights (default: the shipped ones)")
    ap.add_argument("--samples", type=int, default=20000)
    ap.add_argument("--out", type=Path, default=Path("/tmp/bench_stress"))
    ap.add_argument("--locator", choices=LOCATORS, default="rules", help="the locator of the 'located' rows")
    ap.add_argument("--locator-weights", type=Path, default=None, help="with --locator learned: its weights")
    args = ap.parse_args(argv)
    locator = LocatorChoice(args.locator, args.locator_weights)
    cases = []
    for row in _rows(args.cohort, args.split):
        cases += score_case(args.cohort, row, args.weights, args.samples, locator)
    args.out.mkdir(parents=True, exist_ok=True)
    with open(args.out / "cases.csv", "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(cases[0]))
        writer.writeheader()
        writer.writerows(cases)
    text = (f"cohort {args.cohort} split {args.split}, {len(cases) // len(METHODS)} volumes, locator "
            f"{args.locator}{'' if args.locator_weights is None else ' ' + str(args.locator_weights)}; "
            f"{platform.node()} {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}\n\n" + summary(cases))
    (args.out / "summary.md").write_text(text + "\n", encoding="utf-8")
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
