"""Property-based tests of `foundation.config_check` (what JSON Schema cannot say about config.yaml).

Properties: on any nested configuration of dicts, lists and scalars, `non_finite_numbers`
returns exactly the paths of the NaN and infinite floats, in document order (each path leads
back to such a value), and `check_finite` raises an InputError naming the source and every
such path exactly when there is one, nothing else.  A configuration read from YAML text is
checked the same way, and one that contains itself (a YAML alias inside its own anchor) is an
InputError, not a RecursionError.  The workflow's schema (workflow/schemas/config.schema.yaml)
is fuzzed in tests/reliability/test_fuzz_config.py; here it only serves to keep the shipped
config valid after every finite mutation.
"""
from __future__ import annotations

import copy
import json
import math
import re
from pathlib import Path

import jsonschema
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from foundation.config_check import check_config, check_finite, check_landmarks, non_finite_numbers
from foundation.errors import InputError
from foundation.patients import PatientRow

ROOT = Path(__file__).resolve().parents[2]
CONFIG = yaml.safe_load((ROOT / "config.yaml").read_text(encoding="utf-8"))
SCHEMA = yaml.safe_load((ROOT / "workflow" / "schemas" / "config.schema.yaml").read_text(encoding="utf-8"))
FUZZ = settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])

keys = st.text(st.characters(codec="ascii", categories=["L", "N"]) | st.sampled_from("_-"), min_size=1, max_size=6)
scalars = st.one_of(st.none(), st.booleans(), st.integers(), st.floats(), st.text(max_size=4),
                    st.sampled_from([math.nan, math.inf, -math.inf, "nan", ".inf"]))
configs = st.recursive(scalars, lambda inner: st.lists(inner, max_size=4) | st.dictionaries(keys, inner, max_size=4),
                       max_leaves=30)


def _non_finite(node) -> int:
    if isinstance(node, dict):
        return sum(_non_finite(v) for v in node.values())
    if isinstance(node, list):
        return sum(_non_finite(v) for v in node)
    return int(isinstance(node, float) and not math.isfinite(node))


def _resolve(node, path: str):
    for key, index in re.findall(r"(?:^|\.)([^.\[\]]+)|\[(\d+)\]", path):
        node = node[key] if key else node[int(index)]
    return node


@FUZZ
@given(config=st.dictionaries(keys, configs, max_size=5))
def test_every_non_finite_number_is_found_and_named(config):
    paths = non_finite_numbers(config)
    assert len(paths) == _non_finite(config)
    for p in paths:
        value = _resolve(config, p)
        assert isinstance(value, float) and not math.isfinite(value), p
    try:
        check_finite(config, source="cfg.yaml")
    except InputError as err:
        assert paths and err.path == "cfg.yaml"
        assert all(p in err.problem for p in paths)
        return
    assert not paths
    json.dumps(config, allow_nan=False)      # an independent oracle: no NaN or infinity anywhere


@FUZZ
@given(config=st.dictionaries(keys, configs, max_size=5))
def test_yaml_text_is_checked_like_the_loaded_config(config):
    text = yaml.safe_dump(config)
    loaded = yaml.safe_load(text)
    assert len(non_finite_numbers(loaded)) == _non_finite(config)


def _leaves(node, path=()):
    if isinstance(node, dict):
        for k, v in node.items():
            yield from _leaves(v, path + (k,))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield from _leaves(v, path + (i,))
    else:
        yield path, node


NUMBERS = [p for p, v in _leaves(CONFIG) if isinstance(v, (int, float)) and not isinstance(v, bool)]


def _dotted(path) -> str:
    out = ""
    for k in path:
        out += f"[{k}]" if isinstance(k, int) else (f".{k}" if out else str(k))
    return out


@FUZZ
@given(path=st.sampled_from(NUMBERS), value=st.sampled_from([math.nan, math.inf, -math.inf]),
       finite=st.floats(-1e6, 1e6))
def test_shipped_config_with_one_number_replaced(path, value, finite):
    cfg = copy.deepcopy(CONFIG)
    parent = cfg
    for k in path[:-1]:
        parent = parent[k]
    parent[path[-1]] = value
    with pytest.raises(InputError, match=re.escape(_dotted(path))) as err:
        check_finite(cfg)
    assert err.value.path == "config.yaml"
    parent[path[-1]] = finite                # finite values pass this check (range is the schema's job)
    check_finite(cfg)


def test_shipped_config_passes_the_schema_and_the_finite_check():
    jsonschema.Draft202012Validator(SCHEMA).validate(CONFIG)
    check_finite(CONFIG)


@pytest.mark.parametrize("text", ["a: &x [1, *x]\n", "a: &x {b: 1, c: *x}\n", "&top {b: *top}\n"],
                         ids=["list", "dict", "top-level"])
def test_a_config_that_contains_itself_is_an_input_error(text):
    cfg = yaml.safe_load(text)
    with pytest.raises(InputError, match="contains itself") as err:
        check_finite(cfg, source="loop.yaml")
    assert err.value.path == "loop.yaml"


def test_shared_aliases_are_not_cycles_and_deep_nesting_is_fine():
    shared = yaml.safe_load("base: &b {x: .nan}\nfirst: *b\nsecond: *b\n")
    assert non_finite_numbers(shared) == ["base.x", "first.x", "second.x"]
    deep: list = [math.inf]
    for _ in range(5000):                  # deeper than Python's recursion limit
        deep = [deep]
    assert non_finite_numbers({"d": deep}) == ["d" + "[0]" * 5001]


def test_missing_network_weights_are_refused_naming_the_key(tmp_path):
    cfg = copy.deepcopy(CONFIG)
    cfg["reconstruct"].update(method="kidmesh", weights="runs/best.pt")
    with pytest.raises(InputError, match=r"reconstruct\.weights: no such weights file 'runs/best.pt'"):
        check_config(cfg, workdir=tmp_path)
    (tmp_path / "runs").mkdir()
    (tmp_path / "runs" / "best.pt").write_bytes(b"")
    check_config(cfg, workdir=tmp_path)
    cfg["reconstruct"].update(method="classical", weights="elsewhere.pt")   # unused by the classical method
    check_config(cfg, workdir=tmp_path)
    cfg["physics"]["viscosity_Pa_s"] = math.nan
    with pytest.raises(InputError, match=r"physics\.viscosity_Pa_s"):
        check_config(cfg, workdir=tmp_path)


def test_one_inlet_with_two_inlet_landmarks_is_refused():
    cfg = copy.deepcopy(CONFIG)
    rows = [PatientRow("P1", "pre", Path("a.nii.gz"), inlets_mm=((0, 0, 0), (1, 1, 1))),
            PatientRow("P1", "post", Path("b.nii.gz"), inlets_mm=((0, 0, 0),))]
    check_landmarks(cfg, rows)                        # several inlets: any number of landmarks
    cfg["mesh"]["single_inlet"] = True
    with pytest.raises(InputError, match=r"mesh\.single_inlet is true, .* for P1 pre \(2\)"):
        check_landmarks(cfg, rows)
    check_landmarks(cfg, rows[1:])
