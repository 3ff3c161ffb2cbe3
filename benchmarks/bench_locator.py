"""Where do the kidney locators put the crop? The hand rules against the learned locator, with and
without the patient's side, on the same images, scored against the scenes' true labels.

    # images drawn from scenes as the locator's validation draws them (a split that chooses checkpoints)
    .venv/bin/python benchmarks/bench_locator.py --scenes data/synth_train --split val \
        --locator-weights runs/locator/best.pt [--draws 2] [--max-scenes 32] [--out /tmp/bench_locator]
    # a fixed image cohort written from scenes (e.g. the frozen stress cohort; for a release only)
    .venv/bin/python benchmarks/bench_locator.py --cohort data/stress/images --locator-weights W
    # a `kidmesh phantom` cohort (kidney-sized fields of view, no scene labels)
    .venv/bin/python benchmarks/bench_locator.py --phantom data/phantom_cohort_1mm --split val --locator-weights W

Each image gets four locations: rules, rules with the side, learned, learned with the side (the
side is the scene's target side, as a user's patients sheet would give it). A location is
"target" when the chosen centre lies in the target kidney (its parenchyma, sinus or system),
"other kidney" in the contralateral one, "outside" elsewhere, "failed" when the locator found
nothing (on that side). A phantom cohort has no kidney labels: there "target" means within
ON_SYSTEM_MM of the true collecting system (its mask), and the side is that of the phantom's
kidney (its params.json). Scenes-mode images are those of `kidmesh.train_locator.validate_locator`
(the same seeds, labels at 2 mm). Intervals: 2000 bootstrap resamples of the patients. Writes
cases.csv and summary.md under --out and prints the summary.
"""
from __future__ import annotations

import argparse
import csv
import json
import platform
import time
from pathlib import Path

import numpy as np
from scipy import ndimage

from foundation.errors import KidMeshError
from kidmesh.cohort_statistics import patient_bootstrap_interval
from kidmesh.locator_choice import LocatorChoice
from kidmesh.synth.appearance import acquire, draw_appearance
from kidmesh.synth.labels import KIDNEY, KIDNEY_CONTRALATERAL
from kidmesh.synth.scene import read_scene
from kidmesh.synth.training_data import scene_rows
from kidmesh.train_locator import coarse_appearance, load_scenes
from kidmesh.volume_io import read_volume

OUTCOMES = ("target", "other kidney", "outside", "failed")
ON_SYSTEM_MM = 10.0


def outcome(centre: np.ndarray, labels: np.ndarray, affine: np.ndarray) -> str:
    """Which structure of the label volume (world RAS affine) holds the world point `centre`."""
    ijk = np.rint(np.linalg.solve(affine, np.r_[centre, 1.0])[:3]).astype(int)
    if np.any(ijk < 0) or np.any(ijk >= labels.shape):
        return "outside"
    value = int(labels[tuple(ijk)])
    return "target" if value in KIDNEY else "other kidney" if value in KIDNEY_CONTRALATERAL else "outside"


def locate_all(volume, weights: Path, side: str) -> dict[str, tuple[np.ndarray | None, float]]:
    """{method: (centre or None, seconds)} for the four locations of one image."""
    out = {}
    for method in ("rules", "learned"):
        for with_side in (False, True):
            name = method + (" + side" if with_side else "")
            choice = LocatorChoice(method, weights if method == "learned" else None, side if with_side else None)
            t0 = time.perf_counter()
            try:
                centre = np.asarray(choice.locate(volume).center_mm, dtype=np.float64)
            except KidMeshError:
                centre = None
            out[name] = (centre, time.perf_counter() - t0)
    return out


def score(records: list[dict], patient: str, stage: str, draw: int, located, labels, affine, system_centre):
    for name, (centre, seconds) in located.items():
        kind = "failed" if centre is None else outcome(centre, labels, affine)
        distance = 150.0 if centre is None else float(np.linalg.norm(centre - system_centre))
        records.append({"patient": patient, "stage": stage, "draw": draw, "method": name, "outcome": kind,
                        "distance_mm": round(distance, 2), "seconds": round(seconds, 3)})
        print(f"{patient} {stage} {draw} {name}: {kind}, {distance:.0f} mm", flush=True)


def from_scenes(args) -> list[dict]:
    records: list[dict] = []
    scenes = load_scenes(args.scenes, (args.split,), args.cache, log=print)
    sides = {f"{r['patient']}_{r['stage']}": json.loads((args.scenes / r["folder"] / "params.json").read_text())
             ["target"]["side"] for r in scene_rows(args.scenes) if r["split"] == args.split}
    for k, scene in enumerate(scenes[: args.max_scenes]):
        patient, stage = scene.key.rsplit("_", 1)
        for draw in range(args.draws):
            rng = np.random.default_rng([args.seed, 9973, k, draw])     # validate_locator's images
            volume = acquire(scene.labels, scene.urine_fraction, scene.affine,
                             coarse_appearance(draw_appearance(rng)), rng)
            located = locate_all(volume, args.locator_weights, sides[scene.key])
            score(records, patient, stage, draw, located, scene.labels, scene.affine, scene.system_centre_mm)
    return records


