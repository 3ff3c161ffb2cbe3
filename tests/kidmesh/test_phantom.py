"""Synthetic MRU cohort: anatomy truth, image look, files, determinism, command line."""
from __future__ import annotations

import csv
import json
import os

import nibabel as nib
import numpy as np
import pytest
import pyvista as pv
import trimesh
from scipy import ndimage

from kidmesh.phantom import cohort as ph
from kidmesh.phantom import anatomy as pa
from kidmesh.phantom import image as pim
from kidmesh.phantom import reference_layouts, shapes
from kidmesh.cli import main
from kidmesh.volume_io import read_mask, read_volume
from foundation.errors import EnvironmentFailure, InputError
from foundation.patients import read_patients
from foundation.surface_validity import check_surface

SMALL = ph.PhantomConfig(size=64, voxel_mm=2.0, grade=3)              # the network's CPU input
TINY = ph.PhantomConfig(size=40, voxel_mm=3.0, surface_mm=0.5)        # 120 mm field of view


@pytest.fixture(scope="module")
def patient():
    return ph.make_patient(1, 7, SMALL)


def _mesh(v, f) -> trimesh.Trimesh:
    return trimesh.Trimesh(v, f, process=False)


def _world(affine, ijk):
    return ijk @ affine[:3, :3].T + affine[:3, 3]


# ---------------------------------------------------------------------------- anatomy truth
@pytest.mark.parametrize("grade", [1, 2, 3, 4])
def test_true_surfaces_are_closed_outward_genus0_single_component(grade):
    config = ph.PhantomConfig(size=64, voxel_mm=2.0, grade=grade)
    for seed in (11, 12):
        anatomy, truths = ph.accepted_anatomy(3, seed, config)
        assert anatomy.grade == grade
        for stage in ph.STAGES:
            mesh = _mesh(truths[stage].vertices, truths[stage].faces)
            assert mesh.is_watertight and mesh.is_winding_consistent
            assert mesh.euler_number == 2                       # genus 0
            assert len(mesh.split(only_watertight=False)) == 1
            assert mesh.volume > 0                              # outward normals enclose positive volume
            # Outward: the normal of the face nearest the ureter end points along the ureter.
            st = anatomy.stages[stage]
            tip = st.ureter_end_center + st.ureter_end_direction * st.ureter_radius_mm
            nearest = np.argmin(np.linalg.norm(mesh.triangles_center - tip, axis=1))
            assert mesh.face_normals[nearest] @ st.ureter_end_direction > 0.8
            if seed == 11:
                # The project's own validator (manifold, no slivers or self-intersections, no folds).
                report = check_surface(truths[stage].vertices, truths[stage].faces)
                assert report.simulation_ready, report.reasons


def test_anatomy_ranges_by_grade_and_stage():
    for index in range(1, 9):
        a = pa.draw_anatomy(5, index)
        pre, post = a.stages["pre"], a.stages["post"]
        lo, hi = pa.APD_MM[a.grade]
        ap = a.parameters["pelvis_ap_axis"]
        apd_pre, apd_post = 2 * pre.pelvis.radii[ap], 2 * post.pelvis.radii[ap]
        assert lo <= apd_pre <= hi
        assert 0.4 - 1e-9 <= apd_post / apd_pre <= 0.7 + 1e-9            # reduced by 30-60 %
        assert 1.0 - 1e-9 <= 2 * pre.upj_radius_mm <= 3.0 + 1e-9
        assert 4.0 - 1e-9 <= 2 * post.upj_radius_mm <= 6.0 + 1e-9
        assert 2 * pre.upj_radius_mm < 2 * pre.ureter_radius_mm           # narrowed UPJ
        assert 2.0 <= 2 * pre.ureter_radius_mm <= 4.0
        assert pre.ureter_length_mm >= 20.0
        assert 50.0 <= a.kidney_length_mm <= 90.0
        assert 2 <= a.n_major <= 4 and len(a.calyces) >= 2 * a.n_major
        assert {c.end_shape for c in a.calyces} == {pa.CALYX_END[a.grade]}
        np.testing.assert_allclose(pre.ureter_end_center, post.ureter_end_center)     # same ureter


