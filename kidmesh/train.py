"""End-to-end KidMesh training: seeded, checkpointed, resumable, selected on validation only.

Run folder layout (`kidmesh train --out RUN`):
    RUN/config.yaml            the configuration used (a resumed run must use the same one)
    RUN/cache/*.npz            cropped, z-scored images and masks (one per case)
    RUN/templates/template_<n>.npz   templates from the training masks (56, 162, 642)
    RUN/checkpoints/last.pt    model, optimiser, step, RNG state (every `checkpoint_every` steps)
    RUN/best.pt + best.sha256  the weights with the best validation metric (inference format)
    RUN/log.csv, RUN/val.csv   losses per logged step; validation metrics
    RUN/state.json             step, best metric, split sizes, provenance
Every file is written atomically, so a killed run resumes from its last checkpoint (`--resume`)
and draws the same samples and augmentations as an uninterrupted run would have: the sample
order of epoch e and the augmentation of step t are seeded by (seed, e) and (seed, t).
Checkpoints hold only tensors, numbers, strings, lists and dicts: `torch.load(path,
weights_only=True)` reads them. The test split is never looked at.

Nothing is created or written in RUN before all inputs are checked: the whole patients sheet,
every image and mask (readable, masks on their image's grid), and with --resume the checkpoint
(a training checkpoint whose tensors have the shapes of the configured network). A refused
start leaves the run folder as it was (or absent).
"""
from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
import yaml
from tqdm import tqdm

from foundation.atomic import write_text_atomic
from foundation.errors import EnvironmentFailure, InputError
from foundation.provenance import provenance
from kidmesh.checkpoint import (CHECKPOINT_FORMAT, check_resume_checkpoint, compatible_state, initial_weights,
                                resolve_device, save_record, weights_record, write_weights)
from kidmesh.dataset import describe, make_sample, prepare_cases, prepare_negatives, store_cases, training_rows
from kidmesh.losses import GoldMesh, kidmesh_loss, nearest_index
from kidmesh.metrics import dice, rasterize
from kidmesh.model.config import KidMeshConfig, check_recorded_config
from kidmesh.model.kidmesh_net import KidMeshNet
from kidmesh.run_log import append_row, truncate_after
from kidmesh.synth.training_data import (SyntheticSteps, load_regions, scene_rows, synthetic_batches,
                                          validation_cases)
from kidmesh.templates import TEMPLATE_SIZES, build_templates, load_template, save_template, to_unit_sphere

LOG_COLUMNS = ("step", "epoch", "seconds", "total", "extraction", "chamfer", "laplacian", "normal", "edge",
               "area", "seal", "final_vertices")
VAL_COLUMNS = ("step", "dice", "chamfer_mm", "n_cases", "best")
# Synthetic training: the templates are built from this many drawn training crops (fixed seeds).
TEMPLATE_CROPS = 64


# ------------------------------------------------------------------------------ helpers

def _order(n: int, seed: int, epoch: int) -> np.ndarray:
    return np.random.default_rng([seed, 7919, epoch]).permutation(n)


def _normalised_to_mm(size: int, voxel_mm: float) -> float:
    return (size - 1) / 2.0 * voxel_mm


def validate(model: KidMeshNet, cases, config: KidMeshConfig, device: torch.device) -> dict[str, float]:
    """Mean Dice of the rasterised final mesh against the cropped mask, and mean symmetric
    Chamfer (mean of point-to-nearest-point distances, mm) against the pseudo-gold mesh."""
    size = config.model.input_size
    to_index = (size - 1) / 2.0
    dices, chamfers = [], []
    was_training = model.training
    model.eval()
    with torch.no_grad():
        for case in cases:
            sample = make_sample(case)
            out = model(sample.image[None].to(device))
            mesh = out.final[0]
            v = mesh.vertices.cpu().double()
            f = mesh.faces.cpu().numpy()
            try:
                raster = rasterize((v.numpy() + 1.0) * to_index, f, (size,) * 3, np.eye(4))
                dices.append(dice(raster, case.mask))
            except InputError:
                dices.append(0.0)
            g = sample.gold_points.double()
            d1 = (v - g[nearest_index(v, g)]).norm(dim=1).mean()
            d2 = (g - v[nearest_index(g, v)]).norm(dim=1).mean()
            chamfers.append(float(0.5 * (d1 + d2)) * _normalised_to_mm(size, case.spacing_mm))
    set_training_mode(model, config, was_training)
    return {"dice": float(np.mean(dices)), "chamfer_mm": float(np.mean(chamfers)), "n_cases": len(cases)}


