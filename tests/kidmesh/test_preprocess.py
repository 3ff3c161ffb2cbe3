"""kidmesh.preprocess: crop geometry and convention, resampling, kidney location, CLI."""
from __future__ import annotations

import json

import nibabel as nib
import numpy as np
import pytest
from scipy.spatial import cKDTree

from kidmesh.cli import main as kidmesh_main
from kidmesh.volume_io import Volume, read_mask, read_volume, write_volume
from kidmesh.locate import locate_kidney, locate_kidney_details
from kidmesh.locator_choice import LocatorChoice
from kidmesh.preprocess import CropTransform, crop_mask, normalized_to_grid_sample, preprocess
from kidmesh.resample import block_mean, resample_to_grid, source_inside_mask
from foundation.errors import ComputationError, InputError


def _grid_world(shape, affine) -> np.ndarray:
    idx = np.stack(np.meshgrid(*[np.arange(n, dtype=np.float64) for n in shape], indexing="ij"), -1)
    return idx @ affine[:3, :3].T + affine[:3, 3]


# --------------------------------------------------------------------------- CropTransform

def test_crop_transform_json_round_trip_is_exact(tmp_path):
    rng = np.random.default_rng(3)
    t = CropTransform.centered(rng.normal(0, 80, 3), spacing_mm=float(rng.uniform(0.3, 3.0)), size=(96, 112, 128))
    back = CropTransform.from_json(json.loads(json.dumps(t.to_json())))
    np.testing.assert_array_equal(back.index_to_world, t.index_to_world)
    assert back.size == t.size and back.spacing_mm == t.spacing_mm
    t.save(tmp_path / "t.json", extra={"note": "x"})
    loaded = CropTransform.load(tmp_path / "t.json")
    points = rng.normal(0, 1, (50, 3))
    assert np.abs(loaded.normalized_to_world(points) - t.normalized_to_world(points)).max() <= 1e-9
    assert [p.name for p in tmp_path.iterdir()] == ["t.json"]  # atomic: no temporary left
    with pytest.raises(InputError, match="t_missing.json"):
        CropTransform.load(tmp_path / "t_missing.json")
    (tmp_path / "bad.json").write_text('{"size": [4, 4, 4]}')
    with pytest.raises(InputError, match="bad.json"):
        CropTransform.load(tmp_path / "bad.json")


def test_normalized_world_maps_are_inverse_and_corners_are_plus_minus_one():
    size = (8, 10, 13)
    t = CropTransform.centered(np.array([12.5, -40.0, 7.25]), spacing_mm=1.5, size=size)
    rng = np.random.default_rng(0)
    p = rng.normal(0, 100, (200, 3))
    assert np.abs(t.normalized_to_world(t.world_to_normalized(p)) - p).max() < 1e-9
    corners_idx = np.array(np.meshgrid(*[[0, s - 1] for s in size], indexing="ij")).reshape(3, -1).T
    n = t.world_to_normalized(t.index_to_world_points(corners_idx))
    np.testing.assert_allclose(np.abs(n), 1.0, atol=1e-12)
    np.testing.assert_allclose(np.sign(n), np.where(corners_idx > 0, 1.0, -1.0))
    # The centre is n = 0; the first voxel lies (S - 1) / 2 voxels below it.
    np.testing.assert_allclose(t.normalized_to_world(np.zeros((1, 3)))[0], [12.5, -40.0, 7.25], atol=1e-12)
    np.testing.assert_allclose(t.index_to_world_points(np.zeros((1, 3)))[0],
                               [12.5 - 1.5 * 3.5, -40.0 - 1.5 * 4.5, 7.25 - 1.5 * 6.0], atol=1e-12)
    # n_a = 2 i_a / (S_a - 1) - 1 on a non-integer index too
    idx = np.array([[2.5, 3.0, 9.0]])
    np.testing.assert_allclose(t.world_to_normalized(t.index_to_world_points(idx)),
                               2 * idx / (np.array(size) - 1) - 1, atol=1e-12)
    np.testing.assert_array_equal(normalized_to_grid_sample(np.array([[1.0, 2.0, 3.0]])), [[3.0, 2.0, 1.0]])
    torch = pytest.importorskip("torch")
    flipped = normalized_to_grid_sample(torch.tensor([[[1.0, 2.0, 3.0]]], requires_grad=True))
    assert isinstance(flipped, torch.Tensor) and flipped.requires_grad
    assert flipped.detach().numpy().tolist() == [[[3.0, 2.0, 1.0]]]


