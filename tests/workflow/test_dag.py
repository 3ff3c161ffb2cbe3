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