def set_training_mode(model: KidMeshNet, config: KidMeshConfig, training: bool = True) -> None:
    """model.train(training), except that a frozen FEM (`train.freeze_fem`) stays in eval mode."""
    model.train(training)
    if config.train.freeze_fem:
        model.fem.eval()


def check_run_folder(out_dir: Path) -> None:
    """Refuse, before anything is written, a run folder that cannot be created or written."""
    if out_dir.exists() and not out_dir.is_dir():
        raise InputError("the run folder (--out) is a file, not a folder", out_dir)
    existing = out_dir
    while not existing.exists() and existing.parent != existing:
        existing = existing.parent
    if not existing.is_dir():
        raise EnvironmentFailure(f"cannot create the run folder: {existing} is a file", out_dir)
    if not os.access(existing, os.W_OK | os.X_OK):
        what = "the run folder is not writable" if existing == out_dir else \
            f"cannot create the run folder: {existing} is not writable"
        raise EnvironmentFailure(what, out_dir)


def make_run_folder(out_dir: Path) -> None:
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise EnvironmentFailure(f"cannot create the run folder: {err.strerror or err}", out_dir) from None


# ------------------------------------------------------------------------------ training

def prepare_templates(train_cases, out_dir: Path, log: Callable[[str], None]) -> dict[int, tuple]:
    """The run's templates (RUN/templates/), built once from the masks of `train_cases` (a list,
    or a callable giving it, called only when the templates are not there yet)."""
    folder = out_dir / "templates"
    if all((folder / f"template_{n}.npz").is_file() for n in TEMPLATE_SIZES):
        return {n: load_template(n, folder / f"template_{n}.npz") for n in TEMPLATE_SIZES}
    train_cases = [c for c in (train_cases() if callable(train_cases) else train_cases) if c.mask.any()]
    log(f"building templates from {len(train_cases)} training masks")
    templates = build_templates([c.mask for c in train_cases])
    for n, (v, f) in templates.items():
        save_template(folder / f"template_{n}.npz", v, f, f"mean of {len(train_cases)} training masks")
    return templates