# --------------------------------------------------------------------------- resampling

def _partial_volume_sphere(shape, affine, center, radius, sub=(3, 3, 5)) -> np.ndarray:
    """Fraction of each voxel inside a sphere (supersampled), i.e. a thick-slice acquisition."""
    spacing = np.linalg.norm(affine[:3, :3], axis=0)
    frac = np.zeros(shape)
    offsets = [((np.arange(s) + 0.5) / s - 0.5) * spacing[a] for a, s in enumerate(sub)]
    world = _grid_world(shape, affine)
    for dx in offsets[0]:
        for dy in offsets[1]:
            for dz in offsets[2]:
                frac += (((world + [dx, dy, dz] - center) ** 2).sum(-1) < radius ** 2)
    return frac / np.prod(sub)


def test_thick_slice_image_resampled_to_1mm_keeps_sphere_volume():
    # 1 x 1 x 3 mm acquisition of a 12 mm-radius sphere -> 1 mm isotropic crop.
    affine = np.diag([1.0, 1.0, 3.0, 1.0])
    affine[:3, 3] = [-30.0, -30.0, -30.0]
    center, radius = np.array([0.4, -0.3, 0.7]), 12.0
    image = Volume((100.0 * _partial_volume_sphere((61, 61, 21), affine, center, radius)).astype(np.float32), affine)
    # crop centre off the image's voxel phase (a half-voxel phase makes trilinear values of a
    # binary edge exactly 0.5, a degenerate case for any threshold)
    t = CropTransform.centered(np.array([0.3, 0.2, 0.1]), spacing_mm=1.0, size=48)
    crop = resample_to_grid(image, t.index_to_world, t.size)
    volume_mm3 = float((crop > 50.0).sum())
    exact = 4.0 / 3.0 * np.pi * radius ** 3
    assert abs(volume_mm3 / exact - 1.0) < 0.03  # tolerance: 3 % of the sphere's volume
    # crop_mask of a binary thick-slice mask keeps that mask's own volume
    mask = Volume((image.data > 50).astype(np.uint8), affine)
    mask_mm3 = float(mask.data.sum()) * 3.0
    assert abs(crop_mask(mask, t).sum() / mask_mm3 - 1.0) < 0.03  # tolerance 3 %


def test_oblique_image_resamples_a_linear_field_exactly():
    # Trilinear interpolation reproduces a linear function of world position exactly.
    theta = np.deg2rad(20.0)
    rot = np.array([[np.cos(theta), -np.sin(theta), 0], [np.sin(theta), np.cos(theta), 0], [0, 0, 1]])
    affine = np.eye(4)
    affine[:3, :3] = rot @ np.diag([1.3, 0.9, 2.5])
    affine[:3, 3] = -affine[:3, :3] @ np.array([29.5, 39.5, 14.5])  # image centre at the origin
    coef = np.array([0.7, -1.1, 0.4])
    image = Volume((_grid_world((60, 80, 30), affine) @ coef + 100.0).astype(np.float32), affine)
    t = CropTransform.centered(np.array([2.0, 1.0, 3.0]), spacing_mm=1.0, size=20)
    assert source_inside_mask(image, t.index_to_world, t.size).all()
    crop = resample_to_grid(image, t.index_to_world, t.size, anti_aliasing=False)
    expected = _grid_world(t.size, t.index_to_world) @ coef + 100.0
    assert np.abs(crop - expected).max() < 1e-3  # float32 rounding of values ~100


