"""Training on synthetic scenes: crops cut from random images of a scene, the U-Net's and the
locator's training runs on a tiny scenes folder, and the frozen image cohorts written from scenes."""
from __future__ import annotations

import csv
import dataclasses
import json

import numpy as np
import pytest

from kidmesh.metrics import rasterize
from kidmesh.model.config import config_from_dict
from kidmesh.synth.crops import draw_training_crops, scene_region
from kidmesh.synth.scene import draw_scene, read_scene, write_scenes
from kidmesh.volume_io import read_mask, read_volume
from tests.kidmesh.test_train import TINY_MODEL

SPACING = 2.0


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    """Four patients (eight scenes) at 2 mm: enough for a training and a validation split."""
    out = tmp_path_factory.mktemp("scenes") / "synth"
    write_scenes(out, 4, seed=3, spacing_mm=SPACING)
    with open(out / "scenes.tsv", newline="") as fh:
        splits = {r["split"] for r in csv.DictReader(fh, delimiter="\t")}
    assert {"train", "val"} <= splits
    return out


def test_crops_are_cut_from_one_image_with_exact_masks():
    scene = draw_scene(3, 2, "pre", spacing_mm=SPACING)
    region = scene_region("syn0002_pre", "train", scene)
    config = config_from_dict({"model": {**TINY_MODEL, "input_size": 64, "zoom": True}}).model
    first, second = draw_training_crops(region, config, np.random.default_rng(5))
    again, _ = draw_training_crops(region, config, np.random.default_rng(5))
    assert np.array_equal(first.image, again.image)                        # seeded: the same image
    other, _ = draw_training_crops(region, config, np.random.default_rng(6))
    assert not np.array_equal(first.image, other.image)                    # another seed: another image
    for case in (first, second):
        assert case.image.shape == (64, 64, 64) and np.isfinite(case.image).all()
        exact = rasterize(scene.system_vertices, scene.system_faces, case.image.shape, case.index_to_world)
        assert np.array_equal(case.mask, exact) and case.mask.any()
    # the second crop frames the whole system: centred on its box, never coarser, no voxel on a face
    box_centre = 0.5 * (scene.system_vertices.min(axis=0) + scene.system_vertices.max(axis=0))
    assert np.linalg.norm(second.index_to_world[:3, 3] + 31.5 * second.spacing_mm - box_centre) < 2 * SPACING
    assert second.spacing_mm <= first.spacing_mm
    m = second.mask
    on_faces = m[[0, -1]].any() or m[:, [0, -1]].any() or m[:, :, [0, -1]].any()
    extent = np.ptp(scene.system_vertices, axis=0).max()
    assert on_faces == (extent > config.zoom_fill * 63 * config.voxel_mm + 2 * SPACING) or not on_faces


def test_the_unet_trains_on_scenes_and_resumes(scenes, tmp_path):
    from kidmesh.train import train

    raw = {"model": {**TINY_MODEL, "zoom": True, "template_placement": "segmentation_surface"},
           "loss": {k: 0.0 for k in ("chamfer", "laplacian", "normal", "edge", "area", "seal")},
           "train": {"steps": 4, "validate_every": 2, "checkpoint_every": 2, "log_every": 1, "seed": 1,
                     "data_source": "scenes", "max_val_cases": 2}}
    config = config_from_dict(raw)
    state = train(scenes, tmp_path / "run", config, device="cpu", max_steps=2, progress=False, log=lambda m: None)
    assert state["step"] == 2 and (tmp_path / "run" / "best.pt").is_file()
    state = train(scenes, tmp_path / "run", config, resume=True, device="cpu", progress=False, log=lambda m: None)
    assert state["step"] == 4
    with open(tmp_path / "run" / "val.csv", newline="") as fh:
        assert [int(r["step"]) for r in csv.DictReader(fh)] == [2, 4]


def test_the_locator_trains_on_scenes(scenes, tmp_path):
    from kidmesh.learned_locator import load_locator
    from kidmesh.train_locator import LocatorTrainConfig, train_locator

    config = LocatorTrainConfig(steps=2, validate_every=2, checkpoint_every=1, log_every=1, val_draws=1,
                                max_val_scenes=1)
    state = train_locator(scenes, tmp_path / "loc", config, log=lambda m: None)
    assert state["step"] == 2 and 0.0 <= state["inside_kidney"] <= 1.0
    model, record = load_locator(tmp_path / "loc" / "best.pt")
    assert record["step"] == 2