def train(data_dir: str | Path, out_dir: str | Path, config: KidMeshConfig, resume: bool = False,
          device: str = "auto", max_steps: int | None = None, progress: bool = True,
          log: Callable[[str], None] = print, init_from: str | Path | None = None,
          reset_heads: bool = False) -> dict[str, Any]:
    """Train (or resume) a KidMesh model on the cases of `data_dir/patients.tsv`.

    max_steps: stop after this many steps in this call (the run can be resumed later).
    init_from: a weights file or checkpoint whose network weights (and template) start a new
    run (fine-tuning, e.g. under another `template_placement`); the optimiser starts afresh, and
    the run's first validation is at step 0, so best.pt is never worse than the weights it
    started from. reset_heads: zero the displacement heads of those weights (the new run starts
    from the undeformed start mesh).
    Returns the final state record (also written to RUN/state.json)."""
    data_dir, out_dir = Path(data_dir), Path(out_dir)
    sheet = data_dir / "patients.tsv" if data_dir.is_dir() else data_dir
    tc = config.train
    torch.set_num_threads(max(1, int(tc.threads)))
    dev = resolve_device(device, log)
    last = out_dir / "checkpoints" / "last.pt"
    config_file = out_dir / "config.yaml"

    # Everything is checked before the run folder is created or anything in it is written.
    check_run_folder(out_dir)
    if last.is_file() and not resume:
        raise InputError("the run folder already holds a checkpoint: pass --resume to continue it, or choose "
                         "another --out", out_dir)
    if resume and config_file.is_file():
        check_recorded_config(config_file, config, out_dir)
    ckpt = check_resume_checkpoint(last, config, map_location=dev) if resume and last.is_file() else None
    init_state = initial_weights(Path(init_from), config, dev) if init_from is not None and ckpt is None else None
    scenes = tc.data_source == "scenes"
    if scenes:
        scene_rows(data_dir)            # a scenes folder: checked before anything is written
        sheet = data_dir / "scenes.tsv"
    else:
        prepared, zoomed, negatives = _prepared_crops(sheet, out_dir, config, log)

    make_run_folder(out_dir)
    write_text_atomic(config_file, yaml.safe_dump(config.to_dict(), sort_keys=False))
    if scenes:
        regions = load_regions(data_dir, ("train",), out_dir / "cache", log)
        if not regions:
            raise InputError("no training scenes (split 'train') in scenes.tsv", data_dir)
        val_cases = validation_cases(load_regions(data_dir, ("val",), out_dir / "cache", log), config.model,
                                     tc.seed, tc.max_val_cases)
        cases = val_cases
        steps = SyntheticSteps(regions, config.model, tc)
        train_cases = lambda: [steps[k][0].case for k in range(min(TEMPLATE_CROPS, 2 * len(regions)))]  # noqa: E731
        log(f"synthetic training: {len(regions)} scenes, a new image every step; {len(val_cases)} validation crops")
    else:
        cases, train_cases, val_cases = _stored_crops(prepared, zoomed, negatives, tc, log)
    templates = prepare_templates(train_cases, out_dir, log)
    model, optimiser = _new_model(config, templates, dev)
    step, best = 0, None
    if ckpt is not None:
        step, best = _restore(model, optimiser, ckpt, last)
        log(f"resumed at step {step}")
    elif init_state is not None:
        _initialise(model, init_state, reset_heads)
        log(f"network weights from {init_from}" + (" (displacement heads zeroed)" if reset_heads else ""))
    for name in ("log.csv", "val.csv"):
        truncate_after(out_dir / name, step)

    end = tc.steps if max_steps is None else min(tc.steps, step + int(max_steps))
    bar = tqdm(total=tc.steps, initial=step, disable=not progress, desc="kidmesh train", unit="step")
    t0 = time.time()
    if init_state is not None and step == 0 and val_cases:
        best = _validate_and_select(model, val_cases, config, dev, out_dir, step, None, log)
    set_training_mode(model, config)
    drawn = synthetic_batches(regions, config.model, tc, step, end, tc.data_workers) if scenes else None
    while step < end:
        image, mask, golds = _stacked(next(drawn), dev) if scenes else _batch(train_cases, step, tc, dev)
        # Without reconstruction terms only the FEM learns: its meshes would cost a second a step.
        out = model(image, deform=config.loss.reconstructs)
        loss, terms = kidmesh_loss(out, mask, golds, config.loss)
        if not torch.isfinite(loss):
            raise InputError(f"the loss became {float(loss)} at step {step + 1}; lower the learning rate", config_file)
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        optimiser.step()
        step += 1
        bar.update(1)
        bar.set_postfix(loss=f"{terms['total']:.4f}")
        if step % tc.log_every == 0 or step == end:
            append_row(out_dir / "log.csv", LOG_COLUMNS,
                        {"step": step, "epoch": (step * tc.batch_size) // (len(regions) if scenes else len(train_cases)),
                         "seconds": round(time.time() - t0, 2),
                         "final_vertices": out.final[0].vertices.shape[0] if out.final else 0, **terms})
        if val_cases and (step % tc.validate_every == 0 or step == tc.steps):
            best = _validate_and_select(model, val_cases, config, dev, out_dir, step, best, log)
        if step % tc.checkpoint_every == 0 or step == end:
            save_record({"format": CHECKPOINT_FORMAT, "config": config.to_dict(), "model": model.state_dict(),
                         "optimizer": optimiser.state_dict(), "step": step, "best": best,
                         "rng_torch": torch.get_rng_state()}, last)
            _write_state(out_dir, step, tc, best, cases, sheet, config, dev)
    bar.close()
    if not val_cases:
        log("warning: no validation cases: RUN/best.pt is not written; RUN/checkpoints/last.pt holds the weights")
    return _write_state(out_dir, step, tc, best, cases, sheet, config, dev)