def test_point_marked_in_the_image_lands_at_its_normalized_coordinate_in_grid_sample():
    torch = pytest.importorskip("torch")
    import torch.nn.functional as F
    # LPS-like, anisotropic image with a small bright spot at a known world point.
    affine = np.array([[-0.8, 0, 0, 40.0], [0, -0.8, 0, 35.0], [0, 0, 2.0, -20.0], [0, 0, 0, 1]])
    spot = np.array([12.3, -8.6, 9.1])  # world RAS mm
    world = _grid_world((100, 90, 30), affine)
    data = 50.0 + 1000.0 * np.exp(-0.5 * (((world - spot) / [2.0, 2.0, 2.5]) ** 2).sum(-1))
    # A small crop with the spot far off-centre (n ~ (0.8, -0.3, -0.6)) makes both an axis
    # mix-up and an align_corners mix-up move the spot measurably.
    center = spot - np.array([0.8, -0.3, -0.6]) * 15.5 + [0.23, 0.37, 0.11]
    pre = preprocess(Volume(data.astype(np.float32), affine), spacing_mm=1.0, size=32, center_mm=center)
    crop = torch.from_numpy(pre.array)[None, None]
    # Sample the crop on a fine world grid around the spot through grid_sample, then locate
    # the spot as the intensity centroid of the samples.
    offsets = np.stack(np.meshgrid(*[np.linspace(-5.0, 5.0, 21)] * 3, indexing="ij"), -1).reshape(-1, 3)
    points = spot + offsets
    background = float(np.median(pre.array))

    def located(grid_points: np.ndarray, align_corners: bool = True) -> np.ndarray:
        grid = torch.from_numpy(np.ascontiguousarray(grid_points, dtype=np.float32)).view(1, 1, 1, -1, 3)
        values = F.grid_sample(crop, grid, mode="bilinear", align_corners=align_corners).flatten().numpy()
        weights = np.clip(values.astype(np.float64) - background, 0, None)
        return (points * weights[:, None]).sum(0) / weights.sum()

    n = pre.transform.world_to_normalized(points)
    assert np.linalg.norm(located(normalized_to_grid_sample(n)) - spot) < 0.2  # mm
    # the test can fail: without the axis reversal, or with align_corners=False, it misses
    assert np.linalg.norm(located(n) - spot) > 2.0
    assert np.linalg.norm(located(normalized_to_grid_sample(n), align_corners=False) - spot) > 0.3


def test_block_mean_keeps_world_positions_and_totals():
    rng = np.random.default_rng(2)
    affine = np.array([[0.0, -0.7, 0, 30.0], [0.6, 0, 0, -20.0], [0, 0, 3.0, 5.0], [0, 0, 0, 1]])
    data = np.zeros((60, 64, 12), np.float32)
    data[20:31, 25:40, 3:8] = rng.uniform(1, 2, (11, 15, 5))
    volume = Volume(data, affine)
    coarse = block_mean(volume, 2.0)  # factors (3, 2, 1): spacing 0.6 -> 1.8, 0.7 -> 1.4
    assert coarse.shape == (20, 32, 12)
    np.testing.assert_allclose(coarse.spacing_mm, [1.8, 1.4, 3.0], atol=1e-12)
    ratio = np.prod(volume.spacing_mm) / np.prod(coarse.spacing_mm)
    assert abs(coarse.data.sum() - data.sum() * ratio) < 1e-3 * data.sum() * ratio

    def centroid(v: Volume) -> np.ndarray:
        idx = np.argwhere(np.ones(v.shape, bool))
        return v.index_to_world((idx * v.data.reshape(-1, 1)).sum(0) / v.data.sum())[0]

    # within-block intensity variation moves the centroid a little (blocks are 1.8 x 1.4 mm)
    assert np.linalg.norm(centroid(coarse) - centroid(volume)) < 0.1  # mm


