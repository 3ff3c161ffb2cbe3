"""The whole DAG on one tiny synthetic patient: every rule runs, outputs are consistent."""
from __future__ import annotations

import csv
import json

import pytest

from tiny import run_snakemake, tiny_config

pytestmark = [pytest.mark.slow]


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    folder = tmp_path_factory.mktemp("tiny")
    tiny_config(folder)
    done = run_snakemake(folder, "--cores", "2", "--keep-going")
    return folder, done


def test_the_whole_dag_succeeds(tiny_run):
    folder, done = tiny_run
    assert done.returncode == 0, done.stdout[-6000:]


def _summary(folder, stage, mu="0.002"):
    path = folder / "results" / "syn0001" / stage / "flow" / "edge~1" / f"viscosity~{mu}_flow~1" / "summary.json"
    return json.loads(path.read_text())


def test_every_stage_produced_its_outputs(tiny_run):
    tiny_run = tiny_run[0]
    for stage in ("pre", "post"):
        base = tiny_run / "results" / "syn0001" / stage
        for rel in ("preprocess/transform.json", "surface.vtp", "metrics.json", "validate.json",
                    "mesh/edge~1/faces.json", "flow/edge~1/viscosity~0.002_flow~1/result.vtu",
                    "flow/edge~1/viscosity~0.002_flow~1/wall.vtp"):
            assert (base / rel).stat().st_size > 0, rel
    assert (tiny_run / "results" / "syn0001" / "report.html").stat().st_size > 10_000


def test_flow_is_conserved_and_pressure_drops(tiny_run):
    tiny_run = tiny_run[0]
    for stage in ("pre", "post"):
        summary = _summary(tiny_run, stage)
        assert summary["mass_balance_error"] < 5e-3
        assert summary["pressure_drop_Pa"] > 0
        assert summary["pressure_drop_cmH2O"] == pytest.approx(summary["pressure_drop_Pa"] / 98.0665, rel=1e-9)


def test_viscosity_sweep_scales_pressure_exactly(tiny_run):
    tiny_run = tiny_run[0]
    # Stokes with a prescribed flow: pressure is proportional to viscosity (+10 % -> +10 %).
    for stage in ("pre", "post"):
        ratio = _summary(tiny_run, stage, "0.0022")["pressure_drop_Pa"] / _summary(tiny_run, stage)["pressure_drop_Pa"]
        assert ratio == pytest.approx(1.1, rel=1e-6)


def test_cohort_summary_and_benchmarks(tiny_run):
    tiny_run = tiny_run[0]
    with open(tiny_run / "results" / "cohort_summary.tsv") as fh:
        rows = list(csv.DictReader(fh, delimiter="\t"))
    assert [r["patient"] for r in rows] == ["syn0001"]
    bench = tiny_run / "results" / "benchmarks" / "syn0001" / "pre"
    for rule in ("preprocess", "reconstruct", "evaluate", "validate"):
        assert (bench / f"{rule}.tsv").is_file(), rule


def test_second_run_does_nothing(tiny_run):
    tiny_run = tiny_run[0]
    again = run_snakemake(tiny_run, "--cores", "2", "-n")
    assert again.returncode == 0
    assert "Nothing to be done" in again.stdout


def test_the_network_method_reconstructs_in_the_workflow(tmp_path):
    """`reconstruct.method: kidmesh` through the workflow's own rules, up to the
    surface checks and the metrics against the exact surface, for both stages. This tiny patient
    (1.25 mm voxels, a long ureter that makes the zoomed crop 1.65-1.69 mm) is a weak case for the
    shipped network, so the bounds are loose."""
    tiny_config(tmp_path, **{"reconstruct.method": "kidmesh"})
    targets = [f"results/syn0001/{stage}/{name}" for stage in ("pre", "post")
               for name in ("validate.json", "metrics.json")]
    done = run_snakemake(tmp_path, "--cores", "2", *targets)
    assert done.returncode == 0, done.stdout[-6000:]
    for stage in ("pre", "post"):
        base = tmp_path / "results" / "syn0001" / stage
        record = json.loads((base / "reconstruct.json").read_text())
        assert record["method"] == "kidmesh" and record["weights"]["checksum_verified"]
        assert json.loads((base / "validate.json").read_text())["input"]["simulation_ready"]
        metrics = json.loads((base / "metrics.json").read_text())
        assert metrics["dice"] >= 0.6 and metrics["p2sd"] < 1.5, (stage, metrics["dice"], metrics["p2sd"])
