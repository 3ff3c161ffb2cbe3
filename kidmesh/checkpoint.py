"""KidMesh weights on disk: formats, loading, compatibility, the shipped file and its checksum.

Two record formats, both plain dictionaries that `torch.load(path, weights_only=True)` reads
(tensors, numbers, strings, lists and dicts only):
    kidmesh-weights-v1      the inference format (RUN/best.pt, the shipped weights): config, model
                            state (with the template), step, validation metrics
    kidmesh-checkpoint-v1   a training checkpoint (RUN/checkpoints/last.pt): the same plus the
                            optimiser state, the best score and the random-number state
A weights file is checked against a `<name>.sha256` sidecar when there is one; the shipped file
must have its sidecar. A corrupt, mismatched or foreign file is an InputError naming it.
"""
from __future__ import annotations

import hashlib
import io
from pathlib import Path
from typing import Any, Callable

import torch

from foundation.atomic import atomic_file, write_text_atomic
from foundation.errors import InputError
from foundation.provenance import sha256_of
from kidmesh import ASSET_DIR
from kidmesh.model.config import KidMeshConfig, config_from_dict
from kidmesh.model.kidmesh_net import KidMeshNet
from kidmesh.templates import ellipsoid_template

CHECKPOINT_FORMAT = "kidmesh-checkpoint-v1"
WEIGHTS_FORMAT = "kidmesh-weights-v1"

SHIPPED_WEIGHTS = ASSET_DIR / "kidmesh_cpu64.pt"


def tensor_digest(state: dict[str, torch.Tensor]) -> str:
    """SHA-256 (hex) of a table of tensors: names, dtypes, shapes and values, in name order. Two
    files holding the same tensors (the same U-Net saved with other stages) get the same digest."""
    digest = hashlib.sha256()
    for name in sorted(state):
        tensor = state[name].detach().cpu().contiguous()
        digest.update(f"{name}|{tensor.dtype}|{tuple(tensor.shape)}|".encode())
        digest.update(tensor.numpy().tobytes() if tensor.dtype != torch.bfloat16
                      else tensor.view(torch.int16).numpy().tobytes())
    return digest.hexdigest()


def save_record(obj: dict[str, Any], path: Path) -> None:
    """Write a checkpoint or weights record atomically (torch.save into memory, then rename)."""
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
    save_record(record, path)
    digest = sha256_of(path)
    write_text_atomic(path.with_suffix(".sha256"), f"{digest}  {path.name}\n")
    return digest


def initial_weights(path: Path, config: KidMeshConfig, dev) -> dict[str, Any]:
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


# (weights path, device) -> (model, config, record), reused while the file's mtime is unchanged
_MODEL_CACHE: dict[tuple[str, str], tuple[Any, Any, dict[str, Any]]] = {}


def shipped_weights_available() -> bool:
    """True when this installation has the shipped weights and their recorded checksum."""
    return SHIPPED_WEIGHTS.is_file() and SHIPPED_WEIGHTS.with_suffix(".sha256").is_file()


def verify_checksum(path: Path, required: bool) -> str | None:
    """Compare a file with its `<name>.sha256` sidecar; returns the digest (None if no sidecar
    and not required)."""
    sidecar = path.with_suffix(".sha256")
    if not sidecar.is_file():
        if required:
            raise InputError(f"the shipped weights have no recorded checksum ({sidecar.name} missing)", path)
        return None
    try:
        expected = sidecar.read_text(encoding="utf-8").split()[0].lower()
    except (OSError, IndexError) as err:
        raise InputError(f"unreadable checksum file {sidecar.name}: {err}", path) from None
    actual = sha256_of(path)
    if actual != expected:
        raise InputError(f"SHA-256 {actual[:16]}... does not match the recorded {expected[:16]}... "
                         f"({sidecar.name}): the weights file is corrupt or was replaced", path)
    return actual


def load_weights(weights_path: str | Path | None = None, device: str = "auto", log=print):
    """(model in eval mode on its device, KidMeshConfig, record) for a weights file or the shipped one."""
    if weights_path is None:
        if not SHIPPED_WEIGHTS.is_file():
            raise InputError("no shipped KidMesh weights in this installation yet; pass --weights RUN/best.pt "
                             "(train with `kidmesh train`)", SHIPPED_WEIGHTS)
        path, required = SHIPPED_WEIGHTS, True
    else:
        path, required = Path(weights_path), False
    dev = resolve_device(device, log)
    key = (str(path.resolve()), str(dev))
    stat = path.stat() if path.is_file() else None
    cached = _MODEL_CACHE.get(key)
    if cached is not None and stat is not None and cached[2].get("mtime_ns") == stat.st_mtime_ns:
        return cached
    digest = verify_checksum(path, required)
    data = load_checkpoint(path, map_location="cpu")
    model, config = model_from_checkpoint(data, path)
    model.to(dev).eval()
    record = {"weights": str(path), "sha256": digest or sha256_of(path), "checksum_verified": digest is not None,
              "step": int(data.get("step", 0)), "metrics": data.get("metrics", {}), "device": str(dev),
              "mtime_ns": stat.st_mtime_ns if stat else None}
    _MODEL_CACHE[key] = (model, config, record)
    return model, config, record
