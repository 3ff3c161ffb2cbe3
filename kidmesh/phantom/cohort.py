"""Synthetic MRU cohort with exact truth: hydronephrotic kidneys before and after pyeloplasty.

The clinical MRU behind the paper is not public, so KidMesh trains and is measured on this
cohort.  Each patient is one kidney whose collecting system (dilated pelvis by SFU grade 1-4,
2-4 major calyces with cupped / blunted / clubbed minor calyces, a narrowed UPJ, a curved
proximal ureter with a rounded end) is a smooth signed-distance field (`kidmesh.phantom.anatomy`
drawing the shapes of `kidmesh.phantom.shapes`; true surfaces by `kidmesh.phantom.true_surface`);
the post-operative stage has a smaller pelvis (APD -30..60 %) and a wide UPJ (4-6 mm), all else
equal.  Each stage is imaged as a T2-weighted MRU (`kidmesh.phantom.image`): bright urine,
intermediate parenchyma, dark fat-suppressed background, bright distractors (spinal canal,
bowel loops, sometimes a renal cyst), partial volume, bias field, Rician noise, random pose.
The two stages are separate scans: each has its own pose, field-of-view placement, contrast
and noise.  An optional second shape family (`family="hubmap"`) takes the calyx layout, pelvis
orientation and proximal ureter from the HuBMAP CCF Visible Human Female collecting systems
(CC BY 4.0; attribution in params.json), sized by grade like the synthetic family.

Python API
----------
    config = PhantomConfig(size=64, voxel_mm=2.0)             # validated: InputError if bad
    cases = make_patient(index=1, seed=0, config=config)       # {"pre": PhantomCase, "post": ...}
    case = cases["pre"]
    case.image            (nx, ny, nz) float32, voxel order of config.orientation (RAS or LPS)
    case.mask             (nx, ny, nz) uint8, 1 = urine fraction > 0.5 (partial-volume truth)
    case.urine_fraction   (nx, ny, nz) float32 partial-volume fraction of the collecting system
    case.labels           (nx, ny, nz) uint8 tissue at each voxel centre (names: params["image"]["labels"])
    case.affine           (4, 4) voxel index -> world RAS mm
    case.surface_vertices (V, 3) float64 world RAS mm;  case.surface_faces (F, 3) int64,
                          closed, outward wound, one component of genus 0 (checked)
    case.params           dict (what params.json holds)
    write_case(case, folder)                                   # the four files of one stage
    write_cohort(out_dir, n_patients, seed, config, split=(0.7, 0.2, 0.1)) -> Path(patients.tsv)

Other entry points: `accepted_anatomy(index, seed, config)` (the anatomy and its true surfaces
without images), `assign_splits(n, seed, split)`, `split_counts(n, split)`.

Determinism: patient k's anatomy depends only on (seed, k, grade, family, surface_mm), not on
the image settings; its images on (seed, k, stage) and the image settings; so patient k is the
same whatever N is, and rerunning writes the same bytes (NIfTI gzip streams carry no time
stamp; params.json carries no creation time, only the git commit of the code).  Indices are
1-based: patient k is `syn{k:04d}`.  Draws whose true surface is not one genus-0 component
are redrawn (attempt 1, 2, ...; `params["anatomy_attempt"]`).
"""
from __future__ import annotations

import functools
import gzip
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import nibabel as nib
import numpy as np

from foundation.atomic import atomic_directory
from foundation.errors import ComputationError, EnvironmentFailure, InputError
from foundation.geometry import signed_volume, surface_topology
from foundation.provenance import provenance
from foundation.values import positive_finite
from kidmesh.phantom.anatomy import GRADES, Anatomy, draw_anatomy
from kidmesh.phantom.curves import random_rotation
from kidmesh.phantom.image import Field, ImageGeometry, Tissue, synthesize
from kidmesh.phantom.reference_layouts import HUBMAP_ATTRIBUTION, HUBMAP_FILES, Template, load_hubmap_template
from kidmesh.phantom.shapes import Grid, Shape, render
from kidmesh.phantom.true_surface import field_on_grid, surface_from_field

