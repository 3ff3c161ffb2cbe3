"""`kidmesh reconstruct`: MRU volume -> closed, outward surface of the collecting system (world mm).

Methods are a registry, `METHODS`: name -> a callable, or a "module:function" string imported
only when chosen, with the signature

    method(volume: kidmesh.volume_io.Volume, *, spacing_mm: float | None, size: int | None,
           center_mm: np.ndarray | None, weights: Path | None, device: str, log: Callable[[str], None],
           locator: kidmesh.locator_choice.LocatorChoice) -> tuple[vertices (V, 3) world RAS mm, faces (F, 3) int64 outward, info: dict]

(`None` spacing/size: the method's own default, e.g. the crop recorded in network weights;
`locator`: which kidney locator centres the crop when `center_mm` is None, `--locator`).
The methods in `MASK_METHODS` take a segmentation instead of an image: their `volume` is a 0/1 mask.
The default method is the workflow's (`reconstruct.method` in config.yaml): one choice for both.
`--mask-out` also writes the surface rasterised on the input image's grid, for correction in
ITK-SNAP or 3D Slicer; `--method mask -i corrected.nii.gz` takes such a mask back.
"""
from __future__ import annotations

import argparse
import contextlib
import importlib
import json
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from foundation.atomic import atomic_file
from foundation.errors import ComputationError, InputError
from foundation.provenance import provenance
from kidmesh.cli.args import add_locator_arguments, point_mm
from kidmesh.locator_choice import DEFAULT_LOCATOR, locator_choice


def _classical(volume, *, spacing_mm, size, center_mm, weights, device, log, locator):
    # late: `kidmesh --help` imports every command's module; torch and VTK load only for the command that runs
    from kidmesh.classical import classical_reconstruct_with_info

    if weights is not None:
        log(f"note: --weights {weights} is not used by the classical method")
    if device == "cuda":
        log("note: the classical method runs on the CPU; --device cuda is not used")
    return classical_reconstruct_with_info(volume, 1.0 if spacing_mm is None else spacing_mm,
                                           128 if size is None else size, center_mm, locator=locator)


def _from_mask(volume, *, spacing_mm, size, center_mm, weights, device, log, locator):
    # late: `kidmesh --help` imports every command's module; scikit-image loads only for the command that runs
    from kidmesh.mask_surface import surface_from_mask

    for flag, value in (("--size", size), ("--center", center_mm), ("--weights", weights)):
        if value is not None:
            log(f"note: {flag} is not used by the mask method")
    if locator.method != DEFAULT_LOCATOR or locator.weights is not None or locator.side is not None:
        log("note: --locator and --side are not used by the mask method")
    return surface_from_mask(volume, spacing_mm)


METHODS: dict[str, Callable[..., Any] | str] = {"classical": _classical, "kidmesh": "kidmesh.infer:reconstruct_for_cli",
                                                "kidmesh-voxel": "kidmesh.infer:reconstruct_voxel_for_cli",
                                                "mask": _from_mask}
MASK_METHODS = frozenset({"mask"})
"""Methods whose -i is a segmentation (0/1, or one label of a multi-label file) rather than an image."""
DEFAULT_METHOD = "kidmesh"
MASK_SUFFIXES = (".nii", ".nii.gz")


def resolve_method(name: str) -> Callable[..., Any]:
    """The callable registered under `name` (imports "module:function" entries on demand)."""
    if name not in METHODS:
        raise InputError(f"unknown method {name!r}; available: {', '.join(sorted(METHODS))}")
    entry = METHODS[name]
    if isinstance(entry, str):
        module, _, attr = entry.partition(":")
        entry = getattr(importlib.import_module(module), attr)
    return entry


