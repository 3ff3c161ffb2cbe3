import numpy as np
import pytest
from scipy.spatial import Delaunay

from cfd.boundary_conditions import (ML_MIN_TO_M3_S, Inflow, build_dirichlet, p2_face_flux,
                                     poisson_profile, rim_mask, triangle_geometry)
from cfd.fem.quadrature import triangle_rule
from foundation.errors import InputError


def _p2_triangles(points2d: np.ndarray, tris: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Local P2 numbering of a planar triangulation placed in the z = 0 plane: coords (n, 3), tri6."""
    pts = np.column_stack([points2d, np.zeros(len(points2d))])
    pairs = np.sort(tris[:, [[0, 1], [1, 2], [2, 0]]].reshape(-1, 2), axis=1)
    edges, inverse = np.unique(pairs, axis=0, return_inverse=True)
    tri6 = np.hstack([tris, len(pts) + inverse.reshape(-1, 3)])
    coords = np.vstack([pts, 0.5 * (pts[edges[:, 0]] + pts[edges[:, 1]])])
    return coords, tri6


def _disc(radius: float, rings: int):
    pts = [np.zeros((1, 2))]
    for k in range(1, rings + 1):
        t = 2 * np.pi * np.arange(6 * k) / (6 * k)
        pts.append(radius * k / rings * np.column_stack([np.cos(t), np.sin(t)]))
    pts = np.vstack(pts)
    tris = Delaunay(pts).simplices.astype(np.int64)
    a, b, c = (pts[tris[:, i]] for i in range(3))
    ccw = (b - a)[:, 0] * (c - a)[:, 1] - (b - a)[:, 1] * (c - a)[:, 0] > 0
    tris[~ccw] = tris[~ccw][:, [0, 2, 1]]     # normals +z
    return pts, tris


def _independent_flux(coords, tri6, un):
    """Integral of a P2 scalar un (n,) over the triangles with a degree-4 rule (no A/3 identity)."""
    bary, w = triangle_rule(4)
    lam = bary
    vert = lam * (2 * lam - 1)
    edge = 4 * lam[:, [0, 1, 2]] * lam[:, [1, 2, 0]]
    phi = np.hstack([vert, edge])                                   # (q, 6)
    x = coords[tri6[:, :3]]
    area = 0.5 * np.linalg.norm(np.cross(x[:, 1] - x[:, 0], x[:, 2] - x[:, 0]), axis=1)
    return float(np.einsum("k,q,qi,ki->", area, w, phi, un[tri6]))


def test_poisson_profile_on_a_disc_is_the_poiseuille_paraboloid():
    radius, q = 1.5e-3, 2.0 * ML_MIN_TO_M3_S
    pts, tris = _disc(radius, rings=14)
    coords, tri6 = _p2_triangles(pts, tris)
    phi = poisson_profile(coords, tri6)
    un = phi * q / _independent_flux(coords, tri6, phi)
    r = np.hypot(coords[:, 0], coords[:, 1])
    exact = 2 * q / (np.pi * radius ** 2) * (1 - r ** 2 / radius ** 2)
    # 84-gon inscribed in the circle: area deficit 0.1%; profile within 1% of the peak speed
    assert np.max(np.abs(un - exact)) < 0.01 * exact.max()
    assert np.all(phi[rim_mask(tri6, len(coords))] == 0.0)


def test_poisson_profile_on_a_square_matches_the_series_solution():
    # -Lap phi = 1 on a square of side a, phi = 0 on its sides: phi(centre) = 0.0736713 a^2
    a = 2.0
    g = np.linspace(-a / 2, a / 2, 17)
    pts = np.array(np.meshgrid(g, g)).reshape(2, -1).T
    tris = Delaunay(pts).simplices.astype(np.int64)
    coords, tri6 = _p2_triangles(pts, tris)
    phi = poisson_profile(coords, tri6)
    centre = np.argmin(np.linalg.norm(coords, axis=1))
    assert phi[centre] == pytest.approx(0.0736713 * a ** 2, rel=2e-3)
    assert np.all(phi >= -1e-14)


def test_flux_identity_matches_an_independent_quadrature():
    pts, tris = _disc(1.0, rings=6)
    coords, tri6 = _p2_triangles(pts, tris)
    rng = np.random.default_rng(3)
    u = rng.normal(size=(len(coords), 3))
    flux = p2_face_flux(coords, tris, tri6, u)
    assert flux == pytest.approx(_independent_flux(coords, tri6, u[:, 2]), rel=1e-12)


def test_inflow_spec_checks():
    assert Inflow.from_user(1.0, None).value == pytest.approx(1e-6 / 60, rel=1e-15)
    assert Inflow.from_user(None, 1e-4).kind == "velocity"
    for args in [(None, None), (1.0, 1e-4), (0.0, None), (-1.0, None), (None, float("nan")),
                 (float("inf"), None), ("abc", None)]:
        with pytest.raises(InputError):
            Inflow.from_user(*args)


@pytest.fixture(scope="module")
def tube_space():
    from cfd.fem.space import P2P1Space
    from tube import tube_mesh

    mesh = tube_mesh()
    return mesh, P2P1Space(mesh.points_mm * 1e-3, mesh.tets)


def test_tube_parabolic_inflow(tube_space):
    mesh, space = tube_space
    q = 1.0 * ML_MIN_TO_M3_S
    bc = build_dirichlet(space, mesh, Inflow("flow_rate", q))
    u = np.zeros((space.n_p2, 3))
    u[bc.dofs] = bc.values
    inlet = mesh.triangles_of(mesh.face("inlet").id)
    # discrete flux through the inlet (out of the domain is positive): -Q to 1e-10
    flux = p2_face_flux(space.points, inlet, space.face_p2(inlet), u)
    assert flux == pytest.approx(-q, rel=1e-10)
    assert bc.inlet_flow_m3_s["inlet"] == pytest.approx(q, rel=1e-12)
    # no-slip: every P2 dof of every wall triangle is prescribed zero
    wall = np.unique(space.face_p2(mesh.triangles_of(mesh.face("wall").id)))
    assert np.isin(wall, bc.dofs).all() and np.all(u[wall] == 0.0)
    # the inflow points into the tube (+z) and peaks near 2Q/(pi R^2) at the axis (5%: faceting)
    assert np.all(u[bc.dofs][:, 2] >= 0.0)
    r_eff = np.sqrt(mesh.face("inlet").area_mm2 / np.pi) * 1e-3
    assert u[:, 2].max() == pytest.approx(2 * q / (np.pi * r_eff ** 2), rel=0.05)


def test_tube_plug_inflow(tube_space):
    mesh, space = tube_space
    bc = build_dirichlet(space, mesh, Inflow("velocity", 1e-4))
    speeds = np.linalg.norm(bc.values, axis=1)
    assert set(np.round(speeds / 1e-4, 12).tolist()) == {0.0, 1.0}
    area_m2 = mesh.face("inlet").area_mm2 * 1e-6
    # the no-slip rim takes away part of the first ring of triangles: between 70% and 100% of U A
    assert 0.7 * 1e-4 * area_m2 < bc.inlet_flow_m3_s["inlet"] < 1e-4 * area_m2


def test_flow_split_by_area_and_missing_face(tube_space):
    from cfd.meshdir import FaceInfo

    mesh, space = tube_space
    # make the outlet a second inlet: the two caps have nearly equal areas, so nearly equal shares
    two = type(mesh)(mesh.points_mm, mesh.tets, mesh.boundary_faces, mesh.boundary_face_ids,
                     mesh.boundary_face_tets, [f if f.name != "outlet" else
                                               FaceInfo("outlet", f.id, "inlet", f.area_mm2, f.centroid,
                                                        f.normal, f.radius_mm) for f in mesh.faces])
    q = 3.0 * ML_MIN_TO_M3_S
    bc = build_dirichlet(space, two, Inflow("flow_rate", q))
    a_in, a_out = (triangle_geometry(space.points, mesh.triangles_of(i))[0].sum() for i in (2, 3))
    assert bc.inlet_flow_m3_s["inlet"] == pytest.approx(q * a_in / (a_in + a_out), rel=1e-12)
    assert bc.total_inflow_m3_s == pytest.approx(q, rel=1e-12)
    ghost = type(mesh)(mesh.points_mm, mesh.tets, mesh.boundary_faces, mesh.boundary_face_ids,
                       mesh.boundary_face_tets, mesh.faces + [FaceInfo("extra", 9, "outlet", 1.0,
                                                                      [0, 0, 0], [0, 0, 1], 1.0)])
    with pytest.raises(InputError, match="no triangles"):
        build_dirichlet(space, ghost, Inflow("flow_rate", q))


def test_non_planar_inlet_rejected(tube_space):
    mesh, space = tube_space
    # declare the wall an inlet: a cylinder is no cap
    from cfd.meshdir import FaceInfo
    faces = [FaceInfo(f.name, f.id, "inlet" if f.name == "wall" else f.role, f.area_mm2, f.centroid,
                      f.normal, f.radius_mm) for f in mesh.faces]
    faces.append(FaceInfo("w2", 7, "wall", 0.0, [0, 0, 0], [0, 0, 0], 0.0))
    ids = mesh.boundary_face_ids.copy()
    # keep one wall triangle as wall so that the mesh still has a wall
    ids[np.flatnonzero(ids == 1)[0]] = 7
    bad = type(mesh)(mesh.points_mm, mesh.tets, mesh.boundary_faces, ids, mesh.boundary_face_tets, faces)
    with pytest.raises(InputError, match="not planar"):
        build_dirichlet(space, bad, Inflow("flow_rate", 1e-8))
