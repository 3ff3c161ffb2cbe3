"""A tiny but complete configuration of the workflow, and a runner, for the end-to-end tests."""
from __future__ import annotations

import contextlib
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[2]


def edited_config(folder: Path, **changes) -> Path:
    """Write the project's config.yaml into `folder` with dotted keys changed
    (`edited_config(f, **{"physics.viscosity_Pa_s": 0.003})`)."""
    config = yaml.safe_load((ROOT / "config.yaml").read_text())
    for dotted, value in changes.items():
        node = config
        *parents, leaf = dotted.split(".")
        for key in parents:
            node = node[key]
        node[leaf] = value
    path = folder / "config.yaml"
    path.write_text(yaml.safe_dump(config))
    return path


def tiny_config(folder: Path, **changes) -> Path:
    """Write a config.yaml for one small synthetic patient and few sweep runs into `folder`."""
    tiny = {"demo.patients": 1, "demo.seed": 3, "demo.size": 96, "demo.voxel_mm": 1.25,
            "reconstruct.method": "classical", "mesh.edge_mm": 1.0,
            "sweeps": {"viscosity_Pa_s": [0.002, 0.0022], "flow_rate_mL_min": [1.0],
                       "mesh_edge_mm": [1.0], "flow_model": "navier-stokes"}}
    return edited_config(folder, **{**tiny, **changes})


def run_snakemake(folder: Path, *args: str, env: dict | None = None, timeout: int = 1500,
                  **popen) -> subprocess.CompletedProcess:
    """Run the project's Snakefile in `folder` with `folder/config.yaml`."""
    bin_dir = Path(sys.executable).parent
    full_env = dict(os.environ if env is None else env)
    full_env["PATH"] = f"{bin_dir}:{full_env.get('PATH', '')}"
    cmd = [sys.executable, "-m", "snakemake", "--snakefile", str(ROOT / "Snakefile"),
           "--directory", str(folder), "--configfile", str(folder / "config.yaml"), *args]
    return subprocess.run(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                          env=full_env, timeout=timeout, cwd=folder, **popen)


@contextlib.contextmanager
def dag_in_process(folder: Path) -> Iterator:
    """Build the DAG of `folder/config.yaml` with Snakemake's API in this process (a dry run, a
    fraction of a second where a subprocess takes seconds) and yield the workflow, its DAG in
    `.dag` and the Snakefile's functions in `.globals`; the working directory is `folder` inside.
    Raises the workflow's error (a refused configuration) from the `with` statement."""
    # late: Snakemake's API takes a second to import, which the subprocess runs above do not need
    from snakemake.api import SnakemakeApi
    from snakemake.settings.types import ConfigSettings, DAGSettings, OutputSettings, Quietness, ResourceSettings

    with SnakemakeApi(OutputSettings(quiet={Quietness.ALL})) as api:
        workflow_api = api.workflow(resource_settings=ResourceSettings(cores=1),
                                    config_settings=ConfigSettings(configfiles=[folder / "config.yaml"]),
                                    snakefile=ROOT / "Snakefile", workdir=folder)
        workflow_api.dag(dag_settings=DAGSettings()).execute_workflow(executor="dryrun")
        yield workflow_api._workflow  # the API hands out the built workflow only through this attribute
