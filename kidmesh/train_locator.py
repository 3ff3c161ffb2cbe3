"""Training the learned kidney locator on domain-randomised images of synthetic abdomens.

    train_locator(scenes_dir, run_dir, LocatorTrainConfig(...))

Every step takes one training scene (`kidmesh synth` output, split "train"), draws a new
appearance (`kidmesh.synth.appearance.draw_appearance`; with `free_contrast_probability` > 0 that
share of the images has every label's intensity drawn at random, a contrast no urogram has, so
that the locator learns the kidney's shape and place rather than bright urine), acquires the image over the whole scene
(`acquire`, slices no finer than the 2 mm labels the locator is trained from), makes the
locator's input from it exactly as at inference (`kidmesh.learned_locator.locator_input`) and
fits the kidney and collecting-system masks of the scene resampled onto that grid (Dice + binary
cross-entropy over the three deep-supervision levels). Validation: the validation scenes, each
acquired with fixed appearance seeds; the metric is the share of images whose best candidate
lies inside the target kidney (ties broken by the mean distance to the target system's centre).

A run may start from another run's weights (`init_from`, a locator weights file). Run folder:
RUN/checkpoints/last.pt (model, optimiser, step, RNG state, configuration; resumable), RUN/best.pt
+ .sha256 (the locator weights format), RUN/log.csv, RUN/val.csv, RUN/cache/ (2 mm label
volumes). Checkpoints are weights_only-readable.
"""
from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
import torch.nn.functional as F

from foundation.atomic import atomic_file
from foundation.errors import InputError
from kidmesh.checkpoint import save_record, write_weights
from kidmesh.learned_locator import (build_locator, candidates_from_probabilities, load_locator, locator_input,
                                     locator_probabilities, locator_record)
from kidmesh.resample import resample_to_grid
from kidmesh.run_log import append_row
from kidmesh.synth.appearance import TRAINING_APPEARANCE, acquire, draw_appearance
from kidmesh.synth.labels import INDEX, KIDNEY, KIDNEY_CONTRALATERAL, URINE
from kidmesh.synth.scene import read_scene
from kidmesh.synth.training_data import scene_rows
from kidmesh.train import check_run_folder, make_run_folder
from kidmesh.volume_io import Volume

LABEL_STEP = 2                   # the locator learns from labels subsampled to 2 mm
CHECKPOINT_FORMAT = "kidmesh-locator-checkpoint-v1"
LOG_COLUMNS = ("step", "seconds", "loss")
VAL_COLUMNS = ("step", "inside_kidney", "distance_mm", "n_images", "best")
SYSTEM_LABELS = (URINE, INDEX["urine_contralateral"])


@dataclass(frozen=True)
class LocatorTrainConfig:
    steps: int = 3000
    learning_rate: float = 1e-3
    seed: int = 0
    threads: int = 1
    checkpoint_every: int = 100
    validate_every: int = 250
    log_every: int = 10
    val_draws: int = 2            # fixed appearances per validation scene
    max_val_scenes: int = 32
    free_contrast_probability: float = 0.0   # of a training image with every label's intensity random
    init_from: str | None = None  # a locator weights file the new run starts from


@dataclass
class LocatorScene:
    """One scene's labels subsampled for the locator, and where its target kidney and system are."""

    key: str
    split: str
    labels: np.ndarray            # (X, Y, Z) uint8 at 2 mm
    urine_fraction: np.ndarray    # (X, Y, Z) float32
    affine: np.ndarray            # (4, 4)
    system_centre_mm: np.ndarray


def load_scenes(scenes_dir: str | Path, splits: tuple[str, ...], cache_dir: Path,
                log: Callable[[str], None] = print) -> list[LocatorScene]:
    """The scenes of `splits`, subsampled to LABEL_STEP mm and cached as npz under `cache_dir`."""
    scenes_dir = Path(scenes_dir)
    cache_dir.mkdir(parents=True, exist_ok=True)
    out = []
    for row in scene_rows(scenes_dir):
        if row["split"] not in splits:
            continue
        key = f"{row['patient']}_{row['stage']}"
        cached = cache_dir / f"{key}.npz"
        if not cached.is_file():
            scene = read_scene(scenes_dir / row["folder"])
            s = LABEL_STEP
            affine = scene.affine.copy()
            affine[:3, :3] *= s
            with atomic_file(cached) as tmp, open(tmp, "wb") as fh:
                np.savez_compressed(fh, labels=scene.labels[::s, ::s, ::s], affine=affine,
                                    urine_fraction=scene.urine_fraction[::s, ::s, ::s].astype(np.float16),
                                    system_centre_mm=np.asarray(scene.system_centre_mm, dtype=np.float64))
        with np.load(cached) as data:
            out.append(LocatorScene(key, row["split"], data["labels"], data["urine_fraction"].astype(np.float32),
                                    data["affine"], data["system_centre_mm"]))
    log(f"locator scenes ({', '.join(splits)}): {len(out)}")
    return out