def from_cohort(args) -> list[dict]:
    records: list[dict] = []
    with (args.cohort / "patients.tsv").open() as fh:
        rows = list(csv.DictReader(fh, delimiter="\t"))
    for row in rows[: 2 * args.max_scenes]:
        folder = (args.cohort / row["image"]).parent
        params = json.loads((folder / "params.json").read_text())
        scene = read_scene(Path(params["scenes"]) / row["patient"] / row["stage"])
        located = locate_all(read_volume(args.cohort / row["image"]), args.locator_weights,
                             params["scene"]["target"]["side"])
        score(records, row["patient"], row["stage"], 0, located, scene.labels, scene.affine, scene.system_centre_mm)
    return records


def from_phantom(args) -> list[dict]:
    records: list[dict] = []
    with (args.phantom / "patients.tsv").open() as fh:
        rows = [r for r in csv.DictReader(fh, delimiter="\t") if r["split"] == args.split]
    for row in rows[: 2 * args.max_scenes]:
        mask = read_volume(args.phantom / row["mask"])
        system = mask.data > 0.5
        # distance (mm, isotropic voxels) of every voxel to the system: "target" within ON_SYSTEM_MM
        distance = ndimage.distance_transform_edt(~system) * float(mask.spacing_mm.min())
        near = (distance <= ON_SYSTEM_MM).astype(np.uint8)
        centre = mask.index_to_world(np.argwhere(system).mean(axis=0)[None])[0]
        side = json.loads((args.phantom / row["image"]).with_name("params.json").read_text())["side"]
        located = locate_all(read_volume(args.phantom / row["image"]), args.locator_weights, side)
        labels = np.where(near > 0, KIDNEY[0], 0).astype(np.uint8)
        score(records, row["patient"], row["stage"], 0, located, labels, mask.affine, centre)
    return records


def summary(records: list[dict]) -> str:
    lines = ["| locator | in the target kidney [95 % CI] | other kidney | outside | failed | distance to the system "
             "median mm | seconds median |", "|---|---|---|---|---|---|---|"]
    for method in dict.fromkeys(r["method"] for r in records):
        rows = [r for r in records if r["method"] == method]
        hit: dict[str, list[float]] = {}
        for r in rows:
            hit.setdefault(r["patient"], []).append(float(r["outcome"] == "target"))
        lo, hi = patient_bootstrap_interval(hit, np.mean)
        counts = {k: sum(r["outcome"] == k for r in rows) for k in OUTCOMES}
        lines.append(f"| {method} | {counts['target'] / len(rows):.3f} [{lo:.3f}, {hi:.3f}] | {counts['other kidney']} "
                     f"| {counts['outside']} | {counts['failed']} | {np.median([r['distance_mm'] for r in rows]):.1f} | "
                     f"{np.median([r['seconds'] for r in rows]):.2f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    source = ap.add_mutually_exclusive_group(required=True)
    source.add_argument("--scenes", type=Path, help="a `kidmesh synth` folder: images drawn from its scenes")
    source.add_argument("--cohort", type=Path, help="an image cohort written from scenes (patients.tsv, params.json)")
    source.add_argument("--phantom", type=Path, help="a `kidmesh phantom` cohort (patients.tsv with masks)")
    ap.add_argument("--split", default="val", help="with --scenes or --phantom: the split (default val)")
    ap.add_argument("--draws", type=int, default=2, help="with --scenes: images per scene (default 2)")
    ap.add_argument("--max-scenes", type=int, default=32)
    ap.add_argument("--seed", type=int, default=0, help="with --scenes: the locator training's seed (default 0)")
    ap.add_argument("--cache", type=Path, default=Path("/tmp/bench_locator_cache"), help="2 mm label cache")
    ap.add_argument("--locator-weights", type=Path, required=True)
    ap.add_argument("--out", type=Path, default=Path("/tmp/bench_locator"))
    args = ap.parse_args(argv)
    records = from_scenes(args) if args.scenes else from_cohort(args) if args.cohort else from_phantom(args)
    args.out.mkdir(parents=True, exist_ok=True)
    with open(args.out / "cases.csv", "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(records[0]))
        writer.writeheader()
        writer.writerows(records)
    source = (f"scenes {args.scenes} split {args.split}" if args.scenes else f"cohort {args.cohort}" if args.cohort
              else f"phantom cohort {args.phantom} split {args.split}")
    text = (f"{source}, {len(records) // 4} images, learned locator {args.locator_weights}; {platform.node()} "
            f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}\n\n" + summary(records))
    (args.out / "summary.md").write_text(text + "\n", encoding="utf-8")
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
