"""Fuzzing `read_volume`: whatever the bytes, it returns a valid Volume or raises InputError."""
from __future__ import annotations

import gzip
import io
import warnings

import nibabel as nib
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from kidmesh.volume_io import read_volume
from foundation.errors import InputError

FUZZ = settings(max_examples=17, deadline=None, database=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])


def _valid_nifti_bytes() -> bytes:
    rng = np.random.default_rng(0)
    data = rng.normal(100, 20, (12, 10, 8)).astype(np.float32)
    img = nib.Nifti1Image(data, np.diag([1.5, 1.5, 3.0, 1.0]))
    buf = io.BytesIO()
    img.to_file_map({"image": nib.FileHolder(fileobj=buf), "header": nib.FileHolder(fileobj=buf)})
    return buf.getvalue()


VALID_NII = _valid_nifti_bytes()
VALID_NII_GZ = gzip.compress(VALID_NII)


def _check(path) -> None:
    """The property: a Volume that satisfies the reader's promises, or an InputError naming the file."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            v = read_volume(path)
        except InputError as err:
            assert path.name in str(err)
            return
    assert v.data.ndim == 3 and v.data.dtype == np.float32 and min(v.data.shape) >= 2
    assert np.isfinite(v.data).all() and v.data.min() < v.data.max()
    assert np.isfinite(v.affine).all() and (v.spacing_mm > 0).all()
    assert abs(np.linalg.det(v.affine[:3, :3])) > 0
    assert nib.aff2axcodes(v.affine) == ("R", "A", "S")


@FUZZ
@given(blob=st.binary(min_size=0, max_size=2000), suffix=st.sampled_from([".nii", ".nii.gz", ".mha", ".nrrd"]))
def test_random_bytes(tmp_path, blob, suffix):
    path = tmp_path / f"random{suffix}"
    path.write_bytes(blob)
    _check(path)


@FUZZ
@given(cut=st.integers(min_value=0, max_value=len(VALID_NII_GZ)))
def test_truncated_nifti_gz(tmp_path, cut):
    path = tmp_path / "truncated.nii.gz"
    path.write_bytes(VALID_NII_GZ[:cut])
    _check(path)


_PIXDIM = st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=32),
                    st.sampled_from([0.0, -1.0, -0.5, float("nan"), 1.0, 3.0]))


@FUZZ
@given(dims=st.lists(st.integers(min_value=-2, max_value=3000), min_size=1, max_size=5),
       pixdim=st.lists(_PIXDIM, min_size=3, max_size=3),
       sform_code=st.integers(0, 4), qform_code=st.integers(0, 4),
       datatype=st.sampled_from([2, 4, 8, 16, 64, 128, 256, 512, 768, 32, 1792, 9999]),
       flips=st.lists(st.tuples(st.integers(0, 351), st.integers(0, 255)), max_size=4),
       payload=st.integers(0, 5000))
def test_random_headers(tmp_path, dims, pixdim, sform_code, qform_code, datatype, flips, payload):
    raw = bytearray(VALID_NII[:352])
    header = np.frombuffer(bytes(raw[:348]), dtype=nib.Nifti1Header.template_dtype)[0].copy()
    dim = np.ones(8, dtype=np.int16)
    dim[0] = len(dims)
    dim[1:1 + len(dims)] = np.asarray(dims, dtype=np.int16)
    header["dim"] = dim
    header["pixdim"][1:4] = np.asarray(pixdim, dtype=np.float32)
    header["sform_code"], header["qform_code"] = sform_code, qform_code
    header["datatype"] = datatype
    raw[:348] = header.tobytes()
    for pos, value in flips:  # arbitrary byte corruption on top
        raw[pos] = value
    body = np.random.default_rng(payload).integers(0, 256, payload, dtype=np.uint8).tobytes()
    path = tmp_path / "header.nii"
    path.write_bytes(bytes(raw) + body)
    _check(path)


def test_fuzz_strategies_reach_both_outcomes(tmp_path):
    """Guard that the properties above are not vacuous: a valid file passes, a cut one fails."""
    (tmp_path / "ok.nii.gz").write_bytes(VALID_NII_GZ)
    assert read_volume(tmp_path / "ok.nii.gz").shape == (12, 10, 8)
    (tmp_path / "cut.nii.gz").write_bytes(VALID_NII_GZ[: len(VALID_NII_GZ) // 3])
    with pytest.raises(InputError):
        read_volume(tmp_path / "cut.nii.gz")
