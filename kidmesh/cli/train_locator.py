"""`kidmesh train-locator`: train the learned kidney locator on synthetic scenes (resumable)."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from foundation.errors import InputError


def register(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "train-locator", help="train the learned kidney locator on synthetic scenes (resumable)",
        description="Trains the locator network on domain-randomised images of the scenes of SCENES "
                    "(`kidmesh synth` output: split 'train' for training, 'val' for selection). RUN/best.pt "
                    "(+ .sha256) is the weights file `kidmesh reconstruct` can use; RUN/checkpoints/last.pt "
                    "resumes the run (--resume).")
    p.add_argument("--scenes", required=True, type=Path, metavar="SCENES", help="folder with scenes.tsv")
    p.add_argument("--out", required=True, type=Path, metavar="RUN", help="run folder")
    p.add_argument("--steps", type=int, default=3000, metavar="N", help="total training steps (default 3000)")
    p.add_argument("--max-steps", type=int, default=None, metavar="N", help="stop after N steps in this call")
    p.add_argument("--learning-rate", type=float, default=1e-3, metavar="LR", help="Adam's step size (default 1e-3)")
    p.add_argument("--seed", type=int, default=0, metavar="S", help="seed (default 0)")
    p.add_argument("--threads", type=int, default=1, metavar="T", help="CPU threads (default 1)")
    p.add_argument("--resume", action="store_true", help="continue RUN from its last checkpoint")
    p.add_argument("--init-from", type=Path, default=None, metavar="W",
                   help="start a new run from these locator weights (a RUN/best.pt); ignored by --resume")
    p.add_argument("--free-contrast", type=float, default=0.0, metavar="P",
                   help="share of training images with every label's intensity random, not a urogram's "
                        "contrast (default 0)")
    return p


def run(args: argparse.Namespace) -> int:
    # late: `kidmesh --help` imports every command's module; torch and VTK load only for the command that runs
    from kidmesh.train_locator import LocatorTrainConfig, train_locator

    for name in ("steps", "threads"):
        if getattr(args, name) < 1:
            raise InputError(f"--{name} must be at least 1")
    if args.max_steps is not None and args.max_steps < 1:
        raise InputError("--max-steps must be at least 1")
    if not (args.learning_rate > 0 and args.learning_rate < 1):
        raise InputError(f"--learning-rate must lie in (0, 1), got {args.learning_rate}")
    if not 0.0 <= args.free_contrast <= 1.0:
        raise InputError(f"--free-contrast must lie in [0, 1], got {args.free_contrast}")
    if args.init_from is not None and not args.init_from.is_file():
        raise InputError("no such locator weights file", args.init_from)
    config = LocatorTrainConfig(steps=args.steps, learning_rate=args.learning_rate, seed=args.seed, threads=args.threads,
                                free_contrast_probability=args.free_contrast,
                                init_from=None if args.init_from is None else str(args.init_from))
    state = train_locator(args.scenes, args.out, config, resume=args.resume, max_steps=args.max_steps,
                          log=lambda m: print(f"kidmesh train-locator: {m}", file=sys.stderr, flush=True))
    print(json.dumps(state, default=float))
    return 0
