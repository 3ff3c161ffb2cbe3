"""The zoomed model's second crop: the box of a mask, speckle left out, training on zoom crops,
and two-pass inference framing the first pass's segmentation."""
from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

from kidmesh.dataset import load_cases
from kidmesh.volume_io import Volume
from kidmesh.model.config import config_from_dict
from kidmesh.train import train
from kidmesh.second_crop import segmentation_region, zoom_from_mask, zoom_spacing
from foundation.errors import ComputationError, InputError

from tests.kidmesh.test_train import TINY_MODEL, write_sheet

ZOOMED = {**TINY_MODEL, "zoom": True, "zoom_fill": 0.75, "zoom_min_mm": 0.5}


class BrightFEM(torch.nn.Module):
    """A FEM that segments the bright voxels of its input exactly (logit +-5 about the midpoint
    of the crop's range), keeping the inner FEM's features; `inputs` records what it was given."""

    def __init__(self, inner):
        super().__init__()
        self.inner = inner
        self.inputs = []

    def forward(self, x):
        self.inputs.append(x.detach().clone())
        features, _ = self.inner(x)
        logits = torch.where(x > 0.5 * (x.max() + x.min()), 5.0, -5.0)
        return features, [logits[:, :, ::4, ::4, ::4], logits[:, :, ::2, ::2, ::2], logits]


def _zoomed_model(tmp_path, monkeypatch, model=ZOOMED):
    """A zoomed model trained one step on a tiny sheet, its FEM a recording BrightFEM, and
    `kidmesh.infer.load_weights` answering with it -> (model, its weights path)."""
    import kidmesh.infer as infer
    from kidmesh.checkpoint import load_weights

    data = write_sheet(tmp_path / "data", n_train=1, n_val=1)
    cfg = config_from_dict({"model": model, "train": {"steps": 1, "validate_every": 1, "threads": 1}})
    train(data, tmp_path / "run", cfg, progress=False, log=lambda m: None)
    loaded, config, record = load_weights(tmp_path / "run" / "best.pt", "cpu", log=lambda m: None)
    loaded = copy.deepcopy(loaded)
    loaded.fem = BrightFEM(loaded.fem)
    monkeypatch.setattr(infer, "load_weights", lambda *a, **k: (loaded, config, record))
    return loaded, tmp_path / "run" / "best.pt"


def test_zoom_box_frames_the_mask_in_world_mm():
    affine = np.diag([2.0, 2.0, 2.0, 1.0])
    affine[:3, 3] = [-40.0, 10.0, 0.0]
    mask = np.zeros((40, 40, 40), dtype=np.uint8)
    mask[5:15, 20:26, 30:33] = 1                         # voxel cubes span 10 x 6 x 3 voxels
    box = zoom_from_mask(mask, affine, 32, 0.75, 0.5, 2.0)
    np.testing.assert_allclose(box.extent_mm, [20.0, 12.0, 6.0])
    np.testing.assert_allclose(box.center_mm, [-40 + 2 * 9.5, 10 + 2 * 22.5, 2 * 31.0])
    assert box.spacing_mm == pytest.approx(20.0 / (0.75 * 31))
    assert zoom_spacing(1.0, 32, 0.75, 0.5, 2.0) == 0.5          # a speck: the finest spacing
    assert zoom_spacing(500.0, 32, 0.75, 0.5, 2.0) == 2.0        # a huge box: never coarser than the first crop
    assert zoom_from_mask(np.zeros((4, 4, 4)), affine, 32, 0.75, 0.5, 2.0) is None


def test_speckle_is_left_out_of_the_box():
    seg = np.zeros((20, 20, 20), dtype=bool)
    seg[4:8, 4:8, 4:8] = True
    seg[18, 18, 18] = True                               # one voxel on a distractor
    region = segmentation_region(seg)
    assert region.sum() == 64 and not region[18, 18, 18]
    lone = np.zeros_like(seg)
    lone[3, 3, 3] = True
    assert segmentation_region(lone).sum() == 1          # nothing else: kept as it is


