"""Checks of the workflow configuration that JSON Schema cannot express."""
from __future__ import annotations

import math
from typing import Any

from foundation.errors import InputError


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
