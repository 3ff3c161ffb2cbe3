"""Every parameter of the KidMesh network, its losses and its training, in one place.

Defaults are the paper's (section III and IV-B). Where the authors' released code behaves
differently, the released behaviour is an option named `released` / documented below; the
paper's behaviour stays the default. A configuration is read from YAML with `load_config`
(sections `model`, `loss`, `train`); unknown keys are an error, never silently ignored.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from foundation.errors import InputError


@dataclass
class ModelConfig:
    # Input: a cube of `input_size`^3 voxels of `voxel_mm` (paper: 128 at 1 mm).
    input_size: int = 128
    voxel_mm: float = 1.0
    # FEM widths, finest first (paper: 16-32-64-128-256).
    channels: tuple[int, ...] = (16, 32, 64, 128, 256)
    # Template resolution: 56, 162 (paper's choice) or 642 vertices.
    template_vertices: int = 162
    # "shape": the kidney-shaped template (paper); "unit_sphere": the released code's projection
    # of the template onto the unit sphere (the kidney shape is lost).
    template_projection: str = "shape"
    # Where the template starts: "fixed" (paper: the template as stored, the mean training
    # shape at its mean place in the crop) or "segmentation" (ours: moved and scaled per axis so
    # its volume centroid and spread match those of the FEM's own finest segmentation of the
    # image; the fixed template where that segmentation is empty). With a fixed field of view
    # the collecting system may be 1 mL or 50 mL and lie tens of mm from the crop centre.
    template_placement: str = "fixed"
    # "segmentation_surface" (ours): start from the closed genus-0 surface of the FEM's own
    # segmentation, decimated to about `surface_start_vertices` (kidmesh/start_mesh/segmentation_surface.py),
    # falling back to "segmentation" placement where that surface has handles or is too small.
    surface_start_vertices: int = 400
    # Pieces of that segmentation within this many voxels of its largest component are joined to
    # it along the image's brightest path (kidmesh/start_mesh/gap_bridging.py: a sub-voxel UPJ stenosis splits
    # the segmentation); 0 keeps the largest component alone.
    surface_bridge_voxels: float = 8.0
    # Two crops (ours; the paper crops once): false = one crop of `voxel_mm` (paper). true = the
    # FEM segments that first crop, and the mesh is predicted on a second crop of the same size
    # framing the segmentation's bounding box so that it spans `zoom_fill` of the crop, at a
    # spacing clamped to [zoom_min_mm, voxel_mm] (`kidmesh.second_crop`). A 1 mL system then spans
    # tens of voxels instead of five.
    zoom: bool = False
    zoom_fill: float = 0.75
    zoom_min_mm: float = 0.8
    # Intensity constants of the second crop: "crop" = its own clip + z-score, as every crop;
    # "first_crop" = those of the first crop (ours). A large system filling the tighter second
    # crop raises the crop's own mean and spread, so urine lands at a lower z-score than the FEM
    # learned, and the second pass loses the system.
    # "first_crop_scale" = the first crop's mean and spread with the second crop's own clip
    # bounds (ours; `kidmesh.preprocess.zoom_constants` says why).
    zoom_normalization: str = "crop"
    # FEM levels used by each deformation stage, coarse to fine (0 = bottleneck 256 ch ...
    # 4 = finest decoder 16 ch). Paper: five stages, one level each. The "single-stage
    # deformation" ablation is [[0, 1, 2, 3, 4]]: one stage seeing every level at once.
    stage_levels: list[list[int]] = field(default_factory=lambda: [[0], [1], [2], [3], [4]])
    # Vertex upsampling steps; VU runs before each of the last `vu_steps` stages (paper: 3).
    vu_steps: int = 3
    # Sampling neighbourhood of the FSM: "learned" (27 points at GraphConv-predicted offsets,
    # paper), "fixed_grid" (the 3x3x3 grid without learned offsets), "none" (the vertex only).
    # The ablation "w/o learned neighbourhood" is "fixed_grid".
    neighbourhood: str = "learned"
    # Initial sampling offsets: "grid" (3x3x3 grid of `grid_spacing_voxels` voxels of the level
    # sampled, paper) or "zero" (all 27 points on the vertex, released code).
    offset_init: str = "grid"
    grid_spacing_voxels: float = 1.0
    # GCN layers after the aggregation kernel in the FSM.
    fsm_gcn_layers: int = 2
    # Self-attention across vertices: "cosine" (parameter-free, paper), "multihead" (learned
    # 8-head attention, released code), "none" (ablation).
    attention: str = "cosine"
    attention_heads: int = 8
    # GraphConv + BN + ReLU layers per deformation stage (paper: 3).
    de_layers: int = 3
    # Vertex filter after each VU: "two_sided" (paper: drop new vertices that deviate from their
    # parent edge's midpoint by <= filter_low * edge length or > filter_high * edge length),
    # "fraction" (released code: drop the filter_fraction that moved least), "none".
    vertex_filter: str = "two_sided"
    filter_low: float = 0.02
    filter_high: float = 0.5
    filter_fraction: float = 0.3
    # How a stage displaces a vertex (ours): "free" (paper: a linear head to (dx, dy, dz)) or
    # "normal": a scalar along the input mesh's unit vertex normal, bounded by tanh to
    # step_bound_voxels crop voxels (one value for every stage, or one per stage, coarse to fine);
    # a small correction is then what the stage can express, and a zero head still moves nothing.
    displacement: str = "free"
    step_bound_voxels: tuple[float, ...] = (0.5,)
    # Features sampled along each vertex's normal at these offsets (crop voxels) from the maps of
    # the stage (and, with profile_image, from the z-scored crop itself) and given to its
    # displacement stage (ours; empty: none, the paper). A boundary lies across the surface.
    normal_profile_voxels: tuple[float, ...] = ()
    profile_image: bool = False
    # Normalisation in the displacement stages' GraphConv layers: "batch" (paper: BatchNorm over the
    # vertices of the mesh) or "none" (ours): per-mesh statistics remove what every vertex of a
    # mesh shares, such as a surface lying inside the boundary all round.
    de_normalization: str = "batch"
    # With displacement "normal": a step moves a vertex at most this fraction of the distance to
    # the mesh ahead of it along its normal, inward or outward (ours, `kidmesh.model.step_limits`);
    # below 0.5, the two walls of a thin tube stepping toward each other cannot cross. One value
    # for every stage, or one per stage (coarse to fine); 0: off (for that stage).
    wall_step_fraction: tuple[float, ...] = (0.0,)
    # A stage's step is halved at the corners of any face it would turn by more than this angle
    # (degrees; ours, `kidmesh.model.step_limits`): folds are where self-intersections start. 0: off.
    max_face_turn_deg: float = 0.0
    # ... and at the corners of both faces of any edge whose normals it would turn against each
    # other by more than this (degrees; ours): the fold check of `kidmesh mesh` refuses 150. 0: off.
    max_edge_fold_deg: float = 0.0

    def validate(self, source: str | Path | None = None) -> "ModelConfig":
        def bad(msg: str) -> InputError:
            return InputError(f"model configuration: {msg}", source)
        if self.input_size % 16 or self.input_size < 16:
            raise bad(f"input_size must be a positive multiple of 16, got {self.input_size}")
        if len(self.channels) != 5 or min(self.channels) < 1:
            raise bad(f"channels must be five positive widths, got {list(self.channels)}")
        if self.template_vertices not in (56, 162, 642):
            raise bad(f"template_vertices must be 56, 162 or 642, got {self.template_vertices}")
        choices = {"template_projection": ("shape", "unit_sphere"), "template_placement": ("fixed", "segmentation", "segmentation_surface"),
                   "neighbourhood": ("learned", "fixed_grid", "none"),
                   "offset_init": ("grid", "zero"), "attention": ("cosine", "multihead", "none"),
                   "vertex_filter": ("two_sided", "fraction", "none"), "zoom_normalization": ("crop", "first_crop", "first_crop_scale")}
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise bad(f"{name} must be one of {', '.join(allowed)}, got {getattr(self, name)!r}")
        if not 0 <= self.surface_bridge_voxels <= 32:
            raise bad(f"surface_bridge_voxels must be from 0 to 32, got {self.surface_bridge_voxels}")
        if not 16 <= self.surface_start_vertices <= 5000:
            raise bad(f"surface_start_vertices must be from 16 to 5000, got {self.surface_start_vertices}")
        if not 0.1 <= self.zoom_fill <= 1.0:
            raise bad(f"zoom_fill must be between 0.1 and 1, got {self.zoom_fill}")
        if self.zoom and not 0 < self.zoom_min_mm <= self.voxel_mm:
            raise bad(f"zoom_min_mm must be > 0 and at most voxel_mm ({self.voxel_mm}), got {self.zoom_min_mm}")
        if not self.stage_levels or any(not lv or any(i not in range(5) for i in lv) for lv in self.stage_levels):
            raise bad(f"stage_levels must be non-empty lists of FEM levels 0..4, got {self.stage_levels}")
        if not 0 <= self.vu_steps <= len(self.stage_levels) - 1:
            raise bad(f"vu_steps must be between 0 and the number of stages - 1, got {self.vu_steps}")
        if not 0 <= self.filter_low < self.filter_high:
            raise bad("need 0 <= filter_low < filter_high")
        if not 0 <= self.filter_fraction < 1:
            raise bad("filter_fraction must be in [0, 1)")
        if self.de_normalization not in ("batch", "none"):
            raise bad(f"de_normalization must be batch or none, got {self.de_normalization!r}")
        if self.displacement not in ("free", "normal"):
            raise bad(f"displacement must be free or normal, got {self.displacement!r}")
        bounds = tuple(self.step_bound_voxels)
        if len(bounds) not in (1, len(self.stage_levels)) or not all(0 < b <= 8 for b in bounds):
            raise bad("step_bound_voxels must be one value or one per stage, each in (0, 8] voxels, "
                      f"got {list(bounds)}")
        fractions = tuple(self.wall_step_fraction)
        if len(fractions) not in (1, len(self.stage_levels)) or not all(0 <= w < 0.5 for w in fractions):
            raise bad("wall_step_fraction must be one value or one per stage, each in [0, 0.5), "
                      f"got {list(fractions)}")
        if not 0 <= self.max_face_turn_deg < 180:
            raise bad(f"max_face_turn_deg must be in [0, 180), got {self.max_face_turn_deg}")
        if not 0 <= self.max_edge_fold_deg < 180:
            raise bad(f"max_edge_fold_deg must be in [0, 180), got {self.max_edge_fold_deg}")
        if any(fractions) and self.displacement != "normal":
            raise bad("wall_step_fraction needs displacement: normal")
        if not all(-16 <= t <= 16 for t in self.normal_profile_voxels):
            raise bad(f"normal_profile_voxels must lie within +-16 voxels, got {list(self.normal_profile_voxels)}")
        if self.profile_image and not self.normal_profile_voxels:
            raise bad("profile_image needs normal_profile_voxels (the offsets at which the image is sampled)")
        if self.attention == "multihead":
            for lv in self.stage_levels:
                width = sum(self.channels[4 - i] for i in lv)
                if width % self.attention_heads:
                    raise bad(f"multihead attention needs stage widths divisible by {self.attention_heads}, got {width}")
        return self

    def stage_width(self, stage: int) -> int:
        """Feature width of a deformation stage: the sum of the widths of its FEM levels."""
        return sum(self.channels[4 - i] for i in self.stage_levels[stage])

    def step_bound(self, stage: int) -> float:
        """Largest displacement (crop voxels) of a stage under `displacement: normal`."""
        return _of_stage(self.step_bound_voxels, stage)

    def wall_fraction(self, stage: int) -> float:
        """A stage's `wall_step_fraction` (0: no wall limit on it)."""
        return _of_stage(self.wall_step_fraction, stage)

    def profile_width(self, stage: int) -> int:
        """Width of a stage's normal-profile features: offsets x (its maps' widths + the image)."""
        return len(self.normal_profile_voxels) * (self.stage_width(stage) + int(self.profile_image))


