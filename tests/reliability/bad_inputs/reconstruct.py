"""Bad inputs of `kidmesh reconstruct`: a sample of the bad image files, bad outputs, bad weights."""
from __future__ import annotations

from pathlib import Path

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