def test_preprocess_zscore_is_robust_and_checks_the_centre():
    rng = np.random.default_rng(5)
    affine = np.diag([2.0, 2.0, 2.0, 1.0])
    data = rng.normal(200, 30, (40, 40, 40)).astype(np.float32)
    data[20, 20, 20] = 1e7  # one hot voxel
    volume = Volume(data, affine)
    pre = preprocess(volume, spacing_mm=2.0, size=32, center_mm=np.array([39.0, 39.0, 39.0]))
    assert pre.array.shape == (32, 32, 32) and pre.array.dtype == np.float32
    assert abs(float(pre.array.mean())) < 1e-4 and abs(float(pre.array.std()) - 1.0) < 1e-4
    assert float(pre.array.max()) < 5.0  # clipped at the 99.5th percentile, not 1e7
    assert not pre.located_automatically and pre.inside_fraction == pytest.approx(1.0)
    with pytest.raises(InputError, match="outside the image.*negate x and y"):
        preprocess(volume, center_mm=np.array([-39.0, -39.0, 39.0]))
    with pytest.raises(InputError, match="spacing"):
        preprocess(volume, spacing_mm=0.0, center_mm=np.array([39.0, 39.0, 39.0]))
    with pytest.raises(InputError, match="crop size"):
        preprocess(volume, size=4096, center_mm=np.array([39.0, 39.0, 39.0]))


def test_preprocess_with_given_constants_clips_and_scales_with_them():
    rng = np.random.default_rng(6)
    data = rng.normal(200, 30, (40, 40, 40)).astype(np.float32)
    data[10:20, 10:20, 10:20] = 900.0                   # a bright block that a tighter crop is full of
    volume = Volume(data, np.diag([2.0, 2.0, 2.0, 1.0]))
    wide = preprocess(volume, spacing_mm=2.0, size=32, center_mm=np.array([39.0, 39.0, 39.0]))
    tight = preprocess(volume, spacing_mm=1.0, size=16, center_mm=np.array([37.0, 37.0, 37.0]))
    given = preprocess(volume, spacing_mm=1.0, size=16, center_mm=np.array([37.0, 37.0, 37.0]),
                       normalization=wide.normalization)
    c = wide.normalization
    raw = resample_to_grid(volume, tight.transform.index_to_world, tight.transform.size).astype(np.float64)
    expected = (np.clip(raw, c["clip_low"], c["clip_high"]) - c["mean"]) / c["std"]
    np.testing.assert_allclose(given.array, expected, atol=1e-3)
    assert given.normalization["given"] and given.normalization["mean"] == c["mean"]
    # the tight crop's own z-score puts the bright block lower than the wide crop's constants do
    assert float(given.array.max()) > float(tight.array.max()) + 0.5
    for bad in ({"mean": 0.0}, {**c, "std": 0.0}, {**c, "clip_low": c["clip_high"] + 1.0}):
        with pytest.raises(InputError, match="normalisation constants"):
            preprocess(volume, spacing_mm=1.0, size=16, center_mm=np.array([37.0, 37.0, 37.0]), normalization=bad)