def register(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "reconstruct", help="MRU volume (or a mask) -> closed surface of the collecting system (world mm)",
        description="Reconstructs the urine-filled collecting system of an MRU volume (.nii, .nii.gz, "
                    ".nrrd, .mha, or a folder holding a DICOM series) as a closed, outward-oriented "
                    "triangle surface in world RAS mm (.vtp, or .stl/.ply/.obj/.vtk by suffix). Methods: "
                    + ", ".join(f"'{m}'" for m in METHODS) + f" (default '{DEFAULT_METHOD}'). "
                    "'classical': threshold + largest-component, opening/closing, Gaussian smoothing "
                    "and marching cubes (the paper's post-processing chain); 'kidmesh': the network's "
                    "deformed template mesh; 'kidmesh-voxel': the network's own voxel segmentation "
                    "through the same post-processing (the paper's voxel baseline); 'mask': -i is your "
                    "own or corrected segmentation (e.g. from ITK-SNAP or 3D Slicer), turned into a "
                    "surface by the classical post-processing and the same surface checks. "
                    "--mask-out writes the reconstruction as a mask on the image's grid, to correct it "
                    "and come back with --method mask.")
    p.add_argument("-i", "--input", required=True, type=Path, metavar="IMG",
                   help="MRU volume (file, or DICOM series folder); with --method mask: the segmentation")
    p.add_argument("-o", "--output", required=True, type=Path, metavar="SURF", help="output surface (.vtp)")
    p.add_argument("--method", default=DEFAULT_METHOD, choices=sorted(METHODS),
                   help=f"reconstruction method (default {DEFAULT_METHOD})")
    p.add_argument("--series", default=None, metavar="UID",
                   help="SeriesInstanceUID of the series to read from a DICOM folder holding several "
                        "(the image: -i, or --image with --method mask)")
    p.add_argument("--mask-out", type=Path, default=None, metavar="MASK.nii.gz",
                   help="also write the surface rasterised on the image's grid (uint8 0/1 NIfTI)")
    p.add_argument("--image", type=Path, default=None, metavar="IMG",
                   help="with --method mask: the image the mask was drawn on; the mask must lie on its grid")
    p.add_argument("--label", type=int, default=None, metavar="N",
                   help="with --method mask: the label of a multi-label segmentation to reconstruct")
    p.add_argument("--spacing", type=float, default=None, metavar="MM",
                   help="crop voxel size in mm (default: the method's, 1.0 for classical; for mask the "
                        "mask's finest voxel size, at most 1.0)")
    p.add_argument("--size", type=int, default=None, metavar="S",
                   help="crop voxels per axis (default: the method's, 128 for classical)")
    p.add_argument("--center", type=point_mm, default=None, metavar="X,Y,Z",
                   help="crop centre in world RAS mm; default: locate the kidney automatically")
    add_locator_arguments(p)
    p.add_argument("--json", type=Path, default=None, metavar="REPORT.json",
                   help="write the surface checks, timings and provenance here")
    p.add_argument("--weights", type=Path, default=None, metavar="W", help="network weights (network methods)")
    p.add_argument("--device", default="auto", choices=("auto", "cpu", "cuda"),
                   help="compute device for network methods (default auto)")
    return p


def _log(message: str) -> None:
    print(f"kidmesh reconstruct: {message}", file=sys.stderr)


def _check_arguments(args: argparse.Namespace, surface_suffixes: tuple[str, ...]) -> None:
    """Every command-line problem, before anything is read."""
    if args.output.suffix.lower() not in surface_suffixes:
        raise InputError(f"the output surface must end in one of {', '.join(surface_suffixes)}", args.output)
    if args.output.is_dir():
        raise InputError("the output is a folder; give a surface file name", args.output)
    if args.spacing is not None and not (np.isfinite(args.spacing) and args.spacing > 0):
        raise InputError(f"--spacing must be a positive number of mm, got {args.spacing}")
    if args.size is not None and args.size < 16:
        raise InputError(f"--size must be at least 16 voxels, got {args.size}")
    if args.weights is not None and not args.weights.is_file():
        raise InputError("no such weights file", args.weights)
    locator_choice(args.locator, args.locator_weights, args.side)      # its own checks, before anything is read
    if args.method not in MASK_METHODS:
        for flag, value in (("--image", args.image), ("--label", args.label)):
            if value is not None:
                raise InputError(f"{flag} applies to --method mask (the segmentation read by -i)")
    if args.mask_out is not None:
        if not args.mask_out.name.lower().endswith(MASK_SUFFIXES):
            raise InputError("the output mask must be NIfTI: end its name in .nii or .nii.gz", args.mask_out)
        if args.mask_out.is_dir():
            raise InputError("the output mask is a folder; give a file name", args.mask_out)
        if args.mask_out.resolve() in {args.input.resolve(), args.output.resolve()}:
            raise InputError("the output mask would overwrite an input or the surface", args.mask_out)


