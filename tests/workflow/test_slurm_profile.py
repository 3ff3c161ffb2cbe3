"""The workflow's SLURM profile, for real: a one-node cluster on this machine runs one
patient stage from the synthetic image to the flow solution."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from tiny import ROOT, run_snakemake, tiny_config

pytestmark = pytest.mark.slow


def test_stage_runs_through_slurm(slurm_cluster, tmp_path):
    tiny_config(tmp_path)
    target = "results/syn0001/pre/flow/edge~1/viscosity~0.002_flow~1"
    done = run_snakemake(tmp_path, "--profile", str(ROOT / "workflow" / "profiles" / "slurm"),
                         "--jobs", "2", target, env=slurm_cluster)
    assert done.returncode == 0, done.stdout[-6000:]
    # Every job was an sbatch submission: the plugin logs one SLURM job id per rule.
    submitted = [line for line in done.stdout.splitlines() if "SLURM jobid" in line or "slurm jobid" in line.lower()]
    assert len(submitted) >= 5, done.stdout[-4000:]
    slurm_logs = list((tmp_path / ".snakemake" / "slurm_logs").rglob("*.log"))
    rules = {p.parent.name.removeprefix("rule_") for p in slurm_logs}
    assert {"phantom", "preprocess", "reconstruct", "validate", "mesh", "solve"} <= rules, rules
    summary = json.loads((tmp_path / target / "summary.json").read_text())
    assert summary["pressure_drop_Pa"] > 0