def scene_targets(scene: LocatorScene, grid: np.ndarray, shape: tuple[int, int, int]) -> dict[str, np.ndarray]:
    """Boolean kidney, system and target-kidney masks of the scene on the locator grid."""
    def on_grid(mask: np.ndarray) -> np.ndarray:
        volume = Volume(mask.astype(np.float32), scene.affine)
        return resample_to_grid(volume, grid, shape, fill=0.0) > 0.5

    return {"kidney": on_grid(np.isin(scene.labels, KIDNEY + KIDNEY_CONTRALATERAL)),
            "system": on_grid(np.isin(scene.labels, SYSTEM_LABELS)),
            "target_kidney": on_grid(np.isin(scene.labels, KIDNEY))}


def coarse_appearance(appearance):
    """The drawn appearance with pixels and slices no finer than the locator's 2 mm labels (the
    point-spread function scaled with them)."""
    g = appearance.geometry
    in_plane = max(g.in_plane_mm, float(LABEL_STEP))
    geometry = dataclasses.replace(g, in_plane_mm=in_plane, slice_mm=max(g.slice_mm, float(LABEL_STEP)),
                                   fwhm_mm=g.fwhm_mm * in_plane / g.in_plane_mm)
    return dataclasses.replace(appearance, geometry=geometry)


#: LocatorTrainConfig fields a resumed run must share with its checkpoint (the others say how long
#: to run, how often to log, or where it started).
RESUME_FIELDS = ("learning_rate", "seed", "free_contrast_probability", "val_draws", "max_val_scenes")


def sample_image(scene: LocatorScene, rng: np.random.Generator, settings=TRAINING_APPEARANCE
                 ) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """One randomised image of the scene as the locator sees it -> (input, grid, targets)."""
    appearance = coarse_appearance(draw_appearance(rng, settings))
    volume = acquire(scene.labels, scene.urine_fraction, scene.affine, appearance, rng)
    array, grid = locator_input(volume)
    return array, grid, scene_targets(scene, grid, array.shape)


def locator_loss(seg: list[torch.Tensor], target: torch.Tensor) -> torch.Tensor:
    """Dice + binary cross-entropy of each deep-supervision level against the target (1, 2, X, Y, Z),
    average-pooled to the level's size."""
    total = seg[0].new_zeros(())
    for logits in seg:
        t = F.adaptive_avg_pool3d(target, logits.shape[-3:]) if logits.shape[-3:] != target.shape[-3:] else target
        p = torch.sigmoid(logits)
        inter = (p * t).sum(dim=(2, 3, 4))
        dice = 1.0 - (2.0 * inter + 1.0) / (p.sum(dim=(2, 3, 4)) + t.sum(dim=(2, 3, 4)) + 1.0)
        total = total + dice.mean() + F.binary_cross_entropy_with_logits(logits, t)
    return total / len(seg)


def validate_locator(model, scenes: list[LocatorScene], config: LocatorTrainConfig) -> dict[str, float]:
    """Share of validation images whose best candidate lies inside the target kidney, and the
    mean distance (mm) from it to the target system's centre (150 mm when nothing is found)."""
    model.eval()
    inside, distances = [], []
    for k, scene in enumerate(scenes[: config.max_val_scenes]):
        for draw in range(config.val_draws):
            rng = np.random.default_rng([config.seed, 9973, k, draw])
            array, grid, targets = sample_image(scene, rng)
            found = candidates_from_probabilities(locator_probabilities(model, array), grid)
            if not found:
                inside.append(0.0)
                distances.append(150.0)
                continue
            ijk = np.rint(np.linalg.solve(grid, np.r_[found[0].center_mm, 1.0])[:3]).astype(int)
            ok = bool(np.all(ijk >= 0) and np.all(ijk < array.shape) and targets["target_kidney"][tuple(ijk)])
            inside.append(float(ok))
            distances.append(float(np.linalg.norm(found[0].center_mm - scene.system_centre_mm)))
    model.train()
    return {"inside_kidney": float(np.mean(inside)), "distance_mm": float(np.mean(distances)),
            "n_images": float(len(inside))}