STAGES = ("pre", "post")
FAMILIES = ("synthetic", "hubmap")
SPLITS = ("train", "val", "test")
PAPER_SPLIT = (0.7, 0.2, 0.1)          # 112 / 32 / 16 of 160 patients
MAX_ATTEMPTS = 40
BAND_FACTOR = 1.2                      # mixed voxel: centre within 1.2 half-diagonals of a boundary
# The collecting-system SDF grid is clamped to +-2.6 mm whatever the image: smooth unions of
# clamped children depend (slightly, near blends) on the clamp, so a fixed one keeps the truth
# a function of (seed, patient, surface_mm) only.  2.6 mm covers the mixed-voxel band up to
# 1 x 1 x 4 mm voxels; coarser voxels only sub-sample more voxels (still exact).
TRUTH_FAR_MM = 2.6


FILES = ("image.nii.gz", "mask.nii.gz", "surface_true.vtp", "params.json")


def band_far_mm(spacing: np.ndarray) -> float:
    """Distance (mm) within which tissue SDFs must be exact: the mixed-voxel band plus slack."""
    return max(1.0, BAND_FACTOR * 0.5 * float(np.linalg.norm(spacing)) + 0.3)


@dataclass(frozen=True)
class PhantomConfig:
    """Image settings of the cohort.

    size: voxels per in-plane axis (x, y); the field of view is size * voxel_mm on every axis.
    voxel_mm: in-plane voxel size (mm).  slice_mm: spacing (= thickness) along z, the
    superior-inferior axis (None: voxel_mm); the slice count keeps the field of view cubic.
    snr: urine signal / noise sigma (Rician).  orientation: voxel order written, RAS or LPS.
    supersample: sub-samples per smallest voxel edge for partial volume.  surface_mm: grid of
    the true surface.  pose_deg: largest random rotation of the scene.  grade: fix the SFU
    grade (1-4) or None to draw it per patient.  scale: output intensity of urine.
    family: "synthetic" (random calyx layout) or "hubmap" (the calyx layout, pelvis orientation
    and proximal ureter path of the HuBMAP CCF Visible Human Female collecting systems, CC BY
    4.0, read from `hubmap_dir`; sizes still by grade).
    """

    size: int = 128
    voxel_mm: float = 1.0
    slice_mm: float | None = None
    snr: float = 20.0
    orientation: str = "RAS"
    supersample: int = 3
    surface_mm: float = 0.4
    pose_deg: float = 15.0
    grade: int | None = None
    scale: float = 1000.0
    family: str = "synthetic"
    hubmap_dir: str | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.size, (int, np.integer)) or self.size < 16:
            raise InputError(f"size must be an integer of at least 16 voxels, got {self.size!r}")
        positive_finite(self.voxel_mm, "voxel size (mm)")
        if self.slice_mm is not None:
            positive_finite(self.slice_mm, "slice thickness (mm)")
        positive_finite(self.snr, "SNR")
        positive_finite(self.scale, "scale")
        if self.orientation not in ("RAS", "LPS"):
            raise InputError(f"orientation must be RAS or LPS, got {self.orientation!r}")
        if not isinstance(self.supersample, (int, np.integer)) or not 1 <= self.supersample <= 6:
            raise InputError(f"supersample must be an integer 1-6, got {self.supersample!r}")
        if not isinstance(self.surface_mm, (int, float)) or not 0.1 <= self.surface_mm <= 0.5:
            raise InputError(f"surface_mm must lie in [0.1, 0.5] mm (the UPJ can be 1 mm wide), "
                             f"got {self.surface_mm!r}")
        if not isinstance(self.pose_deg, (int, float)) or not 0 <= self.pose_deg <= 180:
            raise InputError(f"pose_deg must lie in [0, 180], got {self.pose_deg!r}")
        if self.grade is not None and self.grade not in GRADES:
            raise InputError(f"grade must be one of 1-4 (SFU) or None, got {self.grade!r}")
        if self.shape[2] < 8:
            raise InputError(f"only {self.shape[2]} slices of {self.slice_mm} mm fit the field of view "
                             f"({self.fov_mm:.0f} mm); use thinner slices or a larger size")
        if np.prod(self.shape) > 512 ** 3:
            raise InputError(f"image of {self.shape} voxels is too large (at most 512^3)")
        if self.family not in FAMILIES:
            raise InputError(f"shape family must be one of {', '.join(FAMILIES)}, got {self.family!r}")
        if self.family == "hubmap":
            if not self.hubmap_dir:
                raise InputError("the hubmap shape family needs the folder of the HuBMAP CCF ureter models "
                                 f"({', '.join(HUBMAP_FILES.values())})")
            for name in HUBMAP_FILES.values():
                if not (Path(self.hubmap_dir) / name).is_file():
                    raise InputError(f"HuBMAP model {name} not found", self.hubmap_dir)

    def templates(self) -> dict[str, Template] | None:
        """The reference layouts of the hubmap family (None for the synthetic family)."""
        if self.family != "hubmap":
            return None
        return {side: _template(str(Path(self.hubmap_dir) / name)) for side, name in HUBMAP_FILES.items()}

    @property
    def spacing(self) -> np.ndarray:
        return np.array([self.voxel_mm, self.voxel_mm, self.slice_mm or self.voxel_mm], dtype=np.float64)

    @property
    def fov_mm(self) -> float:
        return float(self.size * self.voxel_mm)

    @property
    def shape(self) -> tuple[int, int, int]:
        nz = int(round(self.fov_mm / (self.slice_mm or self.voxel_mm)))
        return (int(self.size), int(self.size), nz)