def test_round_cone_sdf_matches_brute_force_distance():
    rng = np.random.default_rng(0)
    a, b, r1, r2 = np.array([0.0, 0, 0]), np.array([6.0, 1.0, -2.0]), 2.5, 1.0
    tube = shapes.Tube(np.array([a, b]), np.array([r1, r2]))
    grid = shapes.Grid(np.array([-5.0, -5.0, -6.0]), np.full(3, 0.37), (40, 30, 30))
    sdf = shapes.render(tube, grid, far=50.0)
    # Brute force: the union of spheres swept along the segment (dense sampling).
    t = np.linspace(0, 1, 4001)[:, None]
    centres, radii = a + t * (b - a), (r1 + t[:, 0] * (r2 - r1))
    idx = rng.integers(0, [40, 30, 30], size=(300, 3))
    pts = grid.origin + idx * grid.spacing
    dist = np.linalg.norm(pts[:, None, :] - centres[None], axis=2) - radii[None]
    brute = dist.min(axis=1)
    assert (brute < 0).sum() > 10 and (brute > 0).sum() > 10
    # Outside, min over swept spheres is the exact distance (4001 samples: error < 2e-3 mm);
    # inside it is only a bound, so there compare the sign.
    np.testing.assert_allclose(sdf[tuple(idx.T)][brute > 0], brute[brute > 0], atol=2e-3)
    clear = np.abs(brute) > 1e-2
    assert np.all(np.sign(sdf[tuple(idx.T)][clear]) == np.sign(brute[clear]))


def test_upj_diameter_measured_on_the_true_surface(patient):
    widths = {}
    for stage, case in patient.items():
        centre = np.asarray(case.params["upj_center_world_mm"])
        radius = np.min(np.linalg.norm(case.surface_vertices - centre, axis=1))
        # Marching cubes on a 0.4 mm grid: vertices lie on grid edges within ~0.1 mm of the surface.
        assert radius == pytest.approx(case.params["upj_diameter_mm"] / 2, abs=0.15)
        widths[stage] = 2 * radius
    assert widths["post"] > widths["pre"] + 1.0
    pre, post = patient["pre"].params, patient["post"].params
    assert post["pelvis_apd_mm"] < 0.7 * pre["pelvis_apd_mm"] + 1e-6
    assert post["pelvis_volume_mL"] < pre["pelvis_volume_mL"]
    assert post["collecting_system_volume_mL"] < pre["collecting_system_volume_mL"]


def test_landmarks_lie_on_the_true_surface(patient):
    for case in patient.values():
        v = case.surface_vertices
        points = [case.params["ureter_end_world_mm"]] + [c["tip_world_mm"] for c in case.params["calyces"]]
        for p in points:
            assert np.min(np.linalg.norm(v - np.asarray(p), axis=1)) < 0.3       # 0.4 mm surface grid
        assert case.params["ureter_length_beyond_upj_mm"] >= 20.0


# ---------------------------------------------------------------------------- image vs truth
def test_surface_inside_field_of_view_and_world_consistent(patient):
    for case in patient.values():
        assert nib.aff2axcodes(case.affine) == ("R", "A", "S")
        inv = np.linalg.inv(case.affine)
        ijk = case.surface_vertices @ inv[:3, :3].T + inv[:3, 3]
        assert ijk.min() >= 1.0 and np.all(ijk.max(axis=0) <= np.array(case.image.shape) - 2.0)
        # Centroid of the mask (world mm) vs the volume centroid of the true surface: 1 voxel.
        mask_centroid = _world(case.affine, np.argwhere(case.mask).mean(axis=0))
        surface_centroid = _mesh(case.surface_vertices, case.surface_faces).center_mass
        assert np.linalg.norm(mask_centroid - surface_centroid) < 2.0


