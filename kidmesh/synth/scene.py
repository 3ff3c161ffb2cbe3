"""Whole-abdomen label scenes for domain-randomised training and the frozen stress cohort (issue 17).

A scene is one stage (pre | post) of one patient: a uint8 label volume (`kidmesh.synth.labels`)
of the whole abdominal cross-section, about 80-160 mm long around the kidneys, on an isotropic
RAS grid, with the exact truth of the target collecting system.  The target system and its
kidney are the phantom's (`kidmesh.phantom.cohort.accepted_anatomy`, placed by
`kidmesh.synth.kidneys`), the abdomen around them is drawn by `kidmesh.synth.organs`; images
are drawn from the labels by `kidmesh.synth.appearance`.

    scene = draw_scene(seed=0, index=1, stage="pre")             # TRAINING_SCENES, 1 mm voxels
    scene.labels            (X, Y, Z) uint8 indices of LABELS
    scene.urine_fraction    (X, Y, Z) float32 in [0, 1]; labels == URINE exactly where it is >= 0.5
    scene.affine            (4, 4) voxel index -> world RAS mm, axes along +R, +A, +S
    scene.system_vertices   (V, 3) world mm, scene.system_faces (F, 3): the exact target surface
    write_scene(scene, folder); read_scene(folder)
    write_scenes(out_dir, n_patients, seed, settings, spacing_mm)  -> out_dir / "scenes.tsv"

Painting order decides overlaps: body, fat, bowel, stomach, duodenum, liver, gallbladder,
spleen, muscles, wall, spine, vessels, arms, perirenal fat, kidneys, sinus fat, renal and
crossing vessels, cysts, contralateral urine, and the target urine last.

Determinism: everything is drawn from numpy Generators seeded by (seed, index, purpose), none
by the stage, so the same (seed, index, stage, settings, spacing) gives the same scene bit for
bit and the two stages of a patient share everything but the collecting system.  Before it is
scaled and placed, patient k's collecting system is the phantom cohort's patient k (same seed)
when the settings draw every grade of the synthetic family at the phantom's surface_mm.
"""
from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from foundation.atomic import atomic_directory
from foundation.errors import EnvironmentFailure, InputError
from foundation.geometry import face_volume_contributions
from foundation.json_file import read_json
from foundation.provenance import provenance
from kidmesh.phantom.anatomy import GRADES, Anatomy
from kidmesh.phantom.cohort import FAMILIES, STAGES, PhantomConfig, accepted_anatomy, assign_splits, patient_id
from kidmesh.phantom.reference_layouts import HUBMAP_ATTRIBUTION
from kidmesh.phantom.shapes import Grid
from kidmesh.surface_io import read_surface, write_surface
from kidmesh.synth.kidneys import (Kidney, draw_contralateral, draw_target, paint_kidneys, place_kidneys,
                                   urine_fraction)
from kidmesh.synth.labels import LABELS, URINE
from kidmesh.synth.organs import Body, Canvas, Intervals, KidneySite, draw_body, draw_from, paint_abdomen
from kidmesh.volume_io import Volume, read_volume, write_volume

FILES = ("labels.nii.gz", "urine_fraction.nii.gz", "surface_true.vtp", "params.json")
SPACING_MM = (0.5, 2.5)
MAX_VOXELS = 120_000_000
DEFAULT_HUBMAP_DIR = Path(__file__).resolve().parents[3] / "shared" / "data" / "hubmap-ccf"
# Generator purposes (after seed, index and the tag 17 that keeps them apart from the phantom's).
KIDNEY, CONTRALATERAL, BODY, PLACEMENT, FIELD_OF_VIEW, ORGANS, SURROUNDINGS, GRADE = range(8)


def _intervals(value: Any, what: str, lo: float, hi: float) -> None:
    try:
        pairs = [(float(a), float(b)) for a, b in value]
    except (TypeError, ValueError):
        raise InputError(f"{what} must be a list of (low, high) intervals, got {value!r}") from None
    if not pairs or not all(math.isfinite(a) and math.isfinite(b) and lo <= a <= b <= hi for a, b in pairs):
        raise InputError(f"{what}: every interval needs {lo:g} <= low <= high <= {hi:g}, got {value!r}")