@functools.lru_cache(maxsize=4)
def _template(path: str) -> Template:
    try:
        return load_hubmap_template(path)
    except ValueError as err:
        raise InputError(str(err), path) from None


@dataclass
class PhantomCase:
    """One stage of one patient; arrays in the voxel order of the configured orientation."""

    patient: str
    stage: str
    image: np.ndarray
    mask: np.ndarray
    urine_fraction: np.ndarray
    affine: np.ndarray
    surface_vertices: np.ndarray
    surface_faces: np.ndarray
    labels: np.ndarray
    params: dict[str, Any] = field(default_factory=dict)


def patient_id(index: int) -> str:
    return f"syn{index:04d}"


def _rng(seed: int, index: int, purpose: int, stage: int = 0) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(index), int(purpose), int(stage)]))


@dataclass(frozen=True)
class BodyTruth:
    """One stage's exact collecting system in the body frame (before the scan's pose):
    SDF `values` (mm, clamped to +-far) on `grid`, and its marching-cubes surface `vertices`
    (V, 3) mm / `faces` (F, 3) with their `topology` (Euler characteristic, components, ...)."""

    grid: Grid
    values: np.ndarray
    vertices: np.ndarray
    faces: np.ndarray
    topology: dict[str, Any]
    far: float


def accepted_anatomy(index: int, seed: int, config: PhantomConfig) -> tuple[Anatomy, dict[str, BodyTruth]]:
    """Draw patient `index` and resample (attempt 1, 2, ...) until both stages' true surfaces
    are one closed, consistently wound component of genus 0 (Euler characteristic 2)."""
    rejected = []
    far_mm = TRUTH_FAR_MM
    for attempt in range(MAX_ATTEMPTS):
        anatomy = draw_anatomy(seed, index, attempt, config.grade, config.templates())
        truths = {}
        for name in STAGES:
            grid, values = field_on_grid(anatomy.stages[name].shape, config.surface_mm, far_mm)
            v, f = surface_from_field(grid, values)
            top = surface_topology(f, len(v))
            if not (top["euler"] == 2 and top["components"] == 1 and top["watertight"] and top["oriented"]):
                rejected.append(f"attempt {attempt} {name}: {top}")
                break
            truths[name] = BodyTruth(grid, values, v, f, top, far_mm)
        else:
            return anatomy, truths
    raise ComputationError(f"patient {patient_id(index)} (seed {seed}): no genus-0 single-component "
                           f"anatomy in {MAX_ATTEMPTS} draws; last: {rejected[-1]}")


def _bisect_surface(sample, start: np.ndarray, direction: np.ndarray, length: float) -> np.ndarray:
    """First point where the SDF changes sign along start + t * direction, t in [0, length]
    (start inside): located on a 0.05 mm ray sampling, then refined by linear interpolation."""
    t = np.arange(0.0, length + 0.05, 0.05)
    d = sample(start[None, :] + t[:, None] * direction[None, :])
    out = np.flatnonzero(d >= 0)
    if len(out) == 0 or out[0] == 0:
        return start + length * direction
    i = out[0]
    frac = d[i - 1] / (d[i - 1] - d[i])
    return start + (t[i - 1] + frac * (t[i] - t[i - 1])) * direction


