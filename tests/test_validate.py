"""The shared input checks (occplan.validate) and the error type of a misused API."""

from __future__ import annotations

import numpy as np
import pytest

from occplan.constants import NUM_CLASSES
from occplan.errors import DataError, UsageError
from occplan.planner import Planner
from occplan.validate import class_ids, float_array, polyline, shape_text


def test_shape_text_prints_free_axes_as_n():
    assert shape_text((6, None, 2)) == "(6, N, 2)"


@pytest.mark.parametrize("value, shape, match", [
    ("abc", None, "expected a numeric array, got str"),
    ([[1.0, 2.0]], (6, 2), r"expected shape \(6, 2\), got \(1, 2\)"),
    ([[1.0, 2.0, 3.0]], (None, 2), r"expected shape \(N, 2\)"),
    ([[0.0, 1.0], [np.nan, 2.0]], (None, 2), r"non-finite value nan at index \(1, 0\)"),
    ([[object(), 1.0]], None, "expected a numeric array"),
])
def test_float_array_refuses_with_one_line_naming_the_input(value, shape, match):
    with pytest.raises(DataError, match=match) as err:
        float_array("traj", value, shape)
    assert str(err.value).startswith("traj: ") and "\n" not in str(err.value)


def test_float_array_converts_and_may_admit_non_finite():
    out = float_array("x", [[1, 2]], (1, None))
    assert out.dtype == np.float64 and out.shape == (1, 2)
    assert np.isnan(float_array("x", [np.nan], finite=False)).all()
    assert float_array("x", [1.5], dtype=np.float32).dtype == np.float32


def test_class_ids_checks_dtype_range_and_shape():
    ok = class_ids("occ", np.array([[0, NUM_CLASSES - 1]], dtype=np.int64), (1, 2))
    assert ok.dtype == np.uint8 and ok.tolist() == [[0, NUM_CLASSES - 1]]
    with pytest.raises(DataError, match="integer class ids"):
        class_ids("occ", np.zeros(2, dtype=np.float32))
    with pytest.raises(DataError, match=rf"0..{NUM_CLASSES - 1}, got 0..{NUM_CLASSES}"):
        class_ids("occ", np.array([0, NUM_CLASSES]))
    with pytest.raises(DataError, match=r"expected shape \(N, 3\)"):
        class_ids("occ", np.zeros((2, 2), dtype=np.uint8), (None, 3))


def test_a_planner_asked_for_what_it_lacks_is_a_usage_error():
    planner = Planner(None, None)
    with pytest.raises(UsageError, match="no controller"):
        planner.refine(np.zeros((6, 2)), np.zeros((5, 2)), costmaps=None)
    with pytest.raises(UsageError, match="needs a world model"):
        planner.decoded_forecast(np.zeros((5, 200, 200, 16), np.uint8), np.zeros((5, 2)), None)


@pytest.mark.parametrize("value", [np.zeros((1, 2)), np.zeros((3, 3)), np.full((3, 2), np.inf),
                                   "route", [[0.0, "a"], [1.0, 2.0]]])  # fmt: skip
def test_a_polyline_needs_two_finite_points(value):
    with pytest.raises(DataError, match="route must be a finite"):
        polyline("route", value)


def test_a_polyline_comes_back_as_float64():
    out = polyline("route", [[0, 0], [1, 2]])
    assert out.dtype == np.float64 and out.shape == (2, 2)