def _probability(value: Any, what: str) -> None:
    if not isinstance(value, (int, float)) or not 0.0 <= value <= 1.0:
        raise InputError(f"{what} must be a probability in [0, 1], got {value!r}")


def _count_range(value: Any, what: str, most: int) -> None:
    if (not isinstance(value, tuple) or len(value) != 2 or not all(isinstance(n, int) for n in value)
            or not 0 <= value[0] <= value[1] <= most):
        raise InputError(f"{what} must be (low, high) integers with 0 <= low <= high <= {most}, got {value!r}")


@dataclass(frozen=True)
class SceneSettings:
    """Every range a scene draws from; validated on construction (InputError).

    Intervals are unions of closed intervals ((low, high), ...), drawn uniformly over their
    total length; counts are (low, high) inclusive integers.  Lengths in mm.
    family, hubmap_dir, surface_mm: the phantom shape family of the target system, the folder
    of the HuBMAP models (hubmap family only; checked when a scene is drawn) and the grid of
    its true surface.  grades: SFU grades of the target (all four: the phantom draws it, so
    the system is the phantom cohort's).  system_scale: isotropic scale of the target system
    and its kidney, drawn log-uniformly (cut so that the kidney is 35-150 mm long).  pelvis_exposure: kidney shift
    along its medial axis in units of the pelvis's medial reach (< 0 intrarenal, > 0.3
    extrarenal).  kink / narrowing / crossing_vessel probability: of a kinked ureter, a
    collapsed ureter segment, a vessel crossing the UPJ.  cysts: renal cysts of the target
    kidney, each touching the system with cyst_touching_probability.  contralateral_grades: SFU
    grades of the other kidney's system.  body_width_mm, body_depth_mm (within 0.6-0.95 of the
    width), subcutaneous_fat_mm (lateral; anterior and posterior vary around it): the body.
    bowel_loops, bowel_gas_probability (of a loop holding gas), touching_bowel_probability (of
    1-2 loops against each kidney), gallbladder_probability, stomach_fill (0 collapsed - 1
    distended), arm_probability (per side): the distractors.  fov_z_mm: length of the field of
    view along the body (longer where the kidneys need it).
    """

    name: str = "custom"
    family: str = "synthetic"
    hubmap_dir: str | None = None
    surface_mm: float = 0.4
    grades: tuple[int, ...] = GRADES
    system_scale: Intervals = ((0.5, 0.9), (1.1, 2.2))
    pelvis_exposure: Intervals = ((-0.5, 0.0), (0.3, 0.7))
    kink_probability: float = 0.15
    narrowing_probability: float = 0.15
    crossing_vessel_probability: float = 0.2
    cysts: tuple[int, int] = (0, 3)
    cyst_touching_probability: float = 0.3
    contralateral_grades: tuple[int, ...] = (1, 2)
    body_width_mm: Intervals = ((150.0, 240.0), (270.0, 320.0))
    body_depth_mm: Intervals = ((100.0, 230.0),)
    subcutaneous_fat_mm: Intervals = ((2.0, 12.0), (16.0, 25.0))
    bowel_loops: tuple[int, int] = (6, 14)
    bowel_gas_probability: float = 0.4
    touching_bowel_probability: float = 0.5
    gallbladder_probability: float = 0.6
    stomach_fill: Intervals = ((0.0, 0.7),)
    arm_probability: float = 0.5
    fov_z_mm: Intervals = ((80.0, 160.0),)

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise InputError(f"settings name must be a non-empty string, got {self.name!r}")
        if self.family not in FAMILIES:
            raise InputError(f"shape family must be one of {', '.join(FAMILIES)}, got {self.family!r}")
        if self.family == "hubmap" and not self.hubmap_dir:
            raise InputError("the hubmap shape family needs hubmap_dir, the folder of the HuBMAP CCF models")
        if not isinstance(self.surface_mm, (int, float)) or not 0.1 <= self.surface_mm <= 0.5:
            raise InputError(f"surface_mm must lie in [0.1, 0.5] mm, got {self.surface_mm!r}")
        for what in ("grades", "contralateral_grades"):
            value = getattr(self, what)
            if not isinstance(value, tuple) or not value or any(g not in GRADES for g in value):
                raise InputError(f"{what} must be a non-empty tuple of SFU grades 1-4, got {value!r}")
        for what, lo, hi in (("system_scale", 0.3, 3.0), ("pelvis_exposure", -1.0, 1.5),
                             ("body_width_mm", 120.0, 400.0), ("body_depth_mm", 80.0, 300.0),
                             ("subcutaneous_fat_mm", 1.0, 40.0), ("stomach_fill", 0.0, 1.0),
                             ("fov_z_mm", 40.0, 300.0)):
            _intervals(getattr(self, what), what, lo, hi)
        for what in ("kink_probability", "narrowing_probability", "crossing_vessel_probability",
                     "cyst_touching_probability", "bowel_gas_probability", "touching_bowel_probability",
                     "gallbladder_probability", "arm_probability"):
            _probability(getattr(self, what), what)
        _count_range(self.cysts, "cysts", 8)
        _count_range(self.bowel_loops, "bowel_loops", 40)

    def phantom_config(self, grade: int | None) -> PhantomConfig:
        """The phantom settings of the target system (InputError if the HuBMAP models are missing)."""
        return PhantomConfig(surface_mm=self.surface_mm, grade=grade, family=self.family, hubmap_dir=self.hubmap_dir)

    def as_json(self) -> dict[str, Any]:
        return json.loads(json.dumps(asdict(self)))