def test_first_crop_scale_keeps_a_small_bright_structure_above_the_first_crops_clip():
    """A bright block of under 0.5 % of the wide crop: the wide crop's upper clip (its 99.5th
    percentile) lies below it, so "first_crop" flattens the block and a dimmer neighbour to one
    value; "first_crop_scale" clips at the tight crop's own percentiles and keeps them apart."""
    from kidmesh.preprocess import CLIP_PERCENTILES, zoom_constants

    rng = np.random.default_rng(7)
    data = rng.normal(200, 30, (40, 40, 40)).astype(np.float32)
    data[18:21, 18:21, 18:21] = 900.0                    # the system: 27 of 64000 voxels
    data[22:25, 18:21, 18:21] = 500.0                    # a dimmer bright neighbour
    volume = Volume(data, np.diag([2.0, 2.0, 2.0, 1.0]))
    centre = np.array([40.0, 38.0, 38.0])
    wide = preprocess(volume, spacing_mm=2.0, size=32, center_mm=centre)
    assert wide.normalization["clip_high"] < 500.0
    assert zoom_constants("crop", wide.normalization) is None
    flat = preprocess(volume, spacing_mm=1.0, size=16, center_mm=centre,
                      normalization=zoom_constants("first_crop", wide.normalization))
    scaled = preprocess(volume, spacing_mm=1.0, size=16, center_mm=centre,
                        normalization=zoom_constants("first_crop_scale", wide.normalization))
    block, neighbour = (slice(6, 10), slice(6, 10), slice(6, 10)), (slice(13, 16), slice(6, 10), slice(6, 10))
    assert float(flat.array[block].max()) == pytest.approx(float(flat.array[neighbour].max()))
    assert float(scaled.array[block].max()) > float(scaled.array[neighbour].max()) + 5.0
    c = wide.normalization
    raw = resample_to_grid(volume, scaled.transform.index_to_world, scaled.transform.size).astype(np.float64)
    lo, hi = np.percentile(raw, CLIP_PERCENTILES)
    np.testing.assert_allclose(scaled.array, (np.clip(raw, lo, hi) - c["mean"]) / c["std"], atol=1e-3)
    assert scaled.normalization["clip"] == "own" and scaled.normalization["mean"] == c["mean"]
    with pytest.raises(ValueError, match="unknown zoom normalisation"):
        zoom_constants("own", c)


# --------------------------------------------------------------------------- kidney location

def _abdomen(rng, kidney=True, spine=True, bowel=True, noise=20.0):
    """T2-like abdomen at 2 x 2 x 2.5 mm: body, a bright ellipsoidal pelvis (56.5 mL) at
    (55, -20, 10) mm, a spinal canal running through the field of view, bowel loops."""
    shape = (110, 90, 80)
    affine = np.diag([2.0, 2.0, 2.5, 1.0])
    affine[:3, 3] = [-110.0, -90.0, -100.0]
    w = _grid_world(shape, affine)
    img = 100.0 + 150.0 * (((w[..., 0] / 105) ** 2 + (w[..., 1] / 80) ** 2) < 1)
    center = np.array([55.0, -20.0, 10.0])
    if kidney:
        img[((((w - center) / [25.0, 18.0, 30.0]) ** 2).sum(-1)) < 1] = 900.0
    if spine:
        img[(w[..., 0] ** 2 + (w[..., 1] + 50.0) ** 2) < 8.0 ** 2] = 950.0
    if bowel:
        t = np.linspace(0, 6 * np.pi, 3000)
        helix = np.stack([-50 + 20 * np.cos(t), 30 + 20 * np.sin(t), -70 + 7 * t], 1)
        line = np.stack([np.full(500, 20.0), np.linspace(-60, 60, 500), np.full(500, -40.0)], 1)
        d, _ = cKDTree(np.vstack([helix, line])).query(w.reshape(-1, 3), distance_upper_bound=3.5)
        img.reshape(-1)[d < 3.0] = 850.0
    img = img + rng.normal(0, noise, shape)
    return Volume(img.astype(np.float32), affine), center


def test_locate_kidney_finds_the_blob_and_ignores_spine_and_bowel():
    rng = np.random.default_rng(7)
    volume, center = _abdomen(rng)
    found = locate_kidney_details(volume)
    assert np.linalg.norm(found.center_mm - center) < 3.0  # mm
    assert 45.0 < found.best.volume_mL < 70.0  # 56.5 mL ellipsoid, 2 mm grid
    np.testing.assert_allclose(locate_kidney(volume), found.center_mm)
    # this image is a body wide, where `auto` would run the learned locator: these are the rules' checks
    pre = preprocess(volume, spacing_mm=2.0, size=48, locator=LocatorChoice("rules"))
    assert pre.located_automatically
    assert np.linalg.norm(pre.center_mm - center) < 3.0


