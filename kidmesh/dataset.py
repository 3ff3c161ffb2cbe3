"""Training data: a patients sheet (patients.tsv with image, mask and split columns) -> cached
network crops -> augmented samples with their pseudo-gold meshes.

First crops are centred exactly as at inference time: on the row's `center` if the sheet gives
one, else on the automatic kidney locator (never on the ground-truth mask, which the network will
not have for a new patient). The second crops of a zoomed model (`kidmesh.second_crop`) frame the mask's
bounding box, as the first pass's segmentation frames it at inference; the shift and scale
augmentations stand for that segmentation's error. Each crop (image z-scored, mask on the same grid, transform) is
cached once as an npz under the run folder, keyed by the input files' size and mtime and the
crop parameters, so an epoch never re-reads NIfTI.

Splits are by patient: the sheet's `split` column if it has one (a patient in two splits is
an error), else a seeded 70/20/10 shuffle of the patients.
"""
from __future__ import annotations

import hashlib
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from foundation.atomic import atomic_file
from foundation.errors import ComputationError, InputError, KidMeshError
from foundation.patients import read_patients
from kidmesh.augment import augment
from kidmesh.locate import LOCATOR_CANDIDATES, locate_kidney_details
from kidmesh.losses import pseudo_gold
from kidmesh.preprocess import crop_mask, preprocess, zoom_constants
from kidmesh.second_crop import zoom_from_mask
from kidmesh.volume_io import read_mask, read_volume

SPLIT_FRACTIONS = (0.7, 0.2, 0.1)


@dataclass
class CropCase:
    """One cached crop. image (S, S, S) float32 z-scored; mask (S, S, S) uint8;
    index_to_world (4, 4) crop voxel index -> world RAS mm."""

    key: str
    patient: str
    stage: str
    split: str
    image: np.ndarray
    mask: np.ndarray
    index_to_world: np.ndarray

    @property
    def spacing_mm(self) -> float:
        """Voxel size of the crop (mm): the first crop's spacing, or a zoom crop's own."""
        return float(np.linalg.norm(np.asarray(self.index_to_world)[:3, 0]))


def assign_splits(rows, seed: int = 0, source: str | Path | None = None) -> dict[str, str]:
    """patient -> split, from the sheet or a seeded 70/20/10 patient-level shuffle."""
    given: dict[str, set[str]] = {}
    for r in rows:
        if r.split:
            given.setdefault(r.patient, set()).add(r.split)
    clash = sorted(p for p, s in given.items() if len(s) > 1)
    if clash:
        raise InputError(f"patient(s) {', '.join(clash)} appear in more than one split (the split must be "
                         "by patient, or pre/post scans of one child leak between train and test)", source)
    patients = sorted({r.patient for r in rows})
    if given and len(given) != len(patients):
        missing = sorted(set(patients) - set(given))
        raise InputError(f"the split column is empty for patient(s) {', '.join(missing[:10])}", source)
    if given:
        return {p: next(iter(s)) for p, s in given.items()}
    order = np.random.default_rng(seed).permutation(len(patients))
    n_train = int(round(SPLIT_FRACTIONS[0] * len(patients)))
    n_val = int(round(SPLIT_FRACTIONS[1] * len(patients)))
    names = ["train"] * n_train + ["val"] * n_val + ["test"] * (len(patients) - n_train - n_val)
    return {patients[i]: names[k] for k, i in enumerate(order)}


def _cache_key(row, size: int, voxel_mm: float, zoom: tuple[float, float] | None = None,
               zoom_normalization: str = "crop") -> str:
    parts = [str(size), repr(float(voxel_mm)), repr(row.center_mm)]
    if zoom is not None:
        parts += ["zoom", repr(float(zoom[0])), repr(float(zoom[1]))]
        if zoom_normalization != "crop":      # keys of "crop" caches stay what they were
            parts += [zoom_normalization]
    for p in (row.image, row.mask):
        st = Path(p).stat()
        parts += [str(Path(p).resolve()), str(st.st_size), str(st.st_mtime_ns)]
    return hashlib.sha1("|".join(parts).encode()).hexdigest()[:16]


