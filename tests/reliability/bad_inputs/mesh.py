"""Bad inputs of `kidmesh mesh`: the bad surfaces its readers share with `validate`, then the
flow-domain checks (ends, landmarks) and bad options and outputs."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from reliability_assets import icosphere

from .common import Env, Setup, Stage, args_case, input_case, valid_surface, write_file
from .surfaces import SURFACE_CASES, sphere_variant, surf_open, write_poly

STAGE = Stage("mesh")
SURFACE_IDS = {"missing", "not-a-mesh", "nan", "open", "two-components", "metres"}


def mesh_argv(e: Env, surface: Path, *extra: str, out: str = "meshdir") -> list[str]:
    return ["mesh", "-i", str(surface), "-o", str(e.p(out)), *extra]


def _option_case(*extra: str, name: str, surface: str = "ball.vtp", out: str = "meshdir"):
    """The valid surface (copied as `surface`) with the options `extra`."""
    return args_case(lambda e: mesh_argv(e, valid_surface(e, surface), *extra, out=out), name)


for _id, _what, _builder, _code, _pattern in SURFACE_CASES:
    if _id in SURFACE_IDS:
        STAGE.add(f"mesh-{_id}", _what, input_case(_builder, mesh_argv), _code, _pattern)

# An inward but closed, manifold surface is re-wound by `kidmesh mesh` itself (the ball then has no
# tube to cut); one whose winding is inconsistent cannot be, and the message names the repair.
STAGE.add("mesh-inside-out-rewound", "inward-oriented (inside-out) faces of a ball: re-wound, then no tube",
          input_case(sphere_variant("inside_out.vtp", lambda v, f: (v, f[:, ::-1])), mesh_argv), 3,
          r"no tubular end")
STAGE.add("mesh-mixed-winding", "half of the faces wound the other way (inconsistent orientation)",
          input_case(sphere_variant("mixed_winding.vtp", lambda v, f: (v, np.vstack([f[: len(f) // 2],
                                                                                     f[len(f) // 2:, ::-1]]))),
                     mesh_argv), 1, r"inconsistent orientation.*kidmesh validate -i mixed_winding\.vtp --repair")
STAGE.add("mesh-sphere-no-tube", "a closed sphere with no tubular end (no ureter to cut)",
          input_case(lambda e: write_poly(e.p("ball.vtp"), *icosphere(5.0, subdivisions=2)), mesh_argv), 3,
          r"ball\.vtp: .*(tub|end|outlet|ureter)")
STAGE.add("mesh-landmark-far", "--outlet landmark 100 mm from the surface",
          _option_case("--outlet=102,1,-1", name="outlet"), 2, r"landmark|far|distance")
STAGE.add("mesh-edge-zero", "--edge-mm 0", _option_case("--edge-mm", "0", name="--edge-mm"), 2, r"edge-mm")


@STAGE.case("mesh-output-is-file", "-o names an existing file", 2, r"not a folder")
def _(e):
    write_file(e.p("meshdir"), "x\n")
    return Setup(mesh_argv(e, valid_surface(e, "ball.vtp")), "meshdir")


STAGE.add("mesh-export-unknown", "--export fbx",
          _option_case("--export", "fbx", name="fbx", surface="s.vtp", out="md"), 2, r"unknown export format")
STAGE.add("mesh-clip-radii", "--clip-radii 10",
          _option_case("--clip-radii", "10", name="--clip-radii", surface="s.vtp", out="md"), 2, r"within")
STAGE.add("mesh-single-inlet-two-landmarks", "--single-inlet with two --inlet landmarks",
          _option_case("--single-inlet", "--inlet", "1,1,1", "2,2,2", name="--single-inlet", surface="s.vtp",
                       out="md"), 2, r"at most one")

STAGE.add("mesh-landmarks-from-missing", "--landmarks-from a folder that does not exist",
          _option_case("--landmarks-from", "nowhere", name="nowhere", surface="s.vtp", out="md"), 2,
          r"mesh directory does not exist")
STAGE.add("mesh-landmarks-from-and-outlet", "--landmarks-from together with --outlet",
          _option_case("--landmarks-from", "nowhere", "--outlet=1,1,1", name="--landmarks-from", surface="s.vtp",
                       out="md"), 2, r"do not also pass --outlet")


@STAGE.case("mesh-landmarks-from-no-faces", "--landmarks-from an empty folder (no faces.json)", 2,
            r"not a mesh directory of `kidmesh mesh`")
def _(e):
    e.p("empty").mkdir()
    return Setup(mesh_argv(e, valid_surface(e, "s.vtp"), "--landmarks-from", str(e.p("empty")), out="md"), "empty")


@STAGE.case("mesh-keeps-previous-meshdir", "a mesh directory from an earlier run, then an open surface: "
            "the old mesh must stay untouched", 1, r"watertight")
def _(e):
    e.assets.copy("mesh_dir", e.p("meshdir"))
    s = surf_open(e)
    return Setup(mesh_argv(e, s), s.name)
