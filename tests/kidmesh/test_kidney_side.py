"""`--side left|right`: the locator keeps what it finds on the patient's side of the body (world
RAS: the right kidney at larger x), from the command line and the patients sheet."""
from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from foundation.errors import ComputationError, InputError
from foundation.patients import read_patients
from kidmesh.cli import main
from kidmesh.kidney_side import body_midline_x_mm, candidates_on_side, kidney_pair_midline_x_mm
from kidmesh.locator_choice import LocatorChoice, locator_choice
from kidmesh.volume_io import Volume, write_volume

SPACING = 2.0


def abdomen(blobs: list[tuple[float, tuple[float, float, float]]], body_x=(-90.0, 70.0), seed: int = 0) -> Volume:
    """A dark field (20) holding a body box (300) over `body_x` (mm) and bright (1000) ellipsoids,
    each (x centre mm, semi-axes mm), 2 mm voxels, world RAS, noise 10."""
    shape = (100, 40, 50)
    affine = np.diag([SPACING, SPACING, SPACING, 1.0])
    affine[:3, 3] = [-100.0, -40.0, -50.0]
    ijk = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), axis=-1).astype(np.float64)
    xyz = ijk * SPACING + affine[:3, 3]
    image = np.full(shape, 20.0)
    image[(xyz[..., 0] > body_x[0]) & (xyz[..., 0] < body_x[1]) & (np.abs(xyz[..., 1]) < 36)] = 300.0
    for x, axes in blobs:
        r2 = ((xyz[..., 0] - x) / axes[0]) ** 2 + (xyz[..., 1] / axes[1]) ** 2 + (xyz[..., 2] / axes[2]) ** 2
        image[r2 <= 1.0] = 1000.0
    image += np.random.default_rng(seed).normal(0.0, 10.0, shape)
    return Volume(image.astype(np.float32), affine)


def test_the_midline_is_the_centre_of_the_body_not_of_the_field_of_view():
    volume = abdomen([], body_x=(-90.0, 50.0))
    assert body_midline_x_mm(volume) == pytest.approx(-20.0, abs=3.0)


def test_candidates_are_kept_by_side_in_their_order():
    found = [SimpleNamespace(center_mm=np.array([x, 0.0, 0.0]), kidney_mL=k) for x, k in
             ((40.0, 150.0), (-55.0, 120.0), (-10.0, 0.0), (70.0, 2.0))]
    assert [c.center_mm[0] for c in candidates_on_side(found, "right", 0.0)] == [40.0, 70.0]
    assert [c.center_mm[0] for c in candidates_on_side(found, "left", 0.0)] == [-55.0, -10.0]
    assert [c.center_mm[0] for c in candidates_on_side(found, "left", -20.0)] == [-55.0]
    # the two large kidneys set the midline; the small blobs do not
    assert kidney_pair_midline_x_mm(found, 5.0) == pytest.approx(-7.5)
    assert kidney_pair_midline_x_mm(found[:1], 5.0) is None


@pytest.mark.parametrize("side, sign", [("left", -1.0), ("right", 1.0)])
def test_the_rules_locator_keeps_the_kidney_on_the_side_asked(side, sign):
    # the bigger system is on the left: without a side the locator takes it
    volume = abdomen([(-50.0, (14.0, 10.0, 16.0)), (50.0, (10.0, 8.0, 12.0))])
    either = LocatorChoice("rules").locate(volume)
    assert either.center_mm[0] < 0
    chosen = LocatorChoice("rules", side=side).locate(volume)
    assert sign * chosen.center_mm[0] > 30.0
    assert all(sign * c.center_mm[0] > 0 for c in chosen.distinct)
    assert chosen.best is chosen.distinct[0]


def test_nothing_on_the_side_asked_is_an_error_naming_the_fix():
    volume = abdomen([(-50.0, (14.0, 10.0, 16.0))])
    with pytest.raises(ComputationError, match="nothing on the patient's right.*--center"):
        LocatorChoice("rules", side="right").locate(volume)


def test_a_bad_side_is_refused():
    with pytest.raises(InputError, match="unknown side"):
        locator_choice("rules", None, "up")


def test_preprocess_side_on_the_command_line(tmp_path):
    image = tmp_path / "mru.nii.gz"
    write_volume(abdomen([(-50.0, (14.0, 10.0, 16.0)), (50.0, (10.0, 8.0, 12.0))]), image)
    out = tmp_path / "prep"
    assert main(["preprocess", "-i", str(image), "-o", str(out), "--spacing", "2", "--size", "32",
                 "--locator", "rules", "--side", "right"]) == 0
    record = json.loads((out / "transform.json").read_text())
    assert record["center_mm"][0] > 30.0
    assert record["provenance"]["parameters"]["side"] == "right"


def test_the_sheet_side_column(tmp_path: Path):
    (tmp_path / "a.nii.gz").write_bytes(b"")
    sheet = tmp_path / "patients.tsv"
    sheet.write_text("patient\tstage\timage\tside\nP1\tpre\ta.nii.gz\tleft\nP1\tpost\ta.nii.gz\t\n")
    rows = read_patients(sheet)
    assert [r.side for r in rows] == ["left", None]
    sheet.write_text("patient\tstage\timage\tside\nP1\tpre\ta.nii.gz\tLeft kidney\n")
    with pytest.raises(InputError, match="side must be one of left, right"):
        read_patients(sheet)


def test_a_cut_flank_leaves_no_midline_and_says_so():
    # the body runs out of the field of view on one side: its width, and so its midline, is unknown
    volume = abdomen([(-50.0, (14.0, 10.0, 16.0))], body_x=(-120.0, 60.0))
    with pytest.raises(ComputationError, match="body reaches the image's left edge.*leave --side out"):
        body_midline_x_mm(volume)
    with pytest.raises(ComputationError, match="body reaches the image's left edge"):
        LocatorChoice("rules", side="left").locate(volume)
    assert LocatorChoice("rules").locate(volume).center_mm[0] < 0