def _prepared_crops(sheet: Path, out_dir: Path, config: KidMeshConfig, log: Callable[[str], None]):
    """Check the sheet and crop every case not in the cache, writing nothing ->
    (first crops, second crops of a zoomed model or None, hard negatives or None)."""
    tc, mc = config.train, config.model
    rows, split_of = training_rows(sheet, tc.seed)
    if not any(split_of[r.patient] == "train" for r in rows):
        raise InputError("no training cases (split 'train') in the patients sheet", sheet)
    cache = out_dir / "cache"
    zoom = (mc.zoom_fill, mc.zoom_min_mm) if mc.zoom else None
    prepared = prepare_cases(rows, split_of, cache, mc.input_size, mc.voxel_mm, sheet, log=log)
    zoomed = (prepare_cases(rows, split_of, cache, mc.input_size, mc.voxel_mm, sheet, log=log,
                            zoom=zoom, zoom_normalization=mc.zoom_normalization) if mc.zoom else None)
    if not any(c.split == "train" for c in (zoomed or prepared).cases):
        raise InputError("no training cases (split 'train') in the patients sheet could be cropped", sheet)
    negatives = None
    if tc.hard_negative_share > 0:
        log("hard negatives: locating the other structures of every training image")
        negatives = prepare_negatives([r for r in rows if split_of[r.patient] == "train"], split_of, cache,
                                      mc.input_size, mc.voxel_mm, zoom=zoom, zoom_normalization=mc.zoom_normalization)
    return prepared, zoomed, negatives


def _stored_crops(prepared, zoomed, negatives, tc, log: Callable[[str], None]) -> tuple[list, list, list]:
    """Write the new crops into the cache -> (first crops of every split, training crops,
    validation crops)."""
    cases = store_cases(prepared)
    train_cases = [c for c in cases if c.split == "train"]
    val_cases = [c for c in cases if c.split == "val"][: tc.max_val_cases]
    if zoomed is not None:
        train_cases, val_cases = _zoom_training_cases(train_cases, store_cases(zoomed), tc)
    if negatives is not None:
        train_cases = _with_negatives(train_cases, store_cases(negatives), tc)
        log(f"hard negatives: {len(negatives.cases)} crops of other structures, "
            f"{sum(not c.mask.any() for c in train_cases)} of {len(train_cases)} training crops without a system")
    n_first = len({id(c) for c in cases} & {id(c) for c in train_cases})
    log(f"cases: {describe(cases)} (validation uses {len(val_cases)}; the test split is never used)"
        + (f"; {len(train_cases)} training crops, of them {n_first} first crops" if zoomed is not None else ""))
    return cases, train_cases, val_cases


def _new_model(config: KidMeshConfig, templates: dict[int, tuple], dev) -> tuple[KidMeshNet, torch.optim.Optimizer]:
    """The seeded network on its template, and its Adam optimiser."""
    tc, mc = config.train, config.model
    tv, tf = templates[mc.template_vertices]
    if mc.template_projection == "unit_sphere":
        tv = to_unit_sphere(tv)
    torch.manual_seed(tc.seed)
    model = KidMeshNet(mc, torch.as_tensor(tv), torch.as_tensor(tf)).to(dev)
    # A frozen FEM's parameters get no gradient, so Adam leaves them alone; they stay in the
    # optimiser so that a checkpoint has the same layout either way.
    model.fem.requires_grad_(not tc.freeze_fem)
    return model, torch.optim.Adam(model.parameters(), lr=tc.learning_rate, weight_decay=tc.weight_decay)


def _restore(model: KidMeshNet, optimiser, ckpt: dict[str, Any], path: Path) -> tuple[int, Any]:
    """Load a training checkpoint into the model and optimiser -> (step, best score)."""
    try:
        model.load_state_dict(compatible_state(model, ckpt["model"]))
        optimiser.load_state_dict(ckpt["optimizer"])
        torch.set_rng_state(ckpt["rng_torch"].cpu())
    except (KeyError, RuntimeError, ValueError, TypeError) as err:
        raise InputError(f"the checkpoint does not fit the network: {str(err).splitlines()[0][:300]}",
                         path) from None
    return int(ckpt["step"]), ckpt.get("best")


