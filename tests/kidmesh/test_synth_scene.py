"""Whole-abdomen label scenes: label table, kidneys beside the spine, exact truth, determinism,
shared abdomen of the two stages, settings, files and the `kidmesh synth` command."""
from __future__ import annotations

import csv
import dataclasses

import numpy as np
import pytest

from foundation.errors import InputError
from foundation.surface_validity import check_surface
from kidmesh.cli import main
from kidmesh.phantom.cohort import SPLITS
from kidmesh.synth import scene as sc
from kidmesh.synth.labels import INDEX, LABELS, URINE

SPACING = 2.0
SEED, PATIENT = 3, 8


@pytest.fixture(scope="module")
def stages():
    return {stage: sc.draw_scene(SEED, PATIENT, stage, spacing_mm=SPACING) for stage in ("pre", "post")}


@pytest.fixture(scope="module")
def pre(stages):
    return stages["pre"]


def _world(scene, mask):
    """World mm (n, 3) of the voxels of a mask."""
    ijk = np.argwhere(mask)
    return ijk @ scene.affine[:3, :3].T + scene.affine[:3, 3]


def test_labels_come_from_the_table_and_cover_the_abdomen(pre):
    labels = pre.labels
    assert labels.dtype == np.uint8 and labels.ndim == 3 and labels.max() < len(LABELS)
    assert labels[0, 0, 0] == INDEX["air"] and labels[-1, -1, -1] == INDEX["air"]
    present = {LABELS[k] for k in np.unique(labels)}
    for name in ("urine", "urine_contralateral", "parenchyma", "parenchyma_contralateral", "renal_sinus_fat",
                 "subcutaneous_fat", "visceral_fat", "muscle", "liver", "bowel_wall", "csf", "bone", "blood",
                 "soft_tissue"):
        assert name in present, name
    assert set(pre.params["present"]) == present
    assert np.allclose(pre.affine[:3, :3], np.eye(3) * SPACING)
    # The whole body cross-section lies inside the field of view: its outer slices are air, or an arm.
    arm = [INDEX[n] for n in ("air", "subcutaneous_fat", "muscle", "bone")]
    for end in (0, -1):
        assert np.all(labels[:, end] == 0) and np.all(np.isin(labels[end], arm))
    extent_z = labels.shape[2] * SPACING
    assert 75.0 <= extent_z <= 260.0


def test_target_urine_lies_in_its_kidney_and_the_other_kidney_across_the_spine(pre):
    side = pre.params["target"]["side"]
    sign = 1.0 if side == "right" else -1.0             # RAS: +x is the patient's right
    urine = _world(pre, pre.labels == URINE)
    other = _world(pre, pre.labels == INDEX["parenchyma_contralateral"])
    canal = _world(pre, pre.labels == INDEX["csf"])
    assert np.all(urine[:, 0] * sign > 0) and np.all(other[:, 0] * sign < 0)
    assert abs(canal[:, 0].mean()) < 5.0
    kidney = _world(pre, np.isin(pre.labels, (INDEX["parenchyma"], INDEX["renal_sinus_fat"])))
    lo, hi = kidney.min(axis=0), kidney.max(axis=0)
    assert np.all(pre.system_centre_mm > lo) and np.all(pre.system_centre_mm < hi)
    target, contra = pre.kidney_centres_mm["target"], pre.kidney_centres_mm["contralateral"]
    assert target[0] * sign > 0 and contra[0] * sign < 0
    assert np.linalg.norm(target - urine.mean(axis=0)) < np.linalg.norm(contra - urine.mean(axis=0))
    assert np.all(_world(pre, pre.labels == INDEX["urine_contralateral"])[:, 0] * sign < 0)


def test_urine_fraction_is_consistent_with_the_labels(pre):
    f = pre.urine_fraction
    assert f.dtype == np.float32 and f.shape == pre.labels.shape
    assert f.min() >= 0.0 and f.max() <= 1.0
    assert np.array_equal(pre.labels == URINE, f >= 0.5)
    assert np.any((f > 0) & (f < 0.5)) and np.any((f >= 0.5) & (f < 1))      # a partial-volume rim


def test_exact_surface_is_closed_outward_genus_zero_and_matches_the_voxels(pre):
    report = check_surface(pre.system_vertices, pre.system_faces)
    assert report.watertight and report.outward and report.n_components == 1 and report.genus == 0
    voxel_volume = SPACING ** 3
    volume = report.volume
    assert abs(np.count_nonzero(pre.labels == URINE) * voxel_volume - volume) < 0.05 * volume
    assert abs(float(pre.urine_fraction.sum()) * voxel_volume - volume) < 0.05 * volume
    assert pre.params["target"]["system_volume_mL"] == pytest.approx(volume / 1000.0, rel=1e-3)
    lo, hi = pre.system_vertices.min(axis=0), pre.system_vertices.max(axis=0)
    assert np.all(pre.system_centre_mm > lo) and np.all(pre.system_centre_mm < hi)


