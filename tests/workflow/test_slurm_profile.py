"""The workflow's SLURM profile, for real: a one-node cluster on this machine runs the image
half of the DAG (synthetic cohort, preprocessing, reconstruction, evaluation, validation) for
one patient stage; every job goes through sbatch. (The meshing and flow rules use the same
profile; they are left out here to keep the suite within its time budget.)"""
from __future__ import annotations

import json
import re

import pytest

from tiny import ROOT, run_snakemake, tiny_config

pytestmark = pytest.mark.slow


def test_stage_runs_through_slurm(slurm_cluster, tmp_path):
    tiny_config(tmp_path)
    targets = ["results/syn0001/pre/validate.json", "results/syn0001/pre/metrics.json",
               "results/syn0001/pre/preprocess/transform.json"]
    done = run_snakemake(tmp_path, "--profile", str(ROOT / "workflow" / "profiles" / "slurm"),
                         "--jobs", "2", *targets, env=slurm_cluster)
    assert done.returncode == 0, done.stdout[-6000:]
    # Every job was an sbatch submission: the plugin prints one SLURM job id per job, with the
    # path of its log (rule_<name>/<id>.log; logs of successful jobs are deleted afterwards).
    submitted = re.findall(r"has been submitted with SLURM jobid (\d+) \(log: \S*rule_(\w+)/", done.stdout)
    rules = {rule for _, rule in submitted}
    assert {"phantom", "preprocess", "reconstruct", "evaluate", "validate"} <= rules, done.stdout[-4000:]
    assert len({job for job, _ in submitted}) == len(submitted)
    metrics = json.loads((tmp_path / targets[1]).read_text())
    assert metrics["dice"] > 0.5
