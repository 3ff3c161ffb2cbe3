"""The stage trainer (`kidmesh train --stages-only`): the deformation stages on a frozen U-Net.

The U-Net (FEM) and its crops come from a weights file (`--unet-from W.pt`): its FEM weights,
template and the model keys that decide the crops and the FEM (FEM_KEYS) are taken from it, the
deformation keys from the configuration. Every training crop (the second crops of a zoomed model,
`kidmesh.dataset.prepare_cases(..., zoom=...)`) is cached `train.stage_cache_copies` times (the
crop and augmentations, `kidmesh.deformation_data`) with the FEM's maps, the start mesh and
samples of the exact surface (`surface_true`; a phantom cohort has one per case); the validation
crops once, with the whole exact surface. A step then runs the graph part only.

The stages are trained one after another, coarse to fine (`train.stage_steps`,
`train.stage_learning_rates`), each on its own output mesh with the refinement terms of
`kidmesh.losses.refinement_loss`, the stages before it frozen; `train.batch_size` crops a step.
Validation: the mean ASSD (mm) of the output (all stages, vertex filter) against the exact
surface of each validation crop, every `train.validate_every` steps and at the end of each stage;
RUN/best.pt (the weights format of `kidmesh.checkpoint`) holds the best, and each stage starts from
it, so a stage that never helps stays at zero. The test split is never read.

Run folder: RUN/config.yaml (the configuration used, the U-Net's keys in), RUN/cache/crops and
RUN/cache/stages (or --cache DIR), RUN/checkpoints/last.pt (every `train.checkpoint_every` steps;
`--resume` continues it exactly: the sample order and the mesh samples are seeded by the step),
RUN/best.pt + best.sha256, RUN/log.csv (losses), RUN/val.csv (validation and training-crop ASSD),
RUN/state.json.
"""
from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
import yaml

from foundation.atomic import write_text_atomic
from foundation.errors import EnvironmentFailure, InputError
from foundation.provenance import provenance, sha256_of
from kidmesh.checkpoint import load_checkpoint, save_record, tensor_digest, weights_record, write_weights
from kidmesh.dataset import describe, prepare_cases, store_cases, training_rows
from kidmesh.deformation_data import CacheJob, CachedCrop, build_missing, cache_key, read_entry
from kidmesh.losses import refinement_loss
from kidmesh.metrics import surface_distances
from kidmesh.model.config import REFINEMENT_TERMS, KidMeshConfig, check_recorded_config, config_from_dict
from kidmesh.model.graph import mesh_topology
from kidmesh.model.kidmesh_net import DeformState, KidMeshNet, StageMesh
from kidmesh.run_log import append_row, truncate_after
from kidmesh.surface_io import read_surface

#: Model keys that decide the FEM and its crops: the U-Net's own values are used.
FEM_KEYS = ("input_size", "voxel_mm", "channels", "zoom", "zoom_fill", "zoom_min_mm", "zoom_normalization")
STAGE_CHECKPOINT_FORMAT = "kidmesh-stage-checkpoint-v1"
#: State-dict prefixes of the deformation stages' tensors (what --init-from carries over).
STAGE_PREFIXES = ("fsms.", "stages.")
LOG_COLUMNS = ("step", "stage", "seconds", "total", *REFINEMENT_TERMS, "vertices")
VAL_COLUMNS = ("step", "stage", "val_assd_mm", "val_hd95_mm", "train_assd_mm", "n_val", "best")
#: Training crops (copy 0) whose ASSD is logged beside the validation's.
TRAIN_MONITOR_CROPS = 8
VALIDATION_SAMPLES = 10_000


# ------------------------------------------------------------------------------ set-up

