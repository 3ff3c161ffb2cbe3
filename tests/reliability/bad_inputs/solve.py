"""Bad inputs of `kidmesh solve`: broken mesh directories (faces.json, volume mesh, exterior
surface), bad physical parameters and bad outputs."""
from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pyvista as pv

from reliability_assets import write_json

from .common import (CANNOT_CREATE, RNG_BYTES, Env, Setup, Stage, args_case, deleted, output_below_a_file,
                     overwritten_with, valid_image, valid_mesh_dir, valid_results, write_file)

STAGE = Stage("solve")
VOLUME = "mesh-complete.mesh.vtu"
EXTERIOR = "mesh-complete.exterior.vtp"


def solve_argv(e: Env, mesh: Path, *extra: str, out: Path | None = None) -> list[str]:
    return ["solve", "-m", str(mesh), "-o", str(out or e.p("results")), *extra]


def _broken_file(filename: str, damage: Callable[[Path], object]):
    """The valid mesh directory with its file `filename` passed to `damage`."""
    def build(e: Env) -> Setup:
        mesh = valid_mesh_dir(e)
        damage(mesh / filename)
        return Setup(solve_argv(e, mesh), filename)
    return build


def _edit_faces(change: Callable[[dict], None]):
    """The valid mesh directory with its faces.json record passed to `change`."""
    def build(e: Env) -> Setup:
        mesh = valid_mesh_dir(e)
        record = json.loads((mesh / "faces.json").read_text())
        change(record)
        write_json(mesh / "faces.json", record)
        return Setup(solve_argv(e, mesh), "faces.json")
    return build


def _roles(mapping: dict[str, str]) -> Callable[[dict], None]:
    def change(record):
        for f in record["faces"]:
            f["role"] = mapping.get(f["name"], f["role"])
    return change


def _edit_vtk(filename: str, change: Callable[[pv.DataSet], None]):
    """The valid mesh directory with its VTK file `filename` read, passed to `change` and saved."""
    def build(e: Env) -> Setup:
        mesh = valid_mesh_dir(e)
        data = pv.read(mesh / filename)
        change(data)
        data.save(mesh / filename)
        return Setup(solve_argv(e, mesh), filename)
    return build


def _invert_some(grid: pv.UnstructuredGrid) -> None:
    """Swap two corners of the first five tetrahedra."""
    cells = grid.cells.reshape(-1, 5).copy()
    cells[:5, [2, 3]] = cells[:5, [3, 2]]
    new = pv.UnstructuredGrid(cells.ravel(), grid.celltypes, grid.points)
    for k, v in grid.point_data.items():
        new.point_data[k] = v
    for k, v in grid.cell_data.items():
        new.cell_data[k] = v
    grid.copy_from(new)


def _nan_point(grid: pv.UnstructuredGrid) -> None:
    pts = np.asarray(grid.points).copy()
    pts[7] = np.nan
    grid.points = pts


def _node_ids(change: Callable[[np.ndarray], np.ndarray]) -> Callable[[pv.PolyData], None]:
    def edit(ext):
        ids = np.asarray(ext.point_data["GlobalNodeID"]).copy()
        ext.point_data["GlobalNodeID"] = change(ids).astype(np.int32)
    return edit


def _unknown_face_id(ext: pv.PolyData) -> None:
    ids = np.asarray(ext.cell_data["ModelFaceID"]).copy()
    ids[0] = 99
    ext.cell_data["ModelFaceID"] = ids.astype(np.int32)


def _options(*extra: str, name: str):
    return args_case(lambda e: solve_argv(e, valid_mesh_dir(e), *extra), name)


STAGE.add("solve-meshdir-missing", "mesh directory does not exist",
          args_case(lambda e: solve_argv(e, e.p("no_mesh")), "no_mesh"), 2, r"does not exist")
STAGE.add("solve-faces-json-missing", "mesh directory without faces.json", _broken_file("faces.json", deleted), 2,
          r"missing faces.json")
STAGE.add("solve-faces-json-not-json", "faces.json is not JSON",
          _broken_file("faces.json", overwritten_with("{'faces': [wall, inlet, outlet]")), 2, r"not valid JSON")
STAGE.add("solve-faces-json-binary", "faces.json holds binary bytes (not UTF-8)",
          _broken_file("faces.json", overwritten_with(RNG_BYTES)), 2, r"not valid JSON|read")
STAGE.add("solve-faces-empty", "faces.json with an empty faces list", _edit_faces(lambda r: r.update(faces=[])), 2,
          r"non-empty 'faces'")
