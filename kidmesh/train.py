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

import csv
import io
import json
import os
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from foundation.atomic import atomic_file, write_text_atomic
from foundation.errors import EnvironmentFailure, InputError
from foundation.provenance import provenance, sha256_of

from kidmesh.model.config import KidMeshConfig, config_from_dict
from kidmesh.model.kidmesh_net import KidMeshNet

CHECKPOINT_FORMAT = "kidmesh-checkpoint-v1"
WEIGHTS_FORMAT = "kidmesh-weights-v1"
LOG_COLUMNS = ("step", "epoch", "seconds", "total", "extraction", "chamfer", "laplacian", "normal", "edge",
               "area", "seal", "final_vertices")
VAL_COLUMNS = ("step", "dice", "chamfer_mm", "n_cases", "best")


# ------------------------------------------------------------------------------ checkpoints

def _save(obj: dict[str, Any], path: Path) -> None:
    buffer = io.BytesIO()
    torch.save(obj, buffer)
    with atomic_file(path) as tmp:
        tmp.write_bytes(buffer.getvalue())


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Read a checkpoint or weights file with weights_only=True; InputError if it is not one."""
    path = Path(path)
    if not path.is_file():
        raise InputError("weights file not found", path)
    try:
        data = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as err:  # torch raises many types for corrupt files (pickle, zip, runtime)
        raise InputError(f"not a readable KidMesh weights file (corrupt or truncated?): {type(err).__name__}: "
                         f"{str(err).splitlines()[0][:200] if str(err) else ''}", path) from None
    if not isinstance(data, dict) or data.get("format") not in (CHECKPOINT_FORMAT, WEIGHTS_FORMAT):
        raise InputError("not a KidMesh weights file (no kidmesh format record)", path)
    for key in ("config", "model"):
        if key not in data:
            raise InputError(f"KidMesh weights file lacks '{key}'", path)
    return data


_STAT_SUFFIXES = (".running_mean", ".running_var", ".num_batches_tracked")


def compatible_state(model: torch.nn.Module, state: dict[str, Any]) -> dict[str, Any]:
    """Drop running-statistics entries the model's layers do not keep (checkpoints written
    before the graph layers' BatchNorm used per-mesh statistics); nothing else is touched."""
    own = model.state_dict()
    return {k: v for k, v in state.items() if k in own or not k.endswith(_STAT_SUFFIXES)}


def model_from_checkpoint(data: dict[str, Any], path: str | Path | None = None) -> tuple[KidMeshNet, KidMeshConfig]:
    """Rebuild the network recorded in a checkpoint; InputError on any mismatch."""
    config = config_from_dict(data["config"], path)
    state = data["model"]
    try:
        model = KidMeshNet(config.model, state["template_vertices"], state["template_faces"])
        model.load_state_dict(compatible_state(model, state), strict=True)
    except (KeyError, RuntimeError, ValueError) as err:
        raise InputError(f"the weights do not fit the network they describe: {str(err).splitlines()[0][:300]}",
                         path) from None
    return model, config


def weights_record(model: KidMeshNet, config: KidMeshConfig, step: int, metrics: dict[str, float]) -> dict[str, Any]:
    return {"format": WEIGHTS_FORMAT, "config": config.to_dict(), "model": model.state_dict(), "step": int(step),
            "metrics": {k: float(v) for k, v in metrics.items()}}


def write_weights(path: str | Path, record: dict[str, Any]) -> str:
    """Write a weights file and its `<name>.sha256` sidecar; returns the hex digest."""
    path = Path(path)
    _save(record, path)
    digest = sha256_of(path)
    write_text_atomic(path.with_suffix(".sha256"), f"{digest}  {path.name}\n")
    return digest


# ------------------------------------------------------------------------------ helpers

def resolve_device(device: str, log: Callable[[str], None] = print) -> torch.device:
    """'auto' -> cuda if available else cpu; 'cuda' without a GPU -> cpu with a loud warning."""
    if device not in ("auto", "cpu", "cuda"):
        raise InputError(f"--device must be auto, cpu or cuda, got {device!r}")
    if device == "cpu":
        return torch.device("cpu")
    if torch.cuda.is_available():
        return torch.device("cuda")
    if device == "cuda":
        log("WARNING: --device cuda was asked for but no CUDA GPU is available: running on the CPU "
            "(much slower)")
    return torch.device("cpu")


