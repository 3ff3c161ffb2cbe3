"""Read and write 3-D medical images as `Volume`s in world RAS millimetres.

Every reader returns the voxel array reoriented so that its axes run (as closely as the
image allows) along +R, +A, +S, together with the affine that maps a voxel index (i, j, k)
of that array to world RAS mm: ``world = affine @ [i, j, k, 1]``. The same anatomy therefore
has the same world position whatever the orientation the file was stored in (LPS DICOM
conversions, RAS NIfTI, oblique acquisitions). Formats:

* NIfTI-1/2 ``.nii``, ``.nii.gz`` (nibabel; sform if its code is set, else qform; a file
  with neither has no defined orientation and is refused),
* NRRD ``.nrrd``/``.nhdr`` and MetaImage ``.mha``/``.mhd`` (SimpleITK, whose LPS
  physical space is converted to RAS),
* DICOM: a folder holding a series (or one of its files), `kidmesh.dicom`; a folder with
  several series needs the SeriesInstanceUID of one (`series=`), else the error lists them.

Everything that is wrong with a file raises `InputError(problem, path)` naming the file,
before the voxel data are loaded where the header alone tells (size, dimensionality,
voxel size, affine), so that an absurdly large image never exhausts memory.
"""
from __future__ import annotations

import gzip
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import nibabel as nib
import numpy as np
from nibabel import orientations as nio

from foundation.atomic import atomic_file
from foundation.errors import InputError
from kidmesh import dicom

#: Largest image accepted by default (voxels, after squeezing): 512^3 float32 is 512 MiB.
MAX_VOXELS = 512 ** 3

_NIFTI_SUFFIXES = (".nii", ".nii.gz")
_ITK_SUFFIXES = (".nrrd", ".nhdr", ".mha", ".mhd")
_DICOM_SUFFIXES = (".dcm", ".ima")
_LPS_TO_RAS = np.diag([-1.0, -1.0, 1.0, 1.0])


@dataclass
class Volume:
    """A 3-D scalar image on a regular grid.

    data:   (I, J, K) array (float32 for images, uint8 0/1 for masks).
    affine: (4, 4) float64, voxel index (i, j, k, 1) -> world RAS mm.
    path:   the file it was read from, if any.
    """

    data: np.ndarray
    affine: np.ndarray
    path: str | None = field(default=None)

    def __post_init__(self) -> None:
        if np.ndim(self.data) != 3:
            raise ValueError(f"Volume data must be a 3-D array, got shape {np.shape(self.data)}")
        self.affine = np.asarray(self.affine, dtype=np.float64)
        if self.affine.shape != (4, 4):
            raise ValueError(f"Volume affine must be (4, 4), got {self.affine.shape}")

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(int(n) for n in self.data.shape)  # type: ignore[return-value]

    @property
    def spacing_mm(self) -> np.ndarray:
        """(3,) voxel size in mm along the array axes (column norms of the affine)."""
        return np.linalg.norm(self.affine[:3, :3], axis=0)

    def index_to_world(self, ijk: np.ndarray) -> np.ndarray:
        """(N, 3) voxel indices (may be fractional) -> (N, 3) world RAS mm."""
        ijk = np.asarray(ijk, dtype=np.float64).reshape(-1, 3)
        return ijk @ self.affine[:3, :3].T + self.affine[:3, 3]

    def world_to_index(self, xyz: np.ndarray) -> np.ndarray:
        """(N, 3) world RAS mm -> (N, 3) fractional voxel indices."""
        inv = np.linalg.inv(self.affine)
        xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
        return xyz @ inv[:3, :3].T + inv[:3, 3]

    def bounds_mm(self) -> tuple[np.ndarray, np.ndarray]:
        """World RAS (min, max) corners, each (3,), of the box spanned by the voxel centres."""
        corners = np.array(np.meshgrid(*[[0, n - 1] for n in self.shape], indexing="ij")).reshape(3, -1).T
        world = self.index_to_world(corners)
        return world.min(axis=0), world.max(axis=0)


