"""Real lumens nobody on this project made: the VMTK aorta (open and closed) and a collecting
system built from the HuBMAP Visible Human Female left ureter model (CC BY 4.0, Browne et al.
2022, HuBMAP CCF 3D Reference Object Library). Skipped when ../shared/data is absent."""
from __future__ import annotations

import numpy as np
import pytest

from cfd.end_detection import assign_boundaries, extract_centerline
from cfd.capping import clip_and_cap
from cfd.surface import read_surface, repair_surface, validation_report
from cfd.volume_mesh import MeshOptions, PipelineOptions, mesh_from_surface
from foundation.errors import ComputationError

pytestmark = [pytest.mark.shared_data]


def _aorta_centerline(shared_data):
    """End points of the VMTK centerline and the inscribed-sphere radius there (mm)."""
    import pyvista as pv

    c = pv.read(shared_data / "vmtk" / "aorta-centerline.vtp")
    radius = np.asarray(c.point_data["MaximumInscribedSphereRadius"])
    ends = {}
    for i in range(c.n_cells):
        ids = c.get_cell(i).point_ids
        ends[tuple(np.round(c.points[ids[0]], 3))] = radius[ids[0]]
        ends[tuple(np.round(c.points[ids[-1]], 3))] = radius[ids[-1]]
    pts = np.array(list(ends))
    proximal = pts[np.argmax(pts[:, 1])]                  # the aorta runs down -y to the iliacs
    distal = pts[np.argsort(pts[:, 1])[:2]]
    return proximal, distal, ends


@pytest.mark.slow
def test_aorta_open_ends_capped_tagged_and_meshed(shared_data):
    v, f = read_surface(shared_data / "vmtk" / "aorta-surface-open-ends.stl")
    proximal, distal, _ = _aorta_centerline(shared_data)
    options = PipelineOptions(cap_open_ends=True, inlets=[proximal], outlets=list(distal),
                              edge_mm=1.8, max_landmark_distance_mm=10.0,
                              mesh=MeshOptions(tolerance=0.04))
    result, capped = mesh_from_surface(v, f, options)
    # the VMTK STL is wound inward: once its ends are capped it is closed and manifold, and
    # meshing re-winds it by itself and says so
    assert result.report["orientation"]["reoriented"] is True
    assert result.report["orientation"]["signed_volume_before_mm3"] < 0
    faces = {fi.name: fi for fi in result.mesh.faces}
    assert set(faces) == {"wall", "outlet_1", "outlet_2", "inlet_1"}
    # the inlet is the proximal aorta, the largest cap; the iliacs about half its radius
    assert faces["inlet_1"].radius_mm > 1.5 * max(faces["outlet_1"].radius_mm, faces["outlet_2"].radius_mm)
    # caps are the open loops as given: outward normals point away from the body
    body = capped.vertices.mean(axis=0)
    for cap in capped.caps:
        assert np.dot(cap.centroid - body, cap.normal) > 0
    checks = result.report["checks"]
    assert checks["volume_relative_error"] <= 0.04        # coarse 1.8 mm test mesh: 4 % stated
    assert all(c["patches"] == 1 for c in checks["caps"].values())
    assert result.report["quality"]["dihedral_deg"]["min"] > 3.0


