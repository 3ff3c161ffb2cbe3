"""Fuzzing of the two user-written inputs of the workflow: config.yaml (validated against
workflow/schemas/config.schema.yaml) and the patients sheet (`foundation.patients.read_patients`).

config.yaml: the shipped configuration is valid; every mutation that breaks the intent of the
schema (a missing key, an unknown key, a value of the wrong type, a negative number, a value
outside an enumeration, a repeated sweep value) is rejected.
patients.tsv: any sheet, even random bytes, gives rows that satisfy the documented checks or
an InputError naming the sheet; no other exception."""
from __future__ import annotations

import copy
import math
import re
import tempfile
from pathlib import Path

import jsonschema
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from foundation.errors import InputError
from foundation.ids import PATIENT_ID
from foundation.patients import OPTIONAL, REQUIRED, read_patients

ROOT = Path(__file__).resolve().parents[2]
CONFIG = yaml.safe_load((ROOT / "config.yaml").read_text(encoding="utf-8"))
SCHEMA = yaml.safe_load((ROOT / "workflow" / "schemas" / "config.schema.yaml").read_text(encoding="utf-8"))
VALIDATOR = jsonschema.Draft202012Validator(SCHEMA)
FUZZ = settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _leaves(node, path=()):
    """(path, value) of every scalar or list leaf of the configuration."""
    if isinstance(node, dict):
        for k, v in node.items():
            yield from _leaves(v, path + (k,))
    else:
        yield path, node


def _objects(node, path=()):
    if isinstance(node, dict):
        yield path
        for k, v in node.items():
            yield from _objects(v, path + (k,))


LEAVES = list(_leaves(CONFIG))
OBJECTS = list(_objects(CONFIG))


def _get(cfg, path):
    for k in path:
        cfg = cfg[k]
    return cfg


def _set(cfg, path, value):
    _get(cfg, path[:-1])[path[-1]] = value


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _wrong_types(value) -> list:
    """Values whose JSON type differs from `value`'s (bool is not a number in JSON Schema)."""
    if isinstance(value, bool):
        return ["true", 1, None, [True]]
    if isinstance(value, int):
        return ["7", 1.5, None, True, [value]]
    if isinstance(value, float):
        return [str(value), None, True, [value], {"value": value}]
    if isinstance(value, str):
        return [3, 2.5, None, False, [value]]
    if isinstance(value, list):
        return ["1,2,3", 1.0, None, {"values": value}]
    raise AssertionError(type(value))


def test_shipped_config_is_valid():
    errors = [e.message for e in VALIDATOR.iter_errors(CONFIG)]
    assert errors == []


@FUZZ
@given(data=st.data())
def test_mutated_config_is_rejected(data):
    cfg = copy.deepcopy(CONFIG)
    kind = data.draw(st.sampled_from(["delete", "unknown_key", "wrong_type", "negative", "enum", "repeat"]))
    if kind == "delete":
        path, _ = data.draw(st.sampled_from(LEAVES + [(p, None) for p in OBJECTS if p]))
        del _get(cfg, path[:-1])[path[-1]]
    elif kind == "unknown_key":
        path = data.draw(st.sampled_from(OBJECTS))
        key = data.draw(st.text(st.characters(codec="ascii", categories=["L", "N"]), min_size=1, max_size=8))
        obj = _get(cfg, path)
        if key in obj:
            key = key + "_extra"
        obj[key] = data.draw(st.sampled_from([1, "x", None, True]))
    elif kind == "wrong_type":
        path, value = data.draw(st.sampled_from(LEAVES))
        _set(cfg, path, data.draw(st.sampled_from(_wrong_types(value))))
    elif kind == "negative":
        numeric = [(p, v) for p, v in LEAVES if _is_number(v) or (isinstance(v, list) and v)]
        path, value = data.draw(st.sampled_from(numeric))
        amount = data.draw(st.floats(1e-6, 1e6))
        if isinstance(value, list):
            i = data.draw(st.integers(0, len(value) - 1))
            value = list(value)
            value[i] = -amount
            _set(cfg, path, value)
        else:
            _set(cfg, path, -int(math.ceil(amount)) if isinstance(value, int) else -amount)
    elif kind == "enum":
        enums = [p for p, v in LEAVES if p in {("reconstruct", "method"), ("reconstruct", "device"),
                                                 ("physics", "model")}]
        path = data.draw(st.sampled_from(enums))
        word = data.draw(st.sampled_from(["Stokes", "gpu", "unet", "", "navier_stokes", "CPU"]))
        _set(cfg, path, word)
    else:
        lists = [(p, v) for p, v in LEAVES if isinstance(v, list) and v]
        path, value = data.draw(st.sampled_from(lists))
        _set(cfg, path, list(value) + [value[0]])
    assert not VALIDATOR.is_valid(cfg), f"{kind} mutation accepted: {cfg}"


