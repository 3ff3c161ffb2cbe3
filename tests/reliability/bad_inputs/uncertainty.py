"""Bad inputs of `kidmesh uncertainty`: bad options, a missing surface, a mesh directory without its
mesh report, a mesh not made from the surface, results not solved on the mesh, an output inside
an input."""
from __future__ import annotations

import json
from pathlib import Path

from foundation.provenance import sha256_of

from .common import (
    Env,
    Setup,
    Stage,
    args_case,
    valid_mesh_dir,
    valid_results,
    valid_surface,
)

STAGE = Stage("uncertainty")


def uncertainty_argv(e: Env, surface: Path, mesh: Path, results: Path, *extra: str, out: Path | None = None) -> list[str]:
    return ["uncertainty", "-i", str(surface), "--mesh-dir", str(mesh), "--results", str(results),
            "-o", str(out or e.p("band")), "--samples", "3", "--sigma-mm", "0.3", *extra]


def _valid(e: Env) -> tuple[Path, Path, Path]:
    return valid_surface(e, "s.vtp"), valid_mesh_dir(e), valid_results(e)


def _with_mesh_report(e: Env, surface_sha: str) -> tuple[Path, Path, Path]:
    """The valid inputs, the mesh directory given a mesh report naming a surface of SHA-256 `surface_sha`."""
    surface, mesh, results = _valid(e)
    report = {"boundaries": [{"name": "outlet", "role": "outlet", "tip_mm": [0, 0, 4]},
                             {"name": "inlet_1", "role": "inlet", "tip_mm": [0, 0, 0]}],
              "provenance": {"inputs": {"surface": {"path": "other.vtp", "sha256": surface_sha}}, "parameters": {}}}
    (mesh / "mesh_report.json").write_text(json.dumps(report), encoding="utf-8")
    return surface, mesh, results


def _options(*extra: str, name: str):
    return args_case(lambda e: uncertainty_argv(e, *_valid(e))[:-4] + list(extra), name)


STAGE.add("uncertainty-no-samples", "--samples 0", _options("--samples", "0", "--sigma-mm", "0.3", name="--samples"),
          2, r"1-200")
STAGE.add("uncertainty-negative-sigma", "--sigma-mm -0.1",
          _options("--samples", "3", "--sigma-mm", "-0.1", name="--sigma-mm"), 2, r"RMS displacement")
STAGE.add("uncertainty-edge-out-of-range", "--edge-mm 0",
          args_case(lambda e: uncertainty_argv(e, *_valid(e), "--edge-mm", "0"), "--edge-mm"), 2, r"tetrahedron edge")
STAGE.add("uncertainty-moved-mesh-with-edge", "--move-base-mesh with --edge-mm",
          args_case(lambda e: uncertainty_argv(e, *_valid(e), "--move-base-mesh", "--edge-mm", "1.0"), "--edge-mm"), 2,
          r"takes no --edge-mm")
STAGE.add("uncertainty-missing-surface", "-i names no file",
          args_case(lambda e: uncertainty_argv(e, e.p("absent.vtp"), valid_mesh_dir(e), valid_results(e)),
                    "absent.vtp"), 2, r"does not exist")


@STAGE.case("uncertainty-no-mesh-report", "a mesh directory without mesh_report.json (not written by kidmesh mesh)",
            2, r"missing the mesh report")
def _no_mesh_report(e: Env) -> Setup:
    return Setup(uncertainty_argv(e, *_valid(e)), "mesh_report.json")


@STAGE.case("uncertainty-other-surface", "a base mesh made from another surface", 2, r"not made from this surface")
def _other_surface(e: Env) -> Setup:
    return Setup(uncertainty_argv(e, *_with_mesh_report(e, "0" * 64)), "s.vtp")


@STAGE.case("uncertainty-other-mesh", "base results solved on another mesh", 2, r"not solved on the mesh")
def _other_mesh(e: Env) -> Setup:
    surface, mesh, results = _with_mesh_report(e, "")
    report = json.loads((mesh / "mesh_report.json").read_text())
    report["provenance"]["inputs"]["surface"]["sha256"] = sha256_of(surface)
    (mesh / "mesh_report.json").write_text(json.dumps(report), encoding="utf-8")
    summary = json.loads((results / "summary.json").read_text())
    summary["inputs"]["volume_mesh_sha256"] = "0" * 64
    (results / "summary.json").write_text(json.dumps(summary), encoding="utf-8")
    return Setup(uncertainty_argv(e, surface, mesh, results), "summary.json")


@STAGE.case("uncertainty-output-inside-mesh", "-o inside the base mesh directory", 2, r"must not be the base mesh")
def _inside(e: Env) -> Setup:
    surface, mesh, results = _valid(e)
    return Setup(uncertainty_argv(e, surface, mesh, results, out=mesh / "band"), "-o")