def test_zoomed_training_uses_zoom_crops_of_the_mask(tmp_path):
    data = write_sheet(tmp_path / "data", n_train=2, n_val=1)
    cfg = config_from_dict({"model": ZOOMED, "train": {"steps": 2, "checkpoint_every": 1, "validate_every": 2,
                                                       "log_every": 1, "threads": 1, "seed": 3, "shift_mm": 2.0,
                                                       "zoom_first_crop_share": 0.34}})
    lines = []
    state = train(data, tmp_path / "run", cfg, progress=False, log=lines.append)
    assert state["step"] == 2 and (tmp_path / "run" / "best.pt").is_file()
    assert any("3 training crops, of them 1 first crops" in m for m in lines)
    zoom_files = sorted((tmp_path / "run" / "cache").glob("*_zoom_*.npz"))
    assert len(zoom_files) == 3
    first = load_cases(data / "patients.tsv", tmp_path / "run" / "cache", 32, 2.0)   # read from the cache
    assert len(first) == 3 and all(c.spacing_mm == pytest.approx(2.0) for c in first)
    # The ellipsoids (semi-axes 18-22 x 13-15 x 11 mm) span 36-44 mm: zoom spacing about 1.6-1.9 mm.
    with np.load(zoom_files[0]) as crop:
        spacing = float(np.linalg.norm(crop["index_to_world"][:3, 0]))
        mask = crop["mask"]
    assert 1.4 < spacing < 2.0
    lo, hi = np.argwhere(mask).min(axis=0), np.argwhere(mask).max(axis=0)
    assert abs((hi - lo).max() + 1 - 0.75 * 31) <= 2.0   # the mask fills three quarters of the crop


def test_two_pass_inference_frames_the_first_segmentation(tmp_path, monkeypatch):
    """With a FEM that segments the bright voxels exactly, the second crop is centred on the
    ellipsoid (3, -2, 1) mm, semi-axes 18 x 13 x 11 mm, at the spacing that makes it fill 3/4."""
    from kidmesh.infer import reconstruct_kidmesh

    from tests.kidmesh.test_infer import _volume

    model, _ = _zoomed_model(tmp_path, monkeypatch)
    image, _, affine = _volume()
    v, f, info = reconstruct_kidmesh(Volume(image, affine), tmp_path / "run" / "best.pt", device="cpu",
                                     center_mm=np.array([0.0, 0.0, 0.0]))
    zoom = info["crop"]["zoom"]
    np.testing.assert_allclose(zoom["center_mm"], [3.0, -2.0, 1.0], atol=2.0)
    assert 34.0 <= max(zoom["box_extent_mm"]) <= 40.0
    assert zoom["spacing_mm"] == pytest.approx(max(zoom["box_extent_mm"]) / (0.75 * 31))
    # The mesh lives in the second crop: inside its box around the ellipsoid, in world mm.
    half = zoom["spacing_mm"] * 31 / 2
    assert np.all(np.abs(v - np.asarray(zoom["center_mm"])) <= half + 1e-6)

    class BlindFEM(BrightFEM):
        def forward(self, x):
            features, seg = super().forward(x)
            return features, [torch.full_like(s, -5.0) for s in seg]

    class BlindOnSecondCall(BrightFEM):
        calls = 0

        def forward(self, x):
            features, seg = super().forward(x)
            BlindOnSecondCall.calls += 1
            return features, seg if BlindOnSecondCall.calls != 2 else [torch.full_like(s, -5.0) for s in seg]

    model.fem = BlindOnSecondCall(model.fem.inner)
    messages = []
    v, f, info = reconstruct_kidmesh(Volume(image, affine), tmp_path / "run" / "best.pt", device="cpu",
                                     center_mm=np.array([0.0, 0.0, 0.0]), log=messages.append)
    # the zoomed crop segmented nothing: the mesh comes from the first crop, and the record says so
    assert BlindOnSecondCall.calls == 3 and "zoom" not in info["crop"] and info["crop"]["spacing_mm"] == 2.0
    assert info["crop"]["zoom_discarded"]["spacing_mm"] == pytest.approx(zoom["spacing_mm"])
    assert any("zoomed crop's segmentation lost the collecting system" in m for m in messages)

    class SpeckOnSecondCall(BrightFEM):
        calls = 0

        def forward(self, x):
            features, seg = super().forward(x)
            SpeckOnSecondCall.calls += 1
            if SpeckOnSecondCall.calls == 2:      # 27 voxels: more than ZOOM_MIN_VOXELS, far less than a quarter
                seg = [torch.full_like(s, -5.0) for s in seg]
                seg[-1][..., 10:13, 10:13, 10:13] = 5.0
            return features, seg

    model.fem = SpeckOnSecondCall(model.fem.inner)
    v, f, info = reconstruct_kidmesh(Volume(image, affine), tmp_path / "run" / "best.pt", device="cpu",
                                     center_mm=np.array([0.0, 0.0, 0.0]), log=lambda m: None)
    assert SpeckOnSecondCall.calls == 3 and "zoom_discarded" in info["crop"]
    assert info["crop"]["zoom_discarded"]["first_pass_volume_mL"] == pytest.approx(4 / 3 * np.pi * 18 * 13 * 11 / 1000,
                                                                                   rel=0.2)

    model.fem = BlindFEM(model.fem.inner)
    with pytest.raises(ComputationError, match="no urine-filled collecting system"):
        reconstruct_kidmesh(Volume(image, affine), tmp_path / "run" / "best.pt", device="cpu",
                            center_mm=np.array([0.0, 0.0, 0.0]))


