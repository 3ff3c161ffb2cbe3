"""`kidmesh reconstruct`: MRU volume -> closed, outward surface of the collecting system (world mm).

Methods are a registry, `METHODS`: name -> a callable, or a "module:function" string imported
only when chosen, with the signature

    method(volume: kidmesh.volume_io.Volume, *, spacing_mm: float | None, size: int | None,
           center_mm: np.ndarray | None, weights: Path | None, device: str, log: Callable[[str], None]
           ) -> tuple[vertices (V, 3) world RAS mm, faces (F, 3) int64 outward, info: dict]

(`None` spacing/size: the method's own default, e.g. the crop recorded in network weights).
The default method is the workflow's (`reconstruct.method` in config.yaml): one choice for both.
"""
from __future__ import annotations

import argparse
import importlib
import json
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from foundation.atomic import atomic_file
from foundation.errors import InputError
from foundation.provenance import provenance
from kidmesh.cli.args import point_mm


def _classical(volume, *, spacing_mm, size, center_mm, weights, device, log):
    # late: `kidmesh --help` imports every command's module; torch and VTK load only for the command that runs
    from kidmesh.classical import classical_reconstruct_with_info

    if weights is not None:
        log(f"note: --weights {weights} is not used by the classical method")
    if device == "cuda":
        log("note: the classical method runs on the CPU; --device cuda is not used")
    return classical_reconstruct_with_info(volume, 1.0 if spacing_mm is None else spacing_mm,
                                           128 if size is None else size, center_mm)


METHODS: dict[str, Callable[..., Any] | str] = {"classical": _classical, "kidmesh": "kidmesh.infer:reconstruct_for_cli",
                                                "kidmesh-voxel": "kidmesh.infer:reconstruct_voxel_for_cli"}
DEFAULT_METHOD = "kidmesh"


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
        "reconstruct", help="MRU volume -> closed surface of the collecting system (world mm)",
        description="Reconstructs the urine-filled collecting system of an MRU volume (.nii, .nii.gz, "
                    ".nrrd, .mha) as a closed, outward-oriented triangle surface in world RAS mm "
                    "(.vtp, or .stl/.ply/.obj/.vtk by suffix). Methods: "
                    + ", ".join(f"'{m}'" for m in METHODS) + f" (default '{DEFAULT_METHOD}'). "
                    "'classical': threshold + largest-component, opening/closing, Gaussian smoothing "
                    "and marching cubes (the paper's post-processing chain); 'kidmesh': the network's "
                    "deformed template mesh; 'kidmesh-voxel': the network's own voxel segmentation "
                    "through the same post-processing (the paper's voxel baseline).")
    p.add_argument("-i", "--input", required=True, type=Path, metavar="IMG", help="MRU volume")
    p.add_argument("-o", "--output", required=True, type=Path, metavar="SURF", help="output surface (.vtp)")
    p.add_argument("--method", default=DEFAULT_METHOD, choices=sorted(METHODS),
                   help=f"reconstruction method (default {DEFAULT_METHOD})")
    p.add_argument("--spacing", type=float, default=None, metavar="MM",
                   help="crop voxel size in mm (default: the method's, 1.0 for classical)")
    p.add_argument("--size", type=int, default=None, metavar="S",
                   help="crop voxels per axis (default: the method's, 128 for classical)")
    p.add_argument("--center", type=point_mm, default=None, metavar="X,Y,Z",
                   help="crop centre in world RAS mm; default: locate the kidney automatically")
    p.add_argument("--json", type=Path, default=None, metavar="REPORT.json",
                   help="write the surface checks, timings and provenance here")
    p.add_argument("--weights", type=Path, default=None, metavar="W", help="network weights (network methods)")
    p.add_argument("--device", default="auto", choices=("auto", "cpu", "cuda"),
                   help="compute device for network methods (default auto)")
    return p


def _log(message: str) -> None:
    print(f"kidmesh reconstruct: {message}", file=sys.stderr)


def run(args: argparse.Namespace) -> int:
    # late: `kidmesh --help` imports every command's module; torch and VTK load only for the command that runs
    from kidmesh.surface_io import SURFACE_SUFFIXES, write_surface
    from kidmesh.volume_io import read_volume

    start = time.perf_counter()
    if args.output.suffix.lower() not in SURFACE_SUFFIXES:
        raise InputError(f"the output surface must end in one of {', '.join(SURFACE_SUFFIXES)}", args.output)
    if args.output.is_dir():
        raise InputError("the output is a folder; give a surface file name", args.output)
    if args.spacing is not None and not (np.isfinite(args.spacing) and args.spacing > 0):
        raise InputError(f"--spacing must be a positive number of mm, got {args.spacing}")
    if args.size is not None and args.size < 16:
        raise InputError(f"--size must be at least 16 voxels, got {args.size}")
    if args.weights is not None and not args.weights.is_file():
        raise InputError("no such weights file", args.weights)
    method = resolve_method(args.method)

    volume = read_volume(args.input)
    center = None if args.center is None else np.asarray(args.center, dtype=np.float64)
    vertices, faces, info = method(volume, spacing_mm=args.spacing, size=args.size, center_mm=center,
                                   weights=args.weights, device=args.device, log=_log)
    surface = info.get("surface") or {}
    parameters = {"method": args.method, "spacing_mm": args.spacing, "size": args.size,
                  "center_mm": None if args.center is None else list(args.center),
                  "weights": None if args.weights is None else str(args.weights), "device": args.device}
    inputs: dict[str, Any] = {"image": args.input}
    if args.weights is not None:
        inputs["weights"] = args.weights
    record = {"output": str(args.output), "units": "mm", "method": args.method, **info,
              "provenance": provenance(inputs=inputs, parameters=parameters,
                                       wall_time_s=time.perf_counter() - start, device=args.device)}
    # The surface and its report are complete under temporary names before either is renamed.
    with atomic_file(args.output) as tmp_surface:
        write_surface(tmp_surface, vertices, faces)
        if args.json is not None:
            with atomic_file(args.json) as tmp_json:
                tmp_json.write_text(json.dumps(record, indent=2, default=_jsonable) + "\n", encoding="utf-8")

    ready = surface.get("simulation_ready")
    print(f"kidmesh reconstruct: {args.method}: {len(vertices)} vertices, {len(faces)} faces, "
          f"volume {surface.get('volume', float('nan')) / 1000:.2f} mL, "
          f"{'simulation-ready' if ready else 'NOT simulation-ready'} -> {args.output} "
          f"({time.perf_counter() - start:.1f} s)")
    for reason in surface.get("reasons", []):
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
