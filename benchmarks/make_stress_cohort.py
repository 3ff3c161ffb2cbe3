"""Make the frozen stress cohort (issue 17): images from generator settings training never draws.

    .venv/bin/python benchmarks/make_stress_cohort.py --out data/stress [--patients 16] [--seed 20261218]

Scenes: `kidmesh synth --settings stress` (the HuBMAP layouts of real collecting systems, held-out
bands of body size, system scale and fat, more cysts and bowel, a dilated other kidney; needs
../shared/data/hubmap-ccf). Images: `kidmesh.synth.appearance.STRESS_APPEARANCE` (held-out bands of
urine, tissue and fat intensity, pixel size, slice thickness, tilt, bias and SNR), one per scene,
in one of several axis codes each. Every patient is in the split "test". The cohort is defined by
this command and its seed: the same command makes the same files. Score it with
`benchmarks/bench_stress.py --cohort OUT/images` for a release only, never to choose between
candidates (choices are made on the validation split).
"""
from __future__ import annotations

import argparse
import csv
import shutil
from pathlib import Path

from kidmesh.synth.appearance import STRESS_APPEARANCE
from kidmesh.synth.image_cohort import write_image_cohort
from kidmesh.synth.scene import STRESS_SCENES, write_scenes


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--patients", type=int, default=16)
    ap.add_argument("--seed", type=int, default=20261218)
    args = ap.parse_args(argv)
    scenes = args.out / "scenes"
    if not (scenes / "scenes.tsv").is_file():
        write_scenes(scenes, args.patients, args.seed, STRESS_SCENES, spacing_mm=1.0,
                     progress=lambda pid: print(f"scene {pid}", flush=True))
    images = args.out / "images"
    shutil.rmtree(images, ignore_errors=True)
    # every patient of the stress cohort is test data: none is ever trained on or chosen by
    write_image_cohort(scenes, images, STRESS_APPEARANCE, args.seed, splits=("train", "val", "test"), split_as="test")
    with open(images / "patients.tsv", newline="") as fh:
        rows = list(csv.DictReader(fh, delimiter="\t"))
    print(f"stress cohort: {images}/patients.tsv ({len(rows)} images)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
