"""The patients sheet (patients.tsv): one row per patient and stage.

Columns: `patient`, `stage` (pre | post) and `image` (a file, or a folder holding a DICOM series)
are required; `series` (the DICOM SeriesInstanceUID to read from an image folder holding several),
`segmentation` (the user's own or corrected segmentation of the image, a 0/1 mask on its grid: the
workflow reconstructs from it instead of the image), `mask` and `surface_true` (references, to
measure the reconstruction), `split` (train | val | test), `center` ("x,y,z" world mm: overrides
the automatic kidney location), `side` (left | right: the patient's side of the hydronephrotic
kidney, where the automatic location looks), `outlet` ("x,y,z") and `inlets` ("x,y,z;x,y,z;...")
are optional.
Relative paths are relative to the sheet's folder. Every id is checked before it reaches a file name.
"""
from __future__ import annotations

import csv
import re
from dataclasses import dataclass, field
from pathlib import Path

from foundation.errors import InputError
from foundation.ids import check_patient_id, check_stage, resolve_input_path

REQUIRED = ("patient", "stage", "image")
OPTIONAL = ("mask", "surface_true", "split", "center", "outlet", "inlets", "segmentation", "series", "side")
SPLITS = ("train", "val", "test")
#: The patient's sides, as the `side` column and `--side` spell them.
SIDES = ("left", "right")
#: A DICOM UID: digits in dot-separated components, at most 64 characters (DICOM PS3.5, 9.1).
DICOM_UID = re.compile(r"^[0-9]+(\.[0-9]+)*$")


@dataclass(frozen=True)
class PatientRow:
    patient: str
    stage: str
    image: Path
    mask: Path | None = None
    surface_true: Path | None = None
    split: str | None = None
    center_mm: tuple[float, float, float] | None = None
    outlet_mm: tuple[float, float, float] | None = None
    inlets_mm: tuple[tuple[float, float, float], ...] = field(default_factory=tuple)
    segmentation: Path | None = None
    series: str | None = None
    side: str | None = None


def parse_point(text: str, what: str, source: str | Path) -> tuple[float, float, float]:
    """'x,y,z' in world mm -> a 3-tuple of finite floats."""
    parts = [p.strip() for p in text.split(",")]
    try:
        values = tuple(float(p) for p in parts)
    except ValueError:
        values = ()
    if len(values) != 3 or any(v != v or abs(v) == float("inf") for v in values):
        raise InputError(f"{what} must be three finite numbers 'x,y,z' in mm, found {text!r}", source)
    return values  # type: ignore[return-value]


def read_patients(path: str | Path) -> list[PatientRow]:
    """Read and check a patients sheet; raises InputError naming the sheet, row and problem."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError("patients sheet not found", path) from None
    except (OSError, UnicodeDecodeError) as err:
        raise InputError(f"cannot read the patients sheet ({err})", path) from None
    try:
        reader = csv.DictReader(text.splitlines(), delimiter="\t")
        header = list(reader.fieldnames or [])
        records = list(reader)
    except csv.Error as err:
        raise InputError(f"not a readable tab-separated sheet ({err})", path) from None
    return _parse_rows(path, records, header)


def _parse_rows(path: Path, records: list[dict], header: list[str]) -> list[PatientRow]:
    missing = [c for c in REQUIRED if c not in header]
    if missing:
        raise InputError(f"missing column(s) {', '.join(missing)} (tab-separated header expected)", path)
    unknown = [c for c in header if c not in REQUIRED + OPTIONAL]
    if unknown:
        raise InputError(f"unknown column(s) {', '.join(unknown)}", path)
    rows: list[PatientRow] = []
    seen: set[tuple[str, str]] = set()
    base = path.parent
    for line_no, raw in enumerate(records, start=2):
        where = f"{path} line {line_no}"
        cells = {k: (v or "").strip() for k, v in raw.items() if k is not None}
        if None in raw:
            raise InputError("more cells than columns", where)
        if not any(cells.values()):
            continue
        patient = check_patient_id(cells.get("patient", ""), where)
        stage = check_stage(cells.get("stage", ""), where)
        if (patient, stage) in seen:
            raise InputError(f"duplicate row for patient {patient} stage {stage}", where)
        seen.add((patient, stage))
        split = cells.get("split") or None
        if split is not None and split not in SPLITS:
            raise InputError(f"split must be one of {', '.join(SPLITS)}, found {split!r}", where)
        optional_path = {k: resolve_input_path(cells[k], base, where) if cells.get(k) else None
                         for k in ("mask", "surface_true", "segmentation")}
        series = cells.get("series") or None
        if series is not None and (len(series) > 64 or not DICOM_UID.match(series)):
            raise InputError(f"series must be a DICOM SeriesInstanceUID (digits and dots, at most 64), "
                             f"found {series!r}", where)
        side = cells.get("side") or None
        if side is not None and side not in SIDES:
            raise InputError(f"side must be one of {', '.join(SIDES)} (the patient's), found {side!r}", where)
        inlets = tuple(parse_point(p, "inlets", where) for p in cells.get("inlets", "").split(";") if p.strip())
        rows.append(PatientRow(
            patient=patient, stage=stage, image=resolve_input_path(cells.get("image", ""), base, where),
            mask=optional_path["mask"], surface_true=optional_path["surface_true"], split=split,
            center_mm=parse_point(cells["center"], "center", where) if cells.get("center") else None,
            outlet_mm=parse_point(cells["outlet"], "outlet", where) if cells.get("outlet") else None,
            inlets_mm=inlets, segmentation=optional_path["segmentation"], series=series, side=side))
    if not rows:
        raise InputError("the patients sheet has no rows", path)
    return rows
