"""Choosing the kidney locator: the hand rules by default, the learned locator from its weights
file (`--locator learned --locator-weights W`), both recorded, bad choices refused before reading."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from foundation.errors import InputError
from kidmesh.checkpoint import write_weights
from kidmesh.cli import main
from kidmesh.learned_locator import build_locator, locator_record
from kidmesh.locator_choice import LocatorChoice, locator_choice
from kidmesh.preprocess import preprocess
from kidmesh import SHIPPED_LOCATOR
from kidmesh.volume_io import Volume, write_volume

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_classical import synthetic_volume  # noqa: E402

#: A locator whose every voxel is kidney and system at this logit: sigmoid(0.2) = 0.55, above the
#: candidates' 0.5 but below the confidence at which the locator is sure.
UNSURE_LOGIT = 0.2


@pytest.fixture(scope="module")
def unsure_locator(tmp_path_factory) -> Path:
    model = build_locator()
    with torch.no_grad():
        for head in model.seg_heads:
            head.weight.zero_()
            head.bias.fill_(UNSURE_LOGIT)
    path = tmp_path_factory.mktemp("locator") / "unsure.pt"
    write_weights(path, locator_record(model, 3, {}))
    return path


def test_bad_choices_are_refused_naming_the_fix(tmp_path):
    with pytest.raises(InputError, match="unknown kidney locator"):
        LocatorChoice("atlas")
    with pytest.raises(InputError, match="goes with --locator learned or auto"):
        locator_choice("rules", tmp_path / "w.pt")
    with pytest.raises(InputError, match="no such locator weights"):
        locator_choice("learned", tmp_path / "missing.pt")
    assert locator_choice(None, "") == LocatorChoice("auto", None)


def test_the_learned_locator_centres_the_crop_and_is_recorded(unsure_locator):
    volume = synthetic_volume(shape=(64, 64, 64))
    rules = preprocess(volume, spacing_mm=2.0, size=32)
    learned = preprocess(volume, spacing_mm=2.0, size=32, locator=LocatorChoice("learned", unsure_locator))
    assert rules.location.to_json()["method"] == "rules"
    record = learned.location.to_json()
    assert record["method"] == "learned" and record["low_confidence"] is True
    # everything is kidney: the one candidate is the middle of the locator's grid, which holds the image
    lo, hi = volume.bounds_mm()
    assert np.linalg.norm(learned.center_mm - (lo + hi) / 2) < 2 * 4.0
    assert np.allclose(learned.center_mm, record["center_mm"])


def test_reconstruct_with_the_learned_locator_records_it_and_warns(unsure_locator, tmp_path, capsys):
    image = tmp_path / "mru.nii.gz"
    write_volume(synthetic_volume(shape=(64, 64, 64)), image)
    surf, report = tmp_path / "s.vtp", tmp_path / "r.json"
    code = main(["reconstruct", "-i", str(image), "-o", str(surf), "--json", str(report), "--method", "classical",
                 "--size", "64", "--locator", "learned", "--locator-weights", str(unsure_locator)])
    assert code == 0
    record = json.loads(report.read_text())
    assert record["crop"]["locator"]["method"] == "learned"
    assert record["provenance"]["parameters"]["locator"] == "learned"
    assert any("not sure" in w for w in record["warnings"])
    assert "not sure this image shows a kidney" in capsys.readouterr().err


def test_reconstruct_refuses_locator_weights_without_the_learned_locator(unsure_locator, tmp_path, capsys):
    image = tmp_path / "mru.nii.gz"
    write_volume(synthetic_volume(shape=(32, 32, 32)), image)
    out = tmp_path / "s.vtp"
    code = main(["reconstruct", "-i", str(image), "-o", str(out), "--locator", "rules",
                 "--locator-weights", str(unsure_locator)])
    assert code == 2 and not out.exists()
    assert "--locator learned or auto" in capsys.readouterr().err


def test_auto_runs_the_learned_locator_on_a_body_wide_image_and_the_rules_on_a_crop(unsure_locator):
    crop = synthetic_volume(shape=(64, 64, 64))                  # 64 mm: a crop around one kidney
    wide = Volume(np.zeros((80, 40, 30), np.float32), np.diag([2.0, 2.0, 2.0, 1.0]))   # 160 mm across
    auto = LocatorChoice("auto", unsure_locator)
    assert auto.method_for(crop) == "rules" and auto.method_for(wide) == "learned"
    assert auto.locate(crop).to_json()["method"] == "rules"
    assert LocatorChoice("learned", unsure_locator).method_for(crop) == "learned"
    assert LocatorChoice("rules").method_for(wide) == "rules"
    # without a weights file, auto falls back on the rules (an install without the shipped file)
    assert LocatorChoice("auto", None).method_for(wide) == ("learned" if SHIPPED_LOCATOR.is_file() else "rules")


def test_a_kidney_without_a_urine_filled_system_is_a_warning():
    from kidmesh.learned_locator import LearnedLocation, LocatorCandidate
    from kidmesh.locator_choice import location_warnings

    def located(system_mL):
        c = LocatorCandidate(np.zeros(3), system_mL, system_mL, 120.0, 0.9)
        return LearnedLocation(c.center_mm, c, (c,))

    assert location_warnings(located(12.0)) == []
    (warning,) = location_warnings(located(0.1))
    assert "no urine-filled collecting system" in warning and "120 mL" in warning