# --------------------------------------------------------------------------- format readers

def _format_of(path: Path) -> str:
    name = path.name.lower()
    if name.endswith(_NIFTI_SUFFIXES):
        return "nifti"
    if name.endswith(_ITK_SUFFIXES):
        return "itk"
    if name.endswith(_DICOM_SUFFIXES):
        return "dicom"
    raise InputError("unsupported image format (expected .nii, .nii.gz, .nrrd, .nhdr, .mha or .mhd, "
                     "or a folder holding a DICOM series)", path)


def _check_geometry(shape: tuple[int, ...], affine: np.ndarray, path: Path, max_voxels: int) -> tuple[int, int, int]:
    """Validate the header's grid before any voxel is read; return the 3-D shape."""
    shape = tuple(int(n) for n in shape)
    if any(n < 0 for n in shape):
        raise InputError(f"negative image dimension in the header: {shape}", path)
    while len(shape) > 3 and shape[-1] == 1:
        shape = shape[:-1]
    if len(shape) > 3:
        raise InputError(f"this is a {len(shape)}-D image of shape {shape} (e.g. a time series or a "
                         "multi-channel image); extract one 3-D volume first", path)
    if len(shape) < 3 or min(shape) < 2:
        raise InputError(f"this is not a 3-D volume (shape {shape}): a 2-D image or a single slice "
                         "cannot be reconstructed in 3-D", path)
    n_voxels = int(np.prod(np.asarray(shape, dtype=np.float64)))
    if n_voxels > max_voxels:
        raise InputError(f"image of shape {shape} has {n_voxels} voxels, more than the limit of "
                         f"{max_voxels} ({round(max_voxels ** (1 / 3))}^3); downsample it first "
                         "(e.g. to 1 mm isotropic) or crop it around the kidney", path)
    affine = np.asarray(affine, dtype=np.float64)
    if affine.shape != (4, 4) or not np.isfinite(affine).all():
        raise InputError("the image affine (voxel-to-world transform) contains NaN or infinite values", path)
    spacing = np.linalg.norm(affine[:3, :3], axis=0)
    if not (spacing > 0).all():
        raise InputError(f"zero voxel size in the image geometry: spacing {spacing.tolist()} mm", path)
    # |det| equals the product of column norms for orthogonal axes; far smaller means
    # (nearly) collinear axes, i.e. a singular or degenerate affine.
    if abs(np.linalg.det(affine[:3, :3])) < 1e-6 * float(np.prod(spacing)):
        raise InputError("the image affine is singular (its voxel axes are collinear)", path)
    return shape[0], shape[1], shape[2]


