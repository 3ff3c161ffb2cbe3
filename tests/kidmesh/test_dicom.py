"""DICOM in: a phantom volume written as a DICOM series reads back with the world geometry of the
volume itself and of dcm2niix's NIfTI of the same files; several series are chosen by UID or
refused with their list; broken series are refused naming the folder."""
from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from foundation.errors import InputError
from kidmesh.dicom import choose_series, find_series, orientation_name
from kidmesh.phantom.cohort import PhantomConfig, make_patient
from kidmesh.volume_io import Volume, read_volume, write_volume
from tests.kidmesh.dicom_writer import oblique, write_dicom_series

DCM2NIIX = shutil.which("dcm2niix")


@pytest.fixture(scope="module")
def phantom() -> Volume:
    """A coarse LPS-stored phantom, turned 20 degrees (an oblique coronal-ish acquisition)."""
    case = make_patient(1, 7, PhantomConfig(size=48, voxel_mm=2.5, slice_mm=3.0, orientation="LPS",
                                            surface_mm=0.5))["pre"]
    return Volume(np.round(case.image).astype(np.float32), oblique(case.affine))


@pytest.fixture(scope="module")
def series_dir(phantom, tmp_path_factory) -> tuple[Path, str]:
    folder = tmp_path_factory.mktemp("dicom") / "study"
    uid = write_dicom_series(folder, phantom.data, phantom.affine)
    return folder, uid


def test_series_reads_with_the_world_geometry_of_the_volume(phantom, series_dir, tmp_path):
    folder, uid = series_dir
    nifti = tmp_path / "phantom.nii.gz"
    write_volume(phantom, nifti)
    expected = read_volume(nifti)               # the same volume through the NIfTI reader (RAS order)
    got = read_volume(folder)
    assert got.shape == expected.shape
    np.testing.assert_allclose(got.affine, expected.affine, atol=1e-6)
    assert np.array_equal(got.data, expected.data)
    # a file of the series stands for its series; the UID may be given for a one-series folder
    one_file = sorted(folder.iterdir())[5]
    assert np.array_equal(read_volume(one_file).affine, got.affine)
    assert np.array_equal(read_volume(folder, series=uid).data, got.data)


@pytest.mark.skipif(DCM2NIIX is None, reason="dcm2niix not installed (Debian package 'dcm2niix')")
def test_series_has_the_world_geometry_of_dcm2niix(series_dir, tmp_path):
    folder, _ = series_dir
    run = subprocess.run([DCM2NIIX, "-z", "y", "-b", "n", "-f", "converted", "-o", str(tmp_path), str(folder)],
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stdout + run.stderr
    converted = read_volume(tmp_path / "converted.nii.gz")
    ours = read_volume(folder)
    assert converted.shape == ours.shape
    np.testing.assert_allclose(ours.affine, converted.affine, atol=1e-4)   # NIfTI stores float32
    assert np.array_equal(ours.data, converted.data)
    corners = np.array([[0, 0, 0], np.array(ours.shape) - 1])
    np.testing.assert_allclose(ours.index_to_world(corners), converted.index_to_world(corners), atol=1e-3)


def test_two_series_are_listed_and_chosen_by_uid(phantom, tmp_path):
    folder = tmp_path / "export"
    first = write_dicom_series(folder, phantom.data, phantom.affine, series=3, description="T2 HASTE cor")
    second = write_dicom_series(folder, phantom.data[:, :, ::2], phantom.affine @ np.diag([1, 1, 2, 1]),
                                series=4, description="T2 3D thick")
    with pytest.raises(InputError, match="2 DICOM series; choose one with --series") as err:
        read_volume(folder)
    message = str(err.value)
    assert first in message and second in message and "T2 HASTE cor" in message and "T2 3D thick" in message
    assert "slice thickness 3 mm" in message and "slice thickness 6 mm" in message
    assert err.value.path == str(folder)
    assert read_volume(folder, series=second).shape[2] == phantom.shape[2] // 2
    assert {s.uid for s in find_series(folder)} == {first, second}
    with pytest.raises(InputError, match="no DICOM series with SeriesInstanceUID 1.2.3"):
        read_volume(folder, series="1.2.3")


def test_broken_series_and_folders_are_refused_naming_the_folder(phantom, tmp_path):
    empty = tmp_path / "not_dicom"
    empty.mkdir()
    (empty / "notes.txt").write_text("no images here\n")
    with pytest.raises(InputError, match="no DICOM series in this folder") as err:
        read_volume(empty)
    assert err.value.path == str(empty)
    gap = tmp_path / "gap"
    write_dicom_series(gap, phantom.data, phantom.affine, skip_slices=(7,))
    with pytest.raises(InputError, match="not evenly spaced"):
        read_volume(gap)
    with pytest.raises(InputError, match="applies to DICOM input only"):
        read_volume(_nifti(phantom, tmp_path), series="1.2")


def test_orientation_names():
    assert orientation_name((1, 0, 0, 0, 1, 0)).startswith("axial")
    assert orientation_name((1, 0, 0, 0, 0, -1)).startswith("coronal")
    assert orientation_name((0, 1, 0, 0, 0, -1)).startswith("sagittal")
    assert orientation_name((1, 0, 0, 0, 0.7071, 0.7071)).startswith("oblique")


def test_choose_series_of_a_single_file(series_dir):
    folder, uid = series_dir
    assert choose_series(sorted(folder.iterdir())[0]).uid == uid


def _nifti(volume: Volume, folder: Path) -> Path:
    path = folder / "plain.nii.gz"
    write_volume(volume, path)
    return path
