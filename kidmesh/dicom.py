"""DICOM series in: the series of a folder, the choice of one, its voxels and world geometry.

A scanner exports MRU as a folder of DICOM files, often with several series in it (localisers,
T2 HASTE, a 3-D volume). `find_series` lists them with what a user needs to tell them apart
(description, orientation, slice thickness, slice count); `choose_series` takes the one named by
its SeriesInstanceUID, or the only one, and refuses otherwise with the list. `series_geometry`
builds the voxel-index -> world (LPS, mm) affine from the tags alone, before any pixel is read:
ImageOrientationPatient gives the row and column directions, PixelSpacing their steps, and the
ImagePositionPatient of the slices, sorted along the slice normal, the origin and the slice step
(the spacing between slice centres, not SliceThickness). The slices must form one regular grid:
same size and orientation, evenly spaced along the normal (no missing slice), no two at one
position (a second echo or time point), not sheared (gantry tilt). `read_series_pixels` then
reads the voxels (rescale slope and intercept applied). The same convention as dcm2niix's, so a
series and its dcm2niix NIfTI have the same world geometry. `kidmesh.volume_io` turns LPS to RAS.

Every problem raises `InputError` naming the folder.
"""
from __future__ import annotations

import contextlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from foundation.errors import InputError

#: Relative tolerance on the slice step and on the orientation of the slices of one series.
GRID_TOLERANCE = 1e-3

_TAGS = {"description": "0008|103e", "orientation": "0020|0037", "position": "0020|0032",
         "spacing": "0028|0030", "thickness": "0018|0050", "rows": "0028|0010", "columns": "0028|0011",
         "modality": "0008|0060", "samples": "0028|0002"}


@dataclass(frozen=True)
class DicomSeries:
    """One series of a folder: its UID, its files sorted along the slice normal, and the tags of
    its first file that describe it (orientation as the six direction cosines of row and column)."""

    folder: Path
    uid: str
    files: tuple[str, ...]
    description: str
    orientation: tuple[float, ...]
    slice_thickness_mm: float | None
    modality: str

    def summary(self) -> str:
        """One line for a listing: UID, description, slices, orientation, slice thickness."""
        thickness = "?" if self.slice_thickness_mm is None else f"{self.slice_thickness_mm:g} mm"
        return (f"{self.uid}: {self.description or '(no description)'}, {self.modality or 'modality ?'}, "
                f"{len(self.files)} slices, {orientation_name(self.orientation)}, slice thickness {thickness}")


def orientation_name(cosines: tuple[float, ...]) -> str:
    """'axial', 'coronal', 'sagittal' (slice normal within 10 degrees of an axis) or 'oblique',
    with the cosines as DICOM writes them."""
    text = "\\".join(f"{c:.3g}" for c in cosines)
    if len(cosines) != 6:
        return f"orientation unknown ({text or 'no ImageOrientationPatient'})"
    normal = np.cross(cosines[:3], cosines[3:])
    axis = int(np.argmax(np.abs(normal)))
    name = ("sagittal", "coronal", "axial")[axis] if abs(normal[axis]) > np.cos(np.radians(10)) else "oblique"
    return f"{name} ({text})"


@contextlib.contextmanager
def _quiet_itk() -> Iterator[object]:
    import SimpleITK as sitk   # late: a large library that only DICOM (and NRRD/MetaImage) input needs

    # ITK prints warnings about ignored metadata straight to stderr; our errors say enough.
    previous = sitk.ProcessObject.GetGlobalWarningDisplay()
    sitk.ProcessObject.SetGlobalWarningDisplay(False)
    try:
        yield sitk
    finally:
        sitk.ProcessObject.SetGlobalWarningDisplay(previous)


def _tags(sitk, file: str) -> dict[str, str]:
    reader = sitk.ImageFileReader()
    reader.SetFileName(file)
    reader.LoadPrivateTagsOff()
    try:
        reader.ReadImageInformation()
    except RuntimeError:
        return {}
    keys = set(reader.GetMetaDataKeys())
    return {name: reader.GetMetaData(tag).strip() for name, tag in _TAGS.items() if tag in keys}


def _numbers(text: str | None) -> tuple[float, ...]:
    try:
        return tuple(float(v) for v in (text or "").split("\\") if v.strip())
    except ValueError:
        return ()


def find_series(folder: str | Path) -> list[DicomSeries]:
    """Every DICOM series directly in `folder` (not in its subfolders). InputError when there is none."""
    folder = Path(folder)
    with _quiet_itk() as sitk:
        reader = sitk.ImageSeriesReader()
        uids = list(reader.GetGDCMSeriesIDs(str(folder)))
        if not uids:
            nested = any(p.is_dir() for p in folder.iterdir()) if folder.is_dir() else False
            raise InputError("no DICOM series in this folder" + (
                " (only in its subfolders: give the folder that holds the slice files)" if nested else
                ": expected a folder of DICOM files, or a .nii, .nii.gz, .nrrd, .nhdr, .mha or .mhd file"),
                folder)
        series = []
        for uid in uids:
            files = tuple(reader.GetGDCMSeriesFileNames(str(folder), uid))
            first = _tags(sitk, files[0])
            thickness = _numbers(first.get("thickness"))
            series.append(DicomSeries(folder, uid, files, first.get("description", ""),
                                      _numbers(first.get("orientation")), thickness[0] if thickness else None,
                                      first.get("modality", "")))
    return series


