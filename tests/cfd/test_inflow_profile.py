"""An inflow profile per inlet node from a file (`kidmesh solve --inflow-profile`).

On a pytetwild tube (R = 1 mm, cap about five edges across) the Hagen-Poiseuille paraboloid
given at the cap's vertices must impose the analytic flow and the pressure drop of the solver's
own parabolic inflow; scaled to a flow rate it must carry exactly that flow.
"""
import json

import numpy as np
import pytest

from cfd.boundary_conditions import ML_MIN_TO_M3_S
from cfd.inflow_profile import check_profile_fits, quadratic_midpoint_values, read_node_profile
from cfd.meshdir import read_mesh_dir
from cfd.solve import solve_mesh_dir
from foundation.errors import InputError
from kidmesh.cli import main

MU, Q_ML_MIN, L_MM = 2e-3, 1.0, 6.0


def _paraboloid_file(mesh, path):
    """Write the Poiseuille profile of Q_ML_MIN at the inlet's vertices; returns (path, R m)."""
    from tube import effective_radius_mm

    inlet = mesh.faces_with_role("inlet")[0]
    verts = np.unique(mesh.triangles_of(inlet.id))
    centre, normal = np.array(inlet.centroid), np.array(inlet.normal)
    radius = effective_radius_mm(mesh) * 1e-3
    x = (mesh.points_mm[verts] - centre) * 1e-3
    r2 = ((x - (x @ normal)[:, None] * normal) ** 2).sum(axis=1)
    q = Q_ML_MIN * ML_MIN_TO_M3_S
    speeds = 2 * q / (np.pi * radius ** 2) * (1 - r2 / radius ** 2)
    path.write_text("# node speed_m_s\n" + "".join(f"{i} {v:.12g}\n" for i, v in zip(verts, speeds)))
    return path, radius


@pytest.fixture(scope="module")
def tube(tmp_path_factory):
    from tube import write_tube_mesh_dir

    root = tmp_path_factory.mktemp("profile")
    write_tube_mesh_dir(root / "mesh", length_mm=L_MM)
    profile, radius = _paraboloid_file(read_mesh_dir(root / "mesh"), root / "profile.txt")
    return root, profile, radius


@pytest.fixture(scope="module")
def given(tube):
    """The summary of the tube solved with the profile's speeds as given."""
    root, profile, _ = tube
    return solve_mesh_dir(root / "mesh", root / "given", viscosity=MU, inflow_profile=profile, method="iterative")


def test_a_paraboloid_at_the_vertices_imposes_its_flow_and_poiseuille(tube, given):
    root, profile, radius = tube
    parabolic = solve_mesh_dir(root / "mesh", root / "parabolic", viscosity=MU, flow_rate_ml_min=Q_ML_MIN,
                               method="iterative")
    # the quadratic midpoint fit carries a paraboloid's flow; the vertices' mean would be 7 % short here
    assert given["inflow_prescribed_mL_min"] == pytest.approx(Q_ML_MIN, rel=1e-3)
    assert given["pressure_drop_Pa"] == pytest.approx(parabolic["pressure_drop_Pa"], rel=2e-3)
    hagen_poiseuille = 8 * MU * L_MM * 1e-3 * Q_ML_MIN * ML_MIN_TO_M3_S / (np.pi * radius ** 4)
    assert given["pressure_drop_Pa"] == pytest.approx(hagen_poiseuille, rel=0.01)
    record = json.loads((root / "given" / "summary.json").read_text())["inputs"]["inflow"]
    assert record["kind"] == "profile" and record["profile_file"]["file"] == str(profile)
    assert record["rim_speed_set_to_zero_max_m_s"] < 0.01 * record["profile_file"]["speed_max_m_s"]


def test_a_profile_with_a_flow_rate_is_scaled_to_carry_it(tube, given):
    root, profile, _ = tube
    assert main(["solve", "-m", str(root / "mesh"), "-o", str(root / "scaled"), "--viscosity", str(MU),
                 "--inflow-profile", str(profile), "--flow-rate", "3", "--solver", "iterative"]) == 0
    scaled = json.loads((root / "scaled" / "summary.json").read_text())
    assert scaled["inflow_prescribed_mL_min"] == pytest.approx(3.0, rel=1e-12)
    assert scaled["faces"]["outlet"]["flow_mL_min"] == pytest.approx(3.0, rel=1e-6)
    factor = 3.0 / given["inflow_prescribed_mL_min"]     # Stokes is linear in the boundary data
    assert scaled["pressure_drop_Pa"] == pytest.approx(factor * given["pressure_drop_Pa"], rel=1e-5)
    assert scaled["inputs"]["inflow"]["kind"] == "flow_rate"
    assert "scaled" in scaled["inputs"]["inflow"]["profile"]