@dataclass
class LossConfig:
    # alpha_1..6: Chamfer, Laplacian, normal, edge, area, seal (paper: 1, .1, .1, .1, 1, .1).
    # A weight of 0 switches a term off (the loss ablations).
    chamfer: float = 1.0
    laplacian: float = 0.1
    normal: float = 0.1
    edge: float = 0.1
    area: float = 1.0
    seal: float = 0.1
    # "mean": each direction of the Chamfer sum divided by its point count (PyTorch3D's
    # convention, resolution independent); "sum": the paper's formula literally.
    chamfer_reduction: str = "mean"
    # "cosine": 1 - <n_f, n_q> of each face corner's unit normal with the nearest pseudo-gold
    # vertex normal (the paper's stated intent: parallel normals); "edge": Pixel2Mesh's
    # <(p - k)/|p - k|, n_q>^2 over one-ring edges; "literal": the paper's printed formula
    # <(p1 - p) x (p2 - p), n_q>^2 (its minimum is a face perpendicular to n_q or collapsed).
    normal_mode: str = "cosine"
    # Seal: lambda of the normal-consistency term and the reference area (fraction of the mean
    # face area) below which a face counts as collapsing.
    seal_lambda: float = 1.0
    seal_area_fraction: float = 0.1
    # Extraction loss: gamma for the deep-supervision levels (coarse S/4, S/2, finest S) and
    # rho = (Dice, cross-entropy) weights; values from the paper's search grid.
    gamma: tuple[float, float, float] = (0.1, 0.3, 0.9)
    rho: tuple[float, float] = (0.5, 0.5)
    extraction: float = 1.0
    # Refinement terms of the stage trainer (`kidmesh.train_deformation`, ours; weight 0 = off, so
    # every existing configuration trains as before), in crop voxels, on points sampled on the
    # meshes rather than on their vertices:
    #   surface_distance        both directions between `mesh_samples` area-weighted samples of the
    #                           stage mesh and the target's samples (the exact surface), Huber with
    #                           `huber_voxels` (unsquared beyond it); "point_to_plane" measures along
    #                           the nearest sample's normal, "point_to_point" to the sample itself
    #   sample_normal           1 - n_p . n_q of each mesh sample and its nearest target sample
    #   displacement_laplacian  |L d|^2 of the stage's displacement d (not of the shape)
    #   edge_stretch            (|e| / |e_in| - 1)^2: edges keep the lengths the stage was given
    # None of them has its minimum at a shrunken mesh. `target_samples`: samples of the target
    # surface stored per training crop. `radius_weight_power` p > 0 weighs the surface terms by
    # the target's local radius^-p (p = 1: by length along the system, so that a thin junction
    # counts as much as the pelvis it drains; 0: by area).
    surface_distance: float = 0.0
    sample_normal: float = 0.0
    displacement_laplacian: float = 0.0
    edge_stretch: float = 0.0
    surface_distance_mode: str = "point_to_plane"
    huber_voxels: float = 0.25
    mesh_samples: int = 4000
    target_samples: int = 30000
    radius_weight_power: float = 0.0

    @property
    def reconstructs(self) -> bool:
        """Whether any reconstruction term is on (if none is, training builds no meshes)."""
        return any(getattr(self, name) > 0 for name in ("chamfer", "laplacian", "normal", "edge", "area", "seal"))

    def validate(self, source: str | Path | None = None) -> "LossConfig":
        if self.chamfer_reduction not in ("mean", "sum"):
            raise InputError(f"loss configuration: chamfer_reduction must be mean or sum, got {self.chamfer_reduction!r}", source)
        if self.normal_mode not in ("cosine", "edge", "literal"):
            raise InputError(f"loss configuration: normal_mode must be cosine, edge or literal, got {self.normal_mode!r}", source)
        weights = (self.chamfer, self.laplacian, self.normal, self.edge, self.area, self.seal, self.extraction,
                   *(getattr(self, name) for name in REFINEMENT_TERMS))
        if min(weights) < 0 or len(self.gamma) != 3 or len(self.rho) != 2:
            raise InputError("loss configuration: weights must be >= 0, gamma three values, rho two", source)
        if self.surface_distance_mode not in ("point_to_plane", "point_to_point"):
            raise InputError("loss configuration: surface_distance_mode must be point_to_plane or point_to_point, "
                             f"got {self.surface_distance_mode!r}", source)
        if not 0 <= self.radius_weight_power <= 2:
            raise InputError(f"loss configuration: radius_weight_power must be in [0, 2], got {self.radius_weight_power}",
                             source)
        if not self.huber_voxels >= 0 or self.mesh_samples < 16 or self.target_samples < 16:
            raise InputError("loss configuration: huber_voxels must be >= 0, mesh_samples and target_samples "
                             "at least 16", source)
        return self

    @property
    def refines(self) -> bool:
        """Whether any refinement term (the stage trainer's) is on."""
        return any(getattr(self, name) > 0 for name in REFINEMENT_TERMS)


