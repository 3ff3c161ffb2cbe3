"""A cohort of MRU images drawn once from synthetic scenes: the frozen validation and stress sets.

    write_image_cohort(scenes_dir, out_dir, settings, seed)

Every scene of the chosen splits becomes one image, acquired over the whole scene (so that the
locator is tested too) with one appearance drawn from `settings`, seeded by (seed, row), and
written in one of `AXIS_CODES` (so the files come in many orientations). Beside it: the mask
(the exact surface rasterised at the image's voxel centres, on the image's grid), the exact
surface (`surface_true.vtp`, world mm) and `params.json` (the scene's and the appearance's
draws); `patients.tsv` lists them with their split, in the layout of `kidmesh phantom`, so the
benchmarks that score phantom cohorts score these too. Written into a temporary folder that is
renamed into place.
"""
from __future__ import annotations

import csv
import io
import json
from pathlib import Path
from typing import Callable

import numpy as np

from foundation.atomic import atomic_directory, write_text_atomic
from foundation.surface_write import write_surface
from kidmesh.metrics import rasterize
from kidmesh.synth.appearance import acquire, draw_appearance, write_acquisition
from kidmesh.synth.scene import read_scene
from kidmesh.synth.training_data import scene_rows
from kidmesh.volume_io import Volume, write_volume

AXIS_CODES = ("RAS", "LPS", "LAS", "PIL", "ASL", "RPI", "SLP", "IRA")
COLUMNS = ("patient", "stage", "image", "mask", "surface_true", "split")


def write_image_cohort(scenes_dir: str | Path, out_dir: str | Path, settings, seed: int,
                       splits: tuple[str, ...] = ("val", "test"), split_as: str | None = None,
                       log: Callable[[str], None] = print) -> Path:
    """Write the image cohort of the scenes of `splits` into `out_dir`; `split_as`: the split every
    row is listed under (default: its scene's)."""
    scenes_dir, out_dir = Path(scenes_dir), Path(out_dir)
    rows = [r for r in scene_rows(scenes_dir) if r["split"] in splits]
    with atomic_directory(out_dir) as tmp:
        table = []
        for k, row in enumerate(rows):
            scene = read_scene(scenes_dir / row["folder"])
            rng = np.random.default_rng([seed, 4253, k])
            appearance = draw_appearance(rng, settings)
            volume = acquire(scene.labels, scene.urine_fraction, scene.affine, appearance, rng)
            codes = AXIS_CODES[int(rng.integers(len(AXIS_CODES)))]
            folder = Path(row["patient"]) / row["stage"]
            (tmp / folder).mkdir(parents=True, exist_ok=True)
            write_acquisition(volume, tmp / folder / "image.nii.gz", codes)
            mask = rasterize(scene.system_vertices, scene.system_faces, volume.shape, volume.affine)
            write_volume(Volume(mask.astype(np.uint8), volume.affine), tmp / folder / "mask.nii.gz")
            write_surface(tmp / folder / "surface_true.vtp", scene.system_vertices, scene.system_faces)
            params = {"scene": scene.params, "appearance": appearance.to_json(), "axis_codes": codes,
                      "seed": seed, "scenes": str(scenes_dir), "urine_voxels": int(mask.sum())}
            write_text_atomic(tmp / folder / "params.json", json.dumps(params, indent=2, default=float))
            table.append({"patient": row["patient"], "stage": row["stage"], "image": str(folder / "image.nii.gz"),
                          "mask": str(folder / "mask.nii.gz"), "surface_true": str(folder / "surface_true.vtp"),
                          "split": split_as or row["split"]})
            log(f"{row['patient']} {row['stage']}: {codes}, {volume.shape}, {mask.sum()} urine voxels")
        buffer = io.StringIO()
        writer = csv.DictWriter(buffer, fieldnames=COLUMNS, delimiter="\t", lineterminator="\n")
        writer.writeheader()
        writer.writerows(table)
        write_text_atomic(tmp / "patients.tsv", buffer.getvalue())
    return out_dir