def unet_network(config: KidMeshConfig, unet_from: Path, log: Callable[[str], None] = print
                 ) -> tuple[KidMeshNet, KidMeshConfig, str]:
    """(network with the U-Net's FEM weights and template, frozen, in eval mode; the configuration
    with the U-Net's FEM_KEYS; the digest of the FEM's tensors, `kidmesh.checkpoint.tensor_digest`,
    which keys the cache: another file with the same U-Net, e.g. a run's best.pt, shares it)."""
    data = load_checkpoint(unet_from)
    recorded = config_from_dict(data["config"], unet_from).model
    model_keys = dataclasses.asdict(config.model)
    changed = [k for k in FEM_KEYS if model_keys[k] != getattr(recorded, k)]
    if changed:
        log(f"stage trainer: {', '.join(changed)} taken from the U-Net's configuration ({unet_from})")
    model_keys.update({k: getattr(recorded, k) for k in FEM_KEYS})
    merged = config_from_dict({**config.to_dict(), "model": model_keys})
    state = data["model"]
    torch.manual_seed(merged.train.seed)        # the stages' initial weights
    try:
        model = KidMeshNet(merged.model, state["template_vertices"], state["template_faces"])
        model.fem.load_state_dict({k[4:]: v for k, v in state.items() if k.startswith("fem.")})
    except (KeyError, RuntimeError, ValueError) as err:
        raise InputError(f"no U-Net of this configuration in the weights: {str(err).splitlines()[0][:300]}",
                         unet_from) from None
    model.fem.requires_grad_(False)
    model.eval()
    return model, merged, tensor_digest(model.fem.state_dict())


def load_stages(model: KidMeshNet, init_from: Path, fem_digest: str) -> None:
    """Start the stages from those of `init_from` (a best.pt or weights file whose stages were
    trained on the same U-Net): its FEM tensors' digest must be `fem_digest` (the model's), and
    every stage tensor must fit. InputError naming the file otherwise; nothing is loaded then."""
    state = load_checkpoint(init_from)["model"]
    fem = {k[4:]: v for k, v in state.items() if k.startswith("fem.")}
    if not fem or tensor_digest(fem) != fem_digest:
        raise InputError("its U-Net is not the one of --unet-from: the stages it holds were trained on another "
                         "U-Net; pass the weights whose stages refine this U-Net", init_from)
    own = {k: v for k, v in model.state_dict().items() if k.startswith(STAGE_PREFIXES)}
    given = {k: v for k, v in state.items() if k.startswith(STAGE_PREFIXES)}
    misfit = sorted(set(own) ^ set(given)) or [k for k in own if own[k].shape != given[k].shape]
    if misfit:
        raise InputError(f"its stages do not fit the configured ones (model.stage_levels and the deformation "
                         f"keys): {', '.join(misfit[:4])}{' ...' if len(misfit) > 4 else ''}", init_from)
    model.load_state_dict(given, strict=False)


