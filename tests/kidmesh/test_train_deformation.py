"""The stage trainer: exact-surface targets follow the augmentation; a tiny run writes its logs and
weights, resumes exactly, and takes its U-Net (and the U-Net's crop keys) from the weights file."""
from __future__ import annotations

import csv
from pathlib import Path

import nibabel as nib
import numpy as np
import pytest
import torch

from foundation.errors import InputError
from kidmesh.checkpoint import load_weights, tensor_digest, weights_record, write_weights
from kidmesh.deformation_data import CropWarp, inscribed_radius, random_warp, sample_target
from kidmesh.model.config import TrainConfig, config_from_dict
from kidmesh.model.kidmesh_net import build_model
from kidmesh.surface_io import write_surface
from kidmesh.templates import sphere_topology
from kidmesh.train_deformation import train_stages

TINY_MODEL = {"input_size": 32, "voxel_mm": 2.0, "channels": [4, 8, 16, 32, 64], "stage_levels": [[3, 4], [4]],
              "vu_steps": 1, "template_placement": "segmentation_surface", "vertex_filter": "none",
              "displacement": "normal", "step_bound_voxels": [0.5, 0.3], "normal_profile_voxels": [-1.0, 0.0, 1.0],
              "profile_image": True}
QUIET = {"log": lambda m: None, "validation_samples": 1000}
OFF = {k: 0.0 for k in ("chamfer", "laplacian", "normal", "edge", "area", "seal")}
LOSS = {**OFF, "surface_distance": 1.0, "sample_normal": 0.05, "displacement_laplacian": 1.0, "edge_stretch": 0.1,
        "mesh_samples": 500, "target_samples": 2000}


@pytest.fixture(autouse=True)
def threads_restored():
    """The trainer sets torch's thread count (train.threads); later tests get theirs back."""
    count = torch.get_num_threads()
    yield
    torch.set_num_threads(count)


def test_the_warp_inverts_exactly_and_moves_the_surface_with_the_image():
    tc = TrainConfig(elastic_magnitude_mm=2.0, shift_mm=3.0)
    warp = random_warp(32, 1.5, tc, np.random.default_rng(4))
    voxel = 2.0 / 31
    p = torch.as_tensor(np.random.default_rng(5).uniform(-0.6, 0.6, (500, 3)))
    x = warp.output(p, voxel)
    assert x is not None and float((warp.source(x) - p).norm(dim=1).max()) <= 1e-3 * voxel
    # The image of a ball (its signed distance) warped: the ball's surface points land on the
    # warped image's zero level.
    g = np.linspace(-1, 1, 32)
    distance = np.linalg.norm(np.stack(np.meshgrid(g, g, g, indexing="ij"), -1), axis=-1) - 0.5
    warped = torch.as_tensor(warp.apply_to_image(distance.astype(np.float32)))
    u = p / p.norm(dim=1, keepdim=True) * 0.5
    from kidmesh.model.vertex_sampling import sample_volume
    level = sample_volume(warped[None].double(), warp.output(u, voxel))[:, 0]
    assert float(level.abs().max()) < 0.5 * voxel
    assert CropWarp.identity().is_identity and torch.equal(CropWarp.identity().output(p, voxel), p)


def test_target_samples_stay_in_the_crop():
    v, f = sphere_topology(642)
    points, normals = sample_target(1.5 * v, f, 3000, np.random.default_rng(0))
    assert len(points) == 3000 and np.abs(points).max() <= 1.0 + 0.2
    assert (np.einsum("ij,ij->i", points, normals) > 0).all()


def _capsule(radius: float, half_length: float, rings: int = 160, sectors: int = 48):
    """A closed tube of radius `radius` along z with hemispherical ends: (vertices, faces)."""
    import trimesh
    return trimesh.creation.capsule(height=2 * half_length, radius=radius, count=[sectors, rings])


