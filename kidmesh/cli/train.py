"""`kidmesh train`: train (or resume) the KidMesh network on a patients sheet."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from foundation.errors import InputError

# The recipes of the shipped weights (in a source checkout; pass --config otherwise): the U-Net's,
# and the whole file's with its deformation stages (the stage trainer's).
CONFIGS = Path(__file__).resolve().parents[2] / "configs"
DEFAULT_CONFIG = CONFIGS / "shipped_unet.yaml"
DEFAULT_STAGE_CONFIG = CONFIGS / "shipped.yaml"


def register(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "train", help="train the KidMesh network end to end (resumable, validation-selected)",
        description="Trains KidMesh on DIR/patients.tsv (columns patient, stage, image, mask, split; the "
                    "layout of `kidmesh phantom` and of your own data). Writes checkpoints, logs and the "
                    "best-on-validation weights (RUN/best.pt, with RUN/best.sha256) into RUN; the test "
                    "split is never used. A killed run continues with --resume.")
    p.add_argument("--data", required=True, type=Path, metavar="DIR", help="folder holding patients.tsv (or the sheet)")
    p.add_argument("--out", required=True, type=Path, metavar="RUN", help="run folder")
    p.add_argument("--config", type=Path, default=None, metavar="YAML",
                   help="training configuration (default: the shipped recipe, configs/shipped_unet.yaml, "
                        "or with --stages-only configs/shipped.yaml)")
    p.add_argument("--resume", action="store_true", help="continue from RUN/checkpoints/last.pt")
    p.add_argument("--init-from", type=Path, default=None, metavar="WEIGHTS",
                   help="start a new run from these network weights (a best.pt or checkpoint); with "
                        "--stages-only, from their deformation stages (trained on the --unet-from U-Net), "
                        "e.g. to train a later stage only; ignored when --resume finds a checkpoint")
    p.add_argument("--reset-heads", action="store_true",
                   help="with --init-from: zero the displacement heads, so the new run starts from the "
                        "undeformed start mesh (e.g. after changing model.template_placement)")
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto",
                   help="auto: CUDA if available (default); cuda without a GPU falls back to CPU with a warning")
    p.add_argument("--max-steps", type=int, default=None, metavar="N",
                   help="stop after N steps in this call (resume later)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    stages = p.add_argument_group(
        "deformation stages only", "train the displacement stages on a frozen U-Net against the exact surfaces "
        "(kidmesh.train_deformation: cached FEM maps, stages one after another, selected on validation ASSD)")
    stages.add_argument("--stages-only", action="store_true", help="train the deformation stages only")
    stages.add_argument("--unet-from", type=Path, default=None, metavar="WEIGHTS",
                        help="the weights file whose U-Net (and crops) the stages refine (needed with --stages-only)")
    stages.add_argument("--train-crops", type=int, default=None, metavar="N",
                        help="a seeded choice of N training crops (the gates: overfit 1, then 16)")
    stages.add_argument("--cache", type=Path, default=None, metavar="DIR",
                        help="cache folder (default RUN/cache); runs on the same U-Net may share one")
    return p


def run(args: argparse.Namespace) -> int:
    if args.max_steps is not None and args.max_steps < 1:
        raise InputError(f"--max-steps must be at least 1, got {args.max_steps}")
    if args.reset_heads and args.init_from is None:
        raise InputError("--reset-heads needs --init-from")
    if args.stages_only:
        return _run_stages(args)
    if args.unet_from is not None or args.train_crops is not None or args.cache is not None:
        raise InputError("--unet-from, --train-crops and --cache go with --stages-only")
    # late: `kidmesh --help` imports every command's module; torch and VTK load only for the command that runs
    from kidmesh.model.config import load_config
    from kidmesh.train import train

    config = load_config(args.config or DEFAULT_CONFIG)
    if config.loss.refines:
        raise InputError("the configuration holds the stage trainer's loss terms (surface_distance, sample_normal, "
                         "displacement_laplacian, edge_stretch): train the stages with --stages-only --unet-from "
                         "WEIGHTS, or the U-Net with a configuration without them (configs/shipped_unet.yaml)",
                         args.config or DEFAULT_CONFIG)
    state = train(args.data, args.out, config, resume=args.resume, device=args.device, max_steps=args.max_steps,
                  progress=not args.no_progress, init_from=args.init_from,
                  reset_heads=args.reset_heads, log=lambda m: print(m, file=sys.stderr, flush=True))
    print(json.dumps({k: state[k] for k in ("step", "steps", "best_score", "selection_metric", "splits")}))
    return 0


def _run_stages(args: argparse.Namespace) -> int:
    # late: as in run()
    from kidmesh.model.config import load_config
    from kidmesh.train_deformation import train_stages

    if args.unet_from is None:
        raise InputError("--stages-only needs --unet-from WEIGHTS (the U-Net the stages refine)")
    if args.reset_heads:
        raise InputError("--reset-heads does not go with --stages-only (a new stage run starts with zero heads)")
    if args.train_crops is not None and args.train_crops < 1:
        raise InputError(f"--train-crops must be at least 1, got {args.train_crops}")
    if args.device == "cuda":
        print("kidmesh train: the stage trainer runs on the CPU", file=sys.stderr)
    state = train_stages(args.data, args.out, load_config(args.config or DEFAULT_STAGE_CONFIG), args.unet_from, resume=args.resume,
                         max_steps=args.max_steps, train_crops=args.train_crops, cache_dir=args.cache,
                         init_from=args.init_from, log=lambda m: print(m, file=sys.stderr, flush=True))
    print(json.dumps({k: state[k] for k in ("step", "steps", "best_assd_mm", "selection_metric")}))
    return 0
