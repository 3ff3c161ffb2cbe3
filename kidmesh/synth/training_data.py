"""The training and validation crops of a run on synthetic scenes (`train.data_source: scenes`).

The scenes folder is `kidmesh synth` output (scenes.tsv: patient, stage, split, folder). Each
scene's region around its system (`kidmesh.synth.crops.SceneRegion`) is cached once as npz
under RUN/cache/; a training step draws a new image of one training region
(`draw_training_crops`, seeded by (seed, step) so that a resumed run draws what an uninterrupted
run would have), and takes its second crop, or with probability `zoom_first_crop_share` its
first crop, as the sample. Validation crops are drawn once per validation scene with fixed
seeds, so every validation sees the same images.
"""
from __future__ import annotations

import csv
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from foundation.atomic import atomic_file
from foundation.errors import ComputationError, InputError
from kidmesh.dataset import CropCase, Sample, make_sample
from kidmesh.synth.crops import SceneRegion, draw_training_crops, scene_region
from kidmesh.synth.scene import read_scene

SCENES_FILE = "scenes.tsv"
MAX_DRAWS = 5            # redraws of a featureless image before the step fails


def is_scene_folder(path: str | Path) -> bool:
    return (Path(path) / SCENES_FILE).is_file()


def scene_rows(scenes_dir: Path) -> list[dict[str, str]]:
    sheet = scenes_dir / SCENES_FILE
    if not sheet.is_file():
        raise InputError(f"not a folder of synthetic scenes (no {SCENES_FILE}; make one with `kidmesh synth`)",
                         scenes_dir)
    with open(sheet, newline="", encoding="utf-8") as fh:
        rows = list(csv.DictReader(fh, delimiter="\t"))
    if not rows or not {"patient", "stage", "split", "folder"} <= set(rows[0]):
        raise InputError(f"{SCENES_FILE} needs the columns patient, stage, split, folder", sheet)
    return rows


def load_regions(scenes_dir: str | Path, splits: tuple[str, ...], cache_dir: Path,
                 log: Callable[[str], None] = print) -> list[SceneRegion]:
    """The regions of the scenes of `splits`, from the cache or cut from the scenes (then cached)."""
    scenes_dir = Path(scenes_dir)
    cache_dir.mkdir(parents=True, exist_ok=True)
    regions = []
    for row in scene_rows(scenes_dir):
        if row["split"] not in splits:
            continue
        key = f"{row['patient']}_{row['stage']}"
        cached = cache_dir / f"region_{key}.npz"
        if not cached.is_file():
            region = scene_region(key, row["split"], read_scene(scenes_dir / row["folder"]))
            with atomic_file(cached) as tmp, open(tmp, "wb") as fh:
                np.savez_compressed(fh, labels=region.labels, urine_fraction=region.urine_fraction.astype(np.float16),
                                    affine=region.affine, vertices=region.system_vertices,
                                    faces=region.system_faces, centre=region.system_centre_mm)
        with np.load(cached) as d:
            # float16 in memory: hundreds of regions at 1 mm must fit in a few GB
            regions.append(SceneRegion(key, row["split"], d["labels"], d["urine_fraction"],
                                       d["affine"], d["vertices"], d["faces"], d["centre"]))
    log(f"synthetic scenes ({', '.join(splits)}): {len(regions)}")
    return regions


def draw_case(region: SceneRegion, model_config, share_first: float, rng: np.random.Generator) -> CropCase:
    """One crop of a new random image of `region`: the second crop, or the first with
    probability `share_first` (always the first for an unzoomed model)."""
    for _ in range(MAX_DRAWS):
        try:
            first, second = draw_training_crops(region, model_config, rng)
        except ComputationError:        # a featureless draw (constant crop): draw another
            continue
        if second is None or rng.random() < share_first:
            return first
        return second
    raise ComputationError(f"{MAX_DRAWS} images of scene {region.key} in a row gave featureless crops")


def validation_cases(regions: list[SceneRegion], model_config, seed: int, limit: int) -> list[CropCase]:
    """The fixed validation crops: one image per validation region, its second crop (first for
    an unzoomed model), seeded by (seed, region index)."""
    return [draw_case(r, model_config, 0.0, np.random.default_rng([seed, 6151, k]))
            for k, r in enumerate(regions[:limit])]


class SyntheticSteps(torch.utils.data.Dataset):
    """Item t: the samples of training step t (a list of `batch_size` Samples), a pure function of
    (seed, t), so that a DataLoader worker can draw them ahead of the network."""

    def __init__(self, regions: list[SceneRegion], model_config, train_config) -> None:
        self.regions, self.mc, self.tc = regions, model_config, train_config

    def __len__(self) -> int:
        return int(self.tc.steps)

    def __getitem__(self, step: int) -> list[Sample]:
        tc, n = self.tc, len(self.regions)
        samples = []
        for k in range(tc.batch_size):
            flat = step * tc.batch_size + k
            epoch, index = divmod(flat, n)
            region = self.regions[np.random.default_rng([tc.seed, 7919, epoch]).permutation(n)[index]]
            rng = np.random.default_rng([tc.seed, 104729, flat])
            samples.append(make_sample(draw_case(region, self.mc, tc.zoom_first_crop_share, rng), tc, rng))
        return samples


def synthetic_batches(regions: list[SceneRegion], model_config, train_config, start: int, end: int, workers: int):
    """Iterator over the sample lists of steps start..end-1, drawn by `workers` processes ahead
    of the training loop (0: in the loop's own process)."""
    dataset = SyntheticSteps(regions, model_config, train_config)
    return iter(torch.utils.data.DataLoader(dataset, batch_size=None, sampler=range(start, end),
                                            num_workers=workers, prefetch_factor=2 if workers else None,
                                            persistent_workers=False))
