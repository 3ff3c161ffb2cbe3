"""Provenance record attached to every output: tool version, commit, inputs, libraries, time."""
from __future__ import annotations

import datetime as _dt
import hashlib
import importlib.metadata
import platform
import subprocess
from pathlib import Path
from typing import Any

_LIBRARIES = ("numpy", "scipy", "torch", "trimesh", "pytetwild", "pyvista", "vtk", "meshio",
              "scikit-image", "nibabel", "pyamg", "snakemake")


def sha256_of(path: str | Path, chunk: int = 1 << 20) -> str:
    """Hex SHA-256 of a file's bytes."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        while block := fh.read(chunk):
            digest.update(block)
    return digest.hexdigest()


def _git_commit() -> str | None:
    here = Path(__file__).resolve().parent.parent
    try:
        out = subprocess.run(["git", "-C", str(here), "rev-parse", "HEAD"], capture_output=True,
                             text=True, timeout=5, check=False)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return out.stdout.strip() or None if out.returncode == 0 else None


def library_versions() -> dict[str, str]:
    versions = {}
    for name in _LIBRARIES:
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            continue
    return versions


def provenance(inputs: dict[str, str | Path] | None = None, parameters: dict[str, Any] | None = None,
               seed: int | None = None, wall_time_s: float | None = None,
               device: str | None = None) -> dict[str, Any]:
    """A JSON-ready provenance record. `inputs` maps a role to a file path; each gets its SHA-256."""
    try:
        version = importlib.metadata.version("kidmesh")
    except importlib.metadata.PackageNotFoundError:
        version = "unknown"
    record: dict[str, Any] = {
        "tool": "kidmesh",
        "version": version,
        "commit": _git_commit(),
        "created_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "python": platform.python_version(),
        "platform": platform.platform(),
        "libraries": library_versions(),
        "inputs": {role: {"path": str(p), "sha256": sha256_of(p)} for role, p in (inputs or {}).items()
                   if Path(p).is_file()},
        "parameters": parameters or {},
    }
    if seed is not None:
        record["seed"] = seed
    if wall_time_s is not None:
        record["wall_time_s"] = round(float(wall_time_s), 3)
    if device is not None:
        record["device"] = device
    return record