STAGE.add("solve-role-unknown", "a face with role 'exit'", _edit_faces(_roles({"outlet": "exit"})), 2,
          r"unknown role")
STAGE.add("solve-no-inlet", "no face with role inlet", _edit_faces(_roles({"inlet": "wall"})), 2,
          r"no face with role 'inlet'")
STAGE.add("solve-no-outlet", "no face with role outlet", _edit_faces(_roles({"outlet": "wall"})), 2,
          r"no face with role 'outlet'")
STAGE.add("solve-units-metres", "faces.json says units m", _edit_faces(lambda r: r.update(units="m")), 2,
          r"units must be 'mm'")
STAGE.add("solve-face-id-duplicate", "two faces with the same id",
          _edit_faces(lambda r: r["faces"][2].update(id=r["faces"][1]["id"])), 2, r"unique")
STAGE.add("solve-face-name-unsafe", "a face named '../inlet'",
          _edit_faces(lambda r: r["faces"][1].update(name="../inlet")), 2, r"unsafe")
STAGE.add("solve-face-key-missing", "a face without 'role'", _edit_faces(lambda r: r["faces"][1].pop("role")), 2,
          r"must have the keys")
STAGE.add("solve-inverted-tets", "five inverted tetrahedra", _edit_vtk(VOLUME, _invert_some), 2, r"inverted")
STAGE.add("solve-nan-coordinates", "a NaN node coordinate in the volume mesh", _edit_vtk(VOLUME, _nan_point), 2,
          r"NaN")
STAGE.add("solve-globalnodeid-out-of-range", "exterior GlobalNodeID shifted past the last node",
          _edit_vtk(EXTERIOR, _node_ids(lambda ids: ids + 10_000)), 2, r"GlobalNodeID")
STAGE.add("solve-globalnodeid-mismatch", "exterior GlobalNodeID permuted (wrong nodes)",
          _edit_vtk(EXTERIOR, _node_ids(lambda ids: np.roll(ids, 1))), 2, r"not a boundary face|GlobalNodeID")
STAGE.add("solve-modelfaceid-unknown", "exterior ModelFaceID 99 not in faces.json",
          _edit_vtk(EXTERIOR, _unknown_face_id), 2, r"ModelFaceID")
STAGE.add("solve-volume-missing", "mesh-complete.mesh.vtu missing", _broken_file(VOLUME, deleted), 2,
          r"missing file")
STAGE.add("solve-volume-garbage", "mesh-complete.mesh.vtu is random bytes",
          _broken_file(VOLUME, overwritten_with(RNG_BYTES)), 2, r"cannot read|not a valid")
STAGE.add("solve-viscosity-negative", "--viscosity -0.002", _options("--viscosity=-0.002", name="viscosity"), 2,
          r"positive")
STAGE.add("solve-viscosity-zero", "--viscosity 0", _options("--viscosity", "0", name="viscosity"), 2, r"positive")
STAGE.add("solve-viscosity-nan", "--viscosity nan", _options("--viscosity", "nan", name="viscosity"), 2, r"finite")
STAGE.add("solve-density-negative", "--density -1050", _options("--density=-1050", name="density"), 2, r"positive")
STAGE.add("solve-flow-zero", "--flow-rate 0", _options("--flow-rate", "0", name="flow rate"), 2, r"positive")
STAGE.add("solve-flow-negative", "--flow-rate -1", _options("--flow-rate=-1", name="flow rate"), 2, r"positive")
STAGE.add("solve-flow-inf", "--flow-rate inf", _options("--flow-rate", "inf", name="flow rate"), 2, r"finite")
STAGE.add("solve-flow-and-velocity", "both --flow-rate and --inlet-velocity",
          _options("--flow-rate", "1", "--inlet-velocity", "1e-4", name="--flow-rate"), 2, r"not allowed with")
STAGE.add("solve-guess-missing", "--initial-guess names no folder",
          args_case(lambda e: solve_argv(e, valid_mesh_dir(e), "--model", "navier-stokes",
                                         "--initial-guess", str(e.p("no_results"))), "no_results"), 2,
          r"does not exist")
STAGE.add("solve-guess-without-p2-file", "--initial-guess of a solve run with --no-p2-file",
          args_case(lambda e: solve_argv(e, valid_mesh_dir(e), "--model", "navier-stokes", "--initial-guess",
                                         str(valid_results(e)), out=e.p("new_results")), "result_p2.vtu"), 2,
          r"without --no-p2-file")
