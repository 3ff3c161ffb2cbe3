"""The shipped weights: loadable with weights_only=True, checked against their recorded SHA-256,
and good on a synthetic test-split patient (cohort seed 1, patient 1 is in the test split of
`kidmesh phantom --patients 160 --seed 1`, which trained the shipped model)."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from kidmesh.checkpoint import SHIPPED_WEIGHTS, shipped_weights_available, verify_checksum
from kidmesh.infer import reconstruct_kidmesh

pytestmark = pytest.mark.skipif(not shipped_weights_available(), reason="no weights shipped in this installation")


def test_shipped_weights_load_with_weights_only_and_match_their_checksum():
    data = torch.load(SHIPPED_WEIGHTS, map_location="cpu", weights_only=True)
    assert data["format"] == "kidmesh-weights-v1" and "model" in data and "config" in data
    assert verify_checksum(SHIPPED_WEIGHTS, required=True) is not None


@pytest.mark.parametrize("stage", ["pre", "post"])
def test_shipped_model_reconstructs_a_test_phantom(stage):
    from kidmesh.volume_io import Volume
    from kidmesh.metrics import surface_report
    from kidmesh.phantom.cohort import PhantomConfig, make_patient

    case = make_patient(1, 1, PhantomConfig(size=128, voxel_mm=1.0))[stage]
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        v, f, info = reconstruct_kidmesh(Volume(case.image.astype(np.float32), case.affine), device="cpu",
                                         log=lambda m: None)
    finally:
        torch.set_num_threads(before)
    assert info["weights"]["checksum_verified"] is True
    report = surface_report((v, f), (case.surface_vertices, case.surface_faces), case.mask, case.affine,
                            n_samples=20000)
    assert report["watertight"] and report["n_self_intersecting_pairs"] == 0 and report["euler_characteristic"] == 2
    assert report["dice"] >= 0.85


def test_the_tracked_shipped_recipe_is_the_configuration_in_the_weights():
    from pathlib import Path

    from kidmesh.model.config import config_from_dict, load_config

    recorded = torch.load(SHIPPED_WEIGHTS, map_location="cpu", weights_only=True)["config"]
    tracked = load_config(Path(__file__).resolve().parents[2] / "configs" / "shipped.yaml")
    assert tracked.to_dict() == config_from_dict(recorded).to_dict()