def test_mask_and_partial_volume_agree_with_enclosed_volume(patient):
    for case in patient.values():
        voxel_ml = np.prod(case.params["image"]["voxel_size_mm"]) / 1000.0
        true_ml = _mesh(case.surface_vertices, case.surface_faces).volume / 1000.0
        assert case.params["collecting_system_volume_mL"] == pytest.approx(true_ml, rel=1e-3)
        # 27 sub-samples per mixed voxel integrate the volume to about a percent.
        assert case.urine_fraction.sum() * voxel_ml == pytest.approx(true_ml, rel=0.03)
        # Thresholding at half occupancy loses the 2-3 mm calyx necks and ureter at 2 mm voxels.
        assert case.mask.sum() * voxel_ml == pytest.approx(true_ml, rel=0.15)
        assert set(np.unique(case.mask)) <= {0, 1} and case.mask.dtype == np.uint8
        # Rasterise the true surface independently (VTK point-in-surface at the voxel centres):
        # it may disagree with the mask only in mixed voxels.
        inv = np.linalg.inv(case.affine)
        ijk = case.surface_vertices @ inv[:3, :3].T + inv[:3, 3]
        lo, hi = np.floor(ijk.min(axis=0)).astype(int) - 1, np.ceil(ijk.max(axis=0)).astype(int) + 2
        box = tuple(slice(a, b) for a, b in zip(lo, hi))
        idx = np.stack(np.meshgrid(*[np.arange(a, b) for a, b in zip(lo, hi)], indexing="ij"), -1).reshape(-1, 3)
        faces = np.hstack([np.full((len(case.surface_faces), 1), 3), case.surface_faces]).ravel()
        surface = pv.PolyData(case.surface_vertices, faces)
        enclosed = pv.PolyData(_world(case.affine, idx.astype(float))).select_interior_points(
            surface, check_surface=False)["selected_points"].astype(bool).reshape(hi - lo)
        mask, frac = case.mask[box].astype(bool), case.urine_fraction[box]
        differ = enclosed != mask
        assert np.all((frac[differ] > 0) & (frac[differ] < 1))
        dice = 2 * (enclosed & mask).sum() / (enclosed.sum() + mask.sum())
        assert dice > 0.85


def test_intensities_urine_brighter_than_parenchyma_brighter_than_background(patient):
    for case in patient.values():
        names = case.params["image"]["labels"]
        urine = ndimage.binary_erosion(case.mask.astype(bool), iterations=1)
        par = ndimage.binary_erosion(case.labels == names.index("parenchyma"), iterations=1)
        bg = ndimage.binary_erosion(case.labels == 0, iterations=2)
        m_u, m_p, m_b = (float(case.image[r].mean()) for r in (urine, par, bg))
        assert m_u > 1.5 * m_p > 1.5 * 1.5 * m_b
        assert "spinal_canal" in names and "bowel_lumen" in names


def test_noise_sigma_and_snr_as_configured(patient):
    case = patient["pre"]
    inner = case.urine_fraction == 1.0                # voxels entirely inside the urine
    pairs = inner[1:] & inner[:-1]
    diff = (case.image[1:] - case.image[:-1])[pairs]
    sigma = float(np.std(diff) / np.sqrt(2))         # neighbour differences cancel the smooth bias
    assert pairs.sum() > 200
    assert sigma == pytest.approx(case.params["image"]["noise_sigma"], rel=0.15)
    snr = float(case.image[inner].mean()) / sigma
    assert 0.7 * SMALL.snr < snr < 1.4 * SMALL.snr   # the bias field moves the local urine signal


def test_thick_slices_and_lps_orientation():
    thick = ph.PhantomConfig(size=48, voxel_mm=2.5, slice_mm=5.0, surface_mm=0.5)
    assert thick.shape == (48, 48, 24)
    ras = ph.make_patient(2, 3, thick)["pre"]
    lps = ph.make_patient(2, 3, ph.PhantomConfig(size=48, voxel_mm=2.5, slice_mm=5.0, surface_mm=0.5,
                                                 orientation="LPS"))["pre"]
    assert nib.aff2axcodes(lps.affine) == ("L", "P", "S")
    np.testing.assert_array_equal(lps.image, ras.image[::-1, ::-1, :])
    # The same voxel maps to the same world point.
    np.testing.assert_allclose(_world(lps.affine, np.array([0, 0, 0])), _world(ras.affine, np.array([47, 47, 0])))
    np.testing.assert_allclose(ras.params["image"]["voxel_size_mm"], [2.5, 2.5, 5.0])
    # Partial volume along the thick axis still integrates the enclosed volume.
    true_ml = _mesh(ras.surface_vertices, ras.surface_faces).volume / 1000.0
    assert ras.urine_fraction.sum() * 2.5 * 2.5 * 5.0 / 1000.0 == pytest.approx(true_ml, rel=0.04)


