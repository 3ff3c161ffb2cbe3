"""Masks out and back in: `reconstruct --mask-out` writes the reconstruction on the image's grid,
`reconstruct --method mask` builds the surface from a (corrected) mask through the classical
post-processing and the surface checks; the loop also runs from a DICOM series."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from foundation.surface_validity import check_surface
from kidmesh.cli import main
from kidmesh.metrics import rasterize, surface_distances
from kidmesh.surface_io import read_surface
from kidmesh.volume_io import Volume, read_mask, read_volume, write_volume
from tests.kidmesh.dicom_writer import write_dicom_series

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_classical import CENTRE, synthetic_volume  # noqa: E402

CLASSICAL = ["--method", "classical", "--size", "64", "--center", ",".join(f"{c:g}" for c in CENTRE)]


@pytest.fixture(scope="module")
def loop(tmp_path_factory):
    """The image, its classical reconstruction and the mask written beside it."""
    folder = tmp_path_factory.mktemp("loop")
    image = folder / "image.nii.gz"
    affine = np.diag([1.2, 1.0, 2.5, 1.0])               # anisotropic, as MRU often is
    affine[:3, 3] = CENTRE - np.array([32 * 1.2, 32.0, 16 * 2.5])
    write_volume(synthetic_volume(shape=(64, 64, 32), affine=affine), image)
    surface, mask, report = folder / "surface.vtp", folder / "mask.nii.gz", folder / "reconstruct.json"
    code = main(["reconstruct", "-i", str(image), "-o", str(surface), "--mask-out", str(mask),
                 "--json", str(report), *CLASSICAL])
    assert code == 0
    return image, surface, mask, report


def test_mask_out_is_the_surface_on_the_image_grid(loop):
    image, surface, mask_path, report = loop
    img, mask = read_volume(image), read_mask(mask_path, like=read_volume(image))
    assert mask.shape == img.shape and np.allclose(mask.affine, img.affine)
    v, f = read_surface(surface)
    assert np.array_equal(mask.data, rasterize(v, f, img.shape, img.affine))
    record = json.loads(report.read_text())
    assert record["mask_out"]["voxels"] == int(mask.data.sum()) > 100


def test_method_mask_rebuilds_the_surface_from_the_mask(loop, tmp_path):
    image, surface, mask_path, _ = loop
    out, report = tmp_path / "again.vtp", tmp_path / "again.json"
    assert main(["reconstruct", "--method", "mask", "-i", str(mask_path), "--image", str(image),
                 "-o", str(out), "--json", str(report)]) == 0
    v, f = read_surface(out)
    assert check_surface(v, f).simulation_ready
    record = json.loads(report.read_text())
    assert record["method"] == "mask" and record["surface"]["simulation_ready"]
    assert record["grid"]["spacing_mm"] == 1.0                     # the finest voxel, at most 1 mm
    assert set(record["provenance"]["inputs"]) == {"mask", "image"}
    original = read_surface(surface)
    distances = surface_distances((v, f), (original.vertices, original.faces), n_samples=20000)
    assert distances["assd"] < 0.8                                 # within a voxel of where it was


def test_a_corrected_mask_moves_the_surface(loop, tmp_path):
    image, _, mask_path, _ = loop
    mask = read_mask(mask_path)
    corrected = mask.data.copy()
    centre = np.round(mask.world_to_index(CENTRE)[0]).astype(int)
    corrected[centre[0]:, :, :] = 0                                # the user cuts the lateral half away
    path = tmp_path / "corrected.nii.gz"
    write_volume(Volume(corrected, mask.affine), path)
    out = tmp_path / "corrected.vtp"
    assert main(["reconstruct", "--method", "mask", "-i", str(path), "-o", str(out)]) == 0
    v, _ = read_surface(out)
    assert v[:, 0].max() < mask.index_to_world(centre)[0, 0] + 1.5    # nothing right of the cut


def test_labels_of_a_multilabel_segmentation(loop, tmp_path):
    _, _, mask_path, _ = loop
    mask = read_mask(mask_path)
    labels = np.where(mask.data > 0, 7, 0).astype(np.uint8)
    labels[:3, :3, :3] = 2                                         # another structure in the corner
    path = tmp_path / "labels.nii.gz"
    write_volume(Volume(labels, mask.affine), path)
    assert main(["reconstruct", "--method", "mask", "-i", str(path), "-o", str(tmp_path / "x.vtp")]) == 2
    assert main(["reconstruct", "--method", "mask", "-i", str(path), "--label", "7",
                 "-o", str(tmp_path / "seven.vtp")]) == 0


def test_bad_masks_are_refused_and_leave_nothing(loop, tmp_path, capsys):
    image, _, mask_path, _ = loop
    mask = read_mask(mask_path)
    empty = tmp_path / "empty.nii.gz"
    write_volume(Volume(np.zeros(mask.shape, np.uint8), mask.affine), empty)
    out = tmp_path / "out.vtp"
    assert main(["reconstruct", "--method", "mask", "-i", str(empty), "-o", str(out)]) == 2
    assert "empty" in capsys.readouterr().err
    shifted = tmp_path / "other_grid.nii.gz"
    write_volume(Volume(mask.data[:, :, 1:], mask.affine), shifted)
    assert main(["reconstruct", "--method", "mask", "-i", str(shifted), "--image", str(image), "-o", str(out)]) == 2
    assert "does not match the image grid" in capsys.readouterr().err
    assert main(["reconstruct", "-i", str(image), "-o", str(out), "--mask-out", str(tmp_path / "m.mha"),
                 *CLASSICAL]) == 2
    assert "NIfTI" in capsys.readouterr().err
    assert main(["reconstruct", "-i", str(image), "-o", str(out), "--label", "3", *CLASSICAL]) == 2
    assert "--method mask" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["empty.nii.gz", "other_grid.nii.gz"]


def test_the_loop_from_a_dicom_series(tmp_path):
    affine = np.diag([1.25, 1.25, 2.0, 1.0])
    affine[:3, 3] = CENTRE - np.array([26 * 1.25, 26 * 1.25, 20 * 2.0])
    volume = synthetic_volume(shape=(52, 52, 40), affine=affine, distractor=False)
    folder = tmp_path / "dicom"
    uid = write_dicom_series(folder, volume.data, volume.affine)
    write_dicom_series(folder, volume.data[:, :, ::2], volume.affine @ np.diag([1, 1, 2, 1]), series=2)
    surface, mask = tmp_path / "surface.vtp", tmp_path / "mask.nii.gz"
    assert main(["reconstruct", "-i", str(folder), "-o", str(surface), *CLASSICAL]) == 2       # two series
    assert main(["reconstruct", "-i", str(folder), "--series", uid, "-o", str(surface), "--mask-out",
                 str(mask), *CLASSICAL]) == 0
    image = read_volume(folder, series=uid)
    written = read_mask(mask, like=image)                       # on the series' own grid
    assert written.data.sum() > 100
    again = tmp_path / "again.vtp"
    assert main(["reconstruct", "--method", "mask", "-i", str(mask), "--image", str(folder), "--series", uid,
                 "-o", str(again)]) == 0


@pytest.mark.shared_data
def test_a_real_multilabel_segmentation_becomes_a_surface(shared_data, tmp_path):
    """TotalSegmentator's segmentation of a real abdominal MR (3 mm, stored LPS): the right kidney
    (label 2) through `--method mask` on the image's grid, and back out as a mask."""
    folder = shared_data / "totalsegmentator"
    out, mask = tmp_path / "kidney.vtp", tmp_path / "kidney_mask.nii.gz"
    assert main(["reconstruct", "--method", "mask", "-i", str(folder / "example_seg_mr.nii.gz"), "--label", "2",
                 "--image", str(folder / "example_mr_sm.nii.gz"), "-o", str(out), "--mask-out", str(mask)]) == 0
    v, f = read_surface(out)
    assert check_surface(v, f).simulation_ready
    image = read_volume(folder / "example_mr_sm.nii.gz")
    label = read_mask(folder / "example_seg_mr.nii.gz", like=image, label=2)
    back = read_mask(mask, like=image)
    overlap = 2 * np.sum(back.data & label.data) / (back.data.sum() + label.data.sum())
    assert overlap > 0.85                                       # 3 mm voxels, smoothed: most of the kidney