def _tissues(anatomy: Anatomy, cs: Field, rotation: np.ndarray, translation: np.ndarray,
             fov_lo: np.ndarray, fov_hi: np.ndarray, spacing: np.ndarray,
             rng: np.random.Generator) -> list[Tissue]:
    """Tissues in priority order (collecting system first), other fields rendered in world."""
    far = band_far_mm(spacing)

    # World grids refine the voxel lattice by an integer factor per axis, so that the voxel
    # centres are grid nodes (read without interpolation); nodes at most 1 mm apart.
    q = np.ceil(spacing / min(1.0, float(spacing.min())) - 1e-9)
    h = spacing / q

    def world_field(shape: Shape) -> Field | None:
        moved = shape.transformed(rotation, translation)
        lo, hi = moved.bbox()
        lo = np.maximum(lo - far, fov_lo - far - spacing)
        hi = np.minimum(hi + far, fov_hi + far + spacing)
        if np.any(hi <= lo):
            return None
        lo = fov_lo + np.floor((lo - fov_lo) / spacing) * spacing     # on the voxel lattice
        grid = Grid.covering(lo, hi, h)
        return Field(grid, render(moved, grid, far), far, np.eye(3), np.zeros(3))

    tissues = [Tissue("urine", cs, 1.0, texture=0.02)]
    order = {"cyst": 0, "bowel": 1, "spinal_canal": 2, "vertebral_body": 3}
    for dis in sorted(anatomy.distractors, key=lambda d: order[d.kind]):
        f = world_field(dis.shape)
        if f is None:
            continue
        if dis.wall_mm > 0:
            tissues.append(Tissue(f"{dis.kind}_lumen", f, dis.intensity, texture=0.08, offset=dis.wall_mm))
            tissues.append(Tissue(f"{dis.kind}_wall", f, dis.wall_intensity, texture=0.1))
        else:
            tissues.append(Tissue(dis.kind, f, dis.intensity, texture=0.05 if dis.kind != "vertebral_body" else 0.2))
    kidney = world_field(anatomy.kidney)
    if kidney is not None:
        tissues.append(Tissue("parenchyma", kidney, float(rng.uniform(0.33, 0.45)), texture=0.1))
    return tissues


def _round(x: Any, nd: int = 4) -> Any:
    if isinstance(x, dict):
        return {k: _round(v, nd) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_round(v, nd) for v in x]
    if isinstance(x, np.ndarray):
        return _round(x.tolist(), nd)
    if isinstance(x, (np.floating, float)):
        return round(float(x), nd)
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    return x


def make_patient(index: int, seed: int, config: PhantomConfig) -> dict[str, PhantomCase]:
    """Both stages of patient `index` (1-based) of cohort `seed`: {"pre": ..., "post": ...}.

    Raises InputError if the field of view cannot hold the collecting system, ComputationError
    if no valid anatomy is found (does not happen with the built-in ranges)."""
    if not isinstance(index, (int, np.integer)) or index < 1:
        raise InputError(f"patient index must be a positive integer, got {index!r}")
    anatomy, truths = accepted_anatomy(index, seed, config)
    return {name: _make_stage(anatomy, truths[name], name, config) for name in STAGES}