# ---------------------------------------------------------------------------- determinism
def test_same_seed_same_arrays_other_seed_differs():
    a = ph.make_patient(1, 21, TINY)
    b = ph.make_patient(1, 21, TINY)
    c = ph.make_patient(1, 22, TINY)
    for stage in ph.STAGES:
        np.testing.assert_array_equal(a[stage].image, b[stage].image)
        np.testing.assert_array_equal(a[stage].mask, b[stage].mask)
        np.testing.assert_array_equal(a[stage].surface_vertices, b[stage].surface_vertices)
        assert a[stage].params == b[stage].params
        assert not np.array_equal(a[stage].image, c[stage].image)
        assert a[stage].params["pelvis_apd_mm"] != c[stage].params["pelvis_apd_mm"]


def test_true_anatomy_does_not_depend_on_the_image_settings():
    _, fine = ph.accepted_anatomy(6, 1, ph.PhantomConfig(size=128, voxel_mm=1.0))
    _, coarse = ph.accepted_anatomy(6, 1, ph.PhantomConfig(size=48, voxel_mm=2.5, slice_mm=5.0, snr=5.0))
    for stage in ph.STAGES:
        np.testing.assert_array_equal(fine[stage].vertices, coarse[stage].vertices)
        np.testing.assert_array_equal(fine[stage].faces, coarse[stage].faces)


def test_patient_k_does_not_depend_on_cohort_size():
    a = pa.draw_anatomy(9, 5)
    b = pa.draw_anatomy(9, 5)
    assert a.grade == b.grade and a.kidney_length_mm == b.kidney_length_mm
    assert ph.assign_splits(10, 9) != ph.assign_splits(10, 10)        # the split is seeded


def test_split_counts_are_patient_level():
    splits = ph.assign_splits(160, 4)
    assert [splits.count(s) for s in ph.SPLITS] == [112, 32, 16]
    assert ph.split_counts(160, (112, 32, 16)) == (112, 32, 16)
    assert ph.split_counts(10, (0.7, 0.2, 0.1)) == (7, 2, 1)
    assert ph.split_counts(2, (0.7, 0.2, 0.1)) == (1, 1, 0)
    with pytest.raises(InputError, match="sum to 150"):
        ph.split_counts(160, (100, 30, 20))
    with pytest.raises(InputError, match="sum to 1"):
        ph.split_counts(160, (0.5, 0.2, 0.1))


# ---------------------------------------------------------------------------- files and CLI
def test_cli_writes_cohort_reproducibly(tmp_path):
    out = tmp_path / "cohort"
    args = ["phantom", "--out", str(out), "--patients", "2", "--seed", "5", "--size", "40",
            "--voxel-mm", "3", "--surface-mm", "0.5", "--split", "1,1,0"]
    assert main(args) == 0
    with open(out / "patients.tsv", newline="") as fh:
        rows = list(csv.DictReader(fh, delimiter="\t"))
    assert list(rows[0]) == ["patient", "stage", "image", "mask", "surface_true", "split"]
    assert [(r["patient"], r["stage"]) for r in rows] == [("syn0001", "pre"), ("syn0001", "post"),
                                                          ("syn0002", "pre"), ("syn0002", "post")]
    assert {r["split"] for r in rows[:2]} | {r["split"] for r in rows[2:]} == {"train", "val"}
    assert rows[0]["split"] == rows[1]["split"] and rows[2]["split"] == rows[3]["split"]
    for r in rows:
        img = nib.load(out / r["image"])
        mask = nib.load(out / r["mask"])
        assert img.get_data_dtype() == np.float32 and mask.get_data_dtype() == np.uint8
        np.testing.assert_allclose(img.affine, mask.affine)
        assert img.shape == (40, 40, 40) and nib.aff2axcodes(img.affine) == ("R", "A", "S")
        params = json.loads((out / r["patient"] / r["stage"] / "params.json").read_text())
        assert params["stage"] == r["stage"] and params["provenance"]["seed"] == 5
        surf = pv.read(out / r["surface_true"])
        assert surf.n_cells == params["surface"]["n_faces"]
    def contents():
        # The git commit in the provenance moves when anyone commits to this checkout meanwhile.
        out_files = {}
        for p in sorted(out.rglob("*")):
            if p.is_file():
                data = p.read_bytes()
                if p.name == "params.json":
                    record = json.loads(data)
                    record["provenance"].pop("commit")
                    data = json.dumps(record).encode()
                out_files[p] = data
        return out_files

    before = contents()
    assert main(args) == 0                                   # rerun: byte-identical files
    assert contents() == before
    assert not [p for p in tmp_path.iterdir() if p.name != "cohort"]    # no temporary left over


