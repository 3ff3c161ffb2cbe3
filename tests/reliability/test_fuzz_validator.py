"""Property-based fuzzing of `foundation.surface_validity.check_surface`.

Contract (module docstring): arrays of the wrong shape, non-finite coordinates, non-integer or
out-of-range indices and an empty face list raise `InputError` with a message; anything else
returns a `SurfaceReport` whose `simulation_ready` is true exactly when `reasons` is empty. No
other exception type, whatever the arrays hold."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from foundation.errors import InputError
from foundation.surface_validity import SurfaceReport, check_surface

FUZZ = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])

coords = st.sampled_from([np.nan, np.inf, -np.inf, 0.0, 1e6]) | st.floats(-1e6, 1e6)
finite = st.floats(min_value=-100.0, max_value=100.0, allow_nan=False, allow_infinity=False)


def _expected_ok(v: np.ndarray, f: np.ndarray) -> bool:
    """True when the contract says check_surface must return a report (no InputError)."""
    if v.ndim != 2 or v.shape[1:] != (3,) or f.ndim != 2 or f.shape[1:] != (3,) or len(f) == 0:
        return False
    if not np.isfinite(v).all():
        return False
    return bool(f.min() >= 0 and f.max() < len(v))


def _check_contract(v: np.ndarray, f: np.ndarray) -> None:
    try:
        report = check_surface(v, f)
    except InputError as err:
        assert str(err).strip(), "InputError without a message"
        assert not _expected_ok(v, f), f"valid arrays refused: {err}"
        return
    assert _expected_ok(v, f), "invalid arrays accepted"
    assert isinstance(report, SurfaceReport)
    assert report.simulation_ready == (not report.reasons)
    assert report.n_faces == len(f) and report.n_vertices == len(v)
    assert report.volume >= 0 and report.area >= 0
    assert 0 <= report.n_degenerate_faces <= len(f)
    report.to_dict()          # JSON-ready: must not raise


@FUZZ
@given(data=st.data())
def test_random_arrays_give_a_report_or_an_input_error(data):
    n_v = data.draw(st.integers(0, 12), label="n_vertices")
    n_f = data.draw(st.integers(0, 16), label="n_faces")
    v = data.draw(hnp.arrays(np.float64, (n_v, 3), elements=coords | finite), label="vertices")
    f = data.draw(hnp.arrays(np.int64, (n_f, 3), elements=st.integers(-3, n_v + 3)), label="faces")
    _check_contract(v, f)


@FUZZ
@given(v=hnp.arrays(np.float64, st.tuples(st.integers(0, 6), st.integers(1, 4)), elements=finite),
       f=hnp.arrays(np.int64, st.tuples(st.integers(0, 6), st.integers(1, 4)), elements=st.integers(0, 5)))
def test_wrong_shapes_are_input_errors(v, f):
    _check_contract(v, f)


@FUZZ
@given(f=hnp.arrays(np.float64, (4, 3), elements=st.floats(-2, 6) | st.sampled_from([np.nan, np.inf, 0.5, 2.0])))
def test_float_face_indices(f):
    """Float (or NaN) indices: integral in-range values are accepted, anything else is an InputError."""
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1], [2, 0, 1]], dtype=float)
    try:
        report = check_surface(v, f)
    except InputError as err:
        assert str(err).strip()
        return
    assert np.isfinite(f).all() and np.all(f == np.round(f)) and f.min() >= 0 and f.max() < len(v)
    assert report.n_faces == 4


def _octahedron() -> tuple[np.ndarray, np.ndarray]:
    v = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], dtype=float)
    f = np.array([[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4], [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]])
    return v, f


def _rotation(angles: tuple[float, float, float]) -> np.ndarray:
    a, b, c = angles
    rx = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    ry = np.array([[np.cos(b), 0, np.sin(b)], [0, 1, 0], [-np.sin(b), 0, np.cos(b)]])
    rz = np.array([[np.cos(c), -np.sin(c), 0], [np.sin(c), np.cos(c), 0], [0, 0, 1]])
    return rx @ ry @ rz


rigid = st.tuples(st.tuples(*[st.floats(0, 2 * np.pi)] * 3), st.floats(0.5, 50.0),
                  st.tuples(*[st.floats(-200, 200)] * 3))


@FUZZ
@given(pose=rigid, which=st.integers(0, 7), defect=st.sampled_from(["duplicate", "flip", "drop", "reverse"]))
def test_defects_of_a_closed_surface_are_always_reported(pose, which, defect):
    """A rigidly moved, scaled octahedron is simulation-ready; duplicating a face, flipping one,
    dropping one or reversing all of them never is (each defect is named in `reasons`)."""
    angles, scale, shift = pose
    v, f = _octahedron()
    v = v @ _rotation(angles).T * scale + np.asarray(shift)
    good = check_surface(v, f)
    assert good.simulation_ready, good.reasons
    assert good.genus == 0 and good.n_components == 1
    if defect == "duplicate":
        bad = np.vstack([f, f[which]])
        expected = "manifold"
    elif defect == "flip":
        bad = f.copy()
        bad[which] = bad[which][::-1]
        expected = "orient"
    elif defect == "drop":
        bad = np.delete(f, which, axis=0)
        expected = "watertight"
    else:
        bad = f[:, ::-1]
        expected = "inward"
    report = check_surface(v, bad)
    assert not report.simulation_ready
    assert any(expected in r for r in report.reasons), report.reasons


@pytest.mark.parametrize("v", [np.zeros((4, 3)), np.full((4, 3), 1e-300), np.full((4, 3), 1e300)],
                         ids=["all-at-origin", "tiny", "huge"])
def test_collapsed_or_extreme_coordinates_give_a_report(v):
    """Every vertex at one point (zero bounding box), or coordinates near the float limits: a
    report saying degenerate, not a division by zero or an overflow."""
    f = np.array([[0, 1, 2], [0, 2, 3], [0, 3, 1], [1, 3, 2]])
    with np.errstate(all="raise"):
        try:
            report = check_surface(v, f)
        except FloatingPointError as err:
            pytest.fail(f"floating-point error inside check_surface: {err}")
    assert not report.simulation_ready
    assert report.n_degenerate_faces == 4


def test_overflowing_coordinates_are_an_input_error():
    v = np.array([[1e300, -1e300, -1e300], [-1e300, -1e300, -1e300], [0.0, 1e300, 0.0]])
    with pytest.raises(InputError):
        check_surface(v, np.array([[0, 1, 2]]))
