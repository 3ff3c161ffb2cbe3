"""The learned locator's grid, its candidates from probability maps, and its weights files."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from foundation.errors import ComputationError, InputError
from kidmesh.checkpoint import write_weights
from kidmesh.learned_locator import (LOCATOR_SPACING_MM, build_locator, candidates_from_probabilities,
                                     load_locator, locate_with_network, locator_grid, locator_input,
                                     locator_record)
from kidmesh.volume_io import Volume


def _volume(shape=(90, 70, 40), spacing=(1.5, 1.5, 4.0)) -> Volume:
    affine = np.diag([*spacing, 1.0])
    affine[:3, 3] = (-60.0, 20.0, 5.0)
    data = np.random.default_rng(0).normal(100, 10, shape).astype(np.float32)
    return Volume(data, affine)


def test_the_grid_covers_the_image_at_4_mm_with_sides_divisible_by_16():
    volume = _volume()
    grid, shape = locator_grid(volume)
    assert all(n % 16 == 0 for n in shape)
    assert np.allclose(np.diag(grid)[:3], LOCATOR_SPACING_MM)
    lo, hi = volume.bounds_mm()
    first, last = grid[:3, 3], grid[:3, 3] + (np.array(shape) - 1) * LOCATOR_SPACING_MM
    assert np.all(first <= lo) and np.all(last >= hi)
    array, grid2 = locator_input(volume)
    assert array.shape == shape and np.allclose(grid, grid2) and np.isfinite(array).all()
    with pytest.raises(InputError, match="more than the locator"):
        locator_grid(Volume(np.zeros((10, 10, 10), np.float32), np.diag([80.0, 80.0, 80.0, 1.0])))


def _ball(shape, centre, radius):
    ijk = np.indices(shape).transpose(1, 2, 3, 0)
    return np.linalg.norm(ijk - np.asarray(centre), axis=-1) <= radius


def test_the_kidney_with_the_larger_system_comes_first_at_its_system():
    shape = (48, 48, 32)
    grid = np.diag([4.0, 4.0, 4.0, 1.0])
    kidney = np.zeros(shape, np.float32)
    system = np.zeros(shape, np.float32)
    kidney[_ball(shape, (12, 24, 16), 6)] = 0.95          # ~900 voxels of 0.064 mL: 58 mL
    kidney[_ball(shape, (36, 24, 16), 6)] = 0.9
    system[_ball(shape, (13, 24, 16), 2)] = 0.9           # small system in the first kidney
    system[_ball(shape, (35, 25, 16), 4)] = 0.99          # dilated system in the second
    system[_ball(shape, (24, 42, 16), 3)] = 0.8           # a system-like blob outside both kidneys
    found = candidates_from_probabilities(np.stack([kidney, system]), grid)
    assert len(found) == 3
    best = found[0]
    assert np.linalg.norm(best.center_mm - np.array([35, 25, 16]) * 4.0) < 4.0
    assert best.kidney_mL > 40 and best.system_mL > found[1].system_mL
    assert {round(c.kidney_mL) == 0 for c in found} == {True, False}     # the lone blob has no kidney
    # a kidney smaller than MIN_KIDNEY_ML is no candidate; nothing at all gives no candidate
    assert candidates_from_probabilities(np.zeros((2, *shape), np.float32), grid) == []


def test_locator_weights_round_trip_and_bad_files_are_named(tmp_path):
    torch.manual_seed(0)
    model = build_locator()
    path = tmp_path / "locator.pt"
    write_weights(path, locator_record(model, 7, {"inside_kidney": 0.5}))
    loaded, record = load_locator(path)
    assert record["step"] == 7 and record["sha256"]
    for a, b in zip(model.state_dict().values(), loaded.state_dict().values()):
        assert torch.equal(a, b)
    with pytest.raises(InputError, match="no kidney locator weights"):
        load_locator(tmp_path / "missing.pt")
    foreign = tmp_path / "foreign.pt"
    torch.save({"format": "something else"}, foreign)
    with pytest.raises(InputError, match="not a KidMesh locator"):
        load_locator(foreign)
    # a locator that sees no kidney says so, and what to do
    blind = build_locator()
    with torch.no_grad():
        for head in blind.seg_heads:
            head.bias.fill_(-30.0)
    write_weights(tmp_path / "blind.pt", locator_record(blind, 1, {}))
    with pytest.raises(ComputationError, match="--center"):
        locate_with_network(_volume(), tmp_path / "blind.pt")


@pytest.mark.xfail(strict=True, reason="known gap (issue 17): the shipped locator was trained 1000 steps with 30 % "
                   "random contrasts; on this T1-like MR, whose kidneys are darker than the body, it centres 16 mm "
                   "from the right kidney's centroid, just outside its label")
def test_the_shipped_locator_centres_inside_a_kidney_of_the_totalsegmentator_mr(shared_data):
    from kidmesh.locator_choice import LocatorChoice
    from kidmesh.volume_io import read_volume

    folder = shared_data / "totalsegmentator"
    volume = read_volume(folder / "example_mr_sm.nii.gz")
    labels = read_volume(folder / "example_seg_mr.nii.gz")
    choice = LocatorChoice()
    assert choice.method_for(volume) == "learned"          # 351 mm across: a whole abdomen
    centre = choice.locate(volume).center_mm
    ijk = np.rint(labels.world_to_index(centre[None])[0]).astype(int)
    assert np.all(ijk >= 0) and np.all(ijk < labels.shape)
    assert int(labels.data[tuple(ijk)]) in (2, 3)         # TotalSegmentator total_mr: kidney_right, kidney_left
