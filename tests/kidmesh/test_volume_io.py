"""kidmesh.volume_io: orientation, formats, masks, writing, and the refusal of bad input files."""
from __future__ import annotations

import gzip
from pathlib import Path

import nibabel as nib
import numpy as np
import pytest

from kidmesh.volume_io import Volume, read_mask, read_volume, write_volume
from foundation.errors import InputError

RAS = ("R", "A", "S")


def _blob_image(shape=(24, 20, 16), center=(14.3, 6.7, 9.2), sigma=2.0) -> np.ndarray:
    """Smooth asymmetric bright blob (float32) at a non-central voxel position."""
    idx = np.stack(np.meshgrid(*[np.arange(n, dtype=np.float64) for n in shape], indexing="ij"), -1)
    r2 = (((idx - np.asarray(center)) / np.array([sigma, 1.3 * sigma, 0.8 * sigma])) ** 2).sum(-1)
    return (1000.0 * np.exp(-0.5 * r2) + 10.0 + idx[..., 0]).astype(np.float32)


def _save_nifti(data: np.ndarray, affine: np.ndarray, path: Path, **header) -> Path:
    img = nib.Nifti1Image(data, affine)
    img.set_sform(affine, code=1)
    img.set_qform(affine, code=1)
    for key, value in header.items():
        img.header[key] = value
    nib.save(img, str(path))
    return path


def _weighted_centroid_world(volume: Volume) -> np.ndarray:
    w = np.clip(volume.data - np.percentile(volume.data, 90), 0, None).astype(np.float64)
    idx = np.stack(np.meshgrid(*[np.arange(n) for n in volume.shape], indexing="ij"), -1).reshape(-1, 3)
    centroid_ijk = (idx * w.reshape(-1, 1)).sum(0) / w.sum()
    return volume.index_to_world(centroid_ijk)[0]


def _ras_affine(spacing=(1.5, 2.0, 3.0), origin=(-20.0, 35.0, -60.0)) -> np.ndarray:
    a = np.diag([*spacing, 1.0])
    a[:3, 3] = origin
    return a


# --------------------------------------------------------------------------- orientation

