"""`kidmesh synth`: write whole-abdomen label scenes with exact truth (pre- and post-operative)."""
from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

from foundation.errors import InputError


def register(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "synth", help="whole-abdomen label scenes for domain-randomised training (labels, urine fraction, "
                      "true surface, parameters)",
        description="Writes DIR/<patient>/<stage>/{labels.nii.gz, urine_fraction.nii.gz, surface_true.vtp, "
                    "params.json} for stage pre and post of patients syn0001..synN, and DIR/scenes.tsv "
                    "(columns patient, stage, split, folder). Deterministic: patient k depends only on the "
                    "seed, k and the settings. The stress settings (ranges training never draws) need the "
                    "HuBMAP CCF models (../shared/data/hubmap-ccf beside the checkout, or --hubmap-dir). The "
                    "cohort is written to a temporary folder and renamed into place, so a failed run leaves "
                    "nothing behind.")
    p.add_argument("--out", required=True, type=Path, metavar="DIR", help="output folder")
    p.add_argument("--patients", required=True, type=int, metavar="N", help="number of patients (>= 1)")
    p.add_argument("--seed", required=True, type=int, metavar="S", help="cohort seed (>= 0)")
    p.add_argument("--settings", choices=("training", "stress"), default="training",
                   help="the ranges drawn: training (default) or the stress cohort's")
    p.add_argument("--spacing-mm", type=float, default=1.0, metavar="MM",
                   help="isotropic voxel spacing of the label volumes (0.5-2.5, default 1.0)")
    p.add_argument("--hubmap-dir", type=Path, default=None, metavar="DIR",
                   help="folder holding VH_F_Ureter_L.glb and VH_F_Ureter_R.glb (stress settings; "
                        "default ../shared/data/hubmap-ccf beside the checkout)")
    return p


def run(args: argparse.Namespace) -> int:
    # late: the scenes pull in numpy, scipy and nibabel, which `kidmesh --help` must not load
    from kidmesh.phantom.cohort import PAPER_SPLIT, split_counts
    from kidmesh.synth.scene import SPACING_MM, STRESS_SCENES, TRAINING_SCENES, write_scenes

    checks = (("--patients", args.patients, args.patients >= 1, "be at least 1"),
              ("--seed", args.seed, args.seed >= 0, "be a non-negative integer"),
              ("--spacing-mm", args.spacing_mm, SPACING_MM[0] <= args.spacing_mm <= SPACING_MM[1],
               f"lie in [{SPACING_MM[0]}, {SPACING_MM[1]}] mm"))
    for flag, value, ok, rule in checks:
        if not ok:
            raise InputError(f"{flag} must {rule}, got {value}")
    settings = TRAINING_SCENES if args.settings == "training" else STRESS_SCENES
    if args.hubmap_dir is not None:
        if settings.family != "hubmap":
            raise InputError("--hubmap-dir is only used by --settings stress (the training settings draw the "
                             "synthetic family)")
        settings = dataclasses.replace(settings, hubmap_dir=str(args.hubmap_dir))
    try:
        if settings.family == "hubmap":
            settings.phantom_config(None)
    except InputError as err:
        raise InputError(f"bad argument: the stress settings need the HuBMAP models: {err}") from None
    start = time.perf_counter()

    def progress(pid: str) -> None:
        print(f"{pid} done ({time.perf_counter() - start:.1f} s)", file=sys.stderr, flush=True)

    sheet = write_scenes(args.out, args.patients, args.seed, settings, args.spacing_mm, progress=progress)
    counts = split_counts(args.patients, PAPER_SPLIT)
    print(f"wrote {2 * args.patients} scenes of {args.patients} patients ({settings.name} settings, train/val/test "
          f"{counts[0]}/{counts[1]}/{counts[2]}) in {time.perf_counter() - start:.1f} s; sheet: {sheet}")
    return 0
