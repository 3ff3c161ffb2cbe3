"""Bad image files for `preprocess` and `reconstruct`.

Each builder writes one bad image into the case's folder and returns its path; `IMAGE_CASES`
pairs each with its description, the expected exit code and the pattern of the message.
"""
from __future__ import annotations

import gzip
import struct
import zlib
from collections.abc import Callable
from pathlib import Path

import nibabel as nib
import numpy as np

from reliability_assets import SHAPE, ellipsoid_volume, grid_affine, write_nifti

from .common import RNG_BYTES, Env, InputBuilder, absent, file_with, write_file


def _png_bytes() -> bytes:
    """A valid 4 x 4 greyscale PNG picture."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    raw = b"".join(b"\0" + bytes([x * 60 % 256 for x in range(4)]) for _ in range(4))
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", 4, 4, 8, 0, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b""))


PNG_BYTES = _png_bytes()


def _unchanged(array: np.ndarray) -> np.ndarray:
    return array


def image_variant(name: str, voxels: Callable[[np.ndarray], np.ndarray] = _unchanged,
                  affine: Callable[[np.ndarray], np.ndarray] = _unchanged, **header) -> InputBuilder:
    """A builder of the valid ellipsoid volume written as `name`, its voxels and (4, 4) affine passed
    through the given changes and `header` (pixdim, sform_code, qform_code) given to write_nifti."""
    def build(e: Env) -> Path:
        image, _, grid = ellipsoid_volume()
        return write_nifti(e.p(name), voxels(image), affine(grid.copy()), **header)
    return build


def _one_voxel(value: float) -> Callable[[np.ndarray], np.ndarray]:
    def change(a: np.ndarray) -> np.ndarray:
        a[3, 4, 5] = value
        return a
    return change


def _zero_third_axis(affine: np.ndarray) -> np.ndarray:
    affine[:3, 2] = 0.0
    return affine


def _third_axis_parallel_to_first(affine: np.ndarray) -> np.ndarray:
    affine[:3, 2] = affine[:3, 0]
    return affine


def _voxel_size(value: float) -> InputBuilder:
    return image_variant("voxelsize.nii.gz", pixdim=(value, 2.0, 2.0), qform_code=0)


def bad_truncated(e: Env) -> Path:
    valid = e.assets.image.read_bytes()
    return write_file(e.p("truncated.nii.gz"), valid[: len(valid) // 2])


def bad_gz_of_text(e: Env) -> Path:
    p = e.p("gzipped_text.nii.gz")
    with gzip.open(p, "wb") as fh:
        fh.write(b"this is not a NIfTI header at all\n" * 30)
    return p


def bad_folder(e: Env) -> Path:
    p = e.p("folder.nii.gz")
    p.mkdir()
    return p


def bad_huge_header(e: Env) -> Path:
    # 2048^3 float32 declared (32 GiB), 64 bytes present: must be refused from the header.
    return write_nifti(e.p("huge_header.nii.gz"), np.zeros(16, np.float32), grid_affine((2048,) * 3, 0.2),
                       shape=(2048, 2048, 2048), payload=bytes(64))


def bad_noise(e: Env) -> Path:
    rng = np.random.default_rng(7)
    noise = np.abs(100.0 + 30.0 * rng.standard_normal(SHAPE)).astype(np.float32)
    return write_nifti(e.p("noise.nii.gz"), noise, grid_affine())


def bad_rgb(e: Env) -> Path:
    rgb = np.zeros(SHAPE, dtype=[("R", "u1"), ("G", "u1"), ("B", "u1")])
    p = e.p("colour.nii.gz")
    nib.save(nib.Nifti1Image(rgb, grid_affine()), p)
    return p


ISOTROPIC_NO_QFORM = {"pixdim": (2.0, 2.0, 2.0), "qform_code": 0}
NRRD_WITHOUT_DATA = "NRRD0004\ntype: float\ndimension: 3\nsizes: 32 32\nencoding: raw\n\n"

IMAGE_CASES: list[tuple[str, str, InputBuilder, int, str]] = [
    # (id, description, builder, code, pattern)
    ("missing", "image file does not exist", absent("missing.nii.gz"), 2, r"not found"),
    ("empty", "empty file named .nii.gz", file_with("empty.nii.gz", b""), 2,
     r"corrupt|truncated|empty|not a readable"),
    ("truncated", "truncated .nii.gz (first half of a valid file)", bad_truncated, 2, r"truncated|corrupt"),
    ("random-gz", "random bytes named .nii.gz", file_with("random.nii.gz", RNG_BYTES), 2,
     r"corrupt|not a readable|gzip"),
    ("random-nii", "random bytes named .nii", file_with("random.nii", RNG_BYTES), 2,
     r"not a readable|malformed|header|corrupt"),
    ("png", "a PNG picture renamed .nii.gz", file_with("picture.nii.gz", PNG_BYTES), 2,
     r"corrupt|not a readable|gzip"),
    ("text", "a text note renamed .nii.gz",
     file_with("notes.nii.gz", "patient P001, MRU on 2024-03-01, see PACS\n" * 20), 2,
     r"corrupt|not a readable|gzip"),
    ("gz-text", "gzip of a text file named .nii.gz", bad_gz_of_text, 2, r"not a readable|header|corrupt"),
    ("folder", "a folder named .nii.gz", bad_folder, 2, r"not a file"),
    ("suffix", "unsupported suffix (.jpg)", file_with("scan.jpg", PNG_BYTES), 2, r"unsupported image format"),
    ("2d", "a 2-D image (one slice)", image_variant("slice2d.nii.gz", lambda a: a[:, :, 16].copy()), 2,
     r"not a 3-D|2-D"),
    ("4d", "a 4-D image (3 volumes)", image_variant("series4d.nii.gz", lambda a: np.stack([a, a, a], axis=-1)),
     2, r"4-D"),
    ("nan", "one NaN voxel", image_variant("nan.nii.gz", _one_voxel(np.nan)), 2, r"NaN"),
    ("inf", "one infinite voxel", image_variant("inf.nii.gz", _one_voxel(np.inf)), 2, r"infinite"),
    ("constant", "constant intensities", image_variant("constant.nii.gz", lambda a: np.full_like(a, 250.0)), 2,
     r"same intensity"),
    ("beyond-float32", "intensities of 1e300 (float64, beyond float32)",
     image_variant("huge_values.nii.gz", lambda a: a.astype(np.float64) * 1e300), 2, r"float32 range"),
    ("pixdim-zero", "zero voxel size (pixdim)", _voxel_size(0.0), 2, r"voxel size"),
    ("pixdim-negative", "negative voxel size (pixdim)", _voxel_size(-2.0), 2, r"voxel size"),
    ("pixdim-nan", "NaN voxel size (pixdim)", _voxel_size(np.nan), 2, r"voxel size"),
    ("affine-zero-axis", "sform with a zero axis (zero voxel size)",
     image_variant("flat_affine.nii.gz", affine=_zero_third_axis, **ISOTROPIC_NO_QFORM), 2,
     r"zero voxel size|singular"),
    ("affine-singular", "singular sform (two parallel axes)",
     image_variant("singular.nii.gz", affine=_third_axis_parallel_to_first, **ISOTROPIC_NO_QFORM), 2,
     r"singular"),
    ("no-orientation", "sform_code = qform_code = 0 (no orientation)",
     image_variant("no_orientation.nii.gz", sform_code=0, **ISOTROPIC_NO_QFORM), 2, r"orientation"),
    ("huge-header", "header declares 2048^3 voxels (32 GiB), 64 bytes of data", bad_huge_header, 2,
     r"more than the limit"),
    ("rgb", "RGB voxels", bad_rgb, 2, r"voxel type|RGB|components"),
    ("nrrd-header", "NRRD header with 2 sizes for 3 dimensions, no data", file_with("scan.nrrd", NRRD_WITHOUT_DATA),
     2, r"not a readable NRRD|cannot read"),
    ("noise", "pure noise, no bright kidney region", bad_noise, 3, r"no plausible"),
]
