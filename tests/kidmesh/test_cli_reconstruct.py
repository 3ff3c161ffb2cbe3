import csv
import json
import sys
import types
from pathlib import Path

import numpy as np
import pytest
import trimesh

from kidmesh.cli import main
from kidmesh.cli import reconstruct as rec_cli
from kidmesh.volume_io import write_volume
from kidmesh.surface_io import read_surface, write_surface
from foundation.surface_validity import check_surface

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_classical import CENTRE, synthetic_volume  # noqa: E402


@pytest.fixture(scope="module")
def image(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("img") / "mru.nii.gz"
    write_volume(synthetic_volume(shape=(64, 64, 64)), path)
    return path


@pytest.fixture(scope="module")
def reconstructed(image, tmp_path_factory):
    out = tmp_path_factory.mktemp("rec")
    surf, report = out / "surface.vtp", out / "reconstruct.json"
    code = main(["reconstruct", "-i", str(image), "-o", str(surf), "--json", str(report),
                 "--method", "classical", "--size", "64", "--center", ",".join(f"{c:g}" for c in CENTRE)])
    return code, surf, report


def test_reconstruct_writes_a_simulation_ready_surface_and_report(reconstructed):
    code, surf, report = reconstructed
    assert code == 0
    v, f = read_surface(surf)
    assert check_surface(v, f).simulation_ready
    assert np.linalg.norm(v.mean(axis=0) - CENTRE) < 10.0             # world mm, near the pelvis
    record = json.loads(report.read_text())
    assert record["method"] == "classical" and record["units"] == "mm"
    assert record["surface"]["simulation_ready"] is True
    assert record["crop"]["located_automatically"] is False and record["crop"]["size"] == 64
    assert record["provenance"]["inputs"]["image"]["sha256"]
    assert record["seconds"]["total"] > 0
    assert not list(surf.parent.glob(".*partial*"))                   # no temporaries left


def test_reconstruct_stl_output_by_suffix(image, tmp_path):
    out = tmp_path / "s.stl"
    assert main(["reconstruct", "-i", str(image), "-o", str(out), "--method", "classical", "--size", "64"]) == 0
    v, f = read_surface(out)
    assert check_surface(v, f).watertight


def test_reconstruct_clear_errors(image, tmp_path, capsys):
    assert main(["reconstruct", "-i", str(tmp_path / "missing.nii.gz"), "-o", str(tmp_path / "a.vtp")]) == 2
    assert "missing.nii.gz" in capsys.readouterr().err
    assert main(["reconstruct", "-i", str(image), "-o", str(tmp_path / "a.txt")]) == 2
    assert ".vtp" in capsys.readouterr().err
    assert main(["reconstruct", "-i", str(image), "-o", str(tmp_path / "a.vtp"), "--spacing", "-1"]) == 2
    assert main(["reconstruct", "-i", str(image), "-o", str(tmp_path / "a.vtp"), "--method", "classical",
                 "--center", "900,0,0"]) == 2
    assert "outside the image" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["reconstruct", "-i", str(image), "-o", str(tmp_path / "a.vtp"), "--method", "nope"])
    assert not (tmp_path / "a.vtp").exists()


def test_method_registry_accepts_a_module_function_entry(image, tmp_path, monkeypatch):
    sphere = trimesh.creation.icosphere(2, radius=5.0)
    calls = {}

    def fake(volume, *, spacing_mm, size, center_mm, weights, device, log, locator):
        calls.update(spacing_mm=spacing_mm, size=size, device=device, shape=volume.shape, locator=locator.method)
        return np.asarray(sphere.vertices) + CENTRE, np.asarray(sphere.faces), {"surface": None}

    module = types.ModuleType("fake_kidmesh_method")
    module.reconstruct_for_cli = fake
    monkeypatch.setitem(sys.modules, "fake_kidmesh_method", module)
    monkeypatch.setitem(rec_cli.METHODS, "fake", "fake_kidmesh_method:reconstruct_for_cli")
    out = tmp_path / "fake.vtp"
    assert main(["reconstruct", "-i", str(image), "-o", str(out), "--method", "fake", "--device", "cpu"]) == 0
    assert calls == {"spacing_mm": None, "size": None, "device": "cpu", "shape": (64, 64, 64), "locator": "auto"}
    assert len(read_surface(out).faces) == len(sphere.faces)
    assert rec_cli.DEFAULT_METHOD in rec_cli.METHODS and "classical" in rec_cli.METHODS


