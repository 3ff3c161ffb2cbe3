"""Validation of patient ids, stage names and user-supplied paths before they reach a file
name or a shell command."""
from __future__ import annotations

import re
from pathlib import Path

from foundation.errors import InputError

# Letters, digits, '_' and '-', starting with a letter or digit: safe as a folder name, as a
# Snakemake wildcard and unquoted in a shell command.
PATIENT_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_-]{0,63}$")
STAGES = ("pre", "post")


def check_patient_id(patient: object, source: str | Path | None = None) -> str:
    """Return `patient` if it is a safe id, else raise InputError naming `source`."""
    if not isinstance(patient, str) or not PATIENT_ID.match(patient):
        raise InputError(
            f"unsafe or empty patient id {patient!r}: use 1-64 letters, digits, '_' or '-', "
            "starting with a letter or digit (no path separators, '..', spaces or shell characters)",
            source)
    return patient


def check_stage(stage: object, source: str | Path | None = None) -> str:
    if stage not in STAGES:
        raise InputError(f"stage must be one of {', '.join(STAGES)}, found {stage!r}", source)
    return str(stage)


def resolve_input_path(value: object, base: str | Path, source: str | Path | None = None) -> Path:
    """A path from a sheet or config, relative to `base` unless absolute; it must not contain
    control characters or newlines (they break logs and shell commands)."""
    if not isinstance(value, str) or not value.strip():
        raise InputError(f"empty path {value!r}", source)
    if any(ord(ch) < 32 for ch in value):
        raise InputError(f"path {value!r} contains control characters", source)
    path = Path(value)
    return path if path.is_absolute() else Path(base) / path


def check_inside(path: str | Path, root: str | Path, source: str | Path | None = None) -> Path:
    """Resolve `path` and require it to lie inside `root` (no escape by '..' or links)."""
    resolved, root_resolved = Path(path).resolve(), Path(root).resolve()
    if resolved != root_resolved and root_resolved not in resolved.parents:
        raise InputError(f"{path} lies outside the results folder {root}", source)
    return resolved