@pytest.mark.parametrize("every", [1, 6])
def test_inscribed_radius_is_the_radius_of_a_tube_and_of_a_ball(every):
    rng = np.random.default_rng(3)
    thin, wide = _capsule(0.02, 0.3), _capsule(0.2, 0.3)
    for mesh, radius in ((thin, 0.02), (wide, 0.2)):
        points, normals = sample_target(mesh.vertices, mesh.faces, 20000, rng)
        r = inscribed_radius(points.astype(np.float64), normals.astype(np.float64), 0.002, 0.5, every=every)
        side = np.abs(points[:, 2]) < 0.25                     # the cylinder, away from the caps' seams
        assert np.median(r[side]) == pytest.approx(radius, rel=0.04)
        assert np.percentile(r[side], 5) > 0.85 * radius and r.max() <= 1.03 * radius
    # Clipped to the range given.
    points, normals = sample_target(wide.vertices, wide.faces, 5000, rng)
    assert inscribed_radius(points.astype(np.float64), normals.astype(np.float64), 0.002, 0.1).max() <= 0.1 + 1e-12


def test_cache_entries_carry_the_radius_the_length_weighting_needs(tmp_path):
    from kidmesh.deformation_data import read_entry, write_entry
    from kidmesh.losses import TargetSamples
    entry = {"image": np.zeros((4, 4, 4), np.float16), "start_vertices": np.zeros((4, 3), np.float32),
             "start_faces": np.zeros((2, 3), np.int32), "target_points": np.zeros((3, 3), np.float32),
             "target_normals": np.zeros((3, 3), np.float32), "spacing_mm": np.float64(1.0),
             "target_radius_voxels": np.array([0.2, 1.0, 4.0], np.float32), "warped": np.bool_(False)}
    write_entry(tmp_path / "a.npz", entry)
    w = read_entry(tmp_path / "a.npz").target.weights(1.0)
    # Below the floor of half a voxel every radius weighs as half a voxel; weights of mean 1.
    torch.testing.assert_close(w, torch.tensor([2.0, 1.0, 0.25], dtype=torch.float64) * 3 / 3.25)
    assert read_entry(tmp_path / "a.npz").target.weights(0.0) is None
    with pytest.raises(ValueError, match="rebuild"):
        TargetSamples(torch.zeros(3, 3), torch.zeros(3, 3)).weights(1.0)


def _cohort(folder: Path, n_train: int = 2, n_val: int = 1) -> Path:
    """Ellipsoidal systems (image, mask, exact surface) on a 40 x 40 x 36 grid of 2 mm."""
    rows = ["patient\tstage\timage\tmask\tsurface_true\tsplit\tcenter"]
    sv, sf = sphere_topology(642)
    shape, voxel = (40, 40, 36), 2.0
    affine = np.diag([voxel, voxel, voxel, 1.0])
    affine[:3, 3] = -np.asarray(shape) * voxel / 2
    idx = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), axis=-1)
    world = idx * voxel + affine[:3, 3]
    for k in range(n_train + n_val):
        axes, centre = np.array([16.0 + 2 * k, 12.0 + k, 10.0]), np.array([2.0 * k - 2, 1.0, -1.0])
        mask = ((((world - centre) / axes) ** 2).sum(-1) <= 1).astype(np.uint8)
        noise = 30 * np.random.default_rng(k).standard_normal(shape)
        image = (100 + 900 * mask.astype(np.float32) + noise).astype(np.float32)
        d = folder / f"p{k}" / "pre"
        d.mkdir(parents=True)
        nib.save(nib.Nifti1Image(image, affine), d / "image.nii.gz")
        nib.save(nib.Nifti1Image(mask, affine), d / "mask.nii.gz")
        write_surface(d / "surface_true.vtp", sv * axes + centre, sf)
        split = "train" if k < n_train else "val"
        rows.append(f"p{k}\tpre\tp{k}/pre/image.nii.gz\tp{k}/pre/mask.nii.gz\tp{k}/pre/surface_true.vtp\t{split}\t"
                    f"{centre[0]},{centre[1]},{centre[2]}")
    (folder / "patients.tsv").write_text("\n".join(rows) + "\n")
    return folder