def test_lps_and_ras_copies_read_to_the_same_array_and_world_positions(tmp_path):
    data = _blob_image()
    ras_aff = _ras_affine()
    ni, nj, _ = data.shape
    # Same anatomy stored LPS: voxel axes 0 and 1 flipped; index i' = n - 1 - i.
    flip = np.array([[-1, 0, 0, ni - 1], [0, -1, 0, nj - 1], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=float)
    lps_data = np.ascontiguousarray(data[::-1, ::-1, :])
    lps_aff = ras_aff @ flip
    assert nib.aff2axcodes(lps_aff) == ("L", "P", "S")
    # And a third copy with permuted axes (k, i, j), e.g. a different slice direction.
    perm_data = np.ascontiguousarray(np.transpose(data, (2, 0, 1)))
    perm_aff = ras_aff[:, [2, 0, 1, 3]]

    a = read_volume(_save_nifti(data, ras_aff, tmp_path / "ras.nii.gz"))
    b = read_volume(_save_nifti(lps_data, lps_aff, tmp_path / "lps.nii.gz"))
    c = read_volume(_save_nifti(perm_data, perm_aff, tmp_path / "perm.nii"))
    for v in (a, b, c):
        assert nib.aff2axcodes(v.affine) == RAS
        assert v.data.dtype == np.float32 and v.data.flags.c_contiguous
        np.testing.assert_array_equal(v.data, data)
        np.testing.assert_allclose(v.affine, ras_aff, atol=1e-5)
    # World position of the blob: expected from the RAS truth, tolerance 0.01 mm.
    expected = ras_aff[:3, :3] @ np.array([14.3, 6.7, 9.2]) + ras_aff[:3, 3]
    positions = [_weighted_centroid_world(v) for v in (a, b, c)]
    for p in positions:
        assert np.linalg.norm(p - positions[0]) < 0.01
    assert np.linalg.norm(positions[0] - expected) < 0.2  # weighted centroid of a sampled blob


def test_oblique_affine_keeps_world_positions(tmp_path):
    data = _blob_image()
    theta = np.deg2rad(25.0)
    rot = np.array([[np.cos(theta), 0, -np.sin(theta)], [0, 1, 0], [np.sin(theta), 0, np.cos(theta)]])
    aff = np.eye(4)
    aff[:3, :3] = np.diag([-1.0, 1.0, -1.0]) @ rot @ np.diag([1.2, 1.2, 2.5])
    aff[:3, 3] = [10.0, -5.0, 30.0]
    v = read_volume(_save_nifti(data, aff, tmp_path / "oblique.nii.gz"))
    raw = Volume(data, aff)
    assert np.linalg.norm(_weighted_centroid_world(v) - _weighted_centroid_world(raw)) < 0.01
    assert (np.diag(v.affine)[:3] > 0).all()  # closest axes now point to +R, +A, +S


def test_trailing_singleton_fourth_dimension_is_squeezed(tmp_path):
    data = _blob_image()[..., None]
    v = read_volume(_save_nifti(data, _ras_affine(), tmp_path / "t1.nii.gz"))
    assert v.shape == data.shape[:3]


# --------------------------------------------------------------------------- other formats

def test_mha_round_trip_via_simpleitk(tmp_path):
    sitk = pytest.importorskip("SimpleITK")
    data = _blob_image()
    img = sitk.GetImageFromArray(np.ascontiguousarray(data.transpose(2, 1, 0)))  # (z, y, x)
    img.SetSpacing((1.5, 2.0, 3.0))
    img.SetOrigin((4.0, -7.0, 12.0))  # LPS physical space
    img.SetDirection((1, 0, 0, 0, 1, 0, 0, 0, 1))
    path = tmp_path / "image.mha"
    sitk.WriteImage(img, str(path))
    v = read_volume(path)
    assert nib.aff2axcodes(v.affine) == RAS
    # ITK LPS point of the blob -> RAS by negating x and y; computed independently here.
    lps = np.array([4.0, -7.0, 12.0]) + np.array([1.5, 2.0, 3.0]) * np.array([14.3, 6.7, 9.2])
    ras = lps * np.array([-1.0, -1.0, 1.0])
    np.testing.assert_allclose(_weighted_centroid_world(v), _weighted_centroid_world(
        Volume(data, _lps_index_to_ras((1.5, 2.0, 3.0), (4.0, -7.0, 12.0)))), atol=0.01)
    assert np.linalg.norm(_weighted_centroid_world(v) - ras) < 0.2


def _lps_index_to_ras(spacing, origin_lps, direction=np.eye(3)) -> np.ndarray:
    aff = np.eye(4)
    aff[:3, :3] = direction * np.asarray(spacing)
    aff[:3, 3] = origin_lps
    return np.diag([-1.0, -1.0, 1.0, 1.0]) @ aff


def test_nrrd_round_trip_via_pynrrd_lps_and_ras_spaces(tmp_path):
    nrrd = pytest.importorskip("nrrd")
    data = _blob_image()
    directions = np.diag([1.5, 2.0, 3.0])
    origin = np.array([4.0, -7.0, 12.0])
    nrrd.write(str(tmp_path / "lps.nrrd"), data, {"space": "left-posterior-superior",
                                                 "space directions": directions, "space origin": origin})
    nrrd.write(str(tmp_path / "ras.nrrd"), data, {"space": "right-anterior-superior",
                                                 "space directions": directions, "space origin": origin})
    lps_v = read_volume(tmp_path / "lps.nrrd")
    ras_v = read_volume(tmp_path / "ras.nrrd")
    for v in (lps_v, ras_v):
        assert nib.aff2axcodes(v.affine) == RAS
    lps_expected = _weighted_centroid_world(Volume(data, _lps_index_to_ras((1.5, 2.0, 3.0), origin)))
    ras_aff = np.eye(4)
    ras_aff[:3, :3], ras_aff[:3, 3] = directions, origin
    ras_expected = _weighted_centroid_world(Volume(data, ras_aff))
    assert np.linalg.norm(_weighted_centroid_world(lps_v) - lps_expected) < 0.01
    assert np.linalg.norm(_weighted_centroid_world(ras_v) - ras_expected) < 0.01
    np.testing.assert_array_equal(ras_v.data, data)  # RAS file: no flip needed


def test_mha_trailing_singleton_and_real_4d(tmp_path):
    sitk = pytest.importorskip("SimpleITK")
    vec = sitk.GetImageFromArray(np.random.default_rng(0).random((5, 6, 7, 3)).astype(np.float32),
                                 isVector=True)
    sitk.WriteImage(vec, str(tmp_path / "rgb.mha"))
    with pytest.raises(InputError, match="components"):
        read_volume(tmp_path / "rgb.mha")
    frames = [sitk.GetImageFromArray(np.random.default_rng(t).random((5, 6, 7)).astype(np.float32))
              for t in range(3)]
    img4 = sitk.JoinSeries(frames)
    assert img4.GetDimension() == 4
    sitk.WriteImage(img4, str(tmp_path / "t4.mha"))
    single = sitk.JoinSeries(frames[:1])
    sitk.WriteImage(single, str(tmp_path / "t1.mha"))
    assert read_volume(tmp_path / "t1.mha").shape == (7, 6, 5)
    with pytest.raises(InputError, match="4-D") as err:
        read_volume(tmp_path / "t4.mha")
    assert "t4.mha" in str(err.value)


# --------------------------------------------------------------------------- bad inputs

def _good(tmp_path: Path, name="good.nii.gz") -> Path:
    return _save_nifti(_blob_image(), _ras_affine(), tmp_path / name)


def _bad_cases(tmp_path: Path) -> dict[str, tuple[Path, str]]:
    """name -> (file, regex expected in the message)."""
    cases: dict[str, tuple[Path, str]] = {}
    cases["missing"] = (tmp_path / "nope.nii.gz", "not found")
    good = _good(tmp_path).read_bytes()
    trunc = tmp_path / "truncated.nii.gz"
    trunc.write_bytes(good[: len(good) // 2])
    cases["truncated gzip"] = (trunc, "gzip|truncated|corrupt")
    junk = tmp_path / "junk.nii.gz"
    junk.write_bytes(np.random.default_rng(1).bytes(4000))
    cases["random bytes"] = (junk, "gzip|NIfTI|corrupt")
    text = tmp_path / "notes.nii"
    text.write_text("this is not an image\n" * 40)
    cases["text as nii"] = (text, "NIfTI")
    inner = tmp_path / "inner.nii.gz"
    inner.write_bytes(gzip.compress(b"not a nifti header" * 30))
    cases["gzip of junk"] = (inner, "NIfTI")
    wrong_ext = tmp_path / "image.png"
    wrong_ext.write_bytes(good)
    cases["extension"] = (wrong_ext, "unsupported image format")
    data = _blob_image()
    nan = data.copy()
    nan[3, 4, 5] = np.nan
    cases["nan"] = (_save_nifti(nan, _ras_affine(), tmp_path / "nan.nii.gz"), "NaN or infinite")
    inf = data.copy()
    inf[1, 1, 1] = np.inf
    cases["inf"] = (_save_nifti(inf, _ras_affine(), tmp_path / "inf.nii.gz"), "NaN or infinite")
    cases["constant"] = (_save_nifti(np.full((8, 8, 8), 7, np.int16), _ras_affine(), tmp_path / "const.nii.gz"),
                         "same intensity")
    for label, value in (("zero", 0.0), ("negative", -1.0), ("nan", np.nan)):
        pix = np.array([1.0, 1.5, value, 3.0, 1, 1, 1, 1], dtype=np.float32)
        p = tmp_path / f"pixdim_{label}.nii.gz"
        img = nib.Nifti1Image(data, None)
        img.header["pixdim"] = pix
        img.header["sform_code"] = 0
        img.header["qform_code"] = 0
        nib.save(img, str(p))
        cases[f"pixdim {label}"] = (p, "voxel size")
    singular = _ras_affine()
    singular[:3, 1] = singular[:3, 0] * 2.0  # collinear axes
    cases["singular"] = (_save_nifti(data, singular, tmp_path / "singular.nii.gz"), "singular")
    zero_col = _ras_affine()
    zero_col[:3, 2] = 0.0
    p = tmp_path / "zerocol.nii.gz"
    img = nib.Nifti1Image(data, None)
    img.header.set_sform(zero_col, code=1)
    img.header["qform_code"] = 0
    nib.save(img, str(p))
    cases["zero affine column"] = (p, "voxel size|singular")
    no_orientation = tmp_path / "no_orientation.nii.gz"
    img = nib.Nifti1Image(data, None)
    img.header["sform_code"], img.header["qform_code"] = 0, 0
    nib.save(img, str(no_orientation))
    cases["no orientation"] = (no_orientation, "no orientation")
    cases["2-D"] = (_save_nifti(data[:, :, 0], np.eye(4), tmp_path / "slice2d.nii.gz"), "not a 3-D")
    cases["single slice"] = (_save_nifti(data[:, :, :1], np.eye(4), tmp_path / "slice1.nii.gz"), "not a 3-D")
    cases["4-D"] = (_save_nifti(np.stack([data, data], -1), np.eye(4), tmp_path / "four.nii.gz"), "4-D")
    rgb = np.zeros((6, 6, 6), dtype=[("R", "u1"), ("G", "u1"), ("B", "u1")])
    rgb["R"] = np.arange(6)[:, None, None]
    cases["rgb"] = (_save_nifti(rgb, np.eye(4), tmp_path / "rgb.nii.gz"), "voxel type")
    folder = tmp_path / "folder.nii.gz"
    folder.mkdir()
    cases["folder"] = (folder, "not a file")
    return cases


def test_every_bad_input_raises_input_error_naming_the_file(tmp_path):
    for name, (path, pattern) in _bad_cases(tmp_path).items():
        with pytest.raises(InputError, match=pattern) as err:
            read_volume(path)
        assert path.name in str(err.value), name
        assert err.value.path == str(path), name


def test_absurd_size_is_refused_from_the_header_before_loading(tmp_path):
    # A header that claims 1024^3 float32 voxels (4 GiB) in front of 1 kB of data: the
    # refusal must come from the header alone (reading the data would fail differently).
    header = nib.Nifti1Header()
    header.set_data_shape((1024, 1024, 1024))
    header.set_data_dtype(np.float32)
    header.set_sform(np.eye(4), code=1)
    path = tmp_path / "huge.nii"
    path.write_bytes(header.binaryblock + b"\x00" * 4 + b"\x01" * 1000)
    with pytest.raises(InputError, match="downsample") as err:
        read_volume(path)
    assert "huge.nii" in str(err.value)
    # and a stricter limit applies to ordinary images too
    with pytest.raises(InputError, match="downsample"):
        read_volume(_good(tmp_path), max_voxels=1000)


def test_integer_image_with_scaling_is_read_in_physical_units(tmp_path):
    data = (np.arange(6 * 7 * 8).reshape(6, 7, 8) % 50).astype(np.int16)
    img = nib.Nifti1Image(data, _ras_affine())
    img.header.set_slope_inter(2.0, -5.0)
    nib.save(img, str(tmp_path / "scaled.nii.gz"))
    v = read_volume(tmp_path / "scaled.nii.gz")
    np.testing.assert_array_equal(v.data, (2.0 * data - 5.0).astype(np.float32))


# --------------------------------------------------------------------------- masks

def _mask_data(shape=(24, 20, 16)) -> np.ndarray:
    m = np.zeros(shape, np.uint8)
    m[5:12, 4:9, 3:10] = 1
    return m


def test_read_mask_binary_and_labels(tmp_path):
    image = read_volume(_good(tmp_path))
    m = read_mask(_save_nifti(_mask_data(), _ras_affine(), tmp_path / "m.nii.gz"), like=image)
    assert m.data.dtype == np.uint8 and int(m.data.sum()) == 7 * 5 * 7
    multi = _mask_data() * 3
    multi[15:20, 10:15, 10:14] = 7
    p = _save_nifti(multi, _ras_affine(), tmp_path / "seg.nii.gz")
    with pytest.raises(InputError, match="not binary.*label") as err:
        read_mask(p)
    assert "seg.nii.gz" in str(err.value)
    m7 = read_mask(p, label=7, like=image)
    assert int(m7.data.sum()) == 5 * 5 * 4 and set(np.unique(m7.data)) == {0, 1}
    with pytest.raises(InputError, match="label 9 does not occur"):
        read_mask(p, label=9)


def test_read_mask_refusals(tmp_path):
    image = read_volume(_good(tmp_path))
    cases = {
        "empty": (np.zeros((24, 20, 16), np.uint8), _ras_affine(), "empty"),
        "full": (np.ones((24, 20, 16), np.uint8), _ras_affine(), "foreground everywhere"),
        "shape": (_mask_data((24, 20, 15)), _ras_affine(), "does not match"),
        "affine": (_mask_data(), _ras_affine(origin=(-20.0, 35.0, -57.0)), "affine"),
        "prob": (_mask_data().astype(np.float32) * 0.7, _ras_affine(), "non-integer"),
    }
    for name, (data, aff, pattern) in cases.items():
        p = _save_nifti(data, aff, tmp_path / f"mask_{name}.nii.gz")
        with pytest.raises(InputError, match=pattern) as err:
            read_mask(p, like=image)
        assert p.name in str(err.value), name


def test_mask_stored_lps_matches_ras_image(tmp_path):
    image = read_volume(_good(tmp_path))
    m = _mask_data()
    ni, nj, _ = m.shape
    flip = np.array([[-1, 0, 0, ni - 1], [0, -1, 0, nj - 1], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=float)
    p = _save_nifti(np.ascontiguousarray(m[::-1, ::-1]), _ras_affine() @ flip, tmp_path / "lps_mask.nii.gz")
    np.testing.assert_array_equal(read_mask(p, like=image).data, m)


# --------------------------------------------------------------------------- writing

def test_write_volume_round_trip_keeps_affine_and_codes(tmp_path):
    data = _blob_image()
    aff = _ras_affine()
    out = tmp_path / "sub" / "out.nii.gz"
    write_volume(Volume(data, aff), out)
    img = nib.load(str(out))
    assert int(img.header["sform_code"]) == 1 and int(img.header["qform_code"]) == 1
    np.testing.assert_allclose(img.get_sform(), aff, atol=1e-6)
    np.testing.assert_allclose(img.get_qform(), aff, atol=1e-5)
    back = read_volume(out)
    np.testing.assert_array_equal(back.data, data)
    np.testing.assert_allclose(back.affine, aff, atol=1e-5)
    mask = Volume(_mask_data(), aff)
    write_volume(mask, tmp_path / "mask.nii")
    assert nib.load(str(tmp_path / "mask.nii")).get_data_dtype() == np.uint8
    assert sorted(p.name for p in tmp_path.rglob("*") if p.is_file()) == ["mask.nii", "out.nii.gz"]
    with pytest.raises(InputError, match="NIfTI only"):
        write_volume(mask, tmp_path / "mask.mha")


# --------------------------------------------------------------------------- real data

def test_totalsegmentator_mr_reorients_to_ras_and_keeps_kidney_positions(shared_data):
    folder = shared_data / "totalsegmentator"
    image_path, seg_path = folder / "example_mr_sm.nii.gz", folder / "example_seg_mr.nii.gz"
    raw = nib.load(str(seg_path))
    assert nib.aff2axcodes(raw.affine) == ("L", "P", "S")
    raw_labels = np.asarray(raw.dataobj)
    volume = read_volume(image_path)
    assert volume.shape == (117, 91, 20)
    assert nib.aff2axcodes(volume.affine) == RAS
    np.testing.assert_allclose(np.diag(volume.affine)[:3], [3.0, 3.0, 3.0], atol=1e-4)
    # TotalSegmentator total_mr map: 2 = kidney_right, 3 = kidney_left (1 spleen, 5 liver).
    for label, side in ((2, +1), (3, -1)):
        mask = read_mask(seg_path, like=volume, label=label)
        ijk = np.argwhere(mask.data).mean(axis=0)
        centroid = volume.index_to_world(ijk)[0]
        raw_ijk = np.argwhere(raw_labels == label).mean(axis=0)
        raw_centroid = raw.affine[:3, :3] @ raw_ijk + raw.affine[:3, 3]
        assert np.linalg.norm(centroid - raw_centroid) < 1e-6
        assert int(mask.data.sum()) == int((raw_labels == label).sum())
        assert side * centroid[0] > 30.0  # right kidney at +x (patient right), left at -x
    liver = read_mask(seg_path, like=volume, label=5)
    assert volume.index_to_world(np.argwhere(liver.data).mean(axis=0))[0, 0] > 0  # liver on the right


def test_itk_formats_refuse_absurd_sizes_and_missing_data(tmp_path):
    # A MetaImage header claiming 2000^3 voxels, with no data behind it: refused from the header.
    header = tmp_path / "huge.mhd"
    header.write_text("ObjectType = Image\nNDims = 3\nDimSize = 2000 2000 2000\nElementType = MET_FLOAT\n"
                      "ElementSpacing = 1 1 1\nElementDataFile = huge.raw\n")
    with pytest.raises(InputError, match="downsample") as err:
        read_volume(header)
    assert "huge.mhd" in str(err.value)
    # A detached NRRD header whose data file is gone.
    nrrd = pytest.importorskip("nrrd")
    nrrd.write(str(tmp_path / "detached.nhdr"), _blob_image(),
               {"space": "left-posterior-superior", "space directions": np.eye(3), "space origin": np.zeros(3)})
    for data_file in tmp_path.glob("detached.raw*"):
        data_file.unlink()
    with pytest.raises(InputError, match="detached.nhdr"):
        read_volume(tmp_path / "detached.nhdr")
    # A 2-D MetaImage.
    sitk = pytest.importorskip("SimpleITK")
    sitk.WriteImage(sitk.GetImageFromArray(np.random.default_rng(0).random((9, 8)).astype(np.float32)),
                    str(tmp_path / "flat.mha"))
    with pytest.raises(InputError, match="not a 3-D volume"):
        read_volume(tmp_path / "flat.mha")