#: The stage trainer's loss terms (LossConfig weights), `kidmesh.losses.refinement_terms`.
REFINEMENT_TERMS = ("surface_distance", "sample_normal", "displacement_laplacian", "edge_stretch")


@dataclass
class TrainConfig:
    steps: int = 20000
    batch_size: int = 1
    learning_rate: float = 1e-4
    weight_decay: float = 0.0
    seed: int = 0
    threads: int = 1
    checkpoint_every: int = 200
    validate_every: int = 500
    log_every: int = 10
    # Validation metric for best-checkpoint selection: "dice" (rasterised mesh vs mask) or "chamfer".
    selection_metric: str = "dice"
    max_val_cases: int = 32
    # Augmentation (paper): rotation +-15 deg, scale 0.9-1.1, Gaussian noise sigma 0.01,
    # elastic deformation on an 8^3 control grid with magnitude 5 (the paper's voxels are 1 mm,
    # so 5 mm here, whatever the crop spacing).
    augment: bool = True
    rotation_deg: float = 15.0
    scale_range: tuple[float, float] = (0.9, 1.1)
    noise_sigma: float = 0.01
    elastic_grid: int = 8
    elastic_magnitude_mm: float = 5.0
    # Random translation of up to +-shift_mm along each axis (ours; 0 = the paper's
    # augmentations). A zoomed model uses it to stand for the first pass's centring error.
    shift_mm: float = 0.0
    # Zoomed models: share of the training samples drawn from the first crop, so that the FEM
    # keeps segmenting it well (the first pass); the rest are zoom crops.
    zoom_first_crop_share: float = 0.25
    # Fine-tuning the deformation stages only (ours): the FEM's weights stay as loaded, it runs
    # in eval mode (its BatchNorm on running statistics, as at inference), so the start surface a
    # stage learns to refine is the one it will be given, and its extraction loss is only logged.
    freeze_fem: bool = False
    # Hard negatives (ours): share of the training samples that are crops centred on the
    # kidney locator's other structures (bowel loops, cysts, the spinal canal: whatever bright
    # blob it might pick instead of the system), each with the true mask inside it as the target
    # (usually empty), so that the FEM learns not to segment them. FEM-only training: an empty
    # target has no pseudo-gold mesh.
    hard_negative_share: float = 0.0
    # The stage trainer (`kidmesh train --stages-only`, ours): steps and Adam learning rate of each
    # deformation stage, trained one after another coarse to fine on cached FEM features (empty:
    # `steps` split evenly, `learning_rate` for all), and the copies of each training crop in the
    # cache (the crop itself and stage_cache_copies - 1 augmentations).
    stage_steps: tuple[int, ...] = ()
    stage_learning_rates: tuple[float, ...] = ()
    stage_cache_copies: int = 4
    # Where the training crops come from: "images" (a patients sheet of images and masks, cropped
    # once and cached) or "scenes" (`kidmesh synth` label scenes: a new domain-randomised image
    # every step, `kidmesh.synth.training_data`). data_workers: processes drawing the synthetic
    # samples ahead of the network (0: in the training process).
    data_source: str = "images"
    data_workers: int = 0

    def validate(self, source: str | Path | None = None) -> "TrainConfig":
        if self.steps < 1 or self.batch_size < 1 or self.learning_rate <= 0 or self.checkpoint_every < 1:
            raise InputError("train configuration: steps, batch_size, checkpoint_every must be >= 1 and learning_rate > 0", source)
        if self.shift_mm < 0 or not 0 <= self.zoom_first_crop_share < 1:
            raise InputError("train configuration: shift_mm must be >= 0 and zoom_first_crop_share in [0, 1)", source)
        if not 0 <= self.hard_negative_share < 1:
            raise InputError("train configuration: hard_negative_share must be in [0, 1)", source)
        if self.data_source not in ("images", "scenes") or not 0 <= self.data_workers <= 8:
            raise InputError("train configuration: data_source must be images or scenes and data_workers 0-8", source)
        if (any(n < 0 for n in self.stage_steps) or any(not lr > 0 for lr in self.stage_learning_rates)
                or self.stage_cache_copies < 1):
            raise InputError("train configuration: stage_steps must be >= 0, stage_learning_rates > 0 and "
                             "stage_cache_copies >= 1", source)
        if self.selection_metric not in ("dice", "chamfer"):
            raise InputError(f"train configuration: selection_metric must be dice or chamfer, got {self.selection_metric!r}", source)
        return self