@pytest.mark.slow
def test_aorta_closed_detection_clip_and_cap(shared_data):
    v, f = read_surface(shared_data / "vmtk" / "aorta-surface.stl")
    fixed = repair_surface(v, f)
    assert any(c["step"] == "fix_orientation" for c in fixed.changes)
    report = validation_report(fixed.vertices, fixed.faces)
    assert report["simulation_ready"], report["reasons"]
    cl = extract_centerline(fixed.vertices, fixed.faces)
    # the two iliacs are tubes of similar length and radius: the ureter rule must refuse
    with pytest.raises(ComputationError, match="ambiguous outlet"):
        assign_boundaries(cl)
    proximal, distal, ends = _aorta_centerline(shared_data)
    specs = assign_boundaries(cl, outlets=list(distal), inlets=[proximal])
    # the iliac ends of this model flare; cut 1.5 radii in, where the tubes are round
    capped, _ = clip_and_cap(fixed.vertices, fixed.faces, specs, clip_radii=1.5)
    assert validation_report(capped.vertices, capped.faces)["simulation_ready"]
    # cap radii against VMTK's inscribed-sphere radius at the nearest centerline end: the
    # area-equivalent radius of a non-circular section is at least the inscribed radius and,
    # for these mildly elliptic sections, at most 40 % more
    import pyvista as pv
    c = pv.read(shared_data / "vmtk" / "aorta-centerline.vtp")
    line_pts = np.asarray(c.points)
    line_r = np.asarray(c.point_data["MaximumInscribedSphereRadius"])
    for cap in capped.caps:
        near = np.linalg.norm(line_pts - cap.centroid, axis=1) < 3.0
        assert near.any()                           # each cap sits on VMTK's centerline (3 mm)
        reference = float(line_r[near].max())
        assert 0.9 * reference <= cap.radius_mm <= 1.4 * reference


def _hubmap_pieces(shared_data):
    import trimesh

    scene = trimesh.load(shared_data / "hubmap-ccf" / "VH_F_Ureter_L.glb")
    pieces = []
    for name, geom in scene.geometry.items():
        if "papilla" in name:          # the papillae are kidney tissue bulging into the calyces
            continue
        pieces.append((name, (np.asarray(geom.vertices) * 1000.0, np.asarray(geom.faces))))  # m -> mm
    return pieces


def _hubmap_lumen(shared_data):
    """The HuBMAP female left lumen (mm), its pieces by name, and where its ureter ends: the
    vertex on the ureter model farthest from the pelvis (the thin ureter leaves the voxel union
    about 20 mm below the pelvis; the lumen's lowest vertex is the inferior calyx)."""
    from scipy.spatial import cKDTree

    from cfd.lumen import lumen_from_meshes

    pieces = dict(_hubmap_pieces(shared_data))
    allpts = np.vstack([p[0] for p in pieces.values()])
    # keep at most 50 mm of ureter below the renal pelvis (the whole ureter is 22 cm long)
    pelvis_low = min(p[0][:, 1].min() for name, p in pieces.items() if "pelvis" in name)
    crop_min = np.array([allpts[:, 0].min() - 5, pelvis_low - 50.0, allpts[:, 2].min() - 5])
    v, f = lumen_from_meshes(list(pieces.values()), spacing_mm=0.4, closing_mm=1.2, crop_min=crop_min)
    ureter = next(p[0] for name, p in pieces.items() if name.endswith("ureter"))
    pelvis = next(p[0] for name, p in pieces.items() if "pelvis" in name).mean(axis=0)
    on_ureter = v[np.isfinite(cKDTree(ureter).query(v, distance_upper_bound=1.5)[0])]
    return v, f, pieces, on_ureter[np.argmax(np.linalg.norm(on_ureter - pelvis, axis=1))]


@pytest.mark.slow
def test_hubmap_collecting_system_lumen_and_mesh(shared_data):
    v, f, _, ureter_end = _hubmap_lumen(shared_data)
    report = validation_report(v, f)
    assert report["simulation_ready"], report["reasons"]
    # as another tool would hand it over: closed, manifold, wound inward; meshing re-winds it
    f = f[:, ::-1].copy()
    assert "oriented inward" in " ".join(validation_report(v, f)["reasons"])
    # HuBMAP's superior calyx chain is as long (from the pelvis) as this 50 mm stretch of
    # ureter and about as narrow: the automatic rule must say so rather than guess
    with pytest.raises(ComputationError, match="ambiguous outlet"):
        mesh_from_surface(v, f, PipelineOptions(edge_mm=1.0))
    # the paper's single inlet keeps the test mesh small; a 1 mm edge on caps of ~1-1.6 mm
    # radius draws rims of 7-10 edges (~95 % of a circle's area): tolerance stated 8 % here
    options = PipelineOptions(edge_mm=1.0, single_inlet=True, outlets=[ureter_end],
                              mesh=MeshOptions(tolerance=0.08))
    result, capped = mesh_from_surface(v, f, options)
    names = [fi.name for fi in result.mesh.faces]
    assert names == ["wall", "outlet", "inlet_1"]
    assert result.report["orientation"]["reoriented"] is True
    assert len(result.report["centerline"]["tube_ends"]) >= 3   # ureter + calyces detected
    outlet = result.mesh.face("outlet")
    assert np.linalg.norm(np.array(outlet.centroid) - ureter_end) < 6.0
    assert result.report["checks"]["volume_relative_error"] <= 0.04
    assert all(c["patches"] == 1 for c in result.report["checks"]["caps"].values())