def _make_stage(anatomy: Anatomy, truth: BodyTruth, name: str, config: PhantomConfig) -> PhantomCase:
    stage = anatomy.stages[name]
    rng = _rng(anatomy.seed, anatomy.index, 2, STAGES.index(name))
    spacing, shape = config.spacing, config.shape
    rotation = random_rotation(rng, config.pose_deg)
    scanner = rng.uniform(-40.0, 40.0, 3)            # where the kidney sits in scanner coordinates
    centre_body = 0.5 * (truth.vertices.min(axis=0) + truth.vertices.max(axis=0))
    translation = scanner - rotation @ centre_body

    def to_world(p: np.ndarray) -> np.ndarray:
        return np.asarray(p) @ rotation.T + translation

    verts = to_world(truth.vertices)
    extent = np.ptp(verts, axis=0)
    fov = np.asarray(shape) * spacing
    margin = 2.0 * spacing
    slack = fov - extent - 2 * margin
    pid = patient_id(anatomy.index)
    if np.any(slack < 0):
        raise InputError(f"the field of view {fov.round(1).tolist()} mm cannot hold the collecting system of "
                         f"{pid} {name} ({extent.round(1).tolist()} mm plus two voxels each side); "
                         "use a larger --size or --voxel-mm")
    shift = rng.uniform(-1.0, 1.0, 3) * np.minimum(slack / 2.0, 8.0)
    centre = 0.5 * (verts.min(axis=0) + verts.max(axis=0)) + shift
    origin = centre - 0.5 * (np.asarray(shape) - 1) * spacing
    geometry = ImageGeometry(shape, spacing, origin)
    cs = Field(truth.grid, truth.values, truth.far, rotation, translation)
    tissues = _tissues(anatomy, cs, rotation, translation, origin, geometry.upper(), spacing, rng)
    out = synthesize(geometry, tissues, background=float(rng.uniform(0.06, 0.1)), background_texture=0.5,
                     snr=config.snr, rng=rng, supersample=config.supersample,
                     bias_amplitude=float(rng.uniform(0.05, 0.2)), scale=config.scale,
                     band_factor=BAND_FACTOR)
    image, fraction, labels = out["image"], out["urine_fraction"], out["labels"]
    mask = (fraction > 0.5).astype(np.uint8)
    affine = geometry.affine()
    if config.orientation == "LPS":
        image, fraction, mask, labels = (a[::-1, ::-1, :].copy() for a in (image, fraction, mask, labels))
        flip = np.diag([-1.0, -1.0, 1.0, 1.0])
        flip[0, 3], flip[1, 3] = shape[0] - 1, shape[1] - 1
        affine = affine @ flip

    # Landmarks on the true surface (world mm), by ray casting in the body-frame truth field.
    def sample_body(points: np.ndarray) -> np.ndarray:
        return Field(truth.grid, truth.values, truth.far, np.eye(3), np.zeros(3)).sample(points)

    ureter_end = _bisect_surface(sample_body, stage.ureter_end_center, stage.ureter_end_direction,
                                 stage.ureter_radius_mm * 1.5 + 2.0)
    calyces = []
    for c in anatomy.calyces:
        tip = _bisect_surface(sample_body, c.end_center, c.direction, c.end_radius_mm + 2.0)
        calyces.append({"major": c.major, "tip_world_mm": to_world(tip), "direction": c.direction @ rotation.T,
                        "neck_diameter_mm": 2 * c.neck_radius_mm, "end_diameter_mm": 2 * c.end_radius_mm,
                        "end_shape": c.end_shape})
    volume_ml = signed_volume(truth.vertices, truth.faces) / 1000.0
    apd = 2.0 * float(stage.pelvis.radii[anatomy.parameters["pelvis_ap_axis"]])
    params: dict[str, Any] = {
        "patient": pid, "stage": name, "index": anatomy.index, "seed": anatomy.seed,
        "family": anatomy.parameters["family"],
        **({"template": anatomy.parameters["template"], "template_scale": anatomy.parameters["template_scale"],
            "template_attribution": HUBMAP_ATTRIBUTION} if "template" in anatomy.parameters else {}),
        "grade_sfu": anatomy.grade, "side": anatomy.side, "kidney_length_mm": anatomy.kidney_length_mm,
        "parenchyma_thickness_mm": anatomy.parenchyma_mm,
        "pelvis_apd_mm": apd, "pelvis_semi_axes_mm": stage.pelvis.radii,
        "pelvis_volume_mL": stage.pelvis.volume_mm3() / 1000.0,
        "pelvis_center_world_mm": to_world(stage.pelvis.center),
        "collecting_system_volume_mL": volume_ml,
        "upj_diameter_mm": 2 * stage.upj_radius_mm, "upj_center_world_mm": to_world(stage.upj_center),
        "ureter_diameter_mm": 2 * stage.ureter_radius_mm,
        "ureter_length_beyond_upj_mm": stage.ureter_length_mm,
        "ureter_end_world_mm": to_world(ureter_end), "ureter_end_direction": stage.ureter_end_direction @ rotation.T,
        "n_major_calyces": anatomy.n_major, "n_minor_calyces": len(calyces), "calyces": calyces,
        "distractors": sorted({d.kind for d in anatomy.distractors}),
        "anatomy_attempt": anatomy.attempt,
        "surface": {"n_vertices": len(verts), "n_faces": len(truth.faces), "resolution_mm": config.surface_mm,
                    "euler_characteristic": truth.topology["euler"], "components": truth.topology["components"],
                    "area_mm2": _area(verts, truth.faces)},
        "image": {"shape": list(shape), "voxel_size_mm": spacing, "orientation": config.orientation,
                  "affine": affine, "snr": config.snr, "noise_sigma": out["noise_sigma"],
                  "intensity_scale": config.scale, "supersample": config.supersample,
                  "urine_voxels": int(mask.sum()), "labels": ["background"] + [t.name for t in tissues]},
        "pose": {"rotation": rotation, "rotation_deg": float(np.rad2deg(np.arccos(
                     np.clip((np.trace(rotation) - 1) / 2, -1.0, 1.0)))), "translation_mm": translation},
        "units": {"length": "mm (world RAS)", "volume": "mL", "intensity": "arbitrary, urine = intensity_scale"},
    }
    return PhantomCase(pid, name, image, mask, fraction, affine, verts, truth.faces.copy(), labels,
                       _round(params, 5))