def _initialise(model: KidMeshNet, state: dict[str, Any], reset_heads: bool) -> None:
    """Start from given network weights; reset_heads zeroes the displacement heads."""
    model.load_state_dict(state)
    if reset_heads:
        with torch.no_grad():
            for stage in model.stages:
                stage.head.weight.zero_()
                stage.head.bias.zero_()


def _batch(train_cases: list, step: int, tc, dev):
    """The augmented samples of one step -> (images (B, 1, S, S, S), masks, pseudo-gold meshes);
    seeded by (seed, epoch) for the order and (seed, sample index) for the augmentation."""
    n_train = len(train_cases)
    samples = []
    for k in range(tc.batch_size):
        flat = step * tc.batch_size + k
        epoch, index = divmod(flat, n_train)
        case = train_cases[_order(n_train, tc.seed, epoch)[index]]
        samples.append(make_sample(case, tc, np.random.default_rng([tc.seed, 104729, flat])))
    return _stacked(samples, dev)


def _stacked(samples: list, dev):
    """Samples -> (images (B, 1, S, S, S), masks, pseudo-gold meshes) on the device."""
    image = torch.stack([s.image for s in samples]).to(dev)
    mask = torch.stack([s.mask for s in samples]).to(dev)
    return image, mask, [GoldMesh(s.gold_points, s.gold_normals).to(dev) for s in samples]


def _validate_and_select(model, val_cases, config: KidMeshConfig, dev, out_dir: Path, step: int, best,
                         log: Callable[[str], None]):
    """Validate, write RUN/best.pt when the score improved, log a val.csv row; the best score."""
    tc = config.train
    metrics = validate(model, val_cases, config, dev)
    score = metrics["dice"] if tc.selection_metric == "dice" else -metrics["chamfer_mm"]
    improved = best is None or score > best
    if improved:
        best = score
        write_weights(out_dir / "best.pt", weights_record(model, config, step, metrics))
    append_row(out_dir / "val.csv", VAL_COLUMNS, {**metrics, "step": step, "best": int(improved)})
    log(f"step {step}: validation dice {metrics['dice']:.4f}, chamfer {metrics['chamfer_mm']:.3f} mm"
        + (" (best so far)" if improved else ""))
    return best


def _zoom_training_cases(first_train: list, zoom_cases: list, tc) -> tuple[list, list]:
    """(training crops, validation crops) of a zoomed model: every zoom crop of the training split
    plus a seeded choice of first crops making up `zoom_first_crop_share` of the whole; the
    validation crops are zoom crops only (the mesh is predicted on those)."""
    zoom_train = [c for c in zoom_cases if c.split == "train"]
    share = tc.zoom_first_crop_share
    n_first = min(len(first_train), int(round(share / (1.0 - share) * len(zoom_train))))
    chosen = np.random.default_rng([tc.seed, 3571]).permutation(len(first_train))[:n_first]
    return zoom_train + [first_train[i] for i in sorted(chosen)], \
        [c for c in zoom_cases if c.split == "val"][: tc.max_val_cases]


def _with_negatives(train_cases: list, negatives: list, tc) -> list:
    """The training crops plus a seeded choice of hard negatives making up `hard_negative_share`
    of the whole (each negative at most once, so fewer when there are not enough)."""
    share = tc.hard_negative_share
    n = min(len(negatives), int(round(share / (1.0 - share) * len(train_cases))))
    chosen = np.random.default_rng([tc.seed, 6007]).permutation(len(negatives))[:n]
    return train_cases + [negatives[i] for i in sorted(chosen)]


def _write_state(out_dir: Path, step: int, tc, best, cases, sheet: Path, config: KidMeshConfig, dev) -> dict[str, Any]:
    state = {"step": step, "steps": tc.steps, "best_score": best, "selection_metric": tc.selection_metric,
             "splits": describe(cases), "provenance": provenance(inputs={"patients": sheet},
                                                                   parameters=config.to_dict(), seed=tc.seed,
                                                                   device=str(dev))}
    write_text_atomic(out_dir / "state.json", json.dumps(state, indent=2, default=str))
    return state