@pytest.mark.parametrize("normalization", ["crop", "first_crop"])
def test_the_second_crop_takes_the_first_crops_intensity_constants(tmp_path, monkeypatch, normalization):
    """The ellipsoid fills far more of the second crop than of the first: its own z-score puts
    the bright voxels lower, the first crop's constants put them where the first pass saw them.
    Training crops (the cache) and inference do the same."""
    from kidmesh.infer import reconstruct_kidmesh

    from tests.kidmesh.test_infer import _volume

    model, _ = _zoomed_model(tmp_path, monkeypatch, {**ZOOMED, "zoom_normalization": normalization})
    image, _, affine = _volume()
    _, _, info = reconstruct_kidmesh(Volume(image, affine), tmp_path / "run" / "best.pt", device="cpu",
                                     center_mm=np.array([0.0, 0.0, 0.0]), log=lambda m: None)
    inputs = model.fem.inputs
    assert info["crop"]["zoom"]["normalization"] == normalization and len(inputs) == 2
    bright_first, bright_zoom = float(inputs[0].max()), float(inputs[1].max())
    brightest = {}                  # (row, "zoom" | "first") -> the crop's largest value
    for path in (tmp_path / "run" / "cache").glob("*.npz"):
        row = "_".join(path.name.split("_")[:2])
        with np.load(path) as crop:
            brightest[row, "zoom" if "_zoom_" in path.name else "first"] = float(crop["image"].max())
    rows = sorted({row for row, _ in brightest})
    assert len(rows) == 2 and len(brightest) == 4
    if normalization == "first_crop":
        assert bright_zoom == pytest.approx(bright_first, abs=1e-4)
        for row in rows:
            assert brightest[row, "zoom"] == pytest.approx(brightest[row, "first"], abs=1e-4)
    else:
        assert bright_zoom < bright_first - 0.3
        assert all(brightest[row, "zoom"] < brightest[row, "first"] - 0.3 for row in rows)


def test_zoom_settings_are_validated():
    with pytest.raises(InputError, match="zoom_min_mm"):
        config_from_dict({"model": {**ZOOMED, "zoom_min_mm": 3.0}})
    with pytest.raises(InputError, match="zoom_fill"):
        config_from_dict({"model": {**ZOOMED, "zoom_fill": 1.5}})
    with pytest.raises(InputError, match="zoom_normalization"):
        config_from_dict({"model": {**ZOOMED, "zoom_normalization": "own"}})
    with pytest.raises(InputError, match="shift_mm"):
        config_from_dict({"train": {"shift_mm": -1.0}})


SYSTEM_MM = np.array([40.0, -2.0, 1.0])
DISTRACTOR_MM = np.array([-40.0, 0.0, 0.0])


def _wide_volume(distractor: bool = True):
    """A 160 x 80 x 72 mm volume: the system (semi-axes 18 x 13 x 11 mm at SYSTEM_MM) and, with
    `distractor`, a ball of 8 mm radius as bright at DISTRACTOR_MM, 80 mm away: a 64 mm crop
    around either does not reach the other. -> (image, affine)."""
    shape, voxel = (80, 40, 36), 2.0
    affine = np.diag([voxel, voxel, voxel, 1.0])
    affine[:3, 3] = -np.asarray(shape) * voxel / 2
    world = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), axis=-1) * voxel + affine[:3, 3]
    bright = (((world - SYSTEM_MM) / [18.0, 13.0, 11.0]) ** 2).sum(-1) <= 1
    if distractor:
        bright |= ((world - DISTRACTOR_MM) ** 2).sum(-1) <= 8.0 ** 2
    image = 100 + 900 * bright.astype(np.float32) + 30 * np.random.default_rng(0).standard_normal(shape)
    return image.astype(np.float32), affine