TRAINING_SCENES = SceneSettings(name="training")
"""What training draws: the synthetic family; system scale 0.5-0.9 or 1.1-2.2 (volumes from
under 1 mL to several hundred mL); intrarenal (exposure -0.5-0) or extrarenal (0.3-0.7)
pelves; 15 % kinked, 15 % collapsed ureter segments, 20 % crossing vessels; 0-3 cysts, 30 % of
them touching the system; a grade 1-2 contralateral system; body width 150-240 or 270-320 mm;
lateral subcutaneous fat 2-12 or 16-25 mm; 6-14 bowel loops, 40 % holding gas, 50 % chance of
loops against each kidney; gallbladder in 60 %; stomach filling 0-0.7; arms in 50 % per side."""

STRESS_SCENES = SceneSettings(
    name="stress", family="hubmap", hubmap_dir=str(DEFAULT_HUBMAP_DIR), system_scale=((0.9, 1.1),),
    pelvis_exposure=((0.0, 0.3), (0.7, 0.9)), kink_probability=0.4, narrowing_probability=0.4,
    crossing_vessel_probability=0.5, cysts=(4, 5), cyst_touching_probability=0.7, contralateral_grades=(3,),
    body_width_mm=((240.0, 270.0),), subcutaneous_fat_mm=((12.0, 16.0),), bowel_loops=(15, 20),
    bowel_gas_probability=0.2, touching_bowel_probability=0.8, gallbladder_probability=0.95,
    stomach_fill=((0.7, 1.0),), arm_probability=0.9)
"""The frozen stress cohort's settings, ranges training never draws: the hubmap family (real
collecting-system layouts; needs ../shared/data/hubmap-ccf beside the checkout, or another
hubmap_dir); system scale 0.9-1.1 (the band training leaves out); pelvis exposure 0-0.3
(hilar) or 0.7-0.9 (markedly extrarenal); body width 240-270 mm and lateral subcutaneous fat
12-16 mm (the held-out bands); 4-5 cysts, 70 % touching the system; a grade 3 contralateral
system (bilateral hydronephrosis: a second large bright system); 15-20 bowel loops, mostly
fluid-filled (gas 20 %), 80 % chance of loops against each kidney; gallbladder in 95 %; a
distended stomach (filling 0.7-1); kinks, collapsed segments (40 % each) and crossing vessels
(50 %) more often; arms in 90 % per side.  Same body depth and field-of-view ranges."""