def test_locate_kidney_in_a_thin_slab_rejects_the_through_going_canal_only():
    # 40 mm slab: the canal segment is short enough to pass the elongation test (about 2.9),
    # so only the through-the-field-of-view rule can reject it; the kidney, cut by the slab
    # at both ends too, is not tube-like and must stay.
    rng = np.random.default_rng(11)
    affine = np.diag([2.0, 2.0, 2.5, 1.0])
    affine[:3, 3] = [-110.0, -90.0, -18.75]
    w = _grid_world((110, 90, 16), affine)
    img = 100.0 + 150.0 * (((w[..., 0] / 105) ** 2 + (w[..., 1] / 80) ** 2) < 1)
    center = np.array([55.0, -20.0, 0.0])
    img[((((w - center) / [25.0, 18.0, 30.0]) ** 2).sum(-1)) < 1] = 900.0
    canal = (w[..., 0] ** 2 + (w[..., 1] + 50.0) ** 2) < 8.0 ** 2
    img[canal] = 950.0
    volume = Volume((img + rng.normal(0, 20, img.shape)).astype(np.float32), affine)
    found = locate_kidney_details(volume)
    assert np.linalg.norm(found.center_mm - center) < 3.0  # mm
    assert found.runner_up is None  # the canal is no candidate at any threshold
    img[((((w - center) / [25.0, 18.0, 30.0]) ** 2).sum(-1)) < 1] = 250.0  # no kidney: canal alone
    with pytest.raises(ComputationError):
        locate_kidney(Volume((img + rng.normal(0, 20, img.shape)).astype(np.float32), affine))


def test_locate_kidney_rejects_decoys_alone_and_pure_noise():
    rng = np.random.default_rng(8)
    decoys, _ = _abdomen(rng, kidney=False)  # spinal canal and bowel loops only
    with pytest.raises(ComputationError, match="no plausible"):
        locate_kidney(decoys)
    noise = Volume(rng.normal(0, 1, (96, 96, 96)).astype(np.float32), np.diag([1.5, 1.5, 1.5, 1.0]), "noise.nii.gz")
    with pytest.raises(ComputationError, match="noise.nii.gz: no plausible"):
        locate_kidney(noise)


# --------------------------------------------------------------------------- CLI

