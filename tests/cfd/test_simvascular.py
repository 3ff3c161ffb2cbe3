"""`kidmesh solve` on a SimVascular mesh-complete folder: one of our mesh directories without its
faces.json (and, as in svMultiPhysics' examples, without the exterior and combined-wall files),
the roles from the command line, the cap frames computed: the same flow as with faces.json."""
from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import pyvista as pv

from cfd.meshdir import read_mesh_dir
from cfd.simvascular import read_simvascular_dir
from foundation.errors import InputError
from kidmesh.cli import main

COARSE = dict(length_mm=4.0, edge_mm=0.6)


@pytest.fixture(scope="module")
def mesh_dir(tmp_path_factory):
    from tube import write_tube_mesh_dir

    return write_tube_mesh_dir(tmp_path_factory.mktemp("ours") / "mesh", **COARSE)


def simvascular_copy(mesh_dir, dest, *, bare: bool = False):
    """Our mesh directory as SimVascular writes one: no faces.json (with `bare`, only the volume
    and mesh-surfaces/, as in svMultiPhysics' examples)."""
    shutil.copytree(mesh_dir, dest)
    (dest / "faces.json").unlink()
    if bare:
        for name in ("mesh-complete.exterior.vtp", "walls_combined.vtp"):
            (dest / name).unlink()
    return dest


def test_the_simvascular_folder_solves_like_our_mesh_directory(mesh_dir, tmp_path, capsys):
    folder = simvascular_copy(mesh_dir, tmp_path / "mesh-complete", bare=True)
    ours, theirs = tmp_path / "ours", tmp_path / "theirs"
    assert main(["solve", "-m", str(mesh_dir), "-o", str(ours), "--no-p2-file"]) == 0
    assert main(["solve", "-m", str(folder), "-o", str(theirs), "--inlet-face", "inlet", "--outlet-face", "outlet",
                 "--no-p2-file"]) == 0, capsys.readouterr().err
    a, b = (json.loads((d / "summary.json").read_text()) for d in (ours, theirs))
    assert b["pressure_drop_Pa"] == pytest.approx(a["pressure_drop_Pa"], rel=1e-9)
    assert b["faces"]["outlet"]["flow_mL_min"] == pytest.approx(1.0, rel=1e-6)
    assert b["inputs"]["faces_json_sha256"] is None
    assert set(b["provenance"]["inputs"]) == {"volume_mesh", "face.inlet", "face.outlet", "face.wall"}
    # the frames the solve computed are those `kidmesh mesh` recorded
    computed = {f["name"]: f for f in json.loads((theirs / "faces.json").read_text())["faces"]}
    recorded = {f.name: f for f in read_mesh_dir(mesh_dir).faces}
    assert set(computed) == set(recorded)
    for name, face in recorded.items():
        assert computed[name]["role"] == face.role and computed[name]["id"] == face.id
        assert computed[name]["area_mm2"] == pytest.approx(face.area_mm2, rel=1e-9)
        if face.role != "wall":
            np.testing.assert_allclose(computed[name]["centroid"], face.centroid, atol=1e-9)
            np.testing.assert_allclose(computed[name]["normal"], face.normal, atol=1e-9)
            assert computed[name]["radius_mm"] == pytest.approx(face.radius_mm, rel=1e-9)
    assert not (ours / "faces.json").exists()          # our own mesh directories keep their outputs
    # the report takes the frames from the results folder
    report = tmp_path / "report.html"
    assert main(["report", "--patient", "SV1", "--pre-results", str(theirs), "--pre-mesh", str(folder),
                 "-o", str(report)]) == 0, capsys.readouterr().err
    assert 'id="view3d-pre"' in report.read_text(encoding="utf-8")


def test_tetrahedra_of_the_other_handedness_are_reordered(mesh_dir, tmp_path):
    folder = simvascular_copy(mesh_dir, tmp_path / "mesh-complete")
    grid = pv.read(folder / "mesh-complete.mesh.vtu")
    cells = grid.cells.reshape(-1, 5).copy()
    cells[:, [2, 3]] = cells[:, [3, 2]]                 # every tetrahedron wound the other way
    flipped = pv.UnstructuredGrid(cells.ravel(), grid.celltypes, grid.points)
    for key, value in grid.point_data.items():
        flipped.point_data[key] = value
    flipped.save(folder / "mesh-complete.mesh.vtu")
    mesh = read_simvascular_dir(folder, ["inlet"], ["outlet"])
    assert mesh.provenance["reordered_tetrahedra"] == len(cells)
    assert [f.role for f in mesh.faces] == ["inlet", "outlet", "wall"]


def test_roles_are_checked_and_named(mesh_dir, tmp_path, capsys):
    folder = simvascular_copy(mesh_dir, tmp_path / "mesh-complete")
    out = tmp_path / "res"
    with pytest.raises(InputError, match=r"no face named 'cap_1' in mesh-surfaces/ \(its faces: inlet, outlet, wall\)"):
        read_simvascular_dir(folder, ["cap_1"], ["outlet"])
    with pytest.raises(InputError, match="both an inlet and an outlet"):
        read_simvascular_dir(folder, ["inlet"], ["inlet"])
    with pytest.raises(InputError, match="one outlet face"):
        read_simvascular_dir(folder, ["inlet"], [])
    assert main(["solve", "-m", str(folder), "-o", str(out)]) == 2
    err = capsys.readouterr().err
    assert "missing faces.json" in err and "--inlet-face NAME and --outlet-face NAME" in err
    assert main(["solve", "-m", str(mesh_dir), "-o", str(out), "--inlet-face", "inlet", "--outlet-face",
                 "outlet"]) == 2
    assert "has a faces.json" in capsys.readouterr().err
    (folder / "mesh-surfaces" / "wall.vtp").unlink()
    with pytest.raises(InputError, match="in no face file"):
        read_simvascular_dir(folder, ["inlet"], ["outlet"])
    assert not out.exists()