def test_same_patient_whatever_cohort_size_and_lps_files_read_back_as_ras(tmp_path):
    config = ph.PhantomConfig(size=40, voxel_mm=3.0, surface_mm=0.5)
    one = ph.make_patient(1, 5, config)["post"]                      # in memory, RAS, alone
    sheet = ph.write_cohort(tmp_path / "c", 1, 5, ph.PhantomConfig(size=40, voxel_mm=3.0, surface_mm=0.5,
                                                                   orientation="LPS"))
    rows = read_patients(sheet)                                     # the project's sheet reader accepts it
    assert [(r.patient, r.stage, r.split) for r in rows] == [("syn0001", "pre", "train"), ("syn0001", "post", "train")]
    path = tmp_path / "c" / "syn0001" / "post" / "image.nii.gz"
    raw = nib.load(path)
    assert nib.aff2axcodes(raw.affine) == ("L", "P", "S")
    volume = read_volume(path)                                      # reoriented to RAS by kidmesh.volume_io
    np.testing.assert_array_equal(volume.data, one.image)
    np.testing.assert_allclose(volume.affine, one.affine, atol=1e-9)
    mask = read_mask(tmp_path / "c" / "syn0001" / "post" / "mask.nii.gz", like=volume)
    np.testing.assert_array_equal(mask.data, one.mask)


@pytest.mark.parametrize("bad, message", [
    (["--patients", "0"], "--patients"),
    (["--voxel-mm", "-1"], "voxel size"),
    (["--snr", "0"], "SNR"),
    (["--slice-mm", "0"], "slice"),
    (["--split", "100,30,20"], "sum to"),
    (["--size", "16", "--voxel-mm", "2"], "field of view"),
])
def test_bad_arguments_are_rejected_without_output(tmp_path, capsys, bad, message):
    out = tmp_path / "cohort"
    args = ["phantom", "--out", str(out), "--patients", "1", "--seed", "1", "--size", "40", "--voxel-mm", "3",
            "--surface-mm", "0.5"] + bad
    assert main(args) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_output_that_is_a_file_or_unwritable(tmp_path, capsys):
    target = tmp_path / "taken"
    target.write_text("x")
    base = ["--patients", "1", "--seed", "1", "--size", "40", "--voxel-mm", "3", "--surface-mm", "0.5"]
    assert main(["phantom", "--out", str(target)] + base) == 2
    assert "not a folder" in capsys.readouterr().err
    assert main(["phantom", "--out", str(target / "sub")] + base) == 4      # parent is a file
    assert "cannot" in capsys.readouterr().err
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("keep me")
    assert main(["phantom", "--out", str(foreign)] + base) == 2
    assert (foreign / "notes.txt").read_text() == "keep me"
    pre_created = tmp_path / "snakemake"                    # only empty folders: replaced
    (pre_created / "syn0001" / "pre").mkdir(parents=True)
    assert main(["phantom", "--out", str(pre_created)] + base) == 0
    assert (pre_created / "patients.tsv").is_file()
    if os.geteuid() != 0:                                    # root ignores permissions
        locked = tmp_path / "locked"
        locked.mkdir(mode=0o500)
        with pytest.raises(EnvironmentFailure):
            ph.write_cohort(locked / "c", 1, 1, TINY)