@dataclass
class KidMeshConfig:
    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    def to_dict(self) -> dict[str, Any]:
        return {"model": _plain(dataclasses.asdict(self.model)), "loss": _plain(dataclasses.asdict(self.loss)),
                "train": _plain(dataclasses.asdict(self.train))}

    def validate(self, source: str | Path | None = None) -> "KidMeshConfig":
        self.model.validate(source)
        self.loss.validate(source)
        self.train.validate(source)
        if self.train.hard_negative_share > 0 and self.loss.reconstructs:
            raise InputError("train configuration: hard negatives (hard_negative_share > 0) train the FEM only; set "
                             "the reconstruction loss weights (chamfer, laplacian, normal, edge, area, seal) to 0", source)
        return self


# Model keys holding one value for every stage or one per stage.
PER_STAGE_KEYS = ("step_bound_voxels", "wall_step_fraction")


def _of_stage(values: tuple[float, ...], stage: int) -> float:
    """values: one for every stage or one per stage -> stage's value."""
    values = tuple(values)
    return float(values[stage] if len(values) > 1 else values[0])


def _plain(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


def _section(cls: type, values: dict[str, Any] | None, name: str, source: str | Path | None):
    values = dict(values or {})
    known = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - set(known))
    if unknown:
        raise InputError(f"unknown key(s) in section '{name}': {', '.join(unknown)}", source)
    for key, value in list(values.items()):
        default = getattr(cls(), key)
        if key in PER_STAGE_KEYS and isinstance(value, (int, float)):
            values[key] = (value,)  # one value for every stage (how configurations before the lists wrote it)
        elif isinstance(default, tuple):
            values[key] = tuple(value)
    return cls(**values)