def _read_inputs(args: argparse.Namespace):
    """(what the method reconstructs from, the grid of --mask-out): the image twice, or the
    segmentation and the image it was drawn on (the segmentation's own grid without --image)."""
    # late: `kidmesh --help` imports every command's module; nibabel and SimpleITK load only here
    from kidmesh.volume_io import read_mask, read_volume

    if args.method not in MASK_METHODS:
        volume = read_volume(args.input, series=args.series)
        return volume, volume
    if args.series is not None and args.image is None:
        raise InputError("--series with --method mask names a series of --image (the image the mask was "
                         "drawn on); give --image")
    image = None if args.image is None else read_volume(args.image, series=args.series)
    mask = read_mask(args.input, like=image, label=args.label)
    return mask, image if image is not None else mask


def _output_mask(args: argparse.Namespace, vertices: np.ndarray, faces: np.ndarray, grid):
    """The --mask-out volume (None without it); ComputationError when the surface is open."""
    from kidmesh.mask_surface import surface_mask   # late: as in `_read_inputs`

    if args.mask_out is None:
        return None
    try:
        mask = surface_mask(vertices, faces, grid)
    except InputError as err:
        raise ComputationError(f"the reconstruction cannot be written as a mask: {err.problem}", args.output) from None
    if not mask.data.any():
        raise ComputationError("the reconstruction covers no voxel centre of the image grid, so the mask "
                               "would be empty", args.mask_out)
    return mask


def run(args: argparse.Namespace) -> int:
    # late: `kidmesh --help` imports every command's module; torch and VTK load only for the command that runs
    from kidmesh.surface_io import SURFACE_SUFFIXES, write_surface
    from kidmesh.volume_io import write_volume

    start = time.perf_counter()
    _check_arguments(args, SURFACE_SUFFIXES)
    method = resolve_method(args.method)
    volume, grid = _read_inputs(args)
    center = None if args.center is None else np.asarray(args.center, dtype=np.float64)
    vertices, faces, info = method(volume, spacing_mm=args.spacing, size=args.size, center_mm=center,
                                   weights=args.weights, device=args.device, log=_log,
                                   locator=locator_choice(args.locator, args.locator_weights, args.side))
    surface = info.get("surface") or {}
    mask = _output_mask(args, vertices, faces, grid)
    parameters = {"method": args.method, "spacing_mm": args.spacing, "size": args.size,
                  "center_mm": None if args.center is None else list(args.center),
                  "weights": None if args.weights is None else str(args.weights), "device": args.device,
                  "series": args.series, "label": args.label, "locator": args.locator,
                  "locator_weights": None if args.locator_weights is None else str(args.locator_weights),
                  "side": args.side}
    inputs: dict[str, Any] = {"mask" if args.method in MASK_METHODS else "image": args.input}
    for role, path in (("image", args.image), ("weights", args.weights), ("locator_weights", args.locator_weights)):
        if path is not None:
            inputs[role] = path
    record = {"output": str(args.output), "units": "mm", "method": args.method, **info,
              "mask_out": None if mask is None else {"path": str(args.mask_out), "shape": list(mask.shape),
                                                     "voxels": int(np.count_nonzero(mask.data))},
              "provenance": provenance(inputs=inputs, parameters=parameters,
                                       wall_time_s=time.perf_counter() - start, device=args.device)}
    # The surface, its mask and its report are complete under temporary names before any is renamed.
    with atomic_file(args.output) as tmp_surface:
        write_surface(tmp_surface, vertices, faces)
        with contextlib.ExitStack() as later:
            if mask is not None:
                write_volume(mask, later.enter_context(atomic_file(args.mask_out)))
            if args.json is not None:
                tmp_json = later.enter_context(atomic_file(args.json))
                tmp_json.write_text(json.dumps(record, indent=2, default=_jsonable) + "\n", encoding="utf-8")

    ready = surface.get("simulation_ready")
    print(f"kidmesh reconstruct: {args.method}: {len(vertices)} vertices, {len(faces)} faces, "
          f"volume {surface.get('volume', float('nan')) / 1000:.2f} mL, "
          f"{'simulation-ready' if ready else 'NOT simulation-ready'} -> {args.output}"
          + (f" (mask: {args.mask_out})" if mask is not None else "")
          + f" ({time.perf_counter() - start:.1f} s)")
    for reason in [*info.get("warnings", []), *surface.get("reasons", [])]:
        _log(f"warning: {reason}")
    return 0


def _jsonable(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")