def test_evaluate_writes_json_and_csv(reconstructed, tmp_path):
    _, surf, _ = reconstructed
    truth = trimesh.creation.icosphere(3, radius=10.0)
    truth_path = tmp_path / "truth.vtp"
    write_surface(truth_path, np.asarray(truth.vertices) + CENTRE, truth.faces)
    out_json, out_csv = tmp_path / "m.json", tmp_path / "m.csv"
    code = main(["evaluate", "--pred", str(surf), "--truth", str(truth_path), "--json", str(out_json),
                 "--csv", str(out_csv), "--samples", "5000"])
    assert code == 0
    record = json.loads(out_json.read_text())
    assert record["units"] == "mm" and record["n_samples"] == 5000
    assert record["hd_mesh"] >= record["hd95_mesh"] >= 0 and record["assd_mesh"] > 0
    assert record["validity"]["watertight"] is True and "dice" not in record      # no mask given
    rows = list(csv.DictReader(out_csv.open()))
    assert len(rows) == 1 and float(rows[0]["assd_mesh"]) == pytest.approx(record["assd_mesh"], rel=1e-5)


def test_evaluate_against_itself_and_with_a_mask(reconstructed, tmp_path):
    from kidmesh import metrics as M

    _, surf, _ = reconstructed
    v, f = read_surface(surf)
    affine = np.eye(4)
    affine[:3, 3] = CENTRE - 40.0
    mask = M.rasterize(v, f, (81, 81, 81), affine)
    from kidmesh.volume_io import Volume
    mask_path = tmp_path / "mask.nii.gz"
    write_volume(Volume(mask, affine), mask_path)
    out = tmp_path / "self.json"
    assert main(["evaluate", "--pred", str(surf), "--truth", str(surf), "--mask", str(mask_path),
                 "--json", str(out), "--samples", "5000"]) == 0
    r = json.loads(out.read_text())
    assert r["assd_mesh"] < 1e-9 and r["hd_mesh"] < 1e-9 and r["p2sd"] < 1e-9
    assert r["dice"] == 1.0 and r["jaccard"] == 1.0
    assert r["hd_outer"] < np.sqrt(3)                      # boundary centres within a voxel diagonal


def test_evaluate_clear_errors(reconstructed, tmp_path, capsys):
    _, surf, _ = reconstructed
    bad = tmp_path / "bad.vtp"
    bad.write_text("not a vtk file")
    assert main(["evaluate", "--pred", str(bad), "--truth", str(surf)]) == 2
    assert "bad.vtp" in capsys.readouterr().err
    v, f = read_surface(surf)
    metres = tmp_path / "metres.vtp"
    write_surface(metres, v / 1000.0 + CENTRE + 200.0, f)     # metres, elsewhere: no overlap
    assert main(["evaluate", "--pred", str(metres), "--truth", str(surf)]) == 2
    assert "millimetres" in capsys.readouterr().err
    assert main(["evaluate", "--pred", str(surf), "--truth", str(tmp_path / "none.vtp")]) == 2
    near = tmp_path / "near_origin_m.vtp"                      # metres, inside the truth's box
    write_surface(near, (v - v.mean(0)) / 1000.0 + v.mean(0), f)
    assert main(["evaluate", "--pred", str(near), "--truth", str(surf)]) == 2
    assert "millimetres" in capsys.readouterr().err
    from kidmesh.volume_io import Volume
    far_mask = tmp_path / "other_scan_mask.nii.gz"
    affine = np.eye(4)
    affine[:3, 3] = CENTRE + 500.0
    block = np.zeros((8, 8, 8), np.uint8)
    block[2:6, 2:6, 2:6] = 1
    write_volume(Volume(block, affine), far_mask)
    assert main(["evaluate", "--pred", str(surf), "--truth", str(surf), "--mask", str(far_mask)]) == 2
    err = capsys.readouterr().err
    assert "other_scan_mask.nii.gz" in err and "another grid" in err


def test_the_command_line_and_the_workflow_default_to_the_same_method():
    import yaml

    from kidmesh.cli.reconstruct import DEFAULT_METHOD

    config = yaml.safe_load((Path(__file__).resolve().parents[2] / "config.yaml").read_text(encoding="utf-8"))
    assert config["reconstruct"]["method"] == DEFAULT_METHOD