STAGE.add("solve-guess-with-stokes", "--initial-guess with the Stokes model",
          args_case(lambda e: solve_argv(e, valid_mesh_dir(e), "--initial-guess", str(valid_results(e)),
                                         out=e.p("new_results")), "results"), 2, r"navier-stokes only")


def _profile(text_of: Callable[[Path], str], *extra: str):
    """The valid mesh directory solved with --inflow-profile of the text `text_of(mesh)`."""
    def build(e: Env) -> Setup:
        mesh = valid_mesh_dir(e)
        path = write_file(e.p("profile.txt"), text_of(mesh))
        return Setup(solve_argv(e, mesh, "--inflow-profile", str(path), *extra), "profile.txt")
    return build


def _one_inlet_node(mesh: Path) -> str:
    ids = pv.read(mesh / "mesh-surfaces" / "inlet.vtp").point_data["GlobalNodeID"]
    return f"{int(ids[0]) - 1} 0.01\n"


STAGE.add("solve-profile-missing", "--inflow-profile names no file",
          args_case(lambda e: solve_argv(e, valid_mesh_dir(e), "--inflow-profile", str(e.p("profile.txt"))),
                    "profile.txt"), 2, r"does not exist")
STAGE.add("solve-profile-three-fields", "an inflow profile line with three numbers",
          _profile(lambda mesh: "0 0.01 0.02\n"), 2, r"line 1 has 3 fields")
STAGE.add("solve-profile-node-out-of-range", "an inflow profile naming a node the mesh lacks",
          _profile(lambda mesh: "999999999 0.01\n"), 2, r"not in the mesh")
STAGE.add("solve-profile-misses-inlet-nodes", "an inflow profile giving one node of the inlet cap",
          _profile(_one_inlet_node), 2, r"inlet nodes off the wall have no speed")
STAGE.add("solve-profile-with-velocity", "--inflow-profile with --inlet-velocity",
          _profile(_one_inlet_node, "--inlet-velocity", "1e-4"), 2, r"leave the uniform inlet velocity out")
STAGE.add("solve-resistance-negative", "--outlet-resistance -5",
          _options("--outlet-resistance=-5", name="outlet resistance"), 2, r"non-negative")


@STAGE.case("solve-output-inside-mesh", "-o inside the mesh directory", 2, r"must not be the mesh directory")
def _(e):
    mesh = valid_mesh_dir(e)
    return Setup(solve_argv(e, mesh, out=mesh / "results"), "results")


@STAGE.case("solve-output-is-file", "-o names an existing file", 2, r"not a folder")
def _(e):
    write_file(e.p("results"), "x\n")
    return Setup(solve_argv(e, valid_mesh_dir(e)), "results")


STAGE.add("solve-output-uncreatable", "-o below a regular file",
          output_below_a_file("results", lambda e, out: solve_argv(e, valid_mesh_dir(e), out=out)), 4, CANNOT_CREATE)
STAGE.add("solve-flow-not-a-number", "--flow-rate abc", _options("--flow-rate", "abc", name="--flow-rate"), 2,
          r"invalid float")
STAGE.add("solve-model-unknown", "--model k-epsilon", _options("--model", "k-epsilon", name="--model"), 2,
          r"invalid choice")
STAGE.add("solve-meshdir-is-file", "-m names a regular file",
          args_case(lambda e: solve_argv(e, valid_image(e)), "image.nii.gz"), 2,
          r"not a (mesh )?(directory|folder)")


@STAGE.case("solve-keeps-previous-results", "a results folder from an earlier run, then a corrupt mesh: "
            "the old results must stay untouched", 2, r"inverted")
def _(e):
    valid_results(e)
    return _edit_vtk(VOLUME, _invert_some)(e)


@STAGE.case("solve-simvascular-unknown-face", "a SimVascular folder (no faces.json) with --outlet-face naming "
            "no face file", 2, r"no face named 'ureter'.*its faces: inlet, outlet, wall")
def _(e):
    mesh = valid_mesh_dir(e)
    (mesh / "faces.json").unlink()
    return Setup(solve_argv(e, mesh, "--inlet-face", "inlet", "--outlet-face", "ureter"), "ureter")


@STAGE.case("solve-simvascular-roles-and-faces-json", "--inlet-face/--outlet-face on a mesh directory that has "
            "a faces.json", 2, r"has a faces.json")
def _(e):
    return Setup(solve_argv(e, valid_mesh_dir(e), "--inlet-face", "inlet", "--outlet-face", "outlet"), "faces.json")