def _area(v: np.ndarray, f: np.ndarray) -> float:
    return float(0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1).sum())


# ------------------------------------------------------------------------------------------
# Files
def _nifti_bytes(data: np.ndarray, affine: np.ndarray) -> bytes:
    img = nib.Nifti1Image(data, affine)
    img.header.set_xyzt_units("mm")
    img.set_qform(affine, code=1)
    img.set_sform(affine, code=1)
    # gzip without file name or time stamp: the same array gives the same bytes.
    return gzip.compress(img.to_bytes(), compresslevel=6, mtime=0)


def write_case(case: PhantomCase, folder: str | Path, provenance_record: dict[str, Any] | None = None) -> None:
    """Write image.nii.gz, mask.nii.gz, surface_true.vtp and params.json into `folder`
    (expected to be a fresh temporary folder that the caller renames into place)."""
    import pyvista as pv        # late: it loads VTK, which only writing the surface file needs

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "image.nii.gz").write_bytes(_nifti_bytes(case.image.astype(np.float32), case.affine))
    (folder / "mask.nii.gz").write_bytes(_nifti_bytes(case.mask.astype(np.uint8), case.affine))
    faces = np.hstack([np.full((len(case.surface_faces), 1), 3, dtype=np.int64), case.surface_faces]).ravel()
    pv.PolyData(case.surface_vertices.astype(np.float64), faces).save(str(folder / "surface_true.vtp"), binary=True)
    params = dict(case.params)
    if provenance_record is not None:
        params["provenance"] = provenance_record
    (folder / "params.json").write_text(json.dumps(params, indent=1) + "\n", encoding="utf-8")


def split_counts(n: int, split: tuple[float, ...] | tuple[int, ...]) -> tuple[int, int, int]:
    """Patients per split (train, val, test) from three counts summing to n, or from three
    fractions summing to 1 (largest-remainder rounding)."""
    if len(split) != 3:
        raise InputError(f"split needs three values (train, val, test), got {list(split)}")
    values = [float(v) for v in split]
    if any(not math.isfinite(v) or v < 0 for v in values):
        raise InputError(f"split values must be non-negative, got {list(split)}")
    if all(float(v).is_integer() for v in values) and sum(values) == n:
        return tuple(int(v) for v in values)  # type: ignore[return-value]
    if abs(sum(values) - 1.0) < 1e-6:
        raw = [v * n for v in values]
        counts = [int(math.floor(r)) for r in raw]
        order = sorted(range(3), key=lambda i: (-(raw[i] - counts[i]), i))
        for i in order[: n - sum(counts)]:
            counts[i] += 1
        return tuple(counts)  # type: ignore[return-value]
    if all(float(v).is_integer() for v in values):
        raise InputError(f"split counts {[int(v) for v in values]} sum to {int(sum(values))}, "
                         f"not to the {n} patients")
    raise InputError(f"split fractions {values} must sum to 1")