def _unet(path: Path) -> Path:
    """A tiny untrained KidMesh network whose segmentation is empty (the start is the template)."""
    config = config_from_dict({"model": {**TINY_MODEL, "displacement": "free", "normal_profile_voxels": [],
                                         "profile_image": False}})
    torch.manual_seed(0)
    model = build_model(config.model)
    with torch.no_grad():
        model.fem.seg_heads[-1].bias.fill_(-20.0)
    write_weights(path, weights_record(model, config, 0, {}))
    return path


def _config(**train):
    return config_from_dict({"model": {**TINY_MODEL, "input_size": 48}, "loss": LOSS,
                             "train": {"steps": 6, "stage_steps": [3, 3], "stage_learning_rates": [3e-3, 1e-3],
                                       "batch_size": 2, "stage_cache_copies": 2, "validate_every": 2,
                                       "checkpoint_every": 1, "log_every": 1, "seed": 2, "elastic_magnitude_mm": 1.0,
                                       **train}})


def test_a_tiny_run_trains_the_stages_in_turn_and_writes_loadable_weights(tmp_path):
    data, unet = _cohort(tmp_path / "data"), _unet(tmp_path / "unet.pt")
    messages = []
    state = train_stages(data, tmp_path / "run", _config(), unet, log=messages.append, validation_samples=1000)
    assert state["step"] == 6 and state["best_assd_mm"] > 0
    assert any("input_size taken from the U-Net" in m for m in messages)      # the U-Net's crops
    with open(tmp_path / "run" / "log.csv") as fh:
        log = list(csv.DictReader(fh))
    assert [int(r["stage"]) for r in log] == [0, 0, 0, 1, 1, 1]
    assert all(float(r["surface_distance"]) > 0 for r in log)
    with open(tmp_path / "run" / "val.csv") as fh:
        val = list(csv.DictReader(fh))
    assert [int(r["step"]) for r in val] == [0, 2, 3, 4, 6] and val[0]["best"] == "1"
    model, config, _ = load_weights(tmp_path / "run" / "best.pt", device="cpu", log=lambda m: None)
    assert config.model.input_size == 32 and config.model.displacement == "normal"
    unet_state = torch.load(unet, weights_only=True)["model"]
    for k, v in model.state_dict().items():
        if k.startswith("fem."):
            assert torch.equal(v, unet_state[k]), k                            # the U-Net stays as it was
    with pytest.raises(InputError, match="--resume"):
        train_stages(data, tmp_path / "run", _config(), unet, log=lambda m: None)


def test_a_resumed_run_equals_an_uninterrupted_one(tmp_path):
    data, unet = _cohort(tmp_path / "data", n_train=1), _unet(tmp_path / "unet.pt")
    cache = tmp_path / "cache"
    train_stages(data, tmp_path / "whole", _config(), unet, cache_dir=cache, **QUIET)
    train_stages(data, tmp_path / "parts", _config(), unet, cache_dir=cache, max_steps=2, **QUIET)
    train_stages(data, tmp_path / "parts", _config(), unet, cache_dir=cache, resume=True, **QUIET)
    whole = torch.load(tmp_path / "whole" / "checkpoints" / "last.pt", weights_only=True)["model"]
    parts = torch.load(tmp_path / "parts" / "checkpoints" / "last.pt", weights_only=True)["model"]
    for k in whole:
        assert torch.equal(whole[k], parts[k]), k
    assert (tmp_path / "whole" / "log.csv").read_text() != ""
    with pytest.raises(InputError, match="configuration differs"):
        train_stages(data, tmp_path / "parts", _config(seed=5), unet, cache_dir=cache, resume=True, **QUIET)