@pytest.mark.parametrize("path, value", [
    (("results",), "my results"), (("results",), "a,b"), (("results",), "/"), (("results",), "$(x)"),
    (("demo", "out"), "demo data"), (("demo", "out"), ""), (("mesh", "edge_mm"), 0.005),
    (("sweeps", "mesh_edge_mm"), [0.6, 0.001]), (("sweeps", "mesh_edge_mm"), [25.0]),
    (("sweeps", "viscosity_Pa_s"), [0.002, 11.0]), (("sweeps", "flow_rate_mL_min"), [1.0, 2000.0])],
    ids=lambda v: repr(v))
def test_what_the_rules_cannot_honour_is_refused_by_the_schema(path, value):
    """Folders go unquoted into the rules' commands and the report's comma-separated sweep entries;
    mesh edges and sweep values have the bounds of the mesher and of their base values."""
    cfg = copy.deepcopy(CONFIG)
    _set(cfg, path, value)
    assert not VALIDATOR.is_valid(cfg)
    for fine in (["results-2"], ["out/run_1"], ["demo/"]):
        cfg = copy.deepcopy(CONFIG)
        _set(cfg, ("results",), fine[0])
        assert VALIDATOR.is_valid(cfg)


@pytest.mark.parametrize("path", [("physics", "viscosity_Pa_s"), ("physics", "flow_rate_mL_min"),
                                  ("demo", "snr"), ("mesh", "edge_mm")], ids=lambda p: ".".join(p))
def test_nan_in_config_is_rejected(path):
    # JSON Schema cannot say 'finite' (every comparison with NaN is false), so the workflow runs
    # foundation.config_check.check_finite after the schema.
    from foundation.config_check import check_finite

    cfg = copy.deepcopy(CONFIG)
    _set(cfg, path, float("nan"))
    with pytest.raises(InputError, match=".".join(path)):
        check_finite(cfg)
    check_finite(CONFIG)


# ------------------------------------------------------------------------------ patients.tsv

_CELLS = st.sampled_from(["p1", "P-002", "syn0001", "../x", "a;b", "a b", "pre", "post", "preop", "train",
                          "val", "test", "img.nii.gz", "/abs/img.nii.gz", "1,2,3", "nan,1,2", "1,2",
                          "1,2,3;4,5,6", "", " ", '"quoted\tcell"', "a\x01b", "ä", "\x00"])
_COLUMNS = st.sampled_from(list(REQUIRED + OPTIONAL) + ["Patient", "extra", ""])


@st.composite
def sheets(draw) -> bytes:
    if draw(st.booleans()) and draw(st.booleans()):
        return draw(st.binary(max_size=300))
    columns = draw(st.lists(_COLUMNS, min_size=0, max_size=8))
    if draw(st.booleans()):
        columns = list(REQUIRED) + columns
    n_rows = draw(st.integers(0, 5))
    lines = ["\t".join(columns)]
    for _ in range(n_rows):
        width = draw(st.sampled_from([len(columns), max(0, len(columns) - 1), len(columns) + 1]))
        lines.append("\t".join(draw(st.one_of(_CELLS, st.text(max_size=6))) for _ in range(width)))
    sep = draw(st.sampled_from(["\n", "\r\n", "\r"]))
    return sep.join(lines).encode("utf-8", errors="surrogatepass")


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(blob=sheets())
def test_random_sheets_give_checked_rows_or_an_input_error(blob):
    with tempfile.TemporaryDirectory() as tmp:
        sheet = Path(tmp) / "patients.tsv"
        sheet.write_bytes(blob)
        try:
            rows = read_patients(sheet)
        except InputError as err:
            assert str(sheet) in str(err), f"message does not name the sheet: {err}"
            return
        assert rows
        seen = set()
        for r in rows:
            assert PATIENT_ID.match(r.patient)
            assert r.stage in ("pre", "post")
            assert (r.patient, r.stage) not in seen
            seen.add((r.patient, r.stage))
            assert r.split in (None, "train", "val", "test")
            for p in (r.image, r.mask, r.surface_true):
                assert p is None or not re.search(r"[\x00-\x1f]", str(p))
            for point in ([r.center_mm, r.outlet_mm] + list(r.inlets_mm)):
                assert point is None or (len(point) == 3 and all(math.isfinite(c) for c in point))


def test_sheet_with_a_huge_cell_is_an_input_error(tmp_path):
    sheet = tmp_path / "patients.tsv"
    sheet.write_text("patient\tstage\timage\n" + 'p1\tpre\t"' + "x" * 200_000 + '"\n', encoding="utf-8")
    with pytest.raises(InputError, match="patients.tsv"):
        read_patients(sheet)


def test_sheet_with_a_nul_byte_is_an_input_error(tmp_path):
    sheet = tmp_path / "patients.tsv"
    sheet.write_bytes(b"patient\tstage\timage\np\x001\tpre\timg.nii.gz\n")
    with pytest.raises(InputError, match="patients.tsv"):
        read_patients(sheet)
