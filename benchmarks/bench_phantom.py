"""Time per synthetic MRU volume (`kidmesh.phantom.cohort`) and the cost of its partial-volume scheme.

    .venv/bin/python benchmarks/bench_phantom.py [--patients 3] [--seed 0]

For each image setting (128^3 at 1 mm: the paper's input; 64^3 at 2 mm: the network's CPU
input; 128x128x32 at 1x1x4 mm: thick slices) it generates `--patients` patients (two volumes
each) and reports CPU and wall seconds per volume, split into the true surface (anatomy draw,
0.4 mm SDF grid, marching cubes, genus check) and the image (tissue fields, partial volume,
bias, noise); with ../shared/data present also the HuBMAP shape family.  Then, on the same
scene, it compares the mixed-voxel band against the obvious alternative, sub-sampling every
voxel of every tissue's box, and checks that both give identical fractions.
"""
from __future__ import annotations

import argparse
import platform
import time
from pathlib import Path

import numpy as np

from kidmesh.phantom import cohort as ph
from kidmesh.phantom import image as pim

SETTINGS = {
    "128^3, 1 mm": dict(size=128, voxel_mm=1.0),
    "64^3, 2 mm": dict(size=64, voxel_mm=2.0),
    "128x128x32, 1x1x4 mm": dict(size=128, voxel_mm=1.0, slice_mm=4.0),
}
HUBMAP = Path(__file__).resolve().parent.parent.parent / "shared" / "data" / "hubmap-ccf"
if (HUBMAP / "VH_F_Ureter_L.glb").is_file():
    SETTINGS["128^3, 1 mm, HuBMAP family"] = dict(size=128, voxel_mm=1.0, family="hubmap", hubmap_dir=str(HUBMAP))


def _clock() -> tuple[float, float]:
    return time.process_time(), time.perf_counter()


def time_setting(config: ph.PhantomConfig, patients: int, seed: int) -> dict[str, float]:
    truth_cpu = total_cpu = total_wall = 0.0
    for index in range(1, patients + 1):
        c0, _ = _clock()
        ph.accepted_anatomy(index, seed, config)
        c1, w1 = _clock()
        ph.make_patient(index, seed, config)          # redoes the truth: subtract it below
        c2, w2 = _clock()
        truth_cpu += c1 - c0
        total_cpu += c2 - c1
        total_wall += w2 - w1
    n = 2 * patients
    return {"cpu": total_cpu / n, "wall": total_wall / n, "truth_cpu": truth_cpu / n,
            "image_cpu": (total_cpu - truth_cpu) / n}


def band_vs_all(config: ph.PhantomConfig, seed: int) -> dict[str, float]:
    captured: dict = {}
    real = ph.synthesize

    def spy(geometry, tissues, **kw):
        captured.update(geometry=geometry, tissues=tissues, supersample=kw["supersample"])
        return real(geometry, tissues, **kw)

    ph.synthesize = spy
    try:
        ph.make_patient(1, seed, config)
    finally:
        ph.synthesize = real
    out = {}
    fractions = {}
    for name, factor in (("band", ph.BAND_FACTOR), ("all", 1e6)):
        c0, _ = _clock()
        labels, band, counts = pim.partial_volume_labels(captured["geometry"], captured["tissues"],
                                                         captured["supersample"], factor)
        out[f"{name}_cpu"] = time.process_time() - c0
        out[f"{name}_voxels"] = len(band)
        full = np.eye(counts.shape[1], dtype=np.float32)[labels.ravel()]
        full[band] = counts
        fractions[name] = full
    out["max_fraction_difference"] = float(np.abs(fractions["band"] - fractions["all"]).max())
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--patients", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    print(f"machine: {platform.platform()}, {platform.processor() or 'cpu'}; "
          f"date {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}")
    print(f"patients per setting: {args.patients} (2 volumes each), seed {args.seed}\n")
    print("| setting | CPU s / volume | wall s / volume | of which true surface (CPU) | image (CPU) |")
    print("|---|---|---|---|---|")
    for name, kw in SETTINGS.items():
        r = time_setting(ph.PhantomConfig(**kw), args.patients, args.seed)
        print(f"| {name} | {r['cpu']:.2f} | {r['wall']:.2f} | {r['truth_cpu']:.2f} | {r['image_cpu']:.2f} |")
    print()
    print("| partial volume at 64^3, 2 mm | sub-sampled voxels | CPU s | ratio |")
    print("|---|---|---|---|")
    r = band_vs_all(ph.PhantomConfig(size=64, voxel_mm=2.0), args.seed)
    print(f"| mixed-voxel band (this code) | {r['band_voxels']} | {r['band_cpu']:.2f} | 1 |")
    print(f"| every voxel of each tissue box | {r['all_voxels']} | {r['all_cpu']:.2f} | "
          f"{r['all_cpu'] / r['band_cpu']:.1f} |")
    print(f"\nlargest difference of any voxel's tissue fraction between the two: {r['max_fraction_difference']:.3g}")


if __name__ == "__main__":
    main()