def config_from_dict(data: dict[str, Any], source: str | Path | None = None) -> KidMeshConfig:
    """Build and validate a KidMeshConfig from a nested dict (sections model, loss, train)."""
    if not isinstance(data, dict):
        raise InputError("configuration must be a mapping with sections model, loss, train", source)
    unknown = sorted(set(data) - {"model", "loss", "train"})
    if unknown:
        raise InputError(f"unknown configuration section(s): {', '.join(unknown)}", source)
    try:
        cfg = KidMeshConfig(_section(ModelConfig, data.get("model"), "model", source),
                            _section(LossConfig, data.get("loss"), "loss", source),
                            _section(TrainConfig, data.get("train"), "train", source))
    except TypeError as err:
        raise InputError(f"malformed configuration: {err}", source) from err
    return cfg.validate(source)


def _unique_key_loader():
    """A yaml SafeLoader that refuses a key given twice in one mapping (yaml keeps the last one
    silently: a stray `model: ...` line once hid behind the real `model:` section)."""
    class UniqueKeyLoader(yaml.SafeLoader):
        pass

    def mapping(loader, node, deep=False):
        seen = set()
        for key_node, _ in node.value:
            key = loader.construct_object(key_node, deep=deep)
            if key in seen:
                raise yaml.constructor.ConstructorError(None, None, f"the key {key!r} is given twice",
                                                        key_node.start_mark)
            seen.add(key)
        return loader.construct_mapping(node, deep)

    UniqueKeyLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, mapping)
    return UniqueKeyLoader