def test_a_first_crop_that_cuts_the_system_is_centred_again(tmp_path, monkeypatch):
    """Centred 30 mm beside the system, the first crop holds only part of it, so the second crop
    would frame that part (the test split's syn0155 post lost its pelvis so). The first pass's
    segmentation reaches the crop's face; the first crop is taken again around it, and the
    second crop then frames the whole system."""
    from kidmesh.infer import reconstruct_kidmesh

    model, _ = _zoomed_model(tmp_path, monkeypatch)
    image, affine = _wide_volume(distractor=False)
    beside = SYSTEM_MM - [30.0, 0.0, 0.0]            # the crop reaches x = 42 mm; the system 22-58 mm
    _, _, info = reconstruct_kidmesh(Volume(image, affine), tmp_path / "run" / "best.pt", device="cpu",
                                     center_mm=beside, log=lambda m: None)
    crop = info["crop"]
    np.testing.assert_allclose(crop["recentred_from_mm"], beside)
    assert 28.0 <= crop["center_mm"][0] <= 36.0        # the middle of the part it saw (22-42 mm)
    np.testing.assert_allclose(crop["zoom"]["center_mm"], SYSTEM_MM, atol=2.0)
    assert 34.0 <= max(crop["zoom"]["box_extent_mm"]) <= 40.0      # the whole 36 mm system
    assert len(model.fem.inputs) == 3                  # first pass, again, then the second crop

    model.fem.inputs.clear()
    _, _, info = reconstruct_kidmesh(Volume(image, affine), tmp_path / "run" / "best.pt", device="cpu",
                                     center_mm=SYSTEM_MM, log=lambda m: None)
    assert "recentred_from_mm" not in info["crop"] and len(model.fem.inputs) == 2     # a whole system: once


def test_automatic_location_tries_the_next_structure_when_the_zoom_does_not_confirm(tmp_path, monkeypatch):
    """The locator's first structure is a distractor: its zoomed crop segments nothing, so the
    second structure is tried and kept once its zoomed crop confirms the first pass. When no
    structure is confirmed, the locator's first choice stands (on its first crop)."""
    import kidmesh.infer as infer_module
    from kidmesh.infer import reconstruct_kidmesh
    from kidmesh.locate import KidneyCandidate, KidneyLocation

    model, _ = _zoomed_model(tmp_path, monkeypatch)

    def candidate(center):
        return KidneyCandidate(np.array(center, float), 3.0, 1.5, 0.8, 10.0, 500.0, 1.0)

    distractor, system = candidate(DISTRACTOR_MM), candidate(SYSTEM_MM)
    location = KidneyLocation(distractor.center_mm, distractor, (distractor, system), 2)
    monkeypatch.setattr(infer_module.LocatorChoice, "locate", lambda self, volume: location)

    class BlindOnCalls(torch.nn.Module):
        """Segments the bright voxels, except on the calls listed in `blind` (1-based)."""

        def __init__(self, inner, blind):
            super().__init__()
            self.inner, self.blind, self.calls = inner, blind, 0

        def forward(self, x):
            features, _ = self.inner(x)
            self.calls += 1
            value = -5.0 if self.calls in self.blind else 5.0
            logits = torch.where(x > 0.5 * (x.max() + x.min()), value, -5.0)
            return features, [logits[:, :, ::4, ::4, ::4], logits[:, :, ::2, ::2, ::2], logits]

    image, affine = _wide_volume()
    inner = model.fem.inner
    model.fem = BlindOnCalls(inner, blind={2})          # call 2: the distractor's zoomed crop
    messages = []
    v, f, info = reconstruct_kidmesh(Volume(image, affine), tmp_path / "run" / "best.pt", device="cpu",
                                     log=messages.append)
    tries = info["crop"]["locator_tries"]
    assert model.fem.calls == 4 and [t["confirmed"] for t in tries] == [False, True]
    assert [t["candidate"] for t in tries] == [0, 1] and tries[0]["zoom_kept_fraction"] == 0.0
    assert info["crop"]["located_automatically"]
    np.testing.assert_allclose(info["crop"]["zoom"]["center_mm"], SYSTEM_MM, atol=2.0)
    assert any("located structure 2 of 2 confirmed" in m for m in messages)

    model.fem = BlindOnCalls(inner, blind={2, 4})       # neither zoomed crop confirms
    messages = []
    v, f, info = reconstruct_kidmesh(Volume(image, affine), tmp_path / "run" / "best.pt", device="cpu",
                                     log=messages.append)
    assert model.fem.calls == 5 and [t["confirmed"] for t in info["crop"]["locator_tries"]] == [False, False]
    np.testing.assert_allclose(info["crop"]["center_mm"], distractor.center_mm)
    assert "zoom_discarded" in info["crop"] and "zoom" not in info["crop"]
    assert any("none of 2 located structures was confirmed" in m for m in messages)

    model.fem = BlindOnCalls(inner, blind={1})          # nothing at all around the distractor
    v, f, info = reconstruct_kidmesh(Volume(image, affine), tmp_path / "run" / "best.pt", device="cpu",
                                     log=lambda m: None)
    assert [t["candidate"] for t in info["crop"]["locator_tries"]] == [1]
    np.testing.assert_allclose(info["crop"]["zoom"]["center_mm"], SYSTEM_MM, atol=2.0)