def _order(n: int, seed: int, epoch: int) -> np.ndarray:
    return np.random.default_rng([seed, 7919, epoch]).permutation(n)


def _normalised_to_mm(size: int, voxel_mm: float) -> float:
    return (size - 1) / 2.0 * voxel_mm


def validate(model: KidMeshNet, cases, config: KidMeshConfig, device: torch.device) -> dict[str, float]:
    """Mean Dice of the rasterised final mesh against the cropped mask, and mean symmetric
    Chamfer (mean of point-to-nearest-point distances, mm) against the pseudo-gold mesh."""
    from kidmesh.dataset import make_sample
    from kidmesh.losses import nearest_index
    from kidmesh.metrics import dice, rasterize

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


def _truncate_csv(path: Path, step: int) -> None:
    """Drop rows logged after `step` (they were written after the checkpoint a resume starts from)."""
    if not path.is_file():
        return
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    if not rows:
        return
    kept = [rows[0]] + [r for r in rows[1:] if r and int(r[0]) <= step]
    buffer = io.StringIO()
    csv.writer(buffer).writerows(kept)
    write_text_atomic(path, buffer.getvalue())


def _append_csv(path: Path, columns: tuple[str, ...], row: dict[str, Any]) -> None:
    new = not path.is_file()
    with open(path, "a", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=columns, extrasaction="ignore")
        if new:
            writer.writeheader()
        writer.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()})