def test_a_locator_run_starts_from_weights_and_resumes_only_with_its_options(scenes, tmp_path):
    import torch

    from foundation.errors import InputError
    from kidmesh.learned_locator import load_locator
    from kidmesh.train_locator import LocatorTrainConfig, train_locator

    first = LocatorTrainConfig(steps=1, validate_every=1, checkpoint_every=1, log_every=1, val_draws=1,
                               max_val_scenes=1)
    train_locator(scenes, tmp_path / "a", first, log=lambda m: None)
    start, _ = load_locator(tmp_path / "a" / "best.pt")
    # lr 0: the new run's weights stay those it started from
    second = LocatorTrainConfig(steps=2, learning_rate=0.0, validate_every=2, checkpoint_every=1, log_every=1,
                                val_draws=1, max_val_scenes=1, free_contrast_probability=1.0,
                                init_from=str(tmp_path / "a" / "best.pt"))
    train_locator(scenes, tmp_path / "b", second, max_steps=1, log=lambda m: None)
    saved = torch.load(tmp_path / "b" / "checkpoints" / "last.pt", weights_only=True)["model"]
    for name, value in start.state_dict().items():
        if value.is_floating_point() and "running" not in name:
            assert torch.equal(saved[name], value), name
    with pytest.raises(InputError, match="other free_contrast_probability"):
        train_locator(scenes, tmp_path / "b", dataclasses.replace(second, free_contrast_probability=0.0),
                      resume=True, log=lambda m: None)
    assert train_locator(scenes, tmp_path / "b", second, resume=True, log=lambda m: None)["step"] == 2


def test_an_image_cohort_from_scenes_is_readable_and_its_masks_match_the_truth(scenes, tmp_path):
    from kidmesh.synth.appearance import STRESS_APPEARANCE
    from kidmesh.synth.image_cohort import write_image_cohort
    from kidmesh.surface_io import read_surface

    out = write_image_cohort(scenes, tmp_path / "images", STRESS_APPEARANCE, seed=9, splits=("val",),
                             log=lambda m: None)
    with open(out / "patients.tsv", newline="") as fh:
        rows = list(csv.DictReader(fh, delimiter="\t"))
    assert rows and all(r["split"] == "val" for r in rows)
    row = rows[0]
    image = read_volume(out / row["image"])
    mask = read_mask(out / row["mask"], like=image)
    truth = read_surface(out / row["surface_true"])
    params = json.loads((out / row["patient"] / row["stage"] / "params.json").read_text())
    assert params["axis_codes"] and mask.data.sum() == params["urine_voxels"] > 0
    again = rasterize(truth.vertices, truth.faces, image.shape, image.affine)
    assert np.array_equal(again, mask.data)
    scene = read_scene(scenes / row["patient"] / row["stage"])
    assert np.allclose(truth.vertices, scene.system_vertices, atol=1e-4)


def test_the_shipped_locator_finds_the_target_kidney_in_whole_abdomen_images(scenes):
    """Scenes of another seed than the training scenes, one randomised image each: `auto` runs the
    shipped learned locator on them (a body wide), which must centre in the target kidney, with and
    without the patient's side."""
    from kidmesh import SHIPPED_LOCATOR
    from kidmesh.locator_choice import LocatorChoice
    from kidmesh.synth.appearance import acquire, draw_appearance
    from kidmesh.synth.labels import KIDNEY
    from kidmesh.synth.training_data import scene_rows
    from kidmesh.train_locator import coarse_appearance

    assert SHIPPED_LOCATOR.is_file()
    hits = {None: 0, "side": 0}
    rows = scene_rows(scenes)
    for k, row in enumerate(rows):
        scene = read_scene(scenes / row["folder"])
        rng = np.random.default_rng([5, k])
        volume = acquire(scene.labels, scene.urine_fraction, scene.affine, coarse_appearance(draw_appearance(rng)), rng)
        assert LocatorChoice().method_for(volume) == "learned"
        for key, side in ((None, None), ("side", scene.params["target"]["side"])):
            centre = LocatorChoice(side=side).locate(volume).center_mm
            ijk = np.rint(np.linalg.solve(scene.affine, np.r_[centre, 1.0])[:3]).astype(int)
            inside = bool(np.all(ijk >= 0) and np.all(ijk < scene.labels.shape) and scene.labels[tuple(ijk)] in KIDNEY)
            hits[key] += inside
    assert hits[None] >= len(rows) - 1 and hits["side"] >= len(rows) - 1, hits