def test_configurations_the_stage_trainer_cannot_use_are_refused(tmp_path):
    data, unet = _cohort(tmp_path / "data", n_train=1, n_val=0), _unet(tmp_path / "unet.pt")
    old = config_from_dict({"model": TINY_MODEL})
    with pytest.raises(InputError, match="refinement term"):
        train_stages(data, tmp_path / "a", old, unet, log=lambda m: None)
    mixed = config_from_dict({"model": TINY_MODEL, "loss": {**LOSS, "chamfer": 1.0}})
    with pytest.raises(InputError, match="chamfer"):
        train_stages(data, tmp_path / "b", mixed, unet, log=lambda m: None)
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def test_a_new_run_starts_from_earlier_stages_and_shares_the_cache_of_the_same_unet(tmp_path):
    data, unet = _cohort(tmp_path / "data", n_train=1), _unet(tmp_path / "unet.pt")
    cache = tmp_path / "cache"
    train_stages(data, tmp_path / "first", _config(), unet, cache_dir=cache, **QUIET)
    built = sorted((cache / "stages").iterdir())
    earlier = tmp_path / "first" / "best.pt"
    # the U-Net from another file with the same FEM tensors (the run's best.pt): the same cache
    messages = []
    state = train_stages(data, tmp_path / "later", _config(stage_steps=[0, 3]), earlier, cache_dir=cache,
                         init_from=earlier, log=messages.append, validation_samples=1000)
    assert sorted((cache / "stages").iterdir()) == built and state["step"] == 3
    assert state["stages_from"] == str(earlier) and any("stages start from" in m for m in messages)
    with open(tmp_path / "later" / "log.csv") as fh:
        assert {int(r["stage"]) for r in csv.DictReader(fh)} == {1}          # stage 0 is not trained
    given = torch.load(earlier, weights_only=True)["model"]
    later = torch.load(tmp_path / "later" / "checkpoints" / "last.pt", weights_only=True)["model"]
    stage0 = [k for k in given if k.startswith(("fsms.0.", "stages.0."))]
    assert stage0 and all(torch.equal(later[k], given[k]) for k in stage0)
    with open(tmp_path / "first" / "val.csv") as fh:
        first_best = min(float(r["val_assd_mm"]) for r in csv.DictReader(fh))
    with open(tmp_path / "later" / "val.csv") as fh:
        start = next(csv.DictReader(fh))
    assert int(start["step"]) == 0 and float(start["val_assd_mm"]) == pytest.approx(first_best, rel=0.02)


def test_stages_from_another_unet_or_of_another_shape_are_refused(tmp_path):
    data, unet = _cohort(tmp_path / "data", n_train=1), _unet(tmp_path / "unet.pt")
    other = tmp_path / "other.pt"
    record = torch.load(unet, weights_only=True)
    record["model"] = {k: (v + 1e-3 if k.startswith("fem.") and v.is_floating_point() else v)
                       for k, v in record["model"].items()}
    torch.save(record, other)
    with pytest.raises(InputError, match="another U-Net"):
        train_stages(data, tmp_path / "a", _config(), unet, init_from=other, **QUIET)
    # the U-Net file's own stages are free-displacement ones without an image profile
    with pytest.raises(InputError, match="do not fit"):
        train_stages(data, tmp_path / "b", _config(), unet, init_from=unet, **QUIET)
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def test_the_tensor_digest_follows_the_values_not_the_order_or_the_file():
    a = {"w": torch.arange(6.0).reshape(2, 3), "b": torch.zeros(3)}
    same = {"b": torch.zeros(3), "w": torch.arange(6.0).reshape(2, 3).clone()}
    assert tensor_digest(a) == tensor_digest(same)
    assert tensor_digest(a) != tensor_digest({**a, "b": torch.tensor([0.0, 0.0, 1e-7])})
    assert tensor_digest(a) != tensor_digest({**a, "w": torch.arange(6.0).reshape(3, 2)})   # the shape
    assert tensor_digest(a) != tensor_digest({**a, "w": torch.arange(6.0, dtype=torch.float64).reshape(2, 3)})