def crop_case(row, size: int, voxel_mm: float, zoom: tuple[float, float] | None = None,
              zoom_normalization: str = "crop") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Read, crop and z-score one row's image and mask -> (image, mask, index_to_world).

    zoom (fill, min_mm): the second crop of a zoomed model (`kidmesh.second_crop`), framing the mask's
    bounding box; None: the first crop (centred as at inference). zoom_normalization other than
    "crop": the second crop takes the first crop's constants as inference does
    (`kidmesh.preprocess.zoom_constants`)."""
    volume = read_volume(row.image)
    mask = read_mask(row.mask, like=volume)
    center, spacing = (None if row.center_mm is None else np.asarray(row.center_mm)), voxel_mm
    constants = None
    if zoom is not None:
        box = zoom_from_mask(mask.data, mask.affine, size, zoom[0], zoom[1], voxel_mm)
        if box is None:
            raise ComputationError("the mask is empty: no collecting system to frame", row.mask)
        if zoom_normalization != "crop":
            constants = zoom_constants(zoom_normalization,
                                       preprocess(volume, spacing_mm=voxel_mm, size=size, center_mm=center).normalization)
        center, spacing = box.center_mm, box.spacing_mm
    pre = preprocess(volume, spacing_mm=spacing, size=size, center_mm=center, normalization=constants)
    cropped = crop_mask(mask, pre.transform)
    if cropped.sum() == 0:
        raise ComputationError("the mask lies outside the crop (the kidney locator found another structure?)",
                               row.image)
    return pre.array, cropped, np.asarray(pre.transform.index_to_world)


#: A locator candidate whose centre lies farther than this (mm) from every mask voxel is a
#: structure other than the system: its crops are hard negatives (`train.hard_negative_share`).
NEGATIVE_CLEARANCE_MM = 20.0


def negative_crops(row, size: int, voxel_mm: float, zoom: tuple[float, float] | None = None,
                   zoom_normalization: str = "crop") -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Crops centred on the kidney locator's other structures in one row's image: every distinct
    candidate the inference could try (`kidmesh.locate.LOCATOR_CANDIDATES`) whose centre lies more
    than NEGATIVE_CLEARANCE_MM from the mask -> [(image, mask, index_to_world)], the mask being
    the true system inside that crop (usually empty).

    Each structure gives its first crop (centred as the first pass on that candidate is) and,
    with zoom (fill, min_mm), a second crop on the same centre at a spacing drawn (seeded by the
    row) between min_mm and voxel_mm, the range of the zoom's own spacings, scaled as
    `zoom_normalization` says (`kidmesh.preprocess.zoom_constants`)."""
    volume = read_volume(row.image)
    mask = read_mask(row.mask, like=volume)
    inside = np.argwhere(mask.data > 0)
    if len(inside) == 0:
        raise ComputationError("the mask is empty: no collecting system to keep clear of", row.mask)
    system_mm = mask.index_to_world(inside.astype(np.float64))
    try:
        candidates = locate_kidney_details(volume).distinct[:LOCATOR_CANDIDATES]
    except ComputationError:
        return []
    rng = np.random.default_rng(int(_cache_key(row, size, voxel_mm, zoom), 16))   # same spacings either way
    out = []
    for cand in candidates:
        centre = np.asarray(cand.center_mm, dtype=np.float64)
        if np.sqrt(((system_mm - centre) ** 2).sum(axis=1).min()) <= NEGATIVE_CLEARANCE_MM:
            continue
        first = preprocess(volume, spacing_mm=voxel_mm, size=size, center_mm=centre)
        out.append((first.array, crop_mask(mask, first.transform), np.asarray(first.transform.index_to_world)))
        if zoom is not None:
            constants = zoom_constants(zoom_normalization, first.normalization)
            second = preprocess(volume, spacing_mm=float(rng.uniform(zoom[1], voxel_mm)), size=size,
                                center_mm=centre, normalization=constants)
            out.append((second.array, crop_mask(mask, second.transform), np.asarray(second.transform.index_to_world)))
    return out


