"""The DAG's shape, lint and start-up validation, without running any stage."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from tiny import edited_config

ROOT = Path(__file__).resolve().parents[2]
SNAKEMAKE = [sys.executable, "-m", "snakemake"]


def _run(args, cwd=ROOT, config_file=None):
    cmd = SNAKEMAKE + ["--snakefile", str(ROOT / "Snakefile"), "--directory", str(cwd)] + args
    if config_file:
        cmd += ["--configfile", str(config_file)]
    env = dict(os.environ, PATH=f"{Path(sys.executable).parent}:{os.environ['PATH']}")
    return subprocess.run(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env,
                          timeout=300)


def _config(tmp_path, **changes):
    return edited_config(tmp_path, **changes)


def test_lint_is_clean():
    out = _run(["--lint"])
    assert out.returncode == 0, out.stdout
    assert "Congratulations" in out.stdout


def test_demo_dag_counts(tmp_path):
    out = _run(["-n", "--cores", "1", "--quiet", "rules"], cwd=tmp_path,
               config_file=_config(tmp_path, **{"demo.patients": 2}))
    assert out.returncode == 0, out.stdout
    counts = {}
    for line in out.stdout.splitlines():
        parts = line.split()
        if len(parts) == 2 and parts[1].isdigit():
            counts[parts[0]] = int(parts[1])
    # 2 patients x 2 stages; physics instances: 3 viscosities + 3 flow rates sharing the base = 5,
    # on the base mesh, plus 2 more meshes of the convergence study at base physics.
    assert counts["phantom"] == 1
    assert counts["reconstruct"] == 4 and counts["evaluate"] == 4
    assert counts["mesh"] == 4 * 3
    assert counts["solve"] == 4 * (5 + 2)


def test_bad_config_is_refused_at_start(tmp_path):
    out = _run(["-n"], cwd=tmp_path, config_file=_config(tmp_path, **{"physics.viscosity_Pa_s": -1}))
    assert out.returncode != 0
    assert "viscosity_Pa_s" in out.stdout


@pytest.mark.parametrize("patient", ["../escape", "a;rm -rf x", "has space"])
def test_unsafe_patient_id_is_refused_at_start(tmp_path, patient):
    sheet = tmp_path / "patients.tsv"
    sheet.write_text(f"patient\tstage\timage\n{patient}\tpre\timg.nii.gz\n")
    out = _run(["-n"], cwd=tmp_path, config_file=_config(tmp_path, patients=str(sheet)))
    assert out.returncode != 0
    assert "unsafe or empty patient id" in out.stdout
    assert not (tmp_path / "results").exists()


def test_a_sheet_with_a_dicom_series_and_an_own_segmentation(tmp_path):
    """A DICOM folder (with the series to read) and a row's own segmentation reach the commands:
    preprocess and reconstruct read that series, the segmented row reconstructs from its mask on
    the image's grid, and every reconstruction also writes its mask."""
    dicom = tmp_path / "scans" / "P001_pre"
    dicom.mkdir(parents=True)
    (dicom / "IM0001.dcm").write_bytes(b"")           # a dry run reads no voxel
    (tmp_path / "P001_post.nii.gz").write_bytes(b"")
    (tmp_path / "P001_post_seg.nii.gz").write_bytes(b"")
    sheet = tmp_path / "patients.tsv"
    sheet.write_text("patient\tstage\timage\tseries\tsegmentation\n"
                     "P001\tpre\tscans/P001_pre\t1.2.826.0.1.7\t\n"
                     "P001\tpost\tP001_post.nii.gz\t\tP001_post_seg.nii.gz\n")
    out = _run(["-n", "-p", "--cores", "1", "results/P001/pre/surface.vtp", "results/P001/post/surface.vtp",
                "results/P001/pre/preprocess/transform.json"], cwd=tmp_path,
               config_file=_config(tmp_path, patients=str(sheet)))
    assert out.returncode == 0, out.stdout
    commands = [line.split("Shell command:", 1)[-1].strip() for line in out.stdout.splitlines()]
    commands = [c for c in commands if c.startswith("kidmesh ")]
    pre = next(c for c in commands if c.startswith("kidmesh reconstruct") and "P001/pre/" in c)
    post = next(c for c in commands if c.startswith("kidmesh reconstruct") and "P001/post/" in c)
    preprocess = next(c for c in commands if c.startswith("kidmesh preprocess"))
    assert f"-i {tmp_path}/scans/P001_pre --series 1.2.826.0.1.7 --method kidmesh" in pre
    assert "--mask-out results/P001/pre/reconstruction_mask.nii.gz" in pre
    assert (f"--method mask -i {tmp_path}/P001_post_seg.nii.gz --image {tmp_path}/P001_post.nii.gz" in post
            and "--weights" not in post and "--mask-out results/P001/post/reconstruction_mask.nii.gz" in post)
    assert "--series 1.2.826.0.1.7" in preprocess
