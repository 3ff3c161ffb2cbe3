"""Bad inputs of `kidmesh pyeloplasty`: every bad surface, a lumen without ureter, bad options."""
from __future__ import annotations

from pathlib import Path

from .common import Env, Stage, args_case, input_case, valid_surface
from .surfaces import SURFACE_CASES

STAGE = Stage("pyeloplasty")


def pyeloplasty_argv(e: Env, surface: Path) -> list[str]:
    return ["pyeloplasty", "-i", str(surface), "-o", str(e.p("post.vtp")), "--json", str(e.p("post.json"))]


for _id, _what, _builder, _code, _pattern in SURFACE_CASES:
    STAGE.add(f"pyeloplasty-{_id}", _what, input_case(_builder, pyeloplasty_argv), _code, _pattern)

STAGE.add("pyeloplasty-no-ureter", "a closed blob (an icosphere): no ureter, no UPJ",
          input_case(lambda e: valid_surface(e, "blob.vtp"), pyeloplasty_argv), 3, r"no ureter")
STAGE.add("pyeloplasty-negative-radius", "--radius-mm -1",
          args_case(lambda e: ["pyeloplasty", "-i", str(valid_surface(e, "s.vtp")), "-o", str(e.p("post.vtp")),
                               "--radius-mm", "-1"], "--radius-mm"), 2, r"positive")
STAGE.add("pyeloplasty-reduce-out-of-range", "--reduce-pelvis 0.8",
          args_case(lambda e: ["pyeloplasty", "-i", str(valid_surface(e, "s.vtp")), "-o", str(e.p("post.vtp")),
                               "--reduce-pelvis", "0.8"], "--reduce-pelvis"), 2, r"\[0, 0\.5\]")
STAGE.add("pyeloplasty-output-format", "-o with an unknown suffix",
          args_case(lambda e: ["pyeloplasty", "-i", str(valid_surface(e, "s.vtp")), "-o", str(e.p("post.txt"))],
                    "post.txt"), 2, r"unknown surface format")
