"""`kidmesh mesh` end to end, and its refusals: each a clear message and no mesh directory."""
from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from cfd.lumen import lumen_from_tubes
from tests.cfd.tube import two_end_kidney_tubes
from cfd.meshdir import read_mesh_dir
from cfd.surface import write_surface
from kidmesh.cli import main


@pytest.fixture(scope="module")
def kidney_file(tmp_path_factory):
    v, f = lumen_from_tubes(two_end_kidney_tubes(), spacing_mm=0.35)
    path = tmp_path_factory.mktemp("surf") / "kidney.vtp"
    write_surface(path, v, f)
    return path, v, f


@pytest.mark.slow
def test_mesh_cli_writes_a_complete_directory(kidney_file, tmp_path, capsys):
    path, _, _ = kidney_file
    out = tmp_path / "mesh"
    code = main(["mesh", "-i", str(path), "-o", str(out), "--edge-mm", "0.9",
                 "--outlet", "0,0,-17", "--export", "gmsh,medit,xdmf,svmp", "--flow-rate", "2"])
    assert code == 0, capsys.readouterr().err
    for name in ("mesh-complete.mesh.vtu", "mesh-complete.exterior.vtp", "walls_combined.vtp",
                 "faces.json", "mesh_report.json", "capped_surface.vtp", "mesh.msh", "mesh.mesh",
                 "mesh.xdmf", "mesh-surfaces/outlet.vtp", "mesh-surfaces/inlet_1.vtp", "solver.xml",
                 "svmp-inflow/inlet_1.profile"):
        assert (out / name).is_file(), name
    mesh = read_mesh_dir(out)
    assert {f.role for f in mesh.faces} == {"wall", "inlet", "outlet"}
    report = json.loads((out / "mesh_report.json").read_text())
    assert report["boundaries"][0]["landmark_mm"] == [0.0, 0.0, -17.0]
    assert report["checks"]["volume_relative_error"] <= 0.02
    assert report["provenance"]["inputs"]["surface"]["sha256"]
    assert report["orientation"] == {"reoriented": False}
    assert "solver.xml" in report["exports"] and "svmp-inflow/inlet_1.profile" in report["exports"]
    import meshio
    msh = meshio.read(out / "mesh.msh")
    tags = np.concatenate([d for d in msh.cell_data["gmsh:physical"]])
    assert set(np.unique(tags)) == {f.id for f in mesh.faces} | {1}
    assert set(msh.field_data) >= {"wall", "outlet", "inlet_1", "fluid"}
    medit = meshio.read(out / "mesh.mesh")
    assert len(medit.cells_dict["tetra"]) == len(mesh.tets)
    import pyvista as pv
    from vtkmodules.vtkIOXdmf2 import vtkXdmfReader
    reader = vtkXdmfReader()
    reader.SetFileName(str(out / "mesh_facets.xdmf"))
    reader.Update()
    facets = pv.wrap(reader.GetOutputDataObject(0))
    assert np.array_equal(np.sort(facets.cell_data["ModelFaceID"]), np.sort(mesh.boundary_face_ids))
    assert not list(tmp_path.glob(".mesh.*"))          # no temporary folder left behind
    # the same boundaries again from that mesh's caps (as the virtual stage takes pre's)
    again = tmp_path / "again"
    assert main(["mesh", "-i", str(path), "-o", str(again), "--edge-mm", "1.2", "--landmarks-from", str(out)]) == 0
    first, second = read_mesh_dir(out).faces, read_mesh_dir(again).faces
    assert [(f.name, f.role) for f in first] == [(f.name, f.role) for f in second]
    for a, b in zip(first, second):
        assert a.role == "wall" or np.linalg.norm(np.subtract(a.centroid, b.centroid)) < 0.5
    record = json.loads((again / "mesh_report.json").read_text())
    assert record["provenance"]["inputs"]["landmarks_from"]["sha256"]


@pytest.mark.parametrize("extra, message", [
    (["--landmarks-from", "MESH", "--outlet", "0,0,-17"], "do not also pass --outlet"),
    (["--landmarks-from", "EMPTY"], "not a mesh directory of `kidmesh mesh`"),
    (["--landmarks-from", "MISSING"], "mesh directory does not exist")])
def test_mesh_cli_refuses_bad_landmark_sources(kidney_file, tmp_path, capsys, extra, message):
    path, _, _ = kidney_file
    (tmp_path / "EMPTY").mkdir()
    (tmp_path / "MESH").mkdir()
    extra = [str(tmp_path / a) if a in ("MESH", "EMPTY", "MISSING") else a for a in extra]
    out = tmp_path / "mesh"
    assert main(["mesh", "-i", str(path), "-o", str(out), *extra]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err
    assert not out.exists()


def _sphere():
    m = trimesh.creation.icosphere(subdivisions=3, radius=8.0)
    return np.asarray(m.vertices, float), np.asarray(m.faces, np.int64)


def _refusals(kidney):
    _, v, f = kidney
    sv, sf = _sphere()
    yield "open", v, f[10:], [], 1, "not watertight"
    half = len(f) // 2
    yield "mixed winding", v, np.vstack([f[:half], f[half:, ::-1]]), [], 1, "kidmesh validate -i in.vtp --repair"
    yield "metres", v * 1e-3, f, [], 1, "metres"
    yield "sphere", sv, sf, [], 3, "no tubular end"
    yield "far landmark", v, f, ["--outlet", "0,60,-17"], 2, "too far"
    yield "bad export", v, f, ["--export", "stl"], 2, "unknown export"
    two_v = np.vstack([sv, sv + 30.0])
    yield "two parts", two_v, np.vstack([sf, sf + len(sv)]), [], 1, "connected components"


@pytest.mark.parametrize("case", range(7), ids=["open", "mixed-winding", "metres", "sphere", "far-landmark",
                                                "bad-export", "two-parts"])
def test_mesh_cli_refuses_with_a_message_and_no_directory(kidney_file, tmp_path, capsys, case):
    name, v, f, extra, exit_code, message = list(_refusals(kidney_file))[case]
    path = tmp_path / "in.vtp"
    write_surface(path, v, f)
    out = tmp_path / "mesh"
    assert main(["mesh", "-i", str(path), "-o", str(out), *extra]) == exit_code
    err = capsys.readouterr().err
    assert message in err and err.count("\n") <= 12          # one message, no traceback
    if exit_code == 1 and name != "metres":                  # what `validate --repair` may fix: it says so
        assert "to fix: `kidmesh validate -i in.vtp --repair -o fixed.vtp`" in err
    assert "Traceback" not in err
    assert not out.exists() and not list(tmp_path.glob(".mesh*"))