def test_failure_midway_leaves_no_partial_output(tmp_path, monkeypatch):
    calls = []
    real = ph.make_patient

    def failing(index, seed, config):
        calls.append(index)
        if index == 2:
            raise RuntimeError("killed")
        return real(index, seed, config)

    monkeypatch.setattr(ph, "make_patient", failing)
    with pytest.raises(RuntimeError):
        ph.write_cohort(tmp_path / "c", 3, 1, TINY)
    assert calls == [1, 2]
    assert list(tmp_path.iterdir()) == []


def test_mixed_voxel_band_loses_nothing_against_supersampling_every_voxel(monkeypatch):
    captured = {}
    real = ph.synthesize

    def spy(geometry, tissues, **kw):
        captured.update(geometry=geometry, tissues=tissues, supersample=kw["supersample"])
        return real(geometry, tissues, **kw)

    monkeypatch.setattr(ph, "synthesize", spy)
    ph.make_patient(4, 2, ph.PhantomConfig(size=40, voxel_mm=3.0, surface_mm=0.5, grade=4))

    def full_fractions(band_factor):
        labels, band, counts = pim.partial_volume_labels(captured["geometry"], captured["tissues"],
                                                         captured["supersample"], band_factor)
        full = np.eye(counts.shape[1], dtype=np.float32)[labels.ravel()]
        full[band] = counts
        return full, len(band)

    banded, n_band = full_fractions(ph.BAND_FACTOR)
    brute, n_all = full_fractions(1e6)              # every voxel near any tissue is sub-sampled
    assert n_all > 1.5 * n_band
    np.testing.assert_array_equal(banded, brute)


# ---------------------------------------------------------------------------- HuBMAP family
def test_hubmap_template_reads_the_reference_layout(shared_data):
    folder = shared_data / "hubmap-ccf"
    left, right = (reference_layouts.load_hubmap_template(folder / reference_layouts.HUBMAP_FILES[side])
                   for side in ("left", "right"))
    assert (left.side, right.side) == ("left", "right")
    # The Visible Human Female models: 10 minor calyces on either side, 4 and 3 major calyces.
    assert sum(len(t) for t in left.tips) == 10 and len(left.branches) == 4
    assert sum(len(t) for t in right.tips) == 10 and len(right.branches) == 3
    for t in (left, right):
        # Local frame: the pelvis lies medial (+u) of the calyx tips, the ureter runs down (-w).
        assert t.pelvis_center[0] > np.vstack(t.tips)[:, 0].mean()
        assert t.ureter[-1][2] < t.ureter[0][2] - 50.0
        np.testing.assert_allclose(t.pelvis_axes @ t.pelvis_axes.T, np.eye(3), atol=1e-9)


def test_hubmap_family_patient_is_valid_and_sized_by_grade(shared_data):
    config = ph.PhantomConfig(size=48, voxel_mm=2.5, surface_mm=0.5, family="hubmap", grade=2,
                              hubmap_dir=str(shared_data / "hubmap-ccf"))
    cases = ph.make_patient(1, 3, config)
    for stage, case in cases.items():
        p = case.params
        assert p["family"] == "hubmap" and p["template"] in reference_layouts.HUBMAP_FILES.values()
        assert p["n_minor_calyces"] == 10 and "CC BY 4.0" in p["template_attribution"]
        assert p["surface"]["euler_characteristic"] == 2 and p["surface"]["components"] == 1
        mesh = _mesh(case.surface_vertices, case.surface_faces)
        assert mesh.is_watertight and mesh.volume > 0
        assert case.urine_fraction.sum() * 2.5 ** 3 / 1000 == pytest.approx(mesh.volume / 1000, rel=0.04)
    assert 12.0 <= cases["pre"].params["pelvis_apd_mm"] <= 18.0
    assert 0.4 - 1e-6 <= cases["post"].params["pelvis_apd_mm"] / cases["pre"].params["pelvis_apd_mm"] <= 0.7 + 1e-6
    assert cases["post"].params["upj_diameter_mm"] > cases["pre"].params["upj_diameter_mm"]


def test_hubmap_family_needs_its_models(tmp_path):
    with pytest.raises(InputError, match="needs the folder"):
        ph.PhantomConfig(family="hubmap")
    with pytest.raises(InputError, match="not found"):
        ph.PhantomConfig(family="hubmap", hubmap_dir=str(tmp_path))
