"""Write a volume as a DICOM series (one MR slice per file) with SimpleITK, for the tests of DICOM
input: the tags a scanner writes for the geometry (ImagePositionPatient per slice,
ImageOrientationPatient, PixelSpacing, SliceThickness, SpacingBetweenSlices) and the ones that
keep a series together for other readers (study/series UIDs and numbers, dates, manufacturer).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

LPS_FROM_RAS = np.diag([-1.0, -1.0, 1.0, 1.0])
UID_ROOT = "1.2.826.0.1.3680043.2.1125.99"


def write_dicom_series(folder: Path, data: np.ndarray, affine_ras: np.ndarray, *, series: int = 1,
                       description: str = "T2 HASTE coronal", skip_slices: tuple[int, ...] = ()) -> str:
    """Write `data` (I, J, K) int16-representable, on the voxel->RAS mm grid `affine_ras`, as one
    DICOM file per k-slice into `folder`; returns the SeriesInstanceUID. `skip_slices` leaves
    those slices out (a broken export)."""
    import SimpleITK as sitk   # late: only the DICOM tests need it

    folder.mkdir(parents=True, exist_ok=True)
    lps = LPS_FROM_RAS @ np.asarray(affine_ras, dtype=np.float64)
    spacing = np.linalg.norm(lps[:3, :3], axis=0)
    direction = lps[:3, :3] / spacing
    image = sitk.GetImageFromArray(np.round(data).astype(np.int16).transpose(2, 1, 0))
    image.SetSpacing(spacing.tolist())
    image.SetOrigin(lps[:3, 3].tolist())
    image.SetDirection(direction.ravel().tolist())
    series_uid, study_uid = f"{UID_ROOT}.{series}.1", f"{UID_ROOT}.0"
    common = {"0008|0060": "MR", "0008|0070": "KidMesh test", "0008|0016": "1.2.840.10008.5.1.4.1.1.4",
              "0010|0010": "PHANTOM^ONE", "0010|0020": "P001", "0020|000d": study_uid, "0020|000e": series_uid,
              "0020|0011": str(series), "0020|0012": "1", "0008|103e": description,
              "0008|0020": "20240101", "0008|0030": "120000", "0008|0021": "20240101", "0008|0031": "120000",
              "0020|0037": "\\".join(f"{c:.10g}" for c in (*direction[:, 0], *direction[:, 1])),
              "0018|0050": f"{spacing[2]:g}", "0018|0088": f"{spacing[2]:g}"}
    writer = sitk.ImageFileWriter()
    writer.KeepOriginalImageUIDOn()
    for k in range(data.shape[2]):
        if k in skip_slices:
            continue
        slice_image = image[:, :, k]
        position = image.TransformIndexToPhysicalPoint((0, 0, k))
        tags = {**common, "0020|0032": "\\".join(f"{c:.10g}" for c in position), "0020|0013": str(k + 1),
                "0008|0018": f"{series_uid}.{k + 1}"}
        for tag, value in tags.items():
            slice_image.SetMetaData(tag, value)
        writer.SetFileName(str(folder / f"s{series:02d}_{k:04d}.dcm"))
        writer.Execute(slice_image)
    return series_uid


def oblique(affine: np.ndarray, degrees: float = 20.0) -> np.ndarray:
    """`affine` turned by `degrees` about the world R axis (an oblique acquisition)."""
    t = np.radians(degrees)
    turn = np.eye(4)
    turn[1:3, 1:3] = [[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]]
    return turn @ np.asarray(affine, dtype=np.float64)