@dataclass
class Scene:
    """One stage of one patient's abdomen (world RAS mm); see the module docstring."""

    labels: np.ndarray
    urine_fraction: np.ndarray
    affine: np.ndarray
    system_vertices: np.ndarray
    system_faces: np.ndarray
    kidney_centres_mm: dict[str, np.ndarray]
    system_centre_mm: np.ndarray
    params: dict[str, Any]


def _rng(seed: int, index: int, purpose: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(index), 17, int(purpose)]))


def _check_draw(seed: Any, index: Any, stage: Any, spacing_mm: Any) -> None:
    if not isinstance(seed, (int, np.integer)) or isinstance(seed, bool) or seed < 0:
        raise InputError(f"the seed must be a non-negative integer, got {seed!r}")
    if not isinstance(index, (int, np.integer)) or isinstance(index, bool) or index < 1:
        raise InputError(f"the patient index must be a positive integer, got {index!r}")
    if stage not in STAGES:
        raise InputError(f"stage must be one of {', '.join(STAGES)}, got {stage!r}")
    if not isinstance(spacing_mm, (int, float)) or not SPACING_MM[0] <= spacing_mm <= SPACING_MM[1]:
        raise InputError(f"the voxel spacing must lie in [{SPACING_MM[0]}, {SPACING_MM[1]}] mm, got {spacing_mm!r}")


def _field_of_view(body: Body, sites: dict[str, KidneySite], rng: np.random.Generator, lengths: Intervals,
                   spacing: float) -> Grid:
    """The whole body cross-section in x and y (with the drawn margins and arms), in z the
    kidneys and systems plus 5 mm, lengthened to a drawn length placed at random around them."""
    z_lo = min(s.lo[2] for s in sites.values()) - 5.0
    z_hi = max(s.hi[2] for s in sites.values()) + 5.0
    length = max(z_hi - z_lo, draw_from(rng, lengths))
    z0 = z_lo - rng.uniform(0.0, length - (z_hi - z_lo))
    # The kidneys lie inside the body; the min / max only guard a kidney pushed against the wall.
    lo_xy = np.minimum(body.fov_lo, np.min([s.lo[:2] for s in sites.values()], axis=0) - 5.0)
    hi_xy = np.maximum(body.fov_hi, np.max([s.hi[:2] for s in sites.values()], axis=0) + 5.0)
    lo = np.floor(np.r_[lo_xy, z0] / spacing) * spacing
    grid = Grid.covering(lo, np.r_[hi_xy, z0 + length], spacing)
    if np.prod(grid.shape) > MAX_VOXELS:
        raise InputError(f"a scene of {grid.shape} voxels is too large (at most {MAX_VOXELS}); use a coarser spacing")
    return grid


