"""Bad inputs of `kidmesh evaluate`: bad predicted surfaces, surfaces in metres, bad reference
masks, bad options and outputs."""
from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from reliability_assets import CENTRE_MM, ellipsoid_volume, icosphere, write_nifti

from .common import (CANNOT_CREATE, Env, Setup, Stage, args_case, file_with, input_case, output_below_a_file,
                     valid_surface)
from .surfaces import CORRUPT_SURFACE_TEXTS, SURFACE_CASES, write_poly

STAGE = Stage("evaluate")
SURFACE_IDS = {"missing", "not-a-mesh", "empty", "nan", "lines"}


def evaluate_argv(pred: Path, truth: Path, *extra: str, samples: str = "2000") -> list[str]:
    return ["evaluate", "--pred", str(pred), "--truth", str(truth), "--samples", samples, *extra]


def _against_valid_truth(e: Env, pred: Path) -> list[str]:
    return evaluate_argv(pred, valid_surface(e, "truth.vtp"))


def _truth_against_itself(e: Env, *extra: str, name: str = "truth.vtp", samples: str = "2000") -> list[str]:
    truth = valid_surface(e, name)
    return evaluate_argv(truth, truth, *extra, samples=samples)


def _metres_case(truth_name: str, truth_scale: float, pred_scale: float, **sphere):
    """Truth `truth_name` and prediction pred_m.vtp: the 8 mm icosphere (keywords of `icosphere`),
    its coordinates multiplied by the given scales."""
    def build(e: Env) -> Setup:
        v, f = icosphere(8.0, **sphere)
        truth = write_poly(e.p(truth_name), v * truth_scale, f)
        return Setup(evaluate_argv(write_poly(e.p("pred_m.vtp"), v * pred_scale, f), truth), "pred_m.vtp")
    return build


def _mask_case(change: Callable[[np.ndarray], np.ndarray], name: str, *extra: str, shift_mm: float = 0.0):
    """The valid truth against itself with the reference mask `change(mask)`, its grid moved by `shift_mm`."""
    def build(e: Env) -> Setup:
        _, mask, affine = ellipsoid_volume()
        affine = affine.copy()
        affine[:3, 3] += shift_mm
        m = write_nifti(e.p(name), change(mask), affine)
        return Setup(_truth_against_itself(e, "--mask", str(m), *extra), name)
    return build


for _id, _what, _builder, _code, _pattern in SURFACE_CASES:
    if _id in SURFACE_IDS:
        STAGE.add(f"evaluate-{_id}", _what, input_case(_builder, _against_valid_truth), _code,
                  _pattern.replace("does not exist|", "does not exist|no such|"))

STAGE.add("evaluate-metres", "prediction in metres (truth in mm)",
          _metres_case("truth.vtp", 1.0, 1e-3, centre=(60.0, -40.0, 30.0)), 2, r"metres")


@STAGE.case("evaluate-metres-near-origin", "prediction in metres, kidney near the world origin", 2, r"metres|unit")
def _(e):
    truth = valid_surface(e, "truth.vtp")
    v, f = icosphere(8.0, CENTRE_MM, subdivisions=3)
    return Setup(evaluate_argv(write_poly(e.p("pred_m.vtp"), v * 1e-3, f), truth), "pred_m.vtp")


STAGE.add("evaluate-both-in-metres", "prediction and truth both in metres (every distance would be m)",
          _metres_case("truth_m.vtp", 1e-3, 1.05e-3, centre=CENTRE_MM, subdivisions=3), 2, r"metres")
STAGE.add("evaluate-mask-empty", "reference mask with no foreground", _mask_case(np.zeros_like, "empty_mask.nii.gz"),
          2, r"empty")
STAGE.add("evaluate-mask-full", "reference mask foreground everywhere", _mask_case(np.ones_like, "full_mask.nii.gz"),
          2, r"foreground everywhere")
STAGE.add("evaluate-mask-nonbinary", "mask with labels 0, 1, 2 (multi-label, no --label)",
          _mask_case(lambda m: (m + (np.arange(m.size).reshape(m.shape) % 7 == 0) * m).astype(np.uint8),
                     "labels.nii.gz"), 2, r"not binary")
STAGE.add("evaluate-mask-probability", "a probability map (float 0..1) as mask",
          _mask_case(lambda m: (0.8 * m + 0.1).astype(np.float32), "probability.nii.gz"), 2, r"non-integer")
STAGE.add("evaluate-mask-label-absent", "--label 5 absent from the segmentation",
          _mask_case(lambda m: m, "seg.nii.gz", "--label", "5"), 2, r"does not occur")
STAGE.add("evaluate-mask-wrong-grid", "mask whose grid lies 500 mm away from both surfaces",
          _mask_case(lambda m: m, "other_scan_mask.nii.gz", shift_mm=500.0), 2, r"grid|overlap|outside|mask")
STAGE.add("evaluate-samples-too-few", "--samples 10",
          args_case(lambda e: _truth_against_itself(e, samples="10"), "--samples"), 2, r"--samples")
STAGE.add("evaluate-label-without-mask", "--label without --mask",
          args_case(lambda e: _truth_against_itself(e, "--label", "1"), "--label"), 2, r"--label needs --mask")
STAGE.add("evaluate-json-uncreatable", "--json below a regular file",
          output_below_a_file("m.json", lambda e, out: _truth_against_itself(e, "--json", str(out))), 4,
          CANNOT_CREATE)
STAGE.add("evaluate-seed-negative", "--seed -1",
          args_case(lambda e: _truth_against_itself(e, "--seed=-1", name="t.vtp"), "--seed"), 2, r">= 0")

for _suffix, _text in CORRUPT_SURFACE_TEXTS:
    STAGE.add(f"evaluate-corrupt-{_suffix[1:]}", f"a corrupt ASCII {_suffix[1:].upper()} surface",
              input_case(file_with(f"broken{_suffix}", _text), _against_valid_truth), 2,
              r"cannot read|no points|not a|empty|no surface")