def choose_series(path: str | Path, uid: str | None = None) -> DicomSeries:
    """The series of the folder `path` (or of the folder of the DICOM file `path`, then the
    series holding that file) named by `uid`, or the only one. InputError listing the series
    when there are several and no `uid`, or when `uid` is not among them."""
    path = Path(path)
    folder = path.parent if path.is_file() else path
    found = find_series(folder)
    if path.is_file():
        found = [s for s in found if str(path) in s.files or path.name in {Path(f).name for f in s.files}]
        if not found:
            raise InputError("not a readable DICOM image file", path)
    listing = "\n".join(f"  - {s.summary()}" for s in found)
    if uid is not None:
        chosen = [s for s in found if s.uid == uid]
        if not chosen:
            raise InputError(f"no DICOM series with SeriesInstanceUID {uid}; the folder holds:\n{listing}", folder)
        return chosen[0]
    if len(found) > 1:
        raise InputError(f"the folder holds {len(found)} DICOM series; choose one with --series UID "
                         f"(or the patients sheet's series column):\n{listing}", folder)
    return found[0]


def series_geometry(series: DicomSeries) -> tuple[tuple[int, int, int], np.ndarray]:
    """(size (columns, rows, slices), (4, 4) voxel index (i, j, k) -> world LPS mm) from the tags
    of every file; InputError when the slices do not form one regular grid."""
    with _quiet_itk() as sitk:
        tags = [_tags(sitk, f) for f in series.files]
    where = series.folder
    if any(not t for t in tags):
        raise InputError(f"series {series.uid}: a file of the series cannot be read as DICOM", where)
    if any(t.get("samples", "1") not in ("", "1") for t in tags):
        raise InputError(f"series {series.uid} holds colour (RGB) images; a scalar MR series is needed", where)
    first = tags[0]
    cosines = np.asarray(_numbers(first.get("orientation")), dtype=np.float64)
    steps = _numbers(first.get("spacing"))
    if cosines.size != 6 or len(steps) != 2 or min(steps) <= 0:
        raise InputError(f"series {series.uid} lacks ImageOrientationPatient or PixelSpacing: its position "
                         "in the body is unknown", where)
    for t in tags[1:]:
        if (t.get("rows"), t.get("columns")) != (first.get("rows"), first.get("columns")) or \
                not np.allclose(_numbers(t.get("orientation")), cosines, atol=GRID_TOLERANCE):
            raise InputError(f"series {series.uid}: its slices differ in size or orientation (a localiser "
                             "or a mixed export?)", where)
    parsed = [_numbers(t.get("position")) for t in tags]
    if any(len(p) != 3 for p in parsed):
        raise InputError(f"series {series.uid}: a slice lacks ImagePositionPatient", where)
    positions = np.array(parsed, dtype=np.float64)
    row, column = cosines[:3], cosines[3:]
    normal = np.cross(row, column)
    step_k = _slice_step(series, positions, normal)
    affine = np.eye(4)
    # PixelSpacing is (between rows, between columns): the column index i moves along the row
    # direction by the column spacing, the row index j along the column direction.
    affine[:3, 0] = row * steps[1]
    affine[:3, 1] = column * steps[0]
    affine[:3, 2] = normal * step_k
    affine[:3, 3] = positions[0]
    return (int(first.get("columns", 0) or 0), int(first.get("rows", 0) or 0), len(tags)), affine


def _slice_step(series: DicomSeries, positions: np.ndarray, normal: np.ndarray) -> float:
    """The signed distance between consecutive slices along `normal`, checked to be constant."""
    where = series.folder
    if len(positions) < 2:
        return 1.0     # a single slice: `volume_io` refuses it as 2-D
    along = (positions - positions[0]) @ normal
    gaps = np.diff(along)
    if np.any(np.abs(gaps) < 1e-6 * max(1.0, float(np.ptp(along)))):
        raise InputError(f"series {series.uid}: several slices share one position (several echoes, "
                         "phases or time points in one series?); export one 3-D volume", where)
    step = float(np.mean(gaps))
    if np.any(np.abs(gaps - step) > GRID_TOLERANCE * abs(step) + 1e-4):
        raise InputError(f"series {series.uid}: the slices are not evenly spaced (steps "
                         f"{gaps.min():.4g} to {gaps.max():.4g} mm): missing slices?", where)
    lateral = positions - positions[0] - np.outer(along, normal)
    if np.abs(lateral).max() > GRID_TOLERANCE * abs(step) * len(positions) + 1e-3:
        raise InputError(f"series {series.uid}: the slices are sheared (gantry tilt); resample it first", where)
    return step


def read_series_pixels(series: DicomSeries) -> np.ndarray:
    """The voxels of `series` as an (I, J, K) array in the order of `series_geometry` (column,
    row, slice), rescale slope and intercept applied."""
    with _quiet_itk() as sitk:
        reader = sitk.ImageSeriesReader()
        reader.SetFileNames(list(series.files))
        try:
            image = reader.Execute()
        except RuntimeError as err:
            first = str(err).strip().splitlines()
            raise InputError(f"series {series.uid}: cannot read the pixel data "
                             f"({first[-1] if first else 'corrupt file?'})", series.folder) from None
        if image.GetNumberOfComponentsPerPixel() != 1:
            raise InputError(f"series {series.uid} has {image.GetNumberOfComponentsPerPixel()} components "
                             "per voxel; a scalar image is needed", series.folder)
        # SimpleITK arrays are indexed (slice, row, column); transpose to (column, row, slice).
        return np.asarray(sitk.GetArrayFromImage(image)).transpose(2, 1, 0)