def test_every_calyx_tip_is_recorded_on_the_exact_surface(pre):
    """The scene records each minor calyx's end on the world surface (for the inlet benchmark):
    within 1 mm of it, pointing outwards from the system's centre."""
    import trimesh

    calyces = pre.params["target"]["calyces"]
    assert len(calyces) >= 2
    tips = np.array([c["tip_world_mm"] for c in calyces])
    mesh = trimesh.Trimesh(pre.system_vertices, pre.system_faces, process=False)
    assert trimesh.proximity.closest_point(mesh, tips)[1].max() < 1.0
    outward = np.einsum("ij,ij->i", tips - pre.system_centre_mm, np.array([c["direction"] for c in calyces]))
    assert np.all(outward > 0)


def test_the_same_arguments_give_the_same_scene(pre):
    again = sc.draw_scene(SEED, PATIENT, "pre", spacing_mm=SPACING)
    assert np.array_equal(again.labels, pre.labels)
    assert np.array_equal(again.urine_fraction, pre.urine_fraction)
    assert np.array_equal(again.system_vertices, pre.system_vertices)
    assert again.params == pre.params


def test_pre_and_post_share_the_abdomen(stages):
    pre, post = stages["pre"], stages["post"]
    assert pre.labels.shape == post.labels.shape and np.array_equal(pre.affine, post.affine)
    neither = (pre.labels != URINE) & (post.labels != URINE)
    assert np.array_equal(pre.labels[neither], post.labels[neither])
    assert np.count_nonzero(post.labels == URINE) < np.count_nonzero(pre.labels == URINE)
    assert np.allclose(pre.kidney_centres_mm["contralateral"], post.kidney_centres_mm["contralateral"])
    for key in ("body", "organs", "contralateral"):
        assert pre.params[key] == post.params[key]


def test_stress_settings_hold_out_what_training_draws():
    train, stress = sc.TRAINING_SCENES, sc.STRESS_SCENES

    def overlap(a, b):        # total length shared by two unions of intervals
        return sum(max(0.0, min(y, q) - max(x, p)) for x, y in a for p, q in b)

    for name in ("system_scale", "pelvis_exposure", "body_width_mm", "subcutaneous_fat_mm", "stomach_fill"):
        assert overlap(getattr(train, name), getattr(stress, name)) == 0.0, name
    for name in ("cysts", "bowel_loops"):
        assert getattr(train, name)[1] < getattr(stress, name)[0], name
    assert not set(train.contralateral_grades) & set(stress.contralateral_grades)
    assert (train.family, stress.family) == ("synthetic", "hubmap")
    for name in ("cyst_touching_probability", "gallbladder_probability", "arm_probability",
                 "touching_bowel_probability", "kink_probability", "crossing_vessel_probability"):
        assert getattr(stress, name) > getattr(train, name), name
    assert stress.bowel_gas_probability < train.bowel_gas_probability


@pytest.mark.parametrize("change", [{"system_scale": ((0.9, 0.5),)}, {"body_width_mm": ()},
                                    {"cysts": (3, 1)}, {"arm_probability": 1.5}, {"grades": (5,)},
                                    {"family": "atlas"}, {"family": "hubmap", "hubmap_dir": None},
                                    {"surface_mm": 1.0}, {"fov_z_mm": "long"}])
def test_settings_refuse_bad_ranges(change):
    with pytest.raises(InputError):
        dataclasses.replace(sc.TRAINING_SCENES, **change)


@pytest.mark.parametrize("args", [(-1, 1, "pre", 2.0), (0, 0, "pre", 2.0), (0, 1, "mid", 2.0), (0, 1, "pre", 3.0),
                                  (0, 1, "pre", float("nan"))])
def test_draw_scene_refuses_bad_arguments(args):
    seed, index, stage, spacing = args
    with pytest.raises(InputError):
        sc.draw_scene(seed, index, stage, spacing_mm=spacing)