def load_config(path: str | Path) -> KidMeshConfig:
    """Read a YAML configuration file (see configs/shipped.yaml); a key given twice is an error."""
    path = Path(path)
    try:
        data = yaml.load(path.read_text(encoding="utf-8"), Loader=_unique_key_loader()) or {}
    except OSError as err:
        raise InputError(f"cannot read the configuration: {err.strerror}", path) from err
    except yaml.YAMLError as err:
        raise InputError(f"not valid YAML: {err}", path) from err
    return config_from_dict(data, path)


def check_recorded_config(config_file: Path, config: KidMeshConfig, out_dir: Path) -> None:
    """A resumed run must use the configuration it was started with (RUN/config.yaml)."""
    try:
        recorded = yaml.safe_load(config_file.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as err:
        raise InputError(f"cannot read the run's recorded configuration: {str(err).splitlines()[0][:200]}",
                         config_file) from None
    # read through the configuration class: keys added to it since the run started take their
    # defaults (which keep the old behaviour), so an upgraded checkout resumes an old run
    try:
        recorded = config_from_dict(recorded, config_file).to_dict()
    except InputError as err:
        raise InputError(f"the run's recorded configuration no longer loads ({err}); start a new run", out_dir) from None
    if recorded != config.to_dict():
        raise InputError("the configuration differs from the one this run was started with "
                         f"({config_file}); resume with the same configuration", out_dir)
