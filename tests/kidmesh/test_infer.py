"""Inference: world-mm output of a trained checkpoint, checksum and device handling, local fix."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from foundation.self_intersection import intersecting_faces
from kidmesh.checkpoint import load_weights
from kidmesh.infer import local_fix, reconstruct_kidmesh
from kidmesh.volume_io import Volume
from kidmesh.model.config import config_from_dict
from kidmesh.templates import ellipsoid_template
from kidmesh.train import train
from foundation.errors import InputError
from foundation.surface_validity import check_surface

TINY = {"input_size": 32, "voxel_mm": 2.0, "channels": [4, 8, 16, 32, 64], "stage_levels": [[1], [3]], "vu_steps": 1}


def _volume(seed=0):
    shape, voxel = (40, 40, 36), 2.0
    affine = np.diag([voxel, voxel, voxel, 1.0])
    affine[:3, 3] = -np.asarray(shape) * voxel / 2
    idx = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), axis=-1)
    world = idx * voxel + affine[:3, 3]
    mask = ((((world - [3.0, -2.0, 1.0]) / [18.0, 13.0, 11.0]) ** 2).sum(-1) <= 1).astype(np.uint8)
    image = (100 + 900 * mask.astype(np.float32) + 30 * np.random.default_rng(seed).standard_normal(shape))
    return image.astype(np.float32), mask, affine


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    import nibabel as nib

    root = tmp_path_factory.mktemp("infer")
    rows = ["patient\tstage\timage\tmask\tsplit\tcenter"]
    for k, split in enumerate(("train", "val")):
        image, mask, affine = _volume(seed=k)
        d = root / "data" / f"p{k}" / "pre"
        d.mkdir(parents=True)
        nib.save(nib.Nifti1Image(image, affine), d / "image.nii.gz")
        nib.save(nib.Nifti1Image(mask, affine), d / "mask.nii.gz")
        rows.append(f"p{k}\tpre\tp{k}/pre/image.nii.gz\tp{k}/pre/mask.nii.gz\t{split}\t3,-2,1")
    (root / "data" / "patients.tsv").write_text("\n".join(rows) + "\n")
    cfg = config_from_dict({"model": TINY, "train": {"steps": 1, "validate_every": 1, "threads": 1}})
    train(root / "data", root / "run", cfg, progress=False, log=lambda m: None)
    return root / "run" / "best.pt"


def test_reconstruction_is_in_world_mm_closed_and_outward(weights):
    image, _, affine = _volume()
    v, f, info = reconstruct_kidmesh(Volume(image, affine), weights, device="cpu", center_mm=np.array([3.0, -2.0, 1.0]))
    assert v.shape[1] == 3 and f.shape == (2 * len(v) - 4, 3)
    # An untrained network returns its template placed in the crop: inside the 64 mm crop box
    # around the given centre, in world millimetres.
    assert np.all(np.abs(v - [3.0, -2.0, 1.0]) <= 31.0 + 1e-6)
    report = check_surface(v, f)
    assert report.watertight and report.outward and report.genus == 0
    assert info["weights"]["checksum_verified"] is True and info["crop"]["size"] == 32
    assert info["surface"]["n_self_intersecting_pairs"] == report.n_self_intersecting_pairs


def test_checksum_mismatch_and_cpu_fallback_are_loud(weights, tmp_path):
    bad = tmp_path / "w.pt"
    bad.write_bytes(weights.read_bytes())
    bad.with_suffix(".sha256").write_text("0" * 64 + "  w.pt\n")
    with pytest.raises(InputError, match="does not match"):
        load_weights(bad, device="cpu")
    messages = []
    _, _, record = load_weights(weights, device="cuda", log=messages.append)
    if not torch.cuda.is_available():
        assert record["device"] == "cpu" and any("WARNING" in m and "CPU" in m for m in messages)
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(InputError, match="corrupt or truncated"):
        load_weights(junk, device="cpu")


def test_missing_shipped_weights_is_a_clear_error(tmp_path, monkeypatch):
    import kidmesh.checkpoint as checkpoint

    monkeypatch.setattr(checkpoint, "SHIPPED_WEIGHTS", tmp_path / "kidmesh_cpu64.pt")   # an installation without them
    assert not checkpoint.shipped_weights_available()
    with pytest.raises(InputError, match="--weights"):
        load_weights(None, device="cpu")
    # shipped weights whose recorded checksum is missing are refused, not loaded unchecked
    (tmp_path / "kidmesh_cpu64.pt").write_bytes(b"not checked")
    with pytest.raises(InputError, match="no recorded checksum"):
        load_weights(None, device="cpu")


def test_local_fix_removes_a_small_self_intersection():
    v, f = ellipsoid_template(642, (30.0, 20.0, 15.0))
    v = v.astype(np.float64)
    assert len(intersecting_faces(v, f)) == 0
    # Drag one vertex 8 mm sideways and 1 mm in, over its neighbours' faces: a local fold
    # whose faces cross their neighbours (7 intersecting pairs).
    i = int(np.argmax(v[:, 0]))
    v[i] += [-1.0, 8.0, 0.0]
    before = check_surface(v, f).n_self_intersecting_pairs
    assert before > 0
    fixed, info = local_fix(v, f)
    assert info["remaining_pairs"] == 0 and check_surface(fixed, f).n_self_intersecting_pairs == 0
    # Local: only the vertices of the crossing faces and their one-ring moved (of 642).
    moved = np.linalg.norm(fixed - v, axis=1) > 0
    assert 0 < moved.sum() == info["vertices_moved"] < 60
    assert np.linalg.norm(v[moved] - v[i], axis=1).max() < 20.0  # all within 20 mm of the defect


def test_local_fix_removes_a_sharp_fold():
    v, f = ellipsoid_template(642, (30.0, 20.0, 15.0))
    v = v.astype(np.float64)
    # Pull one edge (two neighbouring vertices) out 10 mm: a thin fin whose two faces on that
    # edge turn by more than 150 degrees, without crossing anything.
    i = int(np.argmax(v[:, 0]))
    j = next(int(k) for k in f[np.any(f == i, axis=1)].ravel() if k != i)
    v[[i, j]] += [10.0, 0.0, 0.0]
    report = check_surface(v, f)
    assert report.n_sharp_folds > 0 and report.n_self_intersecting_pairs == 0
    fixed, info = local_fix(v, f)
    after = check_surface(fixed, f)
    assert info["remaining_fold_faces"] == 0 and after.n_sharp_folds == 0 and after.simulation_ready
    moved = np.linalg.norm(fixed - v, axis=1) > 0
    assert 0 < moved.sum() == info["vertices_moved"] < 60


def test_cli_entry_refuses_a_crop_other_than_the_trained_one(weights):
    from kidmesh.infer import reconstruct_for_cli

    image, _, affine = _volume()
    with pytest.raises(InputError, match="--spacing"):
        reconstruct_for_cli(Volume(image, affine), spacing_mm=1.0, size=None, center_mm=None, weights=weights,
                            device="cpu", log=lambda m: None)
    with pytest.raises(InputError, match="--size"):
        reconstruct_for_cli(Volume(image, affine), spacing_mm=None, size=128, center_mm=None, weights=weights,
                            device="cpu", log=lambda m: None)
    v, f, info = reconstruct_for_cli(Volume(image, affine), spacing_mm=2.0, size=32,
                                     center_mm=np.array([3.0, -2.0, 1.0]), weights=weights, device="cpu",
                                     log=lambda m: None)
    assert info["method"] == "kidmesh" and len(f) == 2 * len(v) - 4


def test_voxel_baseline_maps_the_network_segmentation_to_world_mm(weights, monkeypatch):
    """`kidmesh-voxel`: the FEM's finest segmentation through the paper's post-processing. The
    FEM is replaced by one that segments the bright voxels exactly, so the surface must be the
    phantom ellipsoid (semi-axes 18, 13, 11 mm around (3, -2, 1)) in world millimetres."""
    import kidmesh.infer as infer
    from kidmesh.infer import reconstruct_voxel_for_cli

    import copy

    model, config, record = load_weights(weights, "cpu", log=lambda m: None)
    model = copy.deepcopy(model)          # load_weights caches its model: patch a copy

    class BrightFEM(torch.nn.Module):
        def forward(self, x):
            logits = torch.where(x > 0.5 * (x.max() + x.min()), 5.0, -5.0)
            return [], [logits[:, :, ::4, ::4, ::4], logits[:, :, ::2, ::2, ::2], logits]

    model.fem = BrightFEM()
    monkeypatch.setattr(infer, "load_weights", lambda *a, **k: (model, config, record))
    image, _, affine = _volume()
    v, f, info = reconstruct_voxel_for_cli(Volume(image, affine), spacing_mm=None, size=None,
                                           center_mm=np.array([3.0, -2.0, 1.0]), weights=weights, device="cpu",
                                           log=lambda m: None)
    report = check_surface(v, f)
    assert report.watertight and report.outward and report.genus == 0
    exact = 4.0 / 3.0 * np.pi * 18 * 13 * 11
    assert abs(report.volume - exact) / exact < 0.12
    np.testing.assert_allclose(v.mean(axis=0), [3.0, -2.0, 1.0], atol=1.5)
    assert info["method"] == "kidmesh-voxel" and info["segmented_voxels"] > 0