def _read_nifti(path: Path, max_voxels: int) -> tuple[np.ndarray, np.ndarray]:
    try:
        img = nib.load(str(path))
    except FileNotFoundError:
        raise InputError("file not found", path) from None
    except (gzip.BadGzipFile, zlib.error, EOFError) as err:
        raise InputError(f"corrupt or truncated gzip stream: {err}", path) from None
    except Exception as err:  # nibabel raises many types for malformed headers
        raise InputError(f"not a readable NIfTI image: {type(err).__name__}: {err}", path) from None
    if not isinstance(img, (nib.Nifti1Image, nib.Nifti2Image)):
        raise InputError(f"not a NIfTI image (nibabel read it as {type(img).__name__})", path)
    header = img.header
    try:
        shape = header.get_data_shape()
        n_spatial = min(3, len(shape))
        # nibabel silently replaces a zero pixdim by 1 while loading; the unfixed header
        # tells the truth that must be refused.
        with nib.openers.ImageOpener(str(path)) as fobj:
            raw_header = type(header).from_fileobj(fobj, check=False)
        pixdim = np.asarray(raw_header["pixdim"][1:1 + n_spatial], dtype=np.float64)
        affine = img.affine
    except Exception as err:
        raise InputError(f"malformed NIfTI header: {type(err).__name__}: {err}", path) from None
    if not np.isfinite(pixdim).all() or (pixdim <= 0).any():
        raise InputError(f"invalid voxel size in the NIfTI header: pixdim {pixdim.tolist()} "
                         "(must be finite and positive)", path)
    if affine is None or (int(header["sform_code"]) == 0 and int(header["qform_code"]) == 0):
        # NIfTI "method 1" (pixdim only) leaves the orientation, and so left and right, unknown.
        raise InputError("the NIfTI header gives no orientation (sform_code = qform_code = 0), so "
                         "world positions and left/right are unknown; convert the scan again with "
                         "its orientation (e.g. dcm2niix from DICOM) or set the sform", path)
    shape3 = _check_geometry(shape, affine, path, max_voxels)
    if np.dtype(header.get_data_dtype()).kind not in "biuf":
        raise InputError(f"unsupported voxel type {header.get_data_dtype()} (expected a scalar "
                         "integer or floating-point image, not RGB or complex)", path)
    try:
        data = np.asanyarray(img.dataobj)
    except (gzip.BadGzipFile, zlib.error, EOFError) as err:
        raise InputError(f"corrupt or truncated gzip stream: {err}", path) from None
    except MemoryError:
        raise InputError(f"not enough memory to load an image of shape {shape}", path) from None
    except Exception as err:
        raise InputError(f"cannot read the voxel data (truncated or corrupt file?): "
                         f"{type(err).__name__}: {err}", path) from None
    return np.asarray(data).reshape(shape3), np.asarray(affine, dtype=np.float64)


def _read_itk(path: Path, max_voxels: int) -> tuple[np.ndarray, np.ndarray]:
    import SimpleITK as sitk   # late: a large library that only NRRD and MetaImage files need

    # ITK prints warnings about ignored metadata straight to stderr; our errors say enough.
    warning_display = sitk.ProcessObject.GetGlobalWarningDisplay()
    sitk.ProcessObject.SetGlobalWarningDisplay(False)
    try:
        return _read_itk_quiet(sitk, path, max_voxels)
    finally:
        sitk.ProcessObject.SetGlobalWarningDisplay(warning_display)


def _read_itk_quiet(sitk, path: Path, max_voxels: int) -> tuple[np.ndarray, np.ndarray]:
    reader = sitk.ImageFileReader()
    reader.SetFileName(str(path))
    try:
        reader.ReadImageInformation()
    except RuntimeError as err:
        first = str(err).strip().splitlines()
        raise InputError(f"not a readable NRRD/MetaImage file: {first[-1] if first else err}", path) from None
    if reader.GetNumberOfComponents() != 1:
        raise InputError(f"image has {reader.GetNumberOfComponents()} components per voxel (vector or "
                         "RGB image); a scalar image is needed", path)
    size = tuple(int(n) for n in reader.GetSize())
    dim = reader.GetDimension()
    spacing = np.asarray(reader.GetSpacing(), dtype=np.float64)
    if not np.isfinite(spacing).all() or (spacing[:3] <= 0).any():
        raise InputError(f"invalid voxel size {spacing.tolist()} (must be finite and positive)", path)
    if dim < 3:
        _check_geometry(size, np.eye(4), path, max_voxels)  # raises the 2-D message
    direction = np.asarray(reader.GetDirection(), dtype=np.float64).reshape(dim, dim)[:3, :3]
    origin = np.asarray(reader.GetOrigin(), dtype=np.float64)[:3]
    lps = np.eye(4)
    lps[:3, :3] = direction * spacing[:3]
    lps[:3, 3] = origin
    affine = _LPS_TO_RAS @ lps
    shape3 = _check_geometry(size, affine, path, max_voxels)
    try:
        image = reader.Execute()
        # SimpleITK arrays are indexed (z, y, x); transpose to the ITK index order (i, j, k).
        data = sitk.GetArrayViewFromImage(image)
    except RuntimeError as err:
        first = str(err).strip().splitlines()
        raise InputError(f"cannot read the voxel data (truncated or corrupt file?): "
                         f"{first[-1] if first else err}", path) from None
    except MemoryError:
        raise InputError(f"not enough memory to load an image of size {size}", path) from None
    data = np.asarray(data).reshape(tuple(reversed(size))).T.reshape(shape3)
    return np.array(data), affine