def assign_splits(n: int, seed: int, split: tuple[float, ...] | tuple[int, ...] = PAPER_SPLIT) -> list[str]:
    """Split name of patients 1..n: a seeded random patient-level partition with the counts of
    `split_counts` (both stages of a patient always share it)."""
    counts = split_counts(n, split)
    names = np.array([s for s, c in zip(SPLITS, counts) for _ in range(c)])
    order = np.random.default_rng(np.random.SeedSequence([int(seed), 0, 3, n])).permutation(n)
    out = np.empty(n, dtype=object)
    out[order] = names
    return [str(s) for s in out]


def _check_out_dir(out_dir: Path) -> None:
    if out_dir.exists() and not out_dir.is_dir():
        raise InputError("the output exists and is not a folder", out_dir)
    # Empty folders (Snakemake pre-creates the output folders) are fine; files that are not a
    # previous cohort are the user's and are never replaced.
    if (out_dir.is_dir() and not (out_dir / "patients.tsv").is_file()
            and any(not p.is_dir() or p.is_symlink() for p in out_dir.rglob("*"))):
        raise InputError("the output folder holds files but no phantom cohort (patients.tsv); "
                         "refusing to replace it", out_dir)


def write_cohort(out_dir: str | Path, n_patients: int, seed: int, config: PhantomConfig,
                 split: tuple[float, ...] | tuple[int, ...] = PAPER_SPLIT, progress=None) -> Path:
    """Write the cohort to `out_dir` and return `out_dir/patients.tsv`.

    The whole cohort is built in a temporary sibling folder and renamed into place at the end,
    so a killed or failed run leaves no partial output; an existing cohort at `out_dir` is
    replaced only on success.  `progress(patient_id)` is called after each patient."""
    out_dir = Path(out_dir)
    if not isinstance(n_patients, (int, np.integer)) or n_patients < 1:
        raise InputError(f"the number of patients must be a positive integer, got {n_patients!r}")
    if not isinstance(seed, (int, np.integer)) or seed < 0:
        raise InputError(f"the seed must be a non-negative integer, got {seed!r}")
    splits = assign_splits(int(n_patients), int(seed), split)
    _check_out_dir(out_dir)
    parameters = {"patients": int(n_patients), "split": list(split), **{
        k: getattr(config, k) for k in ("size", "voxel_mm", "slice_mm", "snr", "orientation", "supersample",
                                        "surface_mm", "pose_deg", "grade", "scale", "family", "hubmap_dir")}}
    inputs = ({f"hubmap_{side}": Path(config.hubmap_dir) / name for side, name in HUBMAP_FILES.items()}
              if config.family == "hubmap" else None)
    record = provenance(inputs=inputs, parameters=parameters, seed=int(seed))
    record.pop("created_utc", None)          # reruns must reproduce the files byte for byte
    rows = ["patient\tstage\timage\tmask\tsurface_true\tsplit"]
    if out_dir.is_symlink():
        raise InputError("the output is a symbolic link; give the real folder", out_dir)
    try:
        with atomic_directory(out_dir) as tmp:
            for index in range(1, int(n_patients) + 1):
                cases = make_patient(index, int(seed), config)
                pid = patient_id(index)
                for name in STAGES:
                    write_case(cases[name], tmp / pid / name, record)
                    rows.append("\t".join([pid, name] + [f"{pid}/{name}/{f}" for f in FILES[:3]]
                                          + [splits[index - 1]]))
                if progress is not None:
                    progress(pid)
            (tmp / "patients.tsv").write_text("\n".join(rows) + "\n", encoding="utf-8")
            _publishable(tmp)
    except OSError as err:        # mkdtemp refused (read-only file system, ...)
        raise EnvironmentFailure(f"cannot write the cohort: {err.strerror or err}", out_dir) from err
    return out_dir / "patients.tsv"


def _publishable(folder: Path) -> None:
    """Give the temporary folder (created 0700) the permissions of an ordinary new folder."""
    mask = os.umask(0)
    os.umask(mask)
    os.chmod(folder, 0o777 & ~mask)
