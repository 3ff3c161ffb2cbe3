"""Bad inputs of `kidmesh reconstruct`: a sample of the bad image files, bad outputs, bad weights, the
DICOM folders (none, two series, an unknown series) and the masks of `--method mask` (empty, on
another grid)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .common import (CANNOT_CREATE, RNG_BYTES, Env, Setup, Stage, args_case, input_case, output_below_a_file,
                     valid_image, write_file)
from .images import IMAGE_CASES

STAGE = Stage("reconstruct")
IMAGE_IDS = {"missing", "truncated", "random-gz", "png", "4d", "nan", "constant", "pixdim-zero", "affine-singular",
             "huge-header", "noise"}


def reconstruct_argv(e: Env, image: Path, *extra: str, out: Path | None = None) -> list[str]:
    return ["reconstruct", "-i", str(image), "-o", str(out or e.p("out.vtp")), "--method", "classical", "--size",
            "32", "--spacing", "2", *extra]


def _kidmesh_argv(e: Env, weights: Path) -> list[str]:
    """The learned method with `weights`, at the command's default crop."""
    return ["reconstruct", "-i", str(valid_image(e)), "-o", str(e.p("out.vtp")), "--method", "kidmesh",
            "--weights", str(weights)]


for _id, _what, _builder, _code, _pattern in IMAGE_CASES:
    if _id in IMAGE_IDS:
        STAGE.add(f"reconstruct-{_id}", _what, input_case(_builder, reconstruct_argv), _code, _pattern)

STAGE.add("reconstruct-output-suffix", "-o with an unknown surface suffix (.txt)",
          args_case(lambda e: ["reconstruct", "-i", str(valid_image(e)), "-o", str(e.p("surface.txt"))],
                    "surface.txt"), 2, r"must end in")
STAGE.add("reconstruct-output-uncreatable", "-o below a regular file",
          output_below_a_file("out.vtp", lambda e, out: reconstruct_argv(e, valid_image(e), out=out)), 4,
          CANNOT_CREATE)
STAGE.add("reconstruct-weights-missing", "--weights file does not exist",
          args_case(lambda e: reconstruct_argv(e, valid_image(e), "--method", "kidmesh", "--weights",
                                               str(e.p("best.pt"))), "best.pt"), 2, r"no such weights")
STAGE.add("reconstruct-weights-random", "--weights of random bytes",
          args_case(lambda e: _kidmesh_argv(e, write_file(e.p("random.pt"), RNG_BYTES)), "random.pt"), 2,
          r"corrupt|truncated|not a")


@STAGE.case("reconstruct-weights-foreign", "--weights: a torch state dict of another model", 2,
            r"not a KidMesh weights file")
def _(e):
    import torch    # heavy (seconds): only the cases that write checkpoints pay for it

    weights = e.p("foreign.pt")
    torch.save(torch.nn.Linear(3, 2).state_dict(), weights)
    return Setup(_kidmesh_argv(e, weights), "foreign.pt")


STAGE.add("reconstruct-weights-wrong-shapes",
          "--weights: a KidMesh record whose tensors have other shapes (another architecture)",
          args_case(lambda e: _kidmesh_argv(e, e.assets.copy("wrong_shape_weights", e.p("other_arch.pt"))),
                    "other_arch.pt"), 2, r"do not fit|shape|mismatch")
STAGE.add("reconstruct-size-small", "--size 8",
          args_case(lambda e: ["reconstruct", "-i", str(valid_image(e)), "-o", str(e.p("out.vtp")), "--method",
                               "classical", "--size", "8"],
                    "--size"), 2, r"at least 16")


# ------------------------------------------------------------------------------ the DICOM and mask doors

def _dicom_study(e: Env, n_series: int) -> Path:
    """A folder holding `n_series` DICOM series of the valid image (the second one every other slice)."""
    from kidmesh.volume_io import read_volume
    from tests.kidmesh.dicom_writer import write_dicom_series

    image = read_volume(valid_image(e, "source.nii.gz"))
    folder = e.p("dicom_study")
    for k in range(n_series):
        step = np.diag([1.0, 1.0, k + 1.0, 1.0])
        write_dicom_series(folder, image.data[:, :, ::k + 1], image.affine @ step, series=k + 1)
    return folder


def _valid_mask(e: Env, name: str, change=None) -> Path:
    """The valid image's 0/1 mask (the bright ellipsoid), passed through `change` (data, affine)."""
    from kidmesh.volume_io import Volume, read_volume, write_volume

    image = read_volume(valid_image(e, "image.nii.gz"))
    data, affine = (image.data > 500).astype(np.uint8), image.affine
    if change is not None:
        data, affine = change(data, affine)
    path = e.p(name)
    write_volume(Volume(data, affine), path)
    return path


def _mask_argv(e: Env, mask: Path, *extra: str) -> list[str]:
    return ["reconstruct", "--method", "mask", "-i", str(mask), "--image", str(e.p("image.nii.gz")),
            "-o", str(e.p("out.vtp")), "--mask-out", str(e.p("out_mask.nii.gz")), *extra]


@STAGE.case("reconstruct-dicom-folder-empty", "-i a folder with no DICOM file in it", 2, r"no DICOM series")
def _(e):
    folder = e.p("scans")
    folder.mkdir()
    write_file(folder / "README.txt", "exported from PACS\n")
    return Setup(reconstruct_argv(e, folder), "scans")


@STAGE.case("reconstruct-dicom-two-series", "-i a DICOM folder holding two series, no --series", 2,
            r"2 DICOM series; choose one with --series")
def _(e):
    return Setup(reconstruct_argv(e, _dicom_study(e, 2), "--mask-out", str(e.p("mask.nii.gz"))), "dicom_study")


@STAGE.case("reconstruct-dicom-unknown-series", "--series names no series of the folder", 2,
            r"no DICOM series with SeriesInstanceUID")
def _(e):
    return Setup(reconstruct_argv(e, _dicom_study(e, 1), "--series", "1.2.3.4"), "dicom_study")


@STAGE.case("reconstruct-mask-empty", "--method mask on a mask with no foreground voxel", 2, r"empty")
def _(e):
    return Setup(_mask_argv(e, _valid_mask(e, "empty_mask.nii.gz", lambda d, a: (np.zeros_like(d), a))),
                 "empty_mask.nii.gz")


@STAGE.case("reconstruct-mask-other-grid", "--method mask on a mask one slice shorter than the image", 2,
            r"does not match the image grid")
def _(e):
    return Setup(_mask_argv(e, _valid_mask(e, "cropped_mask.nii.gz", lambda d, a: (d[:, :, 1:].copy(), a))),
                 "cropped_mask.nii.gz")


@STAGE.case("reconstruct-mask-shifted", "--method mask on a mask of the image's shape, shifted by 5 mm", 2,
            r"not its voxel-to-world affine")
def _(e):
    def shift(d, a):
        moved = a.copy()
        moved[:3, 3] += 5.0
        return d, moved
    return Setup(_mask_argv(e, _valid_mask(e, "shifted_mask.nii.gz", shift)), "shifted_mask.nii.gz")


STAGE.add("reconstruct-mask-out-suffix", "--mask-out with a .mha name",
          args_case(lambda e: reconstruct_argv(e, valid_image(e), "--mask-out", str(e.p("mask.mha"))), "mask.mha"),
          2, r"must be NIfTI")