def stage_schedule(config: KidMeshConfig) -> list[tuple[int, int, float]]:
    """(stage, steps, learning rate) of each stage, coarse to fine."""
    tc, n = config.train, len(config.model.stage_levels)
    steps = list(tc.stage_steps) or [tc.steps // n + (1 if k < tc.steps % n else 0) for k in range(n)]
    rates = list(tc.stage_learning_rates) or [tc.learning_rate]
    if len(steps) != n or len(rates) not in (1, n):
        raise InputError(f"train.stage_steps needs one value per stage ({n}) and stage_learning_rates one or {n}")
    return [(k, int(steps[k]), float(rates[k] if len(rates) > 1 else rates[0])) for k in range(n)]


def _check_config(config: KidMeshConfig) -> None:
    lc = config.loss
    if not lc.refines:
        raise InputError("the stage trainer needs a refinement term: set loss.surface_distance (or another of "
                         f"{', '.join(REFINEMENT_TERMS)}) above 0")
    old = [n for n in ("chamfer", "laplacian", "normal", "edge", "area", "seal") if getattr(lc, n) > 0]
    if old:
        raise InputError(f"the stage trainer does not use the pseudo-gold terms; set {', '.join(old)} to 0")
    if config.model.template_placement != "segmentation_surface":
        raise InputError("the stage trainer refines the segmentation's surface: model.template_placement must "
                         "be segmentation_surface")


def _exact_surfaces(rows) -> dict[tuple[str, str], Path]:
    out = {}
    for r in rows:
        path = r.surface_true if r.surface_true is not None else Path(r.image).parent / "surface_true.vtp"
        if not Path(path).is_file():
            raise InputError(f"the exact surface of {r.patient} ({r.stage}) is not found: the stage trainer "
                             "needs one per case (a `kidmesh phantom` cohort has them)", path)
        out[(r.patient, r.stage)] = Path(path)
    return out


def crops_and_jobs(sheet: Path, cache: Path, config: KidMeshConfig, fem_digest: str, train_crops: int | None,
                   log: Callable[[str], None]) -> tuple[list[CacheJob], list[CacheJob], list[CacheJob], str]:
    """The cache files of the training copies, the training crops' copy 0 (monitored) and the
    validation crops; and the split summary."""
    mc, tc = config.model, config.train
    rows, split_of = training_rows(sheet, tc.seed)
    exact = _exact_surfaces(rows)
    zoom = (mc.zoom_fill, mc.zoom_min_mm) if mc.zoom else None
    cases = store_cases(prepare_cases(rows, split_of, cache / "crops", mc.input_size, mc.voxel_mm, sheet, log=log,
                                      zoom=zoom, zoom_normalization=mc.zoom_normalization))
    train = [c for c in cases if c.split == "train"]
    if not train:
        raise InputError("no training cases (split 'train') in the patients sheet", sheet)
    if train_crops is not None:
        chosen = np.random.default_rng([tc.seed, 2477]).permutation(len(train))[:train_crops]
        train = [train[i] for i in sorted(chosen)]
    val = [c for c in cases if c.split == "val"][: tc.max_val_cases]

    def job(case, copy: int, with_exact: bool) -> CacheJob:
        key = cache_key(case.key, fem_digest, copy, config, with_exact)
        return CacheJob(cache / "stages" / f"{case.patient}_{case.stage}_c{copy}_{key}.npz", case.image,
                        case.index_to_world, exact[(case.patient, case.stage)], copy,
                        (tc.seed, 611, int(case.key, 16) % (2 ** 31), copy), with_exact)

    train_jobs = [job(c, k, k == 0) for c in train for k in range(tc.stage_cache_copies)]
    monitor = [j for j in train_jobs if j.copy == 0][:TRAIN_MONITOR_CROPS]
    summary = (f"{describe(cases)}; {len(train)} training crops x {tc.stage_cache_copies} copies, "
               f"{len(val)} validation crops")
    return train_jobs, monitor, [job(c, 0, True) for c in val], summary


def _read_exact(path: Path) -> tuple[np.ndarray, np.ndarray]:
    surface = read_surface(path)
    return surface.vertices, surface.faces


# ------------------------------------------------------------------------------ the stages on a cached crop

def start_state(crop: CachedCrop) -> DeformState:
    return DeformState(crop.start_vertices, mesh_topology(crop.start_faces, crop.start_vertices.shape[0]))


def stage_loss(model: KidMeshNet, crop: CachedCrop, k: int, config: KidMeshConfig, generator: torch.Generator
               ) -> tuple[torch.Tensor, dict[str, float], int]:
    """The refinement loss of stage k on one crop (the stages before it without gradient); the
    loss, its terms and the stage mesh's vertex count."""
    state = start_state(crop)
    with torch.no_grad():
        for j in range(k):
            state = model.run_stage(j, crop.maps, model.stage_input(j, state), crop.image)
    given = model.stage_input(k, state)
    moved = model.run_stage(k, crop.maps, given, crop.image)
    voxels_per_unit = (config.model.input_size - 1) / 2.0
    loss, terms = refinement_loss(moved.vertices, moved.topo, given.vertices.detach(), crop.target, config.loss,
                                  voxels_per_unit, generator)
    return loss, terms, moved.vertices.shape[0]


@torch.no_grad()
def refined_mesh(model: KidMeshNet, crop: CachedCrop) -> StageMesh:
    """The network's output on a cached crop: every stage, then the vertex filter."""
    state = start_state(crop)
    for k in range(model.n_stages):
        state = model.run_stage(k, crop.maps, model.stage_input(k, state), crop.image)
    return model.output_mesh(state)


def crop_distances(mesh: StageMesh, crop: CachedCrop, size: int, n_samples: int = VALIDATION_SAMPLES) -> dict:
    """ASSD and HD95 (mm) of a mesh in the crop frame against the crop's exact surface."""
    to_mm = (size - 1) / 2.0 * crop.spacing_mm
    v = mesh.vertices.detach().double().numpy() * to_mm
    ev, ef = crop.exact
    return surface_distances((v, mesh.faces.numpy()), (ev * to_mm, ef), n_samples)


def mean_assd(model: KidMeshNet, jobs: list[CacheJob], size: int, n_samples: int = VALIDATION_SAMPLES
              ) -> tuple[float, float]:
    """Mean ASSD and HD95 (mm) of the output over the crops of `jobs` (nan when there are none)."""
    scores = []
    for job in jobs:
        crop = read_entry(job.path, exact=True)
        d = crop_distances(refined_mesh(model, crop), crop, size, n_samples)
        scores.append((d["assd"], d["hd95"]))
    return tuple(np.mean(scores, axis=0)) if scores else (float("nan"), float("nan"))


# ------------------------------------------------------------------------------ run folder records

def _check_resumable(out_dir: Path, config: KidMeshConfig, resume: bool) -> dict[str, Any] | None:
    """The checkpoint to resume (None for a new run); InputError for a run that cannot go on."""
    last = out_dir / "checkpoints" / "last.pt"
    if last.is_file() and not resume:
        raise InputError("the run folder already holds a checkpoint: pass --resume to continue it, or choose "
                         "another --out", out_dir)
    if not (resume and last.is_file()):
        return None
    check_recorded_config(out_dir / "config.yaml", config, out_dir)
    try:
        ckpt = torch.load(last, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises many types for corrupt files (pickle, zip, runtime)
        raise InputError(f"not a readable checkpoint: {type(err).__name__}", last) from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != STAGE_CHECKPOINT_FORMAT:
        raise InputError(f"not a stage-trainer checkpoint (format {STAGE_CHECKPOINT_FORMAT!r} expected)", last)
    return ckpt


@dataclass
class StageRun:
    """What every step of a run needs: the network, its configuration, the run folder, the cache
    files (training copies, monitored training crops, validation crops), the record of the run's
    inputs for state.json, the validation's samples per surface and the log."""

    model: KidMeshNet
    config: KidMeshConfig
    out_dir: Path
    train_jobs: list[CacheJob]
    monitor: list[CacheJob]
    val_jobs: list[CacheJob]
    record: dict[str, Any]
    validation_samples: int
    log: Callable[[str], None]


def _validate(run: StageRun, step: int, stage: int, best: float | None) -> float | None:
    """Validation ASSD of the output; RUN/best.pt when it is the best so far; a val.csv row."""
    size = run.config.model.input_size
    assd, hd95 = mean_assd(run.model, run.val_jobs, size, run.validation_samples)
    train_assd, _ = mean_assd(run.model, run.monitor, size, run.validation_samples)
    improved = bool(np.isfinite(assd) and (best is None or assd < best))
    if improved:
        best = float(assd)
        write_weights(run.out_dir / "best.pt",
                      weights_record(run.model, run.config, step, {"assd_mm": assd, "hd95_mm": hd95}))
    append_row(run.out_dir / "val.csv", VAL_COLUMNS, {"step": step, "stage": stage, "val_assd_mm": float(assd),
                                                       "val_hd95_mm": float(hd95), "train_assd_mm": float(train_assd),
                                                       "n_val": len(run.val_jobs), "best": int(improved)})
    run.log(f"step {step} (stage {stage}): validation ASSD {assd:.4f} mm, HD95 {hd95:.3f} mm, training crops "
            f"{train_assd:.4f} mm" + (" (best so far)" if improved else ""))
    return best


# ------------------------------------------------------------------------------ training

def train_stages(data_dir: str | Path, out_dir: str | Path, config: KidMeshConfig, unet_from: str | Path,
                 resume: bool = False, max_steps: int | None = None, train_crops: int | None = None,
                 cache_dir: str | Path | None = None, log: Callable[[str], None] = print,
                 validation_samples: int = VALIDATION_SAMPLES, init_from: str | Path | None = None
                 ) -> dict[str, Any]:
    """Train (or resume) the deformation stages on the cases of `data_dir/patients.tsv` (see the
    module docstring). max_steps: stop after this many steps in this call; train_crops: a seeded
    choice of that many training crops (the gates); validation_samples: surface samples per
    direction of each validation ASSD; init_from: a weights file whose stages (trained on the same
    U-Net) a new run starts from, e.g. to train a later stage only (`train.stage_steps` 0 for the
    earlier ones). Returns the state record (RUN/state.json)."""
    data_dir, out_dir, unet_from = Path(data_dir), Path(out_dir), Path(unet_from)
    sheet = data_dir / "patients.tsv" if data_dir.is_dir() else data_dir
    torch.set_num_threads(max(1, int(config.train.threads)))
    _check_config(config)
    if out_dir.exists() and not out_dir.is_dir():
        raise InputError("the run folder (--out) is a file, not a folder", out_dir)
    model, config, fem_digest = unet_network(config, unet_from, log)
    ckpt = _check_resumable(out_dir, config, resume)
    if init_from is not None and ckpt is None:
        load_stages(model, Path(init_from), fem_digest)
        log(f"stages start from {init_from}")
    schedule = stage_schedule(config)
    cache = Path(cache_dir) if cache_dir is not None else out_dir / "cache"
    train_jobs, monitor, val_jobs, summary = crops_and_jobs(sheet, cache, config, fem_digest, train_crops, log)
    try:
        (out_dir / "checkpoints").mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise EnvironmentFailure(f"cannot create the run folder: {err.strerror or err}", out_dir) from None
    write_text_atomic(out_dir / "config.yaml", yaml.safe_dump(config.to_dict(), sort_keys=False))
    log(f"cases: {summary}; the test split is never used")
    build_missing(model, train_jobs + val_jobs, config, _read_exact, log)
    run = StageRun(model, config, out_dir, train_jobs, monitor, val_jobs,
                   {"unet_from": str(unet_from), "unet_sha256": sha256_of(unet_from), "fem_digest": fem_digest,
                    **({"stages_from": str(init_from), "stages_from_sha256": sha256_of(init_from)} if init_from else {}),
                    "cases": summary}, validation_samples, log)

    step, best = 0, None
    if ckpt is not None:
        model.load_state_dict(ckpt["model"])
        step, best = int(ckpt["step"]), ckpt.get("best")
        log(f"resumed at step {step}")
    for name in ("log.csv", "val.csv"):
        truncate_after(out_dir / name, step)
    if best is None and val_jobs:
        best = _validate(run, 0, 0, None)
    end = sum(n for _, n, _ in schedule) if max_steps is None else step + int(max_steps)
    first = 0
    for k, n_steps, lr in schedule:
        last = first + n_steps
        if n_steps and step < last and step < end:
            optimiser_state = ckpt["optimizer"] if ckpt is not None and first < step else None
            step, best = _train_stage(run, k, lr, (first, min(last, end), last), step, best, optimiser_state)
        first = last
    return _write_state(run, step, best, sheet)


def _stage_parameters(model: KidMeshNet, k: int) -> list[torch.nn.Parameter]:
    return [*model.fsms[k].parameters(), *model.stages[k].parameters()]


def _batch_gradient(run: StageRun, k: int, step: int, first: int) -> tuple[dict[str, float], int]:
    """Accumulate the gradient of one step of stage k (`train.batch_size` crops, seeded by the
    stage's epoch for the order and by the step for the mesh samples) -> mean terms, vertices."""
    tc, jobs = run.config.train, run.train_jobs
    sums: dict[str, float] = {}
    n_vertices = 0
    for b in range(tc.batch_size):
        epoch, index = divmod((step - first) * tc.batch_size + b, len(jobs))
        order = np.random.default_rng([tc.seed, 7919, k, epoch]).permutation(len(jobs))
        crop = read_entry(jobs[order[index]].path)
        seed = int(np.random.default_rng([tc.seed, 104729, step, b]).integers(2 ** 62))
        loss, terms, n_vertices = stage_loss(run.model, crop, k, run.config, torch.Generator().manual_seed(seed))
        (loss / tc.batch_size).backward()
        for name, value in terms.items():
            sums[name] = sums.get(name, 0.0) + value / tc.batch_size
    return sums, n_vertices


def _train_stage(run: StageRun, k: int, lr: float, bounds: tuple[int, int, int], step: int, best: float | None,
                 optimiser_state: dict | None) -> tuple[int, float | None]:
    """Steps bounds[0] + 1 .. bounds[1] of stage k (which ends at bounds[2]) -> (step, best)."""
    first, stop, last = bounds
    tc, out_dir = run.config.train, run.out_dir
    if step == first and (out_dir / "best.pt").is_file():   # each stage starts from the best so far
        run.model.load_state_dict(load_checkpoint(out_dir / "best.pt")["model"])
    optimiser = torch.optim.Adam(_stage_parameters(run.model, k), lr=lr)
    if optimiser_state is not None:
        optimiser.load_state_dict(optimiser_state)
    run.log(f"stage {k}: steps {first + 1}-{last}, learning rate {lr:g}")
    t0 = time.time()
    while step < stop:
        optimiser.zero_grad(set_to_none=True)
        terms, n_vertices = _batch_gradient(run, k, step, first)
        if not all(np.isfinite(v) for v in terms.values()):
            raise InputError(f"the loss became {terms.get('total')} at step {step + 1}; lower the learning rate")
        optimiser.step()
        step += 1
        if step % tc.log_every == 0 or step == stop:
            append_row(out_dir / "log.csv", LOG_COLUMNS, {"step": step, "stage": k, "vertices": n_vertices,
                                                           "seconds": round(time.time() - t0, 2), **terms})
        if run.val_jobs and (step % tc.validate_every == 0 or step == last):
            best = _validate(run, step, k, best)
        if step % tc.checkpoint_every == 0 or step == stop:
            save_record({"format": STAGE_CHECKPOINT_FORMAT, "config": run.config.to_dict(),
                         "model": run.model.state_dict(), "optimizer": optimiser.state_dict(), "step": step,
                         "stage": k, "best": best}, out_dir / "checkpoints" / "last.pt")
            _write_state(run, step, best)
    return step, best


def _write_state(run: StageRun, step: int, best: float | None, sheet: Path | None = None) -> dict[str, Any]:
    config = run.config
    state = {"step": step, "steps": sum(n for _, n, _ in stage_schedule(config)), "best_assd_mm": best,
             "selection_metric": "validation ASSD to the exact surface (mm)", **run.record}
    if sheet is not None:
        state["provenance"] = provenance(inputs={"patients": sheet}, parameters=config.to_dict(),
                                         seed=config.train.seed, device="cpu")
    write_text_atomic(run.out_dir / "state.json", json.dumps(state, indent=2, default=str))
    return state
