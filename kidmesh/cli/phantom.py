"""`kidmesh phantom`: write a synthetic MRU cohort with exact truth (pre- and post-operative)."""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from foundation.errors import InputError


def _split(text: str) -> tuple[float, float, float]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != 3:
        raise argparse.ArgumentTypeError(
            f"expected three comma-separated counts (e.g. 112,32,16) or fractions (0.7,0.2,0.1), got {text!r}")
    return values  # type: ignore[return-value]


def register(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "phantom", help="synthetic MRU cohort with exact truth (image, mask, true surface, parameters)",
        description="Writes DIR/<patient>/<stage>/{image.nii.gz, mask.nii.gz, surface_true.vtp, params.json} "
                    "for stage pre and post of patients syn0001..synN, and DIR/patients.tsv (columns "
                    "patient, stage, image, mask, surface_true, split). Deterministic: patient k depends "
                    "only on the seed and k. The cohort is written to a temporary folder and renamed "
                    "into place, so a failed run leaves nothing behind.")
    p.add_argument("--out", required=True, type=Path, metavar="DIR", help="output folder")
    p.add_argument("--patients", required=True, type=int, metavar="N", help="number of patients (>= 1)")
    p.add_argument("--seed", required=True, type=int, metavar="S", help="cohort seed (>= 0)")
    p.add_argument("--size", type=int, default=128, metavar="V", help="in-plane voxels per axis (default 128)")
    p.add_argument("--voxel-mm", type=float, default=1.0, metavar="MM", help="in-plane voxel size (default 1.0)")
    p.add_argument("--slice-mm", type=float, default=None, metavar="T",
                   help="slice thickness along superior-inferior, e.g. 4 for 1x1x4 mm voxels (default: "
                        "--voxel-mm); the slice count keeps the field of view cubic")
    p.add_argument("--snr", type=float, default=20.0, help="urine signal / Rician noise sigma (default 20)")
    p.add_argument("--orientation", choices=("RAS", "LPS"), default="RAS",
                   help="voxel order of the written images (the affine is always voxel -> world RAS mm)")
    p.add_argument("--split", type=_split, default=(0.7, 0.2, 0.1), metavar="A,B,C",
                   help="train,val,test patients as counts summing to N or fractions summing to 1 "
                        "(default 0.7,0.2,0.1: the paper's 112/32/16 of 160)")
    p.add_argument("--grade", type=int, choices=(1, 2, 3, 4), default=None,
                   help="fix the SFU hydronephrosis grade (default: drawn per patient)")
    p.add_argument("--surface-mm", type=float, default=0.4, metavar="MM",
                   help="grid of the true surface (default 0.4)")
    p.add_argument("--pose-deg", type=float, default=15.0, metavar="DEG",
                   help="largest random rotation of the anatomy (default 15)")
    p.add_argument("--family", choices=("synthetic", "hubmap"), default="synthetic",
                   help="shape family: random calyx layout (default) or the layout of the HuBMAP CCF "
                        "Visible Human Female collecting systems (CC BY 4.0; needs --hubmap-dir)")
    p.add_argument("--hubmap-dir", type=Path, default=None, metavar="DIR",
                   help="folder holding VH_F_Ureter_L.glb and VH_F_Ureter_R.glb")
    return p


def run(args: argparse.Namespace) -> int:
    # late: the cohort pulls in numpy, scipy and nibabel, which `kidmesh --help` must not load
    from kidmesh.phantom.cohort import PhantomConfig, split_counts, write_cohort

    if args.patients < 1:
        raise InputError(f"--patients must be at least 1, got {args.patients}")
    if args.seed < 0:
        raise InputError(f"--seed must be a non-negative integer, got {args.seed}")
    try:
        config = PhantomConfig(size=args.size, voxel_mm=args.voxel_mm, slice_mm=args.slice_mm, snr=args.snr,
                               orientation=args.orientation, surface_mm=args.surface_mm,
                               pose_deg=args.pose_deg, grade=args.grade, family=args.family,
                               hubmap_dir=None if args.hubmap_dir is None else str(args.hubmap_dir))
    except InputError as err:
        raise InputError(f"bad argument: {err}") from None
    counts = split_counts(args.patients, args.split)
    start = time.perf_counter()

    def progress(pid: str) -> None:
        print(f"{pid} done ({time.perf_counter() - start:.1f} s)", file=sys.stderr, flush=True)

    sheet = write_cohort(args.out, args.patients, args.seed, config, split=args.split, progress=progress)
    print(f"wrote {2 * args.patients} volumes of {args.patients} patients "
          f"(train/val/test {counts[0]}/{counts[1]}/{counts[2]}) in {time.perf_counter() - start:.1f} s; "
          f"sheet: {sheet}")
    return 0