def test_cli_writes_viewable_crop_and_transform(tmp_path, capsys):
    rng = np.random.default_rng(9)
    volume, center = _abdomen(rng, bowel=False)
    src = tmp_path / "mru.nii.gz"
    write_volume(volume, src)
    out = tmp_path / "pre"
    # the rules' crop (this image is a body wide: `auto` would run the learned locator)
    assert kidmesh_main(["preprocess", "-i", str(src), "-o", str(out), "--spacing", "2", "--size", "40",
                         "--locator", "rules"]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["input.nii.gz", "transform.json"]
    record = json.loads((out / "transform.json").read_text())
    assert record["located_automatically"] is True
    assert record["source"]["sha256"] and record["source"]["path"] == str(src)
    t = CropTransform.load(out / "transform.json")
    crop = read_volume(out / "input.nii.gz")
    np.testing.assert_allclose(crop.affine, t.index_to_world, atol=1e-5)
    assert crop.shape == (40, 40, 40)
    assert np.linalg.norm(t.normalized_to_world(np.zeros((1, 3)))[0] - center) < 3.0
    # --center overrides the location
    out2 = tmp_path / "pre2"
    assert kidmesh_main(["preprocess", "-i", str(src), "-o", str(out2), "--size", "16",
                         "--center", "-10,-20,5"]) == 0  # a leading minus is a coordinate
    rec2 = json.loads((out2 / "transform.json").read_text())
    assert rec2["located_automatically"] is False and rec2["center_mm"] == [-10.0, -20.0, 5.0]


def test_cli_bad_inputs_exit_2_with_the_file_name_and_no_output(tmp_path, capsys):
    junk = tmp_path / "junk.nii.gz"
    junk.write_bytes(b"\x1f\x8b" + bytes(range(256)) * 4)
    noise = tmp_path / "noise.nii.gz"
    write_volume(Volume(np.random.default_rng(0).normal(0, 1, (40, 40, 40)).astype(np.float32),
                        np.eye(4)), noise)
    cases = [(["-i", str(tmp_path / "missing.nii.gz")], 2, "missing.nii.gz: file not found"),
             (["-i", str(junk)], 2, "junk.nii.gz"),
             (["-i", str(noise), "--center", "500,0,0"], 2, "noise.nii.gz: the crop centre"),
             (["-i", str(noise), "--spacing", "-1", "--center", "1,1,1"], 2, "--spacing"),
             (["-i", str(noise)], 3, "noise.nii.gz: no plausible")]
    for k, (args, code, message) in enumerate(cases):
        out = tmp_path / f"out{k}"
        assert kidmesh_main(["preprocess", *args, "-o", str(out)]) == code
        err = capsys.readouterr().err
        assert message in err and "Traceback" not in err
        assert not out.exists() or not any(out.iterdir())


# --------------------------------------------------------------------------- real data

def test_totalsegmentator_kidney_crop_contains_the_whole_label(shared_data):
    folder = shared_data / "totalsegmentator"
    volume = read_volume(folder / "example_mr_sm.nii.gz")
    assert nib.aff2axcodes(volume.affine) == ("R", "A", "S")
    for label in (2, 3):  # TotalSegmentator total_mr: 2 kidney_right, 3 kidney_left
        kidney = read_mask(folder / "example_seg_mr.nii.gz", like=volume, label=label)
        centroid = volume.index_to_world(np.argwhere(kidney.data).mean(axis=0))[0]
        pre = preprocess(volume, spacing_mm=1.0, size=128, center_mm=centroid)
        assert pre.array.shape == (128, 128, 128) and not pre.located_automatically
        np.testing.assert_allclose(pre.transform.normalized_to_world(np.zeros((1, 3)))[0], centroid, atol=1e-9)
        cropped = crop_mask(kidney, pre.transform)
        label_mm3 = float(kidney.data.sum()) * 27.0  # 3 mm voxels
        # Whole label inside the crop: the 1 mm resampling keeps its volume within 3 %
        # (3 mm staircase; the label is cut by the lowest slice of the image, whose voxels
        # count half a voxel below their centres); none of it touches the crop faces.
        assert abs(float(cropped.sum()) / label_mm3 - 1.0) < 0.03
        assert not (cropped[[0, -1]].any() or cropped[:, [0, -1]].any() or cropped[:, :, [0, -1]].any())
        # the kidney's z-scored intensities are finite and the crop is not all fill
        assert np.isfinite(pre.array).all() and pre.inside_fraction > 0.3
    # This MR is not a T2 urogram: the kidneys are dark (median 18-29 against an image
    # median of 108) and fat is the bright tissue. The locator must refuse, not crop fat.
    assert np.median(volume.data[kidney.data > 0]) < np.median(volume.data)
    with pytest.raises(ComputationError, match="example_mr_sm.nii.gz: no plausible"):
        locate_kidney(volume)


def test_locate_and_crop_on_synthetic_mru_phantoms():
    """End to end on the project's T2 MRU phantom (LPS files, spinal canal, bowel, cysts,
    bias field, Rician noise): grade-4 hydronephrosis is found and the crop holds it."""
    phantom = pytest.importorskip("kidmesh.phantom.cohort")
    config = phantom.PhantomConfig(size=64, voxel_mm=2.0, supersample=1, surface_mm=0.5,
                                   orientation="LPS", grade=4)
    for index in (2, 4):
        case = phantom.make_patient(index=index, seed=3, config=config)["pre"]
        image, mask = Volume(case.image.astype(np.float32), case.affine), Volume(case.mask, case.affine)
        truth = image.index_to_world(np.argwhere(case.mask).mean(axis=0))[0]
        pre = preprocess(image, spacing_mm=2.0, size=64)
        assert pre.located_automatically
        assert np.linalg.norm(pre.center_mm - truth) < 10.0  # mm, within a 128 mm crop
        # the crop (as wide as the phantom's field of view) keeps >= 95 % of the urine mask
        assert crop_mask(mask, pre.transform).sum() >= 0.95 * case.mask.sum()