def training_rows(sheet: str | Path, seed: int = 0, splits: tuple[str, ...] = ("train", "val")):
    """Read and check the whole patients sheet -> (rows with a mask in `splits`, patient -> split).

    Reads nothing but the sheet and the file system: every id, stage, split and path of the
    sheet is checked (foundation.patients), and the image and mask of every kept row must exist.
    InputError names the sheet (and line) or the missing file."""
    sheet = Path(sheet)
    rows = [r for r in read_patients(sheet) if r.mask is not None]
    if not rows:
        raise InputError("no row of the patients sheet has a mask: nothing to train on", sheet)
    split_of = assign_splits(rows, seed, sheet)
    rows = [r for r in rows if split_of[r.patient] in splits]
    for row in rows:
        for what, path in (("image", row.image), ("mask", row.mask)):
            if not path.exists():
                raise InputError(f"the {what} of patient {row.patient} ({row.stage}) in {sheet.name} is not found",
                                 path)
            if not path.is_file():
                raise InputError(f"the {what} of patient {row.patient} ({row.stage}) in {sheet.name} is not a file",
                                 path)
    return rows, split_of


@dataclass
class PreparedCases:
    """The crops of a sheet, computed or read from the cache, before anything is written:
    `store_cases` writes the new crops into the cache folder."""

    cases: list[CropCase]
    new: list[tuple[Path, CropCase]]
    failed: list[str]


def _read_cached(path: Path, key: str, row, split: str) -> CropCase | None:
    try:
        with np.load(path) as data:
            return CropCase(key, row.patient, row.stage, split, data["image"], data["mask"], data["index_to_world"])
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):
        return None     # a damaged cache entry (disk trouble, killed copy): crop the case again


def prepare_cases(rows, split_of: dict[str, str], cache_dir: str | Path, size: int, voxel_mm: float,
                  source: str | Path | None = None, log=print, zoom: tuple[float, float] | None = None,
                  zoom_normalization: str = "crop") -> PreparedCases:
    """Crop every row not in the cache (read-only: nothing is written). A row whose image or
    mask is not acceptable (unreadable, not binary, another grid than its image) raises that
    InputError, naming the file; a row whose crop fails (ComputationError) is reported through
    `log` and left out, and if more than 10 % fail that is a ComputationError naming `source`."""
    cache_dir = Path(cache_dir)
    cases, new, failed = [], [], []
    for row in rows:
        key = _cache_key(row, size, voxel_mm, zoom, zoom_normalization)
        path = cache_dir / f"{row.patient}_{row.stage}{'_zoom' if zoom else ''}_{key}.npz"
        case = _read_cached(path, key, row, split_of[row.patient]) if path.is_file() else None
        if case is None:
            try:
                image, mask, affine = crop_case(row, size, voxel_mm, zoom, zoom_normalization)
            except InputError:
                raise
            except KidMeshError as err:
                failed.append(f"{row.patient}/{row.stage}: {err}")
                continue
            case = CropCase(key, row.patient, row.stage, split_of[row.patient], image, mask, affine)
            new.append((path, case))
        cases.append(case)
    for message in failed:
        log(f"warning: left out {message}")
    if len(failed) > 0.1 * len(rows):
        raise ComputationError(f"{len(failed)} of {len(rows)} cases could not be cropped (see the warnings)", source)
    return PreparedCases(cases, new, failed)


