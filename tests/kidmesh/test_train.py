"""Training: a tiny model overfits one volume; checkpoints round-trip with weights_only=True;
corrupt or mismatched checkpoints fail clearly; a resumed run equals an uninterrupted one."""
from __future__ import annotations

import csv
from pathlib import Path

import nibabel as nib
import numpy as np
import pytest
import torch
import yaml

from kidmesh.losses import GoldMesh, kidmesh_loss, pseudo_gold
from kidmesh.model.config import LossConfig, ModelConfig, config_from_dict
from kidmesh.model.kidmesh_net import build_model
from kidmesh.templates import ellipsoid_template
from kidmesh.checkpoint import load_checkpoint, model_from_checkpoint
from kidmesh.train import train
from foundation.errors import InputError

TINY_MODEL = {"input_size": 32, "voxel_mm": 2.0, "channels": [4, 8, 16, 32, 64], "stage_levels": [[1], [3]],
              "vu_steps": 1}


def ellipsoid_volume(axes_mm, centre_mm, shape=(40, 40, 36), voxel=2.0, seed=0):
    """A T2-like volume: bright ellipsoidal collecting system on a dark background, and its mask."""
    affine = np.diag([voxel, voxel, voxel, 1.0])
    affine[:3, 3] = -np.asarray(shape) * voxel / 2
    idx = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), axis=-1)
    world = idx * voxel + affine[:3, 3]
    r = (((world - np.asarray(centre_mm)) / np.asarray(axes_mm)) ** 2).sum(-1)
    mask = (r <= 1).astype(np.uint8)
    rng = np.random.default_rng(seed)
    image = (100 + 900 * mask.astype(np.float32) + 30 * rng.standard_normal(shape)).astype(np.float32)
    return image, mask, affine


def write_sheet(folder: Path, n_train=2, n_val=1) -> Path:
    rows = ["patient\tstage\timage\tmask\tsplit\tcenter"]
    for k in range(n_train + n_val):
        axes = (18 + 2 * k, 13 + k, 11)
        centre = (2.0 * k - 2, 1.0, -1.0)
        image, mask, affine = ellipsoid_volume(axes, centre, seed=k)
        d = folder / f"p{k}" / "pre"
        d.mkdir(parents=True)
        nib.save(nib.Nifti1Image(image, affine), d / "image.nii.gz")
        nib.save(nib.Nifti1Image(mask, affine), d / "mask.nii.gz")
        split = "train" if k < n_train else "val"
        rows.append(f"p{k}\tpre\tp{k}/pre/image.nii.gz\tp{k}/pre/mask.nii.gz\t{split}\t{centre[0]},{centre[1]},{centre[2]}")
    (folder / "patients.tsv").write_text("\n".join(rows) + "\n")
    return folder


def tiny_config(steps=4, **train):
    return config_from_dict({"model": TINY_MODEL, "train": {"steps": steps, "checkpoint_every": 2, "validate_every": 2,
                                                            "log_every": 1, "threads": 1, "seed": 3, **train}})


