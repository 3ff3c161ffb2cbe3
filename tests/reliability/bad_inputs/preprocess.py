"""Bad inputs of `kidmesh preprocess`: every bad image file, bad crop arguments, bad outputs."""
from __future__ import annotations

from pathlib import Path

from .common import (CANNOT_CREATE, Env, Setup, Stage, args_case, file_with, input_case, output_below_a_file,
                     valid_image, write_file)
from .images import IMAGE_CASES, bad_truncated, image_variant

STAGE = Stage("preprocess")


def preprocess_argv(e: Env, image: Path, out: Path | None = None) -> list[str]:
    return ["preprocess", "-i", str(image), "-o", str(out or e.p("out")), "--size", "32", "--spacing", "2"]


for _id, _what, _builder, _code, _pattern in IMAGE_CASES:
    STAGE.add(f"preprocess-{_id}", _what, input_case(_builder, preprocess_argv), _code, _pattern)


@STAGE.case("preprocess-center-outside", "--center outside the image", 2, r"outside the image")
def _(e):
    image = valid_image(e)
    return Setup(preprocess_argv(e, image) + ["--center=500,0,0"], image.name)


STAGE.add("preprocess-center-text", "--center that is not three numbers",
          args_case(lambda e: preprocess_argv(e, valid_image(e)) + ["--center", "left kidney"], "--center"), 2,
          r"X,Y,Z")
STAGE.add("preprocess-side-unknown", "--side that is not left or right",
          args_case(lambda e: preprocess_argv(e, valid_image(e)) + ["--side", "up"], "--side"), 2,
          r"invalid choice.*'left', 'right'")
STAGE.add("preprocess-spacing-zero", "--spacing 0",
          args_case(lambda e: ["preprocess", "-i", str(valid_image(e)), "-o", str(e.p("out")), "--spacing", "0"],
                    "--spacing"), 2, r"positive")


@STAGE.case("preprocess-output-is-file", "-o names an existing file", 2, r"not a folder")
def _(e):
    write_file(e.p("out"), "a file\n")
    return Setup(preprocess_argv(e, valid_image(e)), "out")


STAGE.add("preprocess-output-uncreatable", "-o below a regular file (folder cannot be created)",
          output_below_a_file("out", lambda e, out: preprocess_argv(e, valid_image(e), out)), 4, CANNOT_CREATE)
STAGE.add("preprocess-size-huge", "--size 100000 (a 10^15-voxel crop)",
          args_case(lambda e: ["preprocess", "-i", str(valid_image(e)), "-o", str(e.p("out")), "--size", "100000"],
                    "100000"), 2, r"crop size")


@STAGE.case("preprocess-nhdr-data-missing", "detached NRRD header whose data file is missing", 2,
            r"cannot read|not a readable|data")
def _(e):
    header = write_file(e.p("scan.nhdr"), "NRRD0004\ntype: float\ndimension: 3\nsizes: 32 32 32\nspacings: 2 2 2\n"
                        "encoding: raw\nendian: little\ndata file: scan.raw\n\n")
    return Setup(preprocess_argv(e, header), "scan")


STAGE.add("preprocess-mha-huge", "MetaImage header declaring 4096^3 voxels",
          input_case(file_with("huge.mha", b"ObjectType = Image\nNDims = 3\nDimSize = 4096 4096 4096\n"
                               b"ElementSpacing = 0.1 0.1 0.1\nElementType = MET_FLOAT\nElementDataFile = LOCAL\n"
                               + bytes(64)), preprocess_argv), 2, r"more than the limit")
STAGE.add("preprocess-single-slice-3d", "a 3-D header with one slice (32 x 32 x 1)",
          input_case(image_variant("one_slice.nii.gz", lambda a: a[:, :, :1].copy()), preprocess_argv), 2,
          r"not a 3-D|slice")


@STAGE.case("preprocess-keeps-previous-output", "an output folder from an earlier run, then a truncated image: "
            "the old crop must stay untouched", 2, r"truncated|corrupt")
def _(e):
    out = e.p("out")
    out.mkdir()
    write_file(out / "input.nii.gz", b"previous crop")
    write_file(out / "transform.json", "{}")
    image = bad_truncated(e)
    return Setup(preprocess_argv(e, image), image.name)
