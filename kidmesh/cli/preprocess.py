"""`kidmesh preprocess`: crop an MRU volume around the kidney into the network's input."""
from __future__ import annotations

import argparse
import json
import re
import sys
import time
from pathlib import Path

import numpy as np

from foundation.atomic import atomic_file
from foundation.errors import InputError
from foundation.provenance import provenance, sha256_of
from kidmesh.cli.args import add_locator_arguments, point_mm
from kidmesh.locator_choice import location_warnings, locator_choice


def register(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "preprocess", help="crop, resample (isotropic, RAS) and z-score an MRU volume for the network",
        description="Reads an MRU volume (.nii, .nii.gz, .nrrd, .mha, or a DICOM series folder), crops it "
                    "around the kidney on an isotropic RAS-aligned grid and z-scores it. Writes "
                    "DIR/input.nii.gz (the crop, viewable in world coordinates) and DIR/transform.json "
                    "(crop geometry, source checksum, how the centre was found).")
    p.add_argument("-i", "--input", required=True, type=Path, metavar="IMG",
                   help="MRU volume (a file, or a folder holding a DICOM series)")
    p.add_argument("--series", default=None, metavar="UID",
                   help="SeriesInstanceUID of the series to read from a DICOM folder holding several")
    p.add_argument("-o", "--output", required=True, type=Path, metavar="DIR", help="output folder")
    p.add_argument("--spacing", type=float, default=1.0, metavar="MM", help="crop voxel size in mm (default 1.0)")
    p.add_argument("--size", type=int, default=128, metavar="S", help="crop voxels per axis (default 128)")
    p.add_argument("--center", type=point_mm, default=None, metavar="X,Y,Z",
                   help="crop centre in world RAS mm (e.g. a landmark); default: locate the kidney "
                        "automatically (urine is the brightest structure on T2 MRU)")
    add_locator_arguments(p)
    # argparse takes "-10,20,5" for an option flag; let a leading minus start a coordinate
    # triple too, so that "--center -10,20,5" works like "--center=-10,20,5".
    if hasattr(p, "_negative_number_matcher"):
        p._negative_number_matcher = re.compile(r"^-\d+$|^-\d*\.\d+$|^-[\d.eE+-]*,[\d.eE+,-]*$")
    return p


def run(args: argparse.Namespace) -> int:
    # late: `kidmesh --help` imports every command's module; torch and VTK load only for the command that runs
    from kidmesh.preprocess import preprocess
    from kidmesh.volume_io import Volume, read_volume, write_volume

    start = time.perf_counter()
    if not (args.spacing > 0 and np.isfinite(args.spacing)):
        raise InputError(f"--spacing must be a positive number of mm, got {args.spacing}")
    if args.size < 2:
        raise InputError(f"--size must be at least 2, got {args.size}")
    if args.output.exists() and not args.output.is_dir():
        raise InputError("the output exists and is not a folder", args.output)
    locator = locator_choice(args.locator, args.locator_weights, args.side)

    volume = read_volume(args.input, series=args.series)
    result = preprocess(volume, spacing_mm=args.spacing, size=args.size,
                        center_mm=None if args.center is None else np.asarray(args.center), locator=locator)
    parameters = {"spacing_mm": args.spacing, "size": args.size,
                  "center_mm": None if args.center is None else list(args.center), "locator": args.locator,
                  "locator_weights": None if args.locator_weights is None else str(args.locator_weights),
                  "side": args.side}
    record = {
        **result.transform.to_json(),
        "center_mm": [float(v) for v in result.center_mm],
        "located_automatically": result.located_automatically,
        "location": None if result.location is None else result.location.to_json(),
        "inside_fraction": result.inside_fraction,
        "normalization": result.normalization,
        "source": {"path": str(args.input), "sha256": sha256_of(args.input) if args.input.is_file() else None,
                   **({"dicom_series": args.series} if args.series else {}),
                   "shape": list(volume.shape), "affine_ras": volume.affine.tolist(),
                   "spacing_mm": volume.spacing_mm.tolist()},
        "provenance": provenance(inputs={"image": args.input, **({"locator_weights": args.locator_weights}
                                                                 if args.locator_weights else {})},
                                 parameters=parameters,
                                 wall_time_s=time.perf_counter() - start),
    }
    crop = Volume(result.array, result.transform.index_to_world, None)
    # Both files are complete under temporary names before either is renamed into place.
    with atomic_file(args.output / "input.nii.gz") as tmp_image, \
            atomic_file(args.output / "transform.json") as tmp_json:
        write_volume(crop, tmp_image)
        tmp_json.write_text(json.dumps(record, indent=2) + "\n", encoding="utf-8")

    how = "located automatically" if result.located_automatically else "given"
    print(f"kidmesh preprocess: {args.output}: {result.transform.size} crop at {args.spacing:g} mm, "
          f"centre {np.round(result.center_mm, 1).tolist()} mm ({how}), "
          f"{100 * result.inside_fraction:.0f}% inside the image")
    if result.inside_fraction < 0.5:
        print(f"kidmesh preprocess: note: only {100 * result.inside_fraction:.0f}% of the crop lies inside "
              "the image; the rest holds the image minimum", file=sys.stderr)
    if result.location is not None and result.location.ambiguous:
        other = np.round(result.location.runner_up.center_mm, 1).tolist()
        print(f"kidmesh preprocess: note: a second bright structure at {other} mm scores nearly as high "
              "(bilateral hydronephrosis or a full bladder?); check the crop or pass --center",
              file=sys.stderr)
    if result.location is not None:
        for warning in location_warnings(result.location):
            print(f"kidmesh preprocess: warning: {warning}", file=sys.stderr)
    return 0
