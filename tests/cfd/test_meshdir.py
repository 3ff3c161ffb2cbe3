import json

import numpy as np
import pytest

from cfd.meshdir import FaceInfo, TaggedMesh, boundary_faces_of_tets, read_mesh_dir, write_mesh_dir
from foundation.errors import InputError
from foundation.geometry import orient_tets_positive


def _cube_mesh() -> TaggedMesh:
    n = 3  # cells per side; each cube is cut into the 6 Kuhn tetrahedra (no slivers)
    g = np.linspace(0.0, 2.0, n + 1)
    pts = np.array(np.meshgrid(g, g, g, indexing="ij")).reshape(3, -1).T
    idx = np.arange((n + 1) ** 3).reshape(n + 1, n + 1, n + 1)
    corners = np.array([[(i >> 2) & 1, (i >> 1) & 1, i & 1] for i in range(8)])
    kuhn = [[0, 4, 6, 7], [0, 4, 5, 7], [0, 2, 6, 7], [0, 2, 3, 7], [0, 1, 5, 7], [0, 1, 3, 7]]
    tets = []
    for i, j, k in np.ndindex(n, n, n):
        v = [idx[i + a, j + b, k + c] for a, b, c in corners]
        tets += [[v[q] for q in t] for t in kuhn]
    tets = np.array(tets, dtype=np.int64)
    tets, _ = orient_tets_positive(pts, tets)
    faces, owners = boundary_faces_of_tets(tets)
    centroid = pts[faces].mean(axis=1)
    ids = np.where(centroid[:, 2] < 1e-9, 2, np.where(centroid[:, 2] > 2 - 1e-9, 3, 1))
    infos = [FaceInfo("wall", 1, "wall", 16.0, [1, 1, 1], [0, 0, 0], 0.0),
             FaceInfo("inlet", 2, "inlet", 4.0, [1, 1, 0], [0, 0, -1], 1.128),
             FaceInfo("outlet", 3, "outlet", 4.0, [1, 1, 2], [0, 0, 1], 1.128)]
    return TaggedMesh(pts, tets, faces, ids, owners, infos)


def test_boundary_faces_point_outward():
    mesh = _cube_mesh()
    tri = mesh.points_mm[mesh.boundary_faces]
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    outward = tri.mean(axis=1) - 1.0
    assert np.all(np.einsum("ij,ij->i", normals, outward) > 0)
    # 6 sides x 9 squares x 2 triangles
    assert len(mesh.boundary_faces) == 108


def test_round_trip(tmp_path):
    mesh = _cube_mesh()
    write_mesh_dir(mesh, tmp_path / "m")
    back = read_mesh_dir(tmp_path / "m")
    assert np.allclose(back.points_mm, mesh.points_mm)
    assert np.array_equal(back.tets, mesh.tets)
    assert sorted(np.bincount(back.boundary_face_ids).tolist()) == [0, 18, 18, 72]
    assert (tmp_path / "m" / "mesh-surfaces" / "inlet.vtp").is_file()
    assert not any(p.name.endswith(".partial") for p in tmp_path.iterdir())


@pytest.mark.parametrize("change, message", [
    (lambda r: r["faces"].pop(1), "no face with role 'inlet'"),
    (lambda r: r["faces"][0].update(role="porous"), "unknown role"),
    (lambda r: r["faces"][2].update(name="../x"), "unsafe"),
])
def test_bad_faces_json(tmp_path, change, message):
    write_mesh_dir(_cube_mesh(), tmp_path / "m")
    path = tmp_path / "m" / "faces.json"
    record = json.loads(path.read_text())
    change(record)
    path.write_text(json.dumps(record))
    with pytest.raises(InputError, match=message):
        read_mesh_dir(tmp_path / "m")


def test_missing_faces_json(tmp_path):
    write_mesh_dir(_cube_mesh(), tmp_path / "m")
    (tmp_path / "m" / "faces.json").unlink()
    with pytest.raises(InputError, match="missing faces.json"):
        read_mesh_dir(tmp_path / "m")


def test_inverted_tets_rejected(tmp_path):
    mesh = _cube_mesh()
    mesh.tets[0] = mesh.tets[0][[1, 0, 2, 3]]
    write_mesh_dir(mesh, tmp_path / "m")
    with pytest.raises(InputError, match="inverted"):
        read_mesh_dir(tmp_path / "m")


def test_nan_coordinates_rejected(tmp_path):
    mesh = _cube_mesh()
    mesh.points_mm[5] = np.nan
    write_mesh_dir(mesh, tmp_path / "m")
    with pytest.raises(InputError, match="NaN"):
        read_mesh_dir(tmp_path / "m")


def test_a_file_is_not_a_mesh_directory(tmp_path):
    f = tmp_path / "image.nii.gz"
    f.write_bytes(b"\x1f\x8b not a folder")
    with pytest.raises(InputError, match="not a mesh directory") as err:
        read_mesh_dir(f)
    assert err.value.path == str(f)
    with pytest.raises(InputError, match="does not exist"):
        read_mesh_dir(tmp_path / "nowhere")


@pytest.mark.parametrize("name", ["mesh-complete.mesh.vtu", "mesh-complete.exterior.vtp"])
def test_garbage_mesh_files_cannot_be_read_quietly(tmp_path, capfd, name):
    out = write_mesh_dir(_cube_mesh(), tmp_path / "m")
    (out / name).write_bytes(np.random.default_rng(1).integers(0, 256, 4096, dtype=np.uint8).tobytes())
    capfd.readouterr()
    with pytest.raises(InputError, match="cannot read") as err:
        read_mesh_dir(out)
    assert err.value.path == str(out / name) and "\n" not in str(err.value)
    captured = capfd.readouterr()
    assert captured.err == "" and captured.out == ""      # no VTK console errors