def check_resume_checkpoint(path: Path, config: KidMeshConfig, map_location: str | torch.device = "cpu"
                            ) -> dict[str, Any]:
    """Read RUN/checkpoints/last.pt (weights_only) and check it against the network of `config`
    before anything is loaded or written: a training checkpoint, every tensor of the network
    present with its shape, an optimiser state for as many parameters. InputError names the file."""
    ckpt = load_checkpoint(path, map_location=map_location)
    if ckpt.get("format") != CHECKPOINT_FORMAT:
        raise InputError(f"not a training checkpoint (format {ckpt.get('format')!r}, expected "
                         f"{CHECKPOINT_FORMAT!r}; a best.pt weights file cannot be resumed)", path)
    missing = [k for k in ("optimizer", "step", "rng_torch") if k not in ckpt]
    if missing:
        raise InputError(f"the training checkpoint lacks {', '.join(missing)}", path)
    state = ckpt["model"]
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise InputError("the checkpoint's model record is not a table of tensors", path)
    from kidmesh.templates import ellipsoid_template

    mc = config.model
    try:
        reference = KidMeshNet(mc, *(torch.as_tensor(a) for a in ellipsoid_template(mc.template_vertices)))
    except ValueError as err:
        raise InputError(f"the configuration's network cannot be built: {err}", path) from None
    expected = reference.state_dict()
    given = compatible_state(reference, state)
    problems = [f"{k} missing" for k in expected if k not in given]
    problems += [f"{k} unexpected" for k in given if k not in expected]
    problems += [f"{k} has shape {tuple(given[k].shape)}, the network {tuple(v.shape)}"
                 for k, v in expected.items() if k in given and tuple(given[k].shape) != tuple(v.shape)]
    if problems:
        shown = "; ".join(problems[:3]) + (f"; and {len(problems) - 3} more" if len(problems) > 3 else "")
        raise InputError(f"the checkpoint's weights do not fit the network of this configuration (another "
                         f"architecture?): {shown}", path)
    optimiser = ckpt["optimizer"]
    n_params = len(list(reference.parameters()))
    groups = optimiser.get("param_groups") if isinstance(optimiser, dict) else None
    if (not isinstance(groups, list) or "state" not in optimiser
            or sum(len(g.get("params", ())) if isinstance(g, dict) else 0 for g in groups) != n_params):
        raise InputError(f"the checkpoint's optimiser state does not fit the network ({n_params} parameters)", path)
    if not isinstance(ckpt["rng_torch"], torch.Tensor) or ckpt["rng_torch"].dtype != torch.uint8:
        raise InputError("the checkpoint's random-number state is not a byte tensor", path)
    if isinstance(ckpt["step"], bool) or not isinstance(ckpt["step"], int) or ckpt["step"] < 0:
        raise InputError(f"the checkpoint's step {ckpt['step']!r} is not a non-negative integer", path)
    return ckpt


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
    from kidmesh.templates import TEMPLATE_SIZES, build_templates, load_template, save_template

    folder = out_dir / "templates"
    if all((folder / f"template_{n}.npz").is_file() for n in TEMPLATE_SIZES):
        return {n: load_template(n, folder / f"template_{n}.npz") for n in TEMPLATE_SIZES}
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
    import yaml
    from tqdm import tqdm

    from kidmesh.dataset import describe, make_sample, prepare_cases, prepare_negatives, store_cases, training_rows
    from kidmesh.losses import GoldMesh, kidmesh_loss
    from kidmesh.templates import to_unit_sphere

    data_dir, out_dir = Path(data_dir), Path(out_dir)
    sheet = data_dir / "patients.tsv" if data_dir.is_dir() else data_dir
    tc, mc = config.train, config.model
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
        try:
            recorded = yaml.safe_load(config_file.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, yaml.YAMLError) as err:
            raise InputError(f"cannot read the run's recorded configuration: {str(err).splitlines()[0][:200]}",
                             config_file) from None
        if recorded != config.to_dict():
            raise InputError("the configuration differs from the one this run was started with "
                             f"({config_file}); resume with the same configuration", out_dir)
    ckpt = check_resume_checkpoint(last, config, map_location=dev) if resume and last.is_file() else None
    init_state = None
    if init_from is not None and ckpt is None:
        init_state = _initial_weights(Path(init_from), config, dev)
    rows, split_of = training_rows(sheet, tc.seed)
    if not any(split_of[r.patient] == "train" for r in rows):
        raise InputError("no training cases (split 'train') in the patients sheet", sheet)
    prepared = prepare_cases(rows, split_of, out_dir / "cache", mc.input_size, mc.voxel_mm, sheet, log=log)
    zoomed = (prepare_cases(rows, split_of, out_dir / "cache", mc.input_size, mc.voxel_mm, sheet, log=log,
                            zoom=(mc.zoom_fill, mc.zoom_min_mm), zoom_normalization=mc.zoom_normalization)
              if mc.zoom else None)
    if not any(c.split == "train" for c in (zoomed or prepared).cases):
        raise InputError("no training cases (split 'train') in the patients sheet could be cropped", sheet)
    negatives = None
    if tc.hard_negative_share > 0:
        log("hard negatives: locating the other structures of every training image")
        negatives = prepare_negatives([r for r in rows if split_of[r.patient] == "train"], split_of,
                                      out_dir / "cache", mc.input_size, mc.voxel_mm,
                                      zoom=(mc.zoom_fill, mc.zoom_min_mm) if mc.zoom else None,
                                      zoom_normalization=mc.zoom_normalization)

    make_run_folder(out_dir)
    write_text_atomic(config_file, yaml.safe_dump(config.to_dict(), sort_keys=False))
    cases = store_cases(prepared)
    train_cases = [c for c in cases if c.split == "train"]
    val_cases = [c for c in cases if c.split == "val"][: tc.max_val_cases]
    if zoomed is not None:
        train_cases, val_cases = _zoom_training_cases(train_cases, store_cases(zoomed), tc)
    if negatives is not None:
        train_cases = _with_negatives(train_cases, store_cases(negatives), tc)
        log(f"hard negatives: {len(negatives.cases)} crops of other structures, "
            f"{sum(not c.mask.any() for c in train_cases)} of {len(train_cases)} training crops without a system")
    log(f"cases: {describe(cases)} (validation uses {len(val_cases)}; the test split is never used)"
        + (f"; {len(train_cases)} training crops, of them {len({id(c) for c in cases} & {id(c) for c in train_cases})} first crops"
           if zoomed is not None else ""))

    templates = prepare_templates([c for c in train_cases if c.mask.any()], out_dir, log)
    tv, tf = templates[mc.template_vertices]
    if mc.template_projection == "unit_sphere":
        tv = to_unit_sphere(tv)
    torch.manual_seed(tc.seed)
    model = KidMeshNet(mc, torch.as_tensor(tv), torch.as_tensor(tf)).to(dev)
    # A frozen FEM's parameters get no gradient, so Adam leaves them alone; they stay in the
    # optimiser so that a checkpoint has the same layout either way.
    model.fem.requires_grad_(not tc.freeze_fem)
    optimiser = torch.optim.Adam(model.parameters(), lr=tc.learning_rate, weight_decay=tc.weight_decay)
    step, best = 0, None
    if ckpt is not None:
        try:
            model.load_state_dict(compatible_state(model, ckpt["model"]))
            optimiser.load_state_dict(ckpt["optimizer"])
            torch.set_rng_state(ckpt["rng_torch"].cpu())
        except (KeyError, RuntimeError, ValueError, TypeError) as err:
            raise InputError(f"the checkpoint does not fit the network: {str(err).splitlines()[0][:300]}",
                             last) from None
        step, best = int(ckpt["step"]), ckpt.get("best")
        log(f"resumed at step {step}")
    elif init_state is not None:
        model.load_state_dict(init_state)
        if reset_heads:
            with torch.no_grad():
                for stage in model.stages:
                    stage.head.weight.zero_()
                    stage.head.bias.zero_()
        log(f"network weights from {init_from}" + (" (displacement heads zeroed)" if reset_heads else ""))
    for name in ("log.csv", "val.csv"):
        _truncate_csv(out_dir / name, step)

    end = tc.steps if max_steps is None else min(tc.steps, step + int(max_steps))
    n_train = len(train_cases)
    bar = tqdm(total=tc.steps, initial=step, disable=not progress, desc="kidmesh train", unit="step")
    t0 = time.time()
    if init_state is not None and step == 0 and val_cases:
        best = _validate_and_select(model, val_cases, config, dev, out_dir, step, None, log)
    set_training_mode(model, config)
    while step < end:
        samples = []
        for k in range(tc.batch_size):
            flat = step * tc.batch_size + k
            epoch, index = divmod(flat, n_train)
            case = train_cases[_order(n_train, tc.seed, epoch)[index]]
            samples.append(make_sample(case, tc, np.random.default_rng([tc.seed, 104729, flat])))
        image = torch.stack([s.image for s in samples]).to(dev)
        mask = torch.stack([s.mask for s in samples]).to(dev)
        golds = [GoldMesh(s.gold_points, s.gold_normals).to(dev) for s in samples]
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
            _append_csv(out_dir / "log.csv", LOG_COLUMNS, {"step": step, "epoch": (step * tc.batch_size) // n_train,
                                                           "seconds": round(time.time() - t0, 2),
                                                           "final_vertices": out.final[0].vertices.shape[0] if out.final else 0, **terms})
        if val_cases and (step % tc.validate_every == 0 or step == tc.steps):
            best = _validate_and_select(model, val_cases, config, dev, out_dir, step, best, log)
        if step % tc.checkpoint_every == 0 or step == end:
            _save({"format": CHECKPOINT_FORMAT, "config": config.to_dict(), "model": model.state_dict(),
                   "optimizer": optimiser.state_dict(), "step": step, "best": best,
                   "rng_torch": torch.get_rng_state()}, last)
            state = _write_state(out_dir, step, tc, best, cases, sheet, config, dev)
    bar.close()
    if not val_cases:
        log("warning: no validation cases: RUN/best.pt is not written; RUN/checkpoints/last.pt holds the weights")
    return _write_state(out_dir, step, tc, best, cases, sheet, config, dev)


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
    _append_csv(out_dir / "val.csv", VAL_COLUMNS, {**metrics, "step": step, "best": int(improved)})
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


def _initial_weights(path: Path, config: KidMeshConfig, dev) -> dict[str, Any]:
    """The network weights of `path` checked against `config`'s network (InputError naming the
    file when they do not fit); read before anything is written."""
    data = load_checkpoint(path, map_location=dev)
    state = data["model"]
    try:
        probe = KidMeshNet(config.model, state["template_vertices"], state["template_faces"])
        state = compatible_state(probe, state)
        probe.load_state_dict(state, strict=True)
    except (KeyError, RuntimeError, ValueError) as err:
        raise InputError(f"these weights do not fit the configured network: {str(err).splitlines()[0][:300]}",
                         path) from None
    return state


def _write_state(out_dir: Path, step: int, tc, best, cases, sheet: Path, config: KidMeshConfig, dev) -> dict[str, Any]:
    from kidmesh.dataset import describe

    state = {"step": step, "steps": tc.steps, "best_score": best, "selection_metric": tc.selection_metric,
             "splits": describe(cases), "provenance": provenance(inputs={"patients": sheet},
                                                                   parameters=config.to_dict(), seed=tc.seed,
                                                                   device=str(dev))}
    write_text_atomic(out_dir / "state.json", json.dumps(state, indent=2, default=str))
    return state