def _read_dicom(path: Path, max_voxels: int, series: str | None) -> tuple[np.ndarray, np.ndarray]:
    """A DICOM series (the folder `path`, or the series of the file `path`): geometry from the
    tags, checked before the pixels are read."""
    chosen = dicom.choose_series(path, series)
    size, lps = dicom.series_geometry(chosen)
    where = chosen.folder
    affine = _LPS_TO_RAS @ lps
    shape3 = _check_geometry(size, affine, where, max_voxels)
    try:
        data = dicom.read_series_pixels(chosen)
    except MemoryError:
        raise InputError(f"not enough memory to load an image of size {size}", where) from None
    if data.shape != shape3:
        raise InputError(f"series {chosen.uid}: the pixel data ({data.shape}) do not match the tags "
                         f"({shape3})", where)
    return data, affine


def _reorient_to_ras(data: np.ndarray, affine: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Permute/flip the voxel axes to the closest RAS orientation (no resampling), adjusting
    the affine so that every voxel keeps its world position."""
    ornt = nio.io_orientation(affine)
    if np.array_equal(ornt, nio.axcodes2ornt("RAS")):
        return np.ascontiguousarray(data), affine
    new_data = np.ascontiguousarray(nio.apply_orientation(data, ornt))
    new_affine = affine @ nio.inv_ornt_aff(ornt, data.shape)
    return new_data, new_affine


def _read_raw(path: str | Path, max_voxels: int, series: str | None = None) -> tuple[np.ndarray, np.ndarray, Path]:
    path = Path(path)
    if not path.exists():
        raise InputError("file not found", path)
    # a folder is a DICOM series, unless it is named like an image file (a mistake, not a series)
    if not path.is_file() and (not path.is_dir() or path.name.lower().endswith(_NIFTI_SUFFIXES + _ITK_SUFFIXES)):
        raise InputError("not a file", path)
    kind = "dicom" if path.is_dir() else _format_of(path)
    if series is not None and kind != "dicom":
        raise InputError("a series UID (--series) applies to DICOM input only, not to this file", path)
    if kind == "dicom":
        data, affine = _read_dicom(path, max_voxels, series)
    else:
        data, affine = (_read_nifti if kind == "nifti" else _read_itk)(path, max_voxels)
    if data.dtype.kind not in "biuf":
        raise InputError(f"unsupported voxel type {data.dtype} (expected a scalar image)", path)
    data, affine = _reorient_to_ras(data, affine)
    return data, affine, path


# --------------------------------------------------------------------------- public API

def read_volume(path: str | Path, max_voxels: int = MAX_VOXELS, series: str | None = None) -> Volume:
    """Read a 3-D intensity image as float32, reoriented to RAS.

    `path`: a file, or a folder holding a DICOM series; `series`: the SeriesInstanceUID of the
    series to read from a folder that holds several.
    Raises `InputError` naming `path` for: a missing file, an unsupported or corrupt file
    (truncated gzip, not an image), 2-D or real 4-D images (a trailing singleton 4th
    dimension is squeezed), more than `max_voxels` voxels (checked from the header before
    loading), zero/negative/NaN voxel sizes, a singular or non-finite affine, NaN or
    infinite intensities, and constant images; for DICOM, a folder without a series, several
    series and no `series`, an unknown `series`, and slices that are no regular grid.
    """
    data, affine, path = _read_raw(path, max_voxels, series)
    if data.dtype.kind == "f" and not np.isfinite(data).all():
        bad = int(np.count_nonzero(~np.isfinite(data)))
        raise InputError(f"{bad} voxels are NaN or infinite", path)
    with np.errstate(over="ignore"):
        values = data.astype(np.float32, copy=False)
    if not np.isfinite(values).all():
        raise InputError("intensities exceed the float32 range", path)
    lo, hi = float(values.min()), float(values.max())
    if lo == hi:
        raise InputError(f"all voxels have the same intensity ({lo:g}): not an image of anatomy", path)
    return Volume(data=np.ascontiguousarray(values), affine=affine, path=str(path))


def read_mask(path: str | Path, like: Volume | None = None, label: int | None = None,
              max_voxels: int = MAX_VOXELS) -> Volume:
    """Read a binary mask (uint8 0/1), reoriented to RAS.

    `label`: for a multi-label segmentation (e.g. TotalSegmentator's), the label value that
    becomes the foreground; without it the file must hold only 0 and 1.
    `like`: if given, the mask must lie on the same grid (shape and affine within 1e-3 mm
    after both are reoriented to RAS).
    Raises `InputError` naming `path` for non-integer or non-binary values (without
    `label`), a label absent from the file, an empty or all-foreground mask, a grid
    mismatch, and every reading problem of `read_volume`.
    """
    data, affine, path = _read_raw(path, max_voxels)
    if data.dtype.kind == "f":
        if not np.isfinite(data).all():
            raise InputError("the mask contains NaN or infinite values", path)
        if not np.array_equal(data, np.round(data)):
            raise InputError("the mask has non-integer values (a probability map?); threshold it into "
                             "a 0/1 mask first", path)
    values = np.unique(data)
    if label is None:
        if not np.isin(values, (0, 1)).all():
            shown = ", ".join(f"{v:g}" for v in values[:20]) + (", ..." if values.size > 20 else "")
            raise InputError(f"the mask is not binary (values {shown}); for a multi-label "
                             "segmentation choose the structure with label=<value> (--label)", path)
        mask = data == 1
    else:
        if not np.isin(label, values):
            shown = ", ".join(f"{v:g}" for v in values[:40])
            raise InputError(f"label {label} does not occur in the segmentation (labels present: {shown})", path)
        mask = data == label
    n_fg = int(np.count_nonzero(mask))
    if n_fg == 0:
        raise InputError("the mask is empty (no foreground voxel)", path)
    if n_fg == mask.size:
        raise InputError("the mask is foreground everywhere (no background voxel)", path)
    if like is not None:
        if tuple(mask.shape) != tuple(like.shape):
            raise InputError(f"the mask grid {mask.shape} does not match the image grid {like.shape}"
                             + (f" of {like.path}" if like.path else ""), path)
        if not np.allclose(affine, like.affine, rtol=0.0, atol=1e-3):
            raise InputError("the mask has the image's shape but not its voxel-to-world affine "
                             "(different origin, spacing or orientation)"
                             + (f" of {like.path}" if like.path else ""), path)
    return Volume(data=mask.astype(np.uint8), affine=affine, path=str(path))


def write_volume(volume: Volume, path: str | Path) -> None:
    """Write `volume` as NIfTI (.nii or .nii.gz, atomically), with sform and qform set to its
    affine (codes 1, scanner/aligned). Keeps the array's dtype (float32 images, uint8 masks)."""
    path = Path(path)
    if not path.name.lower().endswith(_NIFTI_SUFFIXES):
        raise InputError("write_volume writes NIfTI only: the file name must end in .nii or .nii.gz", path)
    data = np.asarray(volume.data)
    if data.ndim != 3:
        raise InputError(f"write_volume needs a 3-D array, got shape {data.shape}", path)
    if data.dtype == np.bool_:
        data = data.astype(np.uint8)
    affine = np.asarray(volume.affine, dtype=np.float64)
    img = nib.Nifti1Image(data, affine)
    img.header.set_data_dtype(data.dtype)
    img.set_sform(affine, code=1)
    img.set_qform(affine, code=1)
    img.header.set_xyzt_units(xyz="mm")
    with atomic_file(path) as tmp:
        nib.save(img, str(tmp))