def train_locator(scenes_dir: str | Path, run_dir: str | Path, config: LocatorTrainConfig = LocatorTrainConfig(),
                  resume: bool = False, max_steps: int | None = None,
                  log: Callable[[str], None] = print) -> dict[str, Any]:
    """Train (or resume) the locator; returns the last validation record."""
    run_dir = Path(run_dir)
    last = run_dir / "checkpoints" / "last.pt"
    check_run_folder(run_dir)                   # everything is checked before anything is written
    scene_rows(Path(scenes_dir))
    if last.is_file() and not resume:
        raise InputError("the run folder already holds a checkpoint: pass --resume, or choose another --out", run_dir)
    make_run_folder(run_dir)
    torch.set_num_threads(max(1, config.threads))
    train_scenes = load_scenes(scenes_dir, ("train",), run_dir / "cache", log)
    val_scenes = load_scenes(scenes_dir, ("val",), run_dir / "cache", log)
    if not train_scenes:
        raise InputError("no training scenes (split 'train') in scenes.tsv", scenes_dir)
    torch.manual_seed(config.seed)
    model = build_locator()
    optimiser = torch.optim.Adam(model.parameters(), lr=config.learning_rate)
    settings = dataclasses.replace(TRAINING_APPEARANCE, free_contrast_probability=config.free_contrast_probability)
    step, best = 0, None
    recorded = {k: getattr(config, k) for k in RESUME_FIELDS}
    if resume and last.is_file():
        ckpt = torch.load(last, map_location="cpu", weights_only=True)
        if ckpt.get("format") != CHECKPOINT_FORMAT:
            raise InputError("not a locator training checkpoint", last)
        changed = [k for k, v in (ckpt.get("config") or {}).items() if k in recorded and recorded[k] != v]
        if changed:
            raise InputError(f"the run was started with other {', '.join(changed)}; resume with the same "
                             "options, or choose another --out", run_dir)
        model.load_state_dict(ckpt["model"])
        optimiser.load_state_dict(ckpt["optimizer"])
        torch.set_rng_state(ckpt["rng_torch"])
        step, best = int(ckpt["step"]), ckpt.get("best")
        log(f"resumed at step {step}")
    elif config.init_from:
        start, record = load_locator(config.init_from)
        model.load_state_dict(start.state_dict())
        log(f"started from {config.init_from} (step {record['step']})")
    end = config.steps if max_steps is None else min(config.steps, step + max_steps)
    metrics: dict[str, float] = {}
    t0 = time.time()
    model.train()
    while step < end:
        order = np.random.default_rng([config.seed, 7919, step // len(train_scenes)]).permutation(len(train_scenes))
        scene = train_scenes[order[step % len(train_scenes)]]
        array, _, targets = sample_image(scene, np.random.default_rng([config.seed, 104729, step]), settings)
        target = torch.as_tensor(np.stack([targets["kidney"], targets["system"]]).astype(np.float32))[None]
        _, seg = model(torch.as_tensor(array)[None, None])
        loss = locator_loss(seg, target)
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        optimiser.step()
        step += 1
        if step % config.log_every == 0:
            append_row(run_dir / "log.csv", LOG_COLUMNS, {"step": step, "seconds": round(time.time() - t0, 1),
                                                       "loss": float(loss.detach())})
        if val_scenes and (step % config.validate_every == 0 or step == config.steps):
            metrics = validate_locator(model, val_scenes, config)
            score = metrics["inside_kidney"] - 1e-4 * metrics["distance_mm"]
            improved = best is None or score > best
            if improved:
                best = score
                write_weights(run_dir / "best.pt", locator_record(model, step, metrics))
            append_row(run_dir / "val.csv", VAL_COLUMNS, {**metrics, "step": step, "best": int(improved)})
            log(f"step {step}: {metrics['inside_kidney']:.3f} inside the kidney, {metrics['distance_mm']:.1f} mm"
                + (" (best so far)" if improved else ""))
        if step % config.checkpoint_every == 0 or step == end:
            save_record({"format": CHECKPOINT_FORMAT, "model": model.state_dict(), "optimizer": optimiser.state_dict(),
                         "step": step, "best": best, "rng_torch": torch.get_rng_state(), "config": recorded}, last)
    return {"step": step, "best": best, **metrics}
