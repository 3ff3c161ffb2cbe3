"""Bad inputs of `kidmesh validate`: every bad surface, each corrupt format, bad options."""
from __future__ import annotations

from pathlib import Path

from .common import CANNOT_CREATE, Env, Stage, args_case, file_with, input_case, output_below_a_file, valid_surface
from .surfaces import CORRUPT_SURFACE_TEXTS, SURFACE_CASES

STAGE = Stage("validate")


def validate_argv(e: Env, surface: Path) -> list[str]:
    return ["validate", "-i", str(surface)]


for _id, _what, _builder, _code, _pattern in SURFACE_CASES:
    STAGE.add(f"validate-{_id}", _what, input_case(_builder, validate_argv), _code, _pattern)

STAGE.add("validate-repair-without-output", "--repair without -o",
          args_case(lambda e: ["validate", "-i", str(valid_surface(e, "s.vtp")), "--repair"], "--repair"), 2,
          r"needs -o")
STAGE.add("validate-json-uncreatable", "--json below a regular file",
          output_below_a_file("report.json", lambda e, out: ["validate", "-i", str(valid_surface(e, "s.vtp")),
                                                             "--json", str(out)]), 4, CANNOT_CREATE)

for _suffix, _text in CORRUPT_SURFACE_TEXTS:
    STAGE.add(f"validate-corrupt-{_suffix[1:]}", f"a corrupt ASCII {_suffix[1:].upper()} surface",
              input_case(file_with(f"broken{_suffix}", _text), validate_argv), 2,
              r"cannot read|no points|not a|empty|no polygons")