@pytest.fixture
def one_thread():
    """One torch thread (as training uses): OpenMP threads on a busy 2-core machine spin."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def test_tiny_model_overfits_one_volume(one_thread):
    torch.manual_seed(0)
    size = 32
    g = (np.arange(size) - (size - 1) / 2) * 2 / (size - 1)
    x, y, z = np.meshgrid(g, g, g, indexing="ij")
    mask = ((((x - 0.1) / 0.6) ** 2 + (y / 0.4) ** 2 + ((z + 0.05) / 0.35) ** 2) <= 1).astype(np.uint8)
    v, _, n = pseudo_gold(mask)
    gold = [GoldMesh(torch.as_tensor(v), torch.as_tensor(n))]
    noise = np.random.default_rng(0).standard_normal(mask.shape)
    image = torch.as_tensor((2.0 * mask - 1 + 0.1 * noise).astype(np.float32))[None, None]
    target = torch.as_tensor(mask, dtype=torch.float32)[None, None]
    model = build_model(ModelConfig(**{**TINY_MODEL, "channels": (4, 8, 16, 32, 64)}),
                        ellipsoid_template(162, (0.3, 0.3, 0.3)))
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    chamfers = []
    for _ in range(15):
        loss, log = kidmesh_loss(model(image), target, gold, LossConfig())
        opt.zero_grad()
        loss.backward()
        opt.step()
        chamfers.append(log["chamfer"])
    # From a sphere of radius 0.3 to the (0.6, 0.4, 0.35) ellipsoid: the Chamfer term (two
    # stages) falls from about 0.10 to about 0.012 in 15 steps; require a factor of 4.
    assert chamfers[-1] < chamfers[0] / 4


def test_checkpoint_round_trip_with_weights_only(tmp_path):
    data = write_sheet(tmp_path / "data")
    run = tmp_path / "run"
    state = train(data, run, tiny_config(steps=2), progress=False, log=lambda m: None)
    assert state["step"] == 2
    ckpt = torch.load(run / "checkpoints" / "last.pt", weights_only=True)
    assert ckpt["step"] == 2 and ckpt["format"] == "kidmesh-checkpoint-v1"
    model, cfg = model_from_checkpoint(ckpt)
    for name, tensor in model.state_dict().items():
        assert torch.equal(tensor, ckpt["model"][name])
    best = load_checkpoint(run / "best.pt")
    assert 0.0 <= best["metrics"]["dice"] <= 1.0
    with open(run / "log.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert [int(r["step"]) for r in rows] == [1, 2] and all(float(r["total"]) > 0 for r in rows)
    assert (run / "templates" / "template_162.npz").is_file()
    # A second start without --resume refuses to overwrite the run.
    with pytest.raises(InputError, match="--resume"):
        train(data, run, tiny_config(steps=2), progress=False, log=lambda m: None)


def test_corrupt_and_mismatched_checkpoints_fail_clearly(tmp_path):
    data = write_sheet(tmp_path / "data", n_train=1, n_val=0)
    run = tmp_path / "run"
    train(data, run, tiny_config(steps=1), progress=False, log=lambda m: None)
    good = run / "checkpoints" / "last.pt"
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(good.read_bytes()[:1000])
    with pytest.raises(InputError, match="corrupt or truncated"):
        load_checkpoint(truncated)
    foreign = tmp_path / "foreign.pt"
    torch.save({"state_dict": {}}, foreign)
    with pytest.raises(InputError, match="not a KidMesh weights file"):
        load_checkpoint(foreign)
    ckpt = load_checkpoint(good)
    ckpt["config"]["model"]["channels"] = [8, 16, 32, 64, 128]
    with pytest.raises(InputError, match="do not fit"):
        model_from_checkpoint(ckpt, good)


def _params(path):
    return load_checkpoint(path)["model"]


def test_resume_continues_exactly(tmp_path):
    data = write_sheet(tmp_path / "data", n_train=2, n_val=0)
    cfg = tiny_config(steps=4)
    train(data, tmp_path / "straight", cfg, progress=False, log=lambda m: None)
    train(data, tmp_path / "killed", cfg, max_steps=2, progress=False, log=lambda m: None)
    half = load_checkpoint(tmp_path / "killed" / "checkpoints" / "last.pt")
    assert half["step"] == 2
    state = train(data, tmp_path / "killed", cfg, resume=True, progress=False, log=lambda m: None)
    assert state["step"] == 4
    a = load_checkpoint(tmp_path / "straight" / "checkpoints" / "last.pt")
    b = load_checkpoint(tmp_path / "killed" / "checkpoints" / "last.pt")
    assert torch.equal(a["rng_torch"], b["rng_torch"])
    for name in a["model"]:
        torch.testing.assert_close(a["model"][name], b["model"][name], rtol=1e-5, atol=1e-6)
    with open(tmp_path / "killed" / "log.csv") as fh:
        assert [int(r["step"]) for r in csv.DictReader(fh)] == [1, 2, 3, 4]
    with pytest.raises(InputError, match="differs"):
        train(data, tmp_path / "killed", tiny_config(steps=8), resume=True, progress=False, log=lambda m: None)


def test_a_run_started_before_a_key_was_added_resumes(tmp_path):
    """RUN/config.yaml of an older checkout lacks keys added since: they take their defaults."""
    data = write_sheet(tmp_path / "data", n_train=2, n_val=0)
    cfg = tiny_config(steps=3)
    run = tmp_path / "run"
    train(data, run, cfg, max_steps=1, progress=False, log=lambda m: None)
    recorded = yaml.safe_load((run / "config.yaml").read_text())
    del recorded["model"]["wall_step_fraction"]
    (run / "config.yaml").write_text(yaml.safe_dump(recorded))
    assert train(data, run, cfg, resume=True, progress=False, log=lambda m: None)["step"] == 3
    # a per-stage key written as one number, as before it held a list per stage
    recorded["model"]["wall_step_fraction"] = 0.0
    (run / "config.yaml").write_text(yaml.safe_dump(recorded))
    assert train(data, run, cfg, resume=True, progress=False, log=lambda m: None)["step"] == 3
    recorded["model"]["no_such_key"] = 1
    (run / "config.yaml").write_text(yaml.safe_dump(recorded))
    with pytest.raises(InputError, match="no longer loads.*no_such_key"):
        train(data, run, cfg, resume=True, progress=False, log=lambda m: None)


def test_augmentation_moves_image_and_mask_together():
    from kidmesh.augment import augment
    from kidmesh.model.config import TrainConfig

    size = 32
    g = (np.arange(size) - (size - 1) / 2) * 2 / (size - 1)
    x, y, z = np.meshgrid(g, g, g, indexing="ij")
    mask = ((((x - 0.2) / 0.5) ** 2 + (y / 0.3) ** 2 + (z / 0.25) ** 2) <= 1).astype(np.uint8)
    cfg = TrainConfig(noise_sigma=0.0)
    image, warped = augment(mask.astype(np.float32), mask, 2.0, cfg, np.random.default_rng(5))
    # The image here is the mask itself, so its warp thresholded at 0.5 is exactly the warped mask.
    assert np.array_equal(image > 0.5, warped.astype(bool))
    assert not np.array_equal(warped, mask)                       # it did move
    assert 0.7 < warped.sum() / mask.sum() < 1.45                 # scale 0.9-1.1 -> volume x 0.73-1.33
    still = TrainConfig(rotation_deg=0.0, scale_range=(1.0, 1.0), elastic_magnitude_mm=0.0, noise_sigma=0.0)
    same_image, same_mask = augment(mask.astype(np.float32), mask, 2.0, still, np.random.default_rng(5))
    assert np.array_equal(same_mask, mask) and np.allclose(same_image, mask, atol=1e-5)
    noisy, _ = augment(np.zeros_like(mask, dtype=np.float32), mask, 2.0, TrainConfig(rotation_deg=0.0,
                       scale_range=(1.0, 1.0), elastic_magnitude_mm=0.0), np.random.default_rng(1))
    assert abs(noisy.std() - 0.01) < 0.001                        # sigma 0.01 on the z-scored image


def test_train_command_line_reports_bad_configuration(tmp_path, capsys):
    from kidmesh.cli import main

    bad = tmp_path / "bad.yaml"
    bad.write_text("model:\n  input_size: 30\n")
    code = main(["train", "--data", str(tmp_path), "--out", str(tmp_path / "run"), "--config", str(bad)])
    assert code == 2
    err = capsys.readouterr().err
    assert "bad.yaml" in err and "multiple of 16" in err and "Traceback" not in err
    (tmp_path / "typo.yaml").write_text("train:\n  stepz: 3\n")
    assert main(["train", "--data", str(tmp_path), "--out", str(tmp_path / "run"),
                 "--config", str(tmp_path / "typo.yaml")]) == 2
    assert "stepz" in capsys.readouterr().err
    (tmp_path / "twice.yaml").write_text("model: a note that should have been a comment\nmodel:\n  input_size: 64\n")
    assert main(["train", "--data", str(tmp_path), "--out", str(tmp_path / "run"),
                 "--config", str(tmp_path / "twice.yaml")]) == 2
    err = capsys.readouterr().err
    assert "twice.yaml" in err and "'model' is given twice" in err and "Traceback" not in err


def _tree(root: Path) -> dict[str, tuple[int, int]]:
    return {str(p.relative_to(root)): (p.stat().st_size, p.stat().st_mtime_ns) for p in sorted(root.rglob("*"))}


def test_refused_starts_leave_the_run_folder_as_it_was(tmp_path):
    data = write_sheet(tmp_path / "data", n_train=1, n_val=1)
    # a non-binary mask on the validation row: refused naming the mask, no run folder created
    image, mask, affine = ellipsoid_volume((18, 13, 11), (0.0, 1.0, -1.0))
    nib.save(nib.Nifti1Image((mask * 2).astype(np.uint8), affine), data / "p1" / "pre" / "mask.nii.gz")
    with pytest.raises(InputError, match="not binary") as err:
        train(data, tmp_path / "fresh", tiny_config(steps=1), progress=False, log=lambda m: None)
    assert "p1/pre/mask.nii.gz" in str(err.value)
    assert not (tmp_path / "fresh").exists()
    nib.save(nib.Nifti1Image(mask, affine), data / "p1" / "pre" / "mask.nii.gz")

    # a checkpoint of another architecture: refused before config, cache or templates are written
    run = tmp_path / "run"
    train(data, run, tiny_config(steps=1), progress=False, log=lambda m: None)
    other = config_from_dict({"model": {**TINY_MODEL, "channels": [8, 16, 32, 64, 128]},
                              "train": {"steps": 1, "threads": 1, "seed": 3}})
    foreign = tmp_path / "other"
    train(data, foreign, other, progress=False, log=lambda m: None)
    (run / "checkpoints" / "last.pt").write_bytes((foreign / "checkpoints" / "last.pt").read_bytes())
    (run / "config.yaml").unlink()
    before = _tree(run)
    with pytest.raises(InputError, match="do not fit") as err:
        train(data, run, tiny_config(steps=2), resume=True, progress=False, log=lambda m: None)
    assert "last.pt" in str(err.value)
    assert _tree(run) == before


def test_init_from_starts_a_new_run_from_given_weights(tmp_path):
    data = write_sheet(tmp_path / "data", n_train=2, n_val=0)
    train(data, tmp_path / "first", tiny_config(steps=2), progress=False, log=lambda m: None)
    first = tmp_path / "first" / "checkpoints" / "last.pt"
    placed = config_from_dict({"model": {**TINY_MODEL, "template_placement": "segmentation"},
                               "train": {"steps": 1, "checkpoint_every": 1, "log_every": 1, "threads": 1,
                                         "seed": 3, "learning_rate": 1e-12}})
    state = train(data, tmp_path / "second", placed, init_from=first, progress=False, log=lambda m: None)
    assert state["step"] == 1                                  # a new run: its own step count
    a, b = _params(first), _params(tmp_path / "second" / "checkpoints" / "last.pt")
    weights = [k for k in a if not k.endswith(("running_mean", "running_var", "num_batches_tracked"))]
    for name in weights:                                       # one step of a negligible rate away
        torch.testing.assert_close(a[name].float(), b[name].float(), rtol=1e-4, atol=1e-6)
    other = config_from_dict({"model": {**TINY_MODEL, "channels": [2, 4, 8, 16, 32]}, "train": {"steps": 1}})
    with pytest.raises(InputError, match="do not fit"):
        train(data, tmp_path / "third", other, init_from=first, progress=False, log=lambda m: None)
    assert not (tmp_path / "third").exists()


def test_reset_heads_and_first_validation_at_step_zero(tmp_path):
    data = write_sheet(tmp_path / "data", n_train=2, n_val=1)
    train(data, tmp_path / "first", tiny_config(steps=2), progress=False, log=lambda m: None)
    first = tmp_path / "first" / "checkpoints" / "last.pt"
    cfg = tiny_config(steps=1, validate_every=5, learning_rate=1e-12)
    train(data, tmp_path / "second", cfg, init_from=first, reset_heads=True, progress=False, log=lambda m: None)
    with open(tmp_path / "second" / "val.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert [int(r["step"]) for r in rows] == [0, 1]          # the starting weights are validated first
    best = load_checkpoint(tmp_path / "second" / "best.pt")
    heads = [k for k in best["model"] if k.startswith("stages.") and ".head." in k]
    assert heads and all(float(best["model"][k].abs().max()) < 1e-9 for k in heads)   # zeroed, one step at lr 1e-12


def test_reset_heads_without_init_from_is_refused(tmp_path, capsys):
    from kidmesh.cli import main

    data = write_sheet(tmp_path / "data", n_train=1, n_val=0)
    assert main(["train", "--data", str(data), "--out", str(tmp_path / "run"), "--reset-heads"]) == 2
    assert "--reset-heads needs --init-from" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


def test_freeze_fem_trains_the_stages_only(tmp_path):
    data = write_sheet(tmp_path / "data", n_train=2, n_val=0)
    train(data, tmp_path / "first", tiny_config(steps=2), progress=False, log=lambda m: None)
    first = tmp_path / "first" / "checkpoints" / "last.pt"
    train(data, tmp_path / "frozen", tiny_config(steps=3, freeze_fem=True, learning_rate=1e-2), init_from=first,
          progress=False, log=lambda m: None)
    before, after = _params(first), _params(tmp_path / "frozen" / "checkpoints" / "last.pt")
    fem = [k for k in before if k.startswith("fem.")]
    assert any(k.endswith("running_mean") for k in fem)     # eval mode: BatchNorm statistics unchanged too
    assert all(torch.equal(before[k], after[k]) for k in fem)
    stages = [k for k in before if k.startswith(("stages.", "fsms.")) and before[k].is_floating_point()]
    assert any(not torch.equal(before[k], after[k]) for k in stages)


def test_a_loss_without_reconstruction_terms_trains_the_fem_without_meshes(tmp_path):
    data = write_sheet(tmp_path / "data", n_train=2, n_val=0)
    off = {k: 0.0 for k in ("chamfer", "laplacian", "normal", "edge", "area", "seal")}
    cfg = config_from_dict({"model": TINY_MODEL, "loss": off,
                            "train": {"steps": 2, "checkpoint_every": 2, "log_every": 1, "threads": 1, "seed": 3}})
    assert not cfg.loss.reconstructs and LossConfig().reconstructs
    train(data, tmp_path / "fem", cfg, progress=False, log=lambda m: None)
    with open(tmp_path / "fem" / "log.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert [int(r["final_vertices"]) for r in rows] == [0, 0]          # no mesh was built
    assert all(float(r["extraction"]) > 0 and float(r["chamfer"]) == 0 for r in rows)
    model = build_model(ModelConfig(**TINY_MODEL), ellipsoid_template(162))
    out = model(torch.zeros(1, 1, 32, 32, 32), deform=False)
    assert out.stages == [] and out.final == [] and out.seg_logits[-1].shape == (1, 1, 32, 32, 32)


def _volume_with_distractor(folder: Path, distractor: bool = True) -> Path:
    """A 120 x 80 x 72 mm volume: the system (an ellipsoid at x = -25 mm) and, with `distractor`,
    an equally bright ball 55 mm away (the kind of blob the kidney locator may pick instead)."""
    shape, voxel = (60, 40, 36), 2.0
    affine = np.diag([voxel, voxel, voxel, 1.0])
    affine[:3, 3] = -np.asarray(shape) * voxel / 2
    world = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), axis=-1) * voxel + affine[:3, 3]
    mask = ((((world - (-25.0, 0.0, 0.0)) / (16.0, 11.0, 10.0)) ** 2).sum(-1) <= 1).astype(np.uint8)
    ball = (((world - (30.0, 2.0, 0.0)) ** 2).sum(-1) <= 8.0 ** 2) if distractor else np.zeros(shape, bool)
    rng = np.random.default_rng(5)
    image = (100 + 900 * (mask.astype(bool) | ball).astype(np.float32) + 30 * rng.standard_normal(shape)).astype(np.float32)
    d = folder / "p0" / "pre"
    d.mkdir(parents=True)
    nib.save(nib.Nifti1Image(image, affine), d / "image.nii.gz")
    nib.save(nib.Nifti1Image(mask, affine), d / "mask.nii.gz")
    (folder / "patients.tsv").write_text("patient\tstage\timage\tmask\tsplit\n"
                                         "p0\tpre\tp0/pre/image.nii.gz\tp0/pre/mask.nii.gz\ttrain\n")
    return folder


def test_hard_negatives_are_crops_of_the_locators_other_structures(tmp_path):
    from kidmesh.dataset import negative_crops, training_rows

    rows, _ = training_rows(_volume_with_distractor(tmp_path / "with") / "patients.tsv")
    crops = negative_crops(rows[0], 32, 2.0, zoom=(0.75, 0.8), zoom_normalization="first_crop")
    assert len(crops) == 2                            # the ball's first crop and its zoom crop
    centres = [affine[:3, :3] @ np.full(3, 15.5) + affine[:3, 3] for _, _, affine in crops]
    assert all(np.linalg.norm(c - (30.0, 2.0, 0.0)) < 4.0 for c in centres)    # on the ball, not the system
    assert all(mask.sum() == 0 for _, mask, _ in crops)          # the system lies outside both crops
    first, zoom = (np.linalg.norm(a[:3, 0]) for _, _, a in crops)
    assert first == pytest.approx(2.0) and 0.8 <= zoom <= 2.0
    own = negative_crops(rows[0], 32, 2.0, zoom=(0.75, 0.8), zoom_normalization="crop")
    assert np.array_equal(own[1][2], crops[1][2])      # the same zoom grid, scaled differently:
    assert not np.allclose(own[1][0], crops[1][0])     # with the first crop's constants
    rows, _ = training_rows(_volume_with_distractor(tmp_path / "without", distractor=False) / "patients.tsv")
    assert negative_crops(rows[0], 32, 2.0, zoom=(0.75, 0.8)) == []       # the locator finds the system only


def test_hard_negatives_train_the_fem_and_need_a_fem_only_loss(tmp_path):
    data = write_sheet(tmp_path / "data", n_train=2, n_val=0)
    _volume_with_distractor(tmp_path / "extra")
    (data / "q0").symlink_to(tmp_path / "extra" / "p0")
    with open(data / "patients.tsv", "a") as fh:
        fh.write("q0\tpre\tq0/pre/image.nii.gz\tq0/pre/mask.nii.gz\ttrain\t\n")
    off = {k: 0.0 for k in ("chamfer", "laplacian", "normal", "edge", "area", "seal")}
    with pytest.raises(InputError, match="FEM only"):
        config_from_dict({"model": TINY_MODEL, "train": {"hard_negative_share": 0.3}})
    cfg = config_from_dict({"model": TINY_MODEL, "loss": off,
                            "train": {"steps": 4, "checkpoint_every": 2, "log_every": 1, "threads": 1, "seed": 3,
                                      "hard_negative_share": 0.3}})
    messages = []
    train(data, tmp_path / "neg", cfg, progress=False, log=messages.append)
    assert any("hard negatives: 1 crops of other structures, 1 of 4 training crops without a system" in m
               for m in messages), messages
    with open(tmp_path / "neg" / "log.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 4 and all(np.isfinite(float(r["extraction"])) and float(r["extraction"]) > 0 for r in rows)
    assert len(list((tmp_path / "neg" / "cache").glob("*_negatives_*.npz"))) == 3    # one per training row


@pytest.mark.parametrize("path", sorted(Path(__file__).resolve().parents[2].glob("configs/experiments/*.yaml")),
                         ids=lambda p: p.name)
def test_every_experimental_configuration_loads(path):
    from kidmesh.model.config import load_config
    config = load_config(path)
    assert config.model.input_size > 0 and config.train.steps > 0


def test_a_radius_weighting_power_out_of_range_is_refused():
    with pytest.raises(InputError, match="radius_weight_power"):
        config_from_dict({"loss": {"radius_weight_power": -1.0}})
    assert config_from_dict({"loss": {"radius_weight_power": 1.0}}).loss.radius_weight_power == 1.0