def _volume_centroid(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Centroid (3,) of the solid bounded by a closed outward surface (tetrahedra on the origin)."""
    c = v.mean(axis=0)
    vol = face_volume_contributions(v, f, c)
    return c + (vol[:, None] * (v[f[:, 0]] + v[f[:, 1]] + v[f[:, 2]] - 3 * c)).sum(axis=0) / (4.0 * vol.sum())


def draw_scene(seed: int, index: int, stage: str, settings: SceneSettings = TRAINING_SCENES,
               spacing_mm: float = 1.0) -> Scene:
    """Stage `stage` of patient `index` (1-based) of cohort `seed` on a grid of `spacing_mm`.

    Raises InputError for bad arguments, a missing HuBMAP folder or a spacing too coarse for
    the drawn system scale (the truth field must reach half a voxel)."""
    _check_draw(seed, index, stage, spacing_mm)
    if not isinstance(settings, SceneSettings):
        raise InputError(f"settings must be a SceneSettings, got {type(settings).__name__}")
    h = float(spacing_mm)
    grade = None if tuple(sorted(settings.grades)) == GRADES else int(_rng(seed, index, GRADE).choice(settings.grades))
    anatomy, truths = accepted_anatomy(int(index), int(seed), settings.phantom_config(grade))
    target = draw_target(anatomy, truths, _rng(seed, index, KIDNEY), scales=settings.system_scale,
                         exposures=settings.pelvis_exposure, kink_probability=settings.kink_probability,
                         narrowing_probability=settings.narrowing_probability, surface_mm=settings.surface_mm)
    finest = 2.0 * target.truths[stage].far * target.placement.scale
    if finest < h:
        raise InputError(f"a spacing of {h:g} mm is too coarse for the drawn system scale "
                         f"{target.placement.scale:.2f}; use at most {finest:.2f} mm")
    other = draw_contralateral(target, _rng(seed, index, CONTRALATERAL), settings.contralateral_grades, int(index))
    kidneys = {k.side: k for k in (target, other)}
    kidneys = {side: kidneys[side] for side in ("right", "left")}
    extents = [k.world_extent() for k in kidneys.values()]
    body = draw_body(_rng(seed, index, BODY), settings.body_width_mm, settings.body_depth_mm,
                     settings.subcutaneous_fat_mm, settings.arm_probability,
                     max(float(hi[0] - lo[0]) for lo, hi in extents), max(float(hi[1] - lo[1]) for lo, hi in extents))
    kidneys = place_kidneys(body, kidneys, _rng(seed, index, PLACEMENT))
    target = kidneys[target.side]
    sites = {side: k.site() for side, k in kidneys.items()}
    grid = _field_of_view(body, sites, _rng(seed, index, FIELD_OF_VIEW), settings.fov_z_mm, h)
    canvas = Canvas.empty(grid)
    organs = paint_abdomen(canvas, body, sites, _rng(seed, index, ORGANS), bowel_loops=settings.bowel_loops,
                           gas_probability=settings.bowel_gas_probability,
                           gallbladder_probability=settings.gallbladder_probability, stomach_fill=settings.stomach_fill)
    fraction = urine_fraction(grid, target, stage)
    system = fraction >= 0.5
    everywhere = tuple(slice(0, n) for n in grid.shape)
    around = paint_kidneys(canvas, body, kidneys, target.side, (everywhere, system), _rng(seed, index, SURROUNDINGS),
                           cysts=settings.cysts, cyst_touching_probability=settings.cyst_touching_probability,
                           crossing_vessel_probability=settings.crossing_vessel_probability,
                           touching_bowel_probability=settings.touching_bowel_probability,
                           gas_probability=settings.bowel_gas_probability)
    canvas.labels[system] = URINE
    truth = target.truths[stage]
    vertices = target.placement.points(truth.vertices)
    centres = {k: np.asarray(v, dtype=np.float64) for k, v in around.pop("kidney_centres_mm").items()}
    scene = Scene(canvas.labels, fraction, _affine(grid), vertices, truth.faces.copy(), centres,
                  _volume_centroid(vertices, truth.faces), {})
    scene.params = _params(scene, int(seed), int(index), stage, settings, anatomy, target, other, body, organs, around)
    return scene


def _affine(grid: Grid) -> np.ndarray:
    a = np.diag(np.r_[grid.spacing, 1.0])
    a[:3, 3] = grid.origin
    return a


def _json_ready(value: Any) -> Any:
    """`value` with numpy arrays and scalars as plain lists and numbers."""
    return json.loads(json.dumps(value, default=lambda x: x.tolist() if hasattr(x, "tolist") else str(x)))


def _calyx_tips(anatomy: Anatomy, target: Kidney, vertices: np.ndarray, faces: np.ndarray) -> list[dict[str, Any]]:
    """Each minor calyx's end on the world surface (vertices (n, 3) mm, faces (m, 3)): where a
    ray from its end sphere's centre along its direction first leaves the surface (the bottom
    of a cup's papilla dent), as the phantom cohort records it; the sphere's apex where no
    ray hit is found."""
    import trimesh

    mesh = trimesh.Trimesh(vertices, faces, process=False)
    out = []
    for c in anatomy.calyces:  # 2-16 calyces, one ray each
        origin = target.placement.points(c.end_center)
        direction = target.placement.direction(c.direction)
        hits, _, _ = mesh.ray.intersects_location(origin[None], direction[None])
        ahead = hits[(hits - origin) @ direction > 0] if len(hits) else hits
        tip = (ahead[np.argmin(np.linalg.norm(ahead - origin, axis=1))] if len(ahead)
               else origin + c.end_radius_mm * target.placement.scale * direction)
        out.append({"major": c.major, "tip_world_mm": np.round(tip, 3), "direction": np.round(direction, 5),
                    "end_shape": c.end_shape,
                    "end_diameter_mm": round(2.0 * c.end_radius_mm * target.placement.scale, 3)})
    return out


def _params(scene: Scene, seed: int, index: int, stage: str, settings: SceneSettings, anatomy: Anatomy,
            target: Kidney, other: Kidney, body: Body, organs: dict[str, Any], around: dict[str, Any]) -> dict[str, Any]:
    """What was drawn, JSON-ready (lengths world mm, volumes mL)."""
    counts = np.bincount(scene.labels.ravel(), minlength=len(LABELS))
    volume_ml = float(face_volume_contributions(scene.system_vertices, scene.system_faces).sum()) / 1000.0
    hubmap = ({"template": anatomy.parameters["template"], "template_attribution": HUBMAP_ATTRIBUTION}
              if "template" in anatomy.parameters else {})
    return _json_ready({
        "patient": patient_id(index), "index": index, "seed": seed, "stage": stage, "settings": settings.name,
        "spacing_mm": float(scene.affine[0, 0]), "shape": list(scene.labels.shape), "affine": scene.affine,
        "labels": list(LABELS),
        "target": {"side": target.side, "grade_sfu": anatomy.grade, "family": anatomy.parameters["family"], **hubmap,
                   "anatomy_attempt": anatomy.attempt, "system_volume_mL": round(volume_ml, 4),
                   "system_centre_mm": np.round(scene.system_centre_mm, 3),
                   "kidney_centre_mm": np.round(scene.kidney_centres_mm["target"], 3), **target.record,
                   "calyces": _calyx_tips(anatomy, target, scene.system_vertices, scene.system_faces)},
        "contralateral": {"side": other.side, **other.record,
                          "kidney_centre_mm": np.round(scene.kidney_centres_mm["contralateral"], 3)},
        "body": body.params(), "organs": {**organs, **around},
        "present": [name for name, n in zip(LABELS, counts) if n > 0],
        "label_voxels": {name: int(n) for name, n in zip(LABELS, counts)},
        "settings_values": settings.as_json(),
        "units": {"length": "mm (world RAS)", "volume": "mL"},
    })


# ------------------------------------------------------------------------------------------
# Files

def write_scene(scene: Scene, folder: str | Path, provenance_record: dict[str, Any] | None = None) -> None:
    """Write labels.nii.gz (uint8), urine_fraction.nii.gz (uint8, fraction x 255), surface_true.vtp
    and params.json into `folder`, atomically (a temporary folder renamed into place)."""
    folder = Path(folder)
    with atomic_directory(folder) as tmp:
        write_volume(Volume(scene.labels.astype(np.uint8), scene.affine), tmp / FILES[0])
        quantised = np.rint(scene.urine_fraction.astype(np.float64) * 255.0).astype(np.uint8)
        write_volume(Volume(quantised, scene.affine), tmp / FILES[1])
        write_surface(tmp / FILES[2], scene.system_vertices, scene.system_faces)
        params = dict(scene.params)
        if provenance_record is not None:
            params["provenance"] = provenance_record
        (tmp / FILES[3]).write_text(json.dumps(params, indent=1) + "\n", encoding="utf-8")


def read_scene(folder: str | Path) -> Scene:
    """A scene written by `write_scene` (the urine fraction quantised to 1/255)."""
    folder = Path(folder)
    labels = read_volume(folder / FILES[0])
    fraction = read_volume(folder / FILES[1])
    if labels.shape != fraction.shape or not np.allclose(labels.affine, fraction.affine, atol=1e-4):
        raise InputError("labels.nii.gz and urine_fraction.nii.gz are not on the same grid", folder)
    values = labels.data
    if np.any(values != np.rint(values)) or values.min() < 0 or values.max() >= len(LABELS):
        raise InputError(f"labels.nii.gz holds values outside the label table 0-{len(LABELS) - 1}", folder)
    surface = read_surface(folder / FILES[2])
    params = read_json(folder / FILES[3], "the scene's params.json", "written by kidmesh synth")
    try:
        centres = {k: np.asarray(params[k]["kidney_centre_mm"], dtype=np.float64) for k in ("target", "contralateral")}
        centre = np.asarray(params["target"]["system_centre_mm"], dtype=np.float64)
    except (KeyError, TypeError, ValueError):
        raise InputError("params.json lacks the kidney and system centres of a scene", folder / FILES[3]) from None
    return Scene(values.astype(np.uint8), (fraction.data / np.float32(255.0)).astype(np.float32), labels.affine,
                 surface.vertices, surface.faces, centres, centre, params)


def _check_out_dir(out_dir: Path) -> None:
    if out_dir.is_symlink():
        raise InputError("the output is a symbolic link; give the real folder", out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise InputError("the output exists and is not a folder", out_dir)
    if (out_dir.is_dir() and not (out_dir / "scenes.tsv").is_file()
            and any(not p.is_dir() or p.is_symlink() for p in out_dir.rglob("*"))):
        raise InputError("the output folder holds files but no scene cohort (scenes.tsv); refusing to replace it",
                         out_dir)


def write_scenes(out_dir: str | Path, n_patients: int, seed: int, settings: SceneSettings = TRAINING_SCENES,
                 spacing_mm: float = 1.0, progress=None) -> Path:
    """Write both stages of patients 1..n_patients to out_dir/<patient>/<stage>/ and the sheet
    out_dir/scenes.tsv (patient, stage, split, folder; splits as `assign_splits` gives them);
    built in a temporary folder renamed into place.  `progress(patient_id)` after each patient."""
    out_dir = Path(out_dir)
    if not isinstance(n_patients, (int, np.integer)) or n_patients < 1:
        raise InputError(f"the number of patients must be a positive integer, got {n_patients!r}")
    _check_draw(seed, 1, STAGES[0], spacing_mm)
    _check_out_dir(out_dir)
    if settings.family == "hubmap":
        settings.phantom_config(None)            # the HuBMAP models are there, before anything is written
    splits = assign_splits(int(n_patients), int(seed))
    record = provenance(parameters={"patients": int(n_patients), "spacing_mm": float(spacing_mm),
                                    "settings": settings.as_json()}, seed=int(seed))
    record.pop("created_utc", None)              # reruns must reproduce the files
    rows = ["patient\tstage\tsplit\tfolder"]
    try:
        with atomic_directory(out_dir) as tmp:
            for index in range(1, int(n_patients) + 1):
                pid = patient_id(index)
                for stage in STAGES:
                    write_scene(draw_scene(int(seed), index, stage, settings, spacing_mm), tmp / pid / stage, record)
                    rows.append("\t".join([pid, stage, splits[index - 1], f"{pid}/{stage}"]))
                if progress is not None:
                    progress(pid)
            (tmp / "scenes.tsv").write_text("\n".join(rows) + "\n", encoding="utf-8")
    except OSError as err:
        raise EnvironmentFailure(f"cannot write the scenes: {err.strerror or err}", out_dir) from err
    return out_dir / "scenes.tsv"