def _disc(rings=4):
    """A triangulated unit disc in the plane z = 0.3 x + 0.1 y (so that it is not axis-aligned)."""
    import scipy.spatial

    pts = [np.zeros(2)]
    for k in range(1, rings + 1):
        t = np.linspace(0, 2 * np.pi, 6 * k, endpoint=False) + 0.3 * k
        pts.extend(np.stack([k / rings * np.cos(t), k / rings * np.sin(t)], axis=1))
    xy = np.array(pts)
    tris = scipy.spatial.Delaunay(xy).simplices
    return np.column_stack([xy, 0.3 * xy[:, 0] + 0.1 * xy[:, 1]]), tris


def test_the_midpoint_fit_is_exact_for_quadratics_and_the_mean_is_not():
    points, tris = _disc()
    quadratic = 1.0 - 0.7 * points[:, 0] ** 2 + 0.4 * points[:, 0] * points[:, 1] - points[:, 1] ** 2
    edges = np.unique(np.sort(tris[:, [[0, 1], [1, 2], [2, 0]]].reshape(-1, 2), axis=1), axis=0)
    mids = 0.5 * (points[edges[:, 0]] + points[edges[:, 1]])
    exact = 1.0 - 0.7 * mids[:, 0] ** 2 + 0.4 * mids[:, 0] * mids[:, 1] - mids[:, 1] ** 2
    fitted = quadratic_midpoint_values(points, tris, quadratic, edges)
    np.testing.assert_allclose(fitted, exact, atol=1e-10)
    mean = 0.5 * (quadratic[edges[:, 0]] + quadratic[edges[:, 1]])
    assert np.abs(mean - exact).max() > 1e-3


@pytest.mark.parametrize("text, pattern", [
    ("", "has no nodes"),
    ("0 1 2\n", "line 1 has 3 fields"),
    ("# header\n-1 0.1\n", "line 2: the node index '-1' is not a non-negative integer"),
    ("3 abc\n", "line 1: the speed 'abc' is not a number"),
    ("3 nan\n", "not finite"),
    ("3 0.1\n3 0.2\n", "node 3 is given 2 times"),
    ("3 -0.1\n4 0\n", "no node has a positive speed"),
])
def test_a_malformed_profile_is_refused_naming_the_file(tmp_path, text, pattern):
    path = tmp_path / "profile.txt"
    path.write_text(text)
    with pytest.raises(InputError, match=pattern) as err:
        read_node_profile(path)
    assert err.value.path == str(path)


def test_a_profile_of_another_mesh_is_refused(tube, tmp_path):
    root, profile, _ = tube
    mesh = read_mesh_dir(root / "mesh")
    check_profile_fits(read_node_profile(profile), mesh)
    lines = profile.read_text().splitlines()[1:]
    shifted = tmp_path / "one_based.txt"        # indices + 1: GlobalNodeID instead of GlobalNodeID - 1
    shifted.write_text("".join(f"{int(i) + 1} {v}\n" for i, v in (line.split() for line in lines)))
    with pytest.raises(InputError, match="not on an inlet face.*0-based"):
        check_profile_fits(read_node_profile(shifted), mesh)
    partial = tmp_path / "partial.txt"
    partial.write_text("\n".join(lines[: len(lines) // 2]) + "\n")
    with pytest.raises(InputError, match="inlet nodes off the wall have no speed"):
        check_profile_fits(read_node_profile(partial), mesh)


@pytest.mark.parametrize("index", ["\u00b2", "99999999999999999999"])
def test_an_index_that_is_no_int64_is_refused_not_a_traceback(tmp_path, index):
    path = tmp_path / "profile.txt"
    path.write_text(f"{index} 0.1\n")
    with pytest.raises(InputError, match="not a non-negative integer of at most 18 digits"):
        read_node_profile(path)


def test_a_profile_giving_an_inlet_no_net_inflow_is_refused_naming_the_file(tube, tmp_path):
    root, profile, _ = tube
    lines = [line.split() for line in profile.read_text().splitlines()[1:]]
    mesh = read_mesh_dir(root / "mesh")
    inlet = mesh.faces_with_role("inlet")[0]
    centre = np.array(inlet.centroid)
    # positive on one half of the cap, as negative on the other: a net flow of about zero, then below
    x = {int(i): mesh.points_mm[int(i)] - centre for i, _ in lines}
    axis = np.cross(np.array(inlet.normal), [1.0, 0.0, 0.0])
    signed = tmp_path / "signed.txt"
    signed.write_text("".join(f"{i} {(-1.0 if x[int(i)] @ axis > 0 else 0.5) * float(v)}\n" for i, v in lines))
    with pytest.raises(InputError, match="no net inflow") as err:
        solve_mesh_dir(root / "mesh", tmp_path / "res", inflow_profile=signed, method="iterative")
    assert err.value.path == str(signed)
    assert not (tmp_path / "res").exists()