def test_ureter_changes_crossing_vessel_and_cysts_clear_of_the_lumen():
    settings = dataclasses.replace(sc.TRAINING_SCENES, name="features", kink_probability=1.0,
                                   narrowing_probability=1.0, crossing_vessel_probability=1.0, cysts=(3, 3),
                                   cyst_touching_probability=1.0)
    scene = sc.draw_scene(1, 2, "pre", settings, spacing_mm=SPACING)
    ureter = scene.params["target"]["ureter"]
    assert ureter.get("rejected") or (ureter["kink"] and ureter["collapsed_segment"])
    assert scene.params["organs"]["crossing_vessel"] is not None
    cysts = scene.params["organs"]["cysts"]
    assert cysts and all(c["touching_system"] for c in cysts)
    for c in cysts:
        gap = np.linalg.norm(scene.system_vertices - c["centre_mm"], axis=1).min() - c["radius_mm"]
        assert -0.3 < gap < 1.5
    urine = scene.labels == URINE
    grown = np.zeros_like(urine)
    grown[1:] |= urine[:-1]
    grown[:-1] |= urine[1:]
    assert np.any(grown & (scene.labels == INDEX["cyst"]))       # cysts meet the system


@pytest.mark.shared_data
def test_stress_scene_draws_its_own_ranges(shared_data):
    settings = dataclasses.replace(sc.STRESS_SCENES, hubmap_dir=str(shared_data / "hubmap-ccf"))
    scene = sc.draw_scene(0, 1, "post", settings, spacing_mm=2.5)
    assert scene.params["target"]["family"] == "hubmap" and "template_attribution" in scene.params["target"]
    assert 0.9 <= scene.params["target"]["system_scale"] <= 1.1
    assert 240.0 <= scene.params["body"]["width_mm"] <= 270.0
    assert scene.params["contralateral"]["grade_sfu"] == 3
    assert 1 <= len(scene.params["organs"]["cysts"]) <= 5
    assert np.array_equal(scene.labels == URINE, scene.urine_fraction >= 0.5)


def test_scene_files_round_trip(pre, tmp_path):
    sc.write_scene(pre, tmp_path / "scene")
    assert sorted(p.name for p in (tmp_path / "scene").iterdir()) == sorted(sc.FILES)
    back = sc.read_scene(tmp_path / "scene")
    assert np.array_equal(back.labels, pre.labels) and np.allclose(back.affine, pre.affine)
    assert np.abs(back.urine_fraction - pre.urine_fraction).max() <= 0.5 / 255 + 1e-6
    assert np.array_equal(back.labels == URINE, back.urine_fraction >= 0.5)
    assert np.allclose(back.system_vertices, pre.system_vertices)
    assert np.array_equal(back.system_faces, pre.system_faces)
    assert np.allclose(back.system_centre_mm, pre.system_centre_mm, atol=1e-3)
    assert np.allclose(back.kidney_centres_mm["target"], pre.kidney_centres_mm["target"], atol=1e-3)
    assert back.params == pre.params


def test_cli_writes_a_readable_cohort(tmp_path):
    out = tmp_path / "scenes"
    assert main(["synth", "--out", str(out), "--patients", "1", "--seed", "5", "--spacing-mm", "2.5"]) == 0
    with open(out / "scenes.tsv", newline="") as fh:
        rows = list(csv.DictReader(fh, delimiter="\t"))
    assert [(r["patient"], r["stage"]) for r in rows] == [("syn0001", "pre"), ("syn0001", "post")]
    assert all(r["split"] in SPLITS for r in rows)
    for row in rows:
        scene = sc.read_scene(out / row["folder"])
        assert scene.params["stage"] == row["stage"] and "provenance" in scene.params
    drawn = sc.draw_scene(5, 1, "post", spacing_mm=2.5)
    assert np.array_equal(sc.read_scene(out / "syn0001" / "post").labels, drawn.labels)


@pytest.mark.parametrize("extra, message", [(["--patients", "0"], "--patients"), (["--seed=-2"], "--seed"),
                                            (["--spacing-mm", "0"], "--spacing-mm"),
                                            (["--settings", "stress", "--hubmap-dir", "nowhere"], "HuBMAP"),
                                            (["--hubmap-dir", "nowhere"], "--hubmap-dir")])
def test_cli_refuses_bad_arguments(tmp_path, capsys, extra, message):
    argv = ["synth", "--out", str(tmp_path / "scenes"), "--patients", "1", "--seed", "1", *extra]
    assert main(argv) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "scenes").exists() and not list(tmp_path.iterdir())


def test_cli_refuses_an_output_that_is_not_a_scene_cohort(tmp_path, capsys):
    (tmp_path / "scenes").mkdir()
    (tmp_path / "scenes" / "notes.txt").write_text("mine\n")
    assert main(["synth", "--out", str(tmp_path / "scenes"), "--patients", "1", "--seed", "1"]) == 2
    assert "scenes.tsv" in capsys.readouterr().err
    assert [p.name for p in (tmp_path / "scenes").iterdir()] == ["notes.txt"]