def test_every_major_calyx_of_the_hubmap_lumen_gets_an_inlet(shared_data):
    """The four major calyces of the HuBMAP female left lumen (each with its cup-shaped minor
    calyces): with the outlet at the lumen's ureter end, the automatic rule puts an inlet cap
    within 5 mm of the minor calyces of every major calyx, and no inlet elsewhere."""
    from scipy.spatial import cKDTree

    v, f, pieces, outlet = _hubmap_lumen(shared_data)
    cl = extract_centerline(v, f)
    capped, _ = clip_and_cap(v, f, assign_boundaries(cl, outlets=[outlet]), 1.0, 0.0,
                             cl.pelvis_centre, cl.pelvis_radius_mm)
    inlets = [c.centroid for c in capped.caps if c.role == "inlet"]
    majors = {n: p[0] for n, p in pieces.items() if "major_calyx" in n}
    groups = {m: [] for m in majors}
    for name, (pts, _) in pieces.items():   # each minor calyx drains into the nearest major
        if "minor_calyx" in name:
            groups[min(majors, key=lambda m: cKDTree(majors[m]).query(pts)[0].min())].append(pts)
    assert len(groups) == 4 and all(groups.values())
    minor_sets = [cKDTree(np.vstack(g)) for g in groups.values()]
    for tree in minor_sets:
        assert min(tree.query(p)[0] for p in inlets) <= 5.0
    assert all(min(t.query(p)[0] for t in minor_sets) <= 5.0 for p in inlets)   # no extra inlet


@pytest.mark.slow
def test_mesh_cli_reorients_the_inward_vmtk_aorta_and_says_so(shared_data, tmp_path, capsys):
    """The closed VMTK aorta as it comes (wound inward): `kidmesh mesh` meshes it, the report
    says it was re-wound, and the volume mesh fills the lumen (positive volume, faces outward)."""
    import json

    from cfd.meshdir import read_mesh_dir
    from kidmesh.cli import main

    proximal, distal, _ = _aorta_centerline(shared_data)
    point = lambda p: ",".join(f"{c:.4f}" for c in p)  # noqa: E731
    out = tmp_path / "aorta_mesh"
    code = main(["mesh", "-i", str(shared_data / "vmtk" / "aorta-surface.stl"), "-o", str(out),
                 f"--inlet={point(proximal)}", f"--outlet={point(distal[0])}", f"--outlet={point(distal[1])}",
                 "--edge-mm", "1.8", "--clip-radii", "1.5", "--max-landmark-distance-mm", "10"])
    assert code == 0, capsys.readouterr().err
    assert "re-wound" in capsys.readouterr().err
    report = json.loads((out / "mesh_report.json").read_text())
    assert report["orientation"]["reoriented"] is True
    # the lumen (13.2 mL before the ends are cut 1.5 radii in), filled from the inside
    assert 0.5 * 13184 < report["checks"]["volume_mm3"] < 13184
    assert -report["orientation"]["signed_volume_before_mm3"] == pytest.approx(13184.3, rel=1e-4)
    mesh = read_mesh_dir(out)
    assert {f.role for f in mesh.faces} == {"wall", "inlet", "outlet"}