def prepare_negatives(rows, split_of: dict[str, str], cache_dir: str | Path, size: int, voxel_mm: float,
                      zoom: tuple[float, float] | None = None, zoom_normalization: str = "crop") -> PreparedCases:
    """The hard-negative crops (`negative_crops`) of every row, computed or read from the cache
    (read-only; `store_cases` writes them): one cache file per row, holding its N >= 0 crops."""
    cache_dir = Path(cache_dir)
    cases, new = [], []
    for row in rows:
        key = hashlib.sha1(f"{_cache_key(row, size, voxel_mm, zoom, zoom_normalization)}|negatives|"
                           f"{NEGATIVE_CLEARANCE_MM!r}".encode()).hexdigest()[:16]
        path = cache_dir / f"{row.patient}_{row.stage}_negatives_{key}.npz"
        crops = _read_negatives(path) if path.is_file() else None
        if crops is None:
            crops = negative_crops(row, size, voxel_mm, zoom, zoom_normalization)
            new.append((path, crops))
        cases += [CropCase(f"{key}-{j}", row.patient, row.stage, split_of[row.patient], image, mask, affine)
                  for j, (image, mask, affine) in enumerate(crops)]
    return PreparedCases(cases, new, [])


def _read_negatives(path: Path) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]] | None:
    try:
        with np.load(path) as data:
            return list(zip(data["images"], data["masks"], data["index_to_world"]))
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):
        return None


def store_cases(prepared: PreparedCases) -> list[CropCase]:
    """Write the new crops of `prepare_cases` (or `prepare_negatives`) into their cache files
    (atomically); the cases."""
    for path, item in prepared.new:
        with atomic_file(path) as tmp, open(tmp, "wb") as fh:
            if isinstance(item, CropCase):
                np.savez_compressed(fh, image=item.image, mask=item.mask, index_to_world=item.index_to_world)
            else:           # a row's hard negatives, possibly none
                images, masks, affines = ([np.stack(part) for part in zip(*item)] if item else
                                          [np.zeros(0, np.float32), np.zeros(0, np.uint8), np.zeros(0)])
                np.savez_compressed(fh, images=images, masks=masks, index_to_world=affines)
    return prepared.cases


def load_cases(sheet: str | Path, cache_dir: str | Path, size: int, voxel_mm: float, seed: int = 0,
               log=print, splits: tuple[str, ...] = ("train", "val")) -> list[CropCase]:
    """The rows of the sheet with a mask in the given splits (training never reads the test
    split), cropped (cached): `training_rows`, `prepare_cases`, then `store_cases`."""
    rows, split_of = training_rows(sheet, seed, splits)
    return store_cases(prepare_cases(rows, split_of, cache_dir, size, voxel_mm, sheet, log))


@dataclass
class Sample:
    """A network-ready sample: image (1, S, S, S), mask (1, S, S, S) float, pseudo-gold mesh."""

    case: CropCase
    image: torch.Tensor
    mask: torch.Tensor
    gold_points: torch.Tensor
    gold_normals: torch.Tensor


def make_sample(case: CropCase, train_cfg=None, rng: np.random.Generator | None = None) -> Sample:
    """The case itself (rng None) or one random augmentation of it (mm-sized parameters at the
    case's own spacing), with its pseudo-gold mesh (marching cubes of the possibly augmented mask,
    unsmoothed, normalised coordinates)."""
    image, mask = case.image, case.mask
    if rng is not None and train_cfg is not None and train_cfg.augment:
        image, mask = augment(image, mask, case.spacing_mm, train_cfg, rng)
        if mask.sum() == 0 and case.mask.any():     # augmentation pushed the structure out
            image, mask = case.image, case.mask
    if mask.any():
        v, _, n = pseudo_gold(mask)
    else:                 # a hard negative: no structure, no pseudo-gold (FEM-only training)
        v = n = np.zeros((0, 3), dtype=np.float32)
    return Sample(case, torch.as_tensor(np.ascontiguousarray(image))[None], torch.as_tensor(mask, dtype=torch.float32)[None],
                  torch.as_tensor(v), torch.as_tensor(n))


def describe(cases: list[CropCase]) -> str:
    counts = {s: sum(c.split == s for c in cases) for s in ("train", "val", "test")}
    return ", ".join(f"{k} {v}" for k, v in counts.items())

