"""Checks of the workflow configuration that JSON Schema cannot express: finite numbers, files
that must exist, and what the configuration asks of the patients sheet. Each refusal names the
key, before any job starts."""
from __future__ import annotations

import math
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from foundation.errors import InputError
from foundation.patients import PatientRow


def non_finite_numbers(config: Any, where: str = "") -> list[str]:
    """Dotted paths of every NaN or infinite number in a nested config (dicts and lists), in
    document order. Walks without recursion (no depth limit); a dict or list that contains
    itself (a YAML alias inside its own anchor) is an InputError."""
    found: list[str] = []
    stack: list[tuple[Any, str, frozenset[int]]] = [(config, where, frozenset())]
    while stack:
        node, path, ancestors = stack.pop()
        if isinstance(node, (dict, list)):
            if id(node) in ancestors:
                raise InputError(f"the configuration contains itself at {path or 'its top level'} "
                                 "(a YAML alias inside its own anchor)")
            inner = ancestors | {id(node)}
            if isinstance(node, dict):
                children = [(value, f"{path}.{key}" if path else str(key)) for key, value in node.items()]
            else:
                children = [(value, f"{path}[{i}]") for i, value in enumerate(node)]
            stack.extend((value, p, inner) for value, p in reversed(children))
        elif isinstance(node, float) and not math.isfinite(node):
            found.append(path)
    return found


def check_finite(config: dict, source: str = "config.yaml") -> None:
    """Raise InputError naming every NaN/inf value: every comparison with NaN is false, so a
    schema's minimum and maximum let `.nan` through."""
    try:
        bad = non_finite_numbers(config)
    except InputError as err:
        raise InputError(err.problem, source) from None
    if bad:
        raise InputError(f"non-finite number(s) at {', '.join(bad)}", source)


def check_config(config: dict, workdir: str | Path = ".", source: str = "config.yaml") -> None:
    """Every check of a schema-valid configuration: finite numbers (`check_finite`), and the
    network weights of `reconstruct.weights` exist when the network reconstructs (relative paths
    from `workdir`, the workflow's working directory). Raises InputError naming the key."""
    check_finite(config, source)
    reconstruct = config["reconstruct"]
    weights = reconstruct["weights"]
    if reconstruct["method"] == "kidmesh" and weights and not (Path(workdir) / weights).is_file():
        raise InputError(f"reconstruct.weights: no such weights file {weights!r} (empty: the shipped "
                         "weights)", source)


def check_landmarks(config: dict, rows: Iterable[PatientRow], source: str = "config.yaml") -> None:
    """`mesh.single_inlet: true` meshes one inlet: a sheet row naming more than one inlet
    landmark asks for what the mesher refuses. Raises InputError naming the key and the rows."""
    if not config["mesh"]["single_inlet"]:
        return
    many = [f"{r.patient} {r.stage} ({len(r.inlets_mm)})" for r in rows if len(r.inlets_mm) > 1]
    if many:
        raise InputError("mesh.single_inlet is true, but the patients sheet gives more than one inlet "
                         f"landmark for {', '.join(many)}: give at most one, or set it false", source)
