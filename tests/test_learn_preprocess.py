"""NaN interpolation against data whose missing values are known (lines, cubics, constants)."""

from __future__ import annotations

import numpy as np
import pytest

from lapsim.errors import LapsimError
from lapsim.preprocess import interpolate_nans, nan_gaps


def _linear(T=50, D=3):
    t = np.arange(T, dtype=float)
    return np.stack([0.5 + 0.1 * (d + 1) * t - 0.02 * d for d in range(D)], axis=1)


def test_interior_gaps_of_a_line_are_recovered_exactly():
    truth = _linear()
    x = truth.copy()
    x[5:9, 0] = np.nan
    x[20, 1] = np.nan
    x[30:45, 2] = np.nan
    x[12:14, 2] = np.nan
    before = x.copy()
    out, report = interpolate_nans(x, "linear")
    np.testing.assert_allclose(out, truth, atol=1e-12)
    np.testing.assert_array_equal(np.isnan(x), np.isnan(before))  # input untouched
    assert report == [
        {"dimension": 0, "start": 5, "length": 4, "kind": "interior"},
        {"dimension": 1, "start": 20, "length": 1, "kind": "interior"},
        {"dimension": 2, "start": 12, "length": 2, "kind": "interior"},
        {"dimension": 2, "start": 30, "length": 15, "kind": "interior"},
    ]


def test_cubic_method_recovers_a_cubic_polynomial():
    t = np.arange(40, dtype=float)
    truth = 1e-3 * t**3 - 0.05 * t**2 + 0.3 * t + 2.0
    x = truth.copy()
    x[[3, 4, 17, 18, 19, 33]] = np.nan
    out, report = interpolate_nans(x, "cubic")
    assert out.shape == truth.shape
    np.testing.assert_allclose(out, truth, rtol=0, atol=1e-9)
    # linear interpolation of the same cubic is not exact (so the test tells the methods apart)
    lin, _ = interpolate_nans(x, "linear")
    assert np.max(np.abs(lin - truth)) > 1e-3
    assert [(r["start"], r["length"]) for r in report] == [(3, 2), (17, 3), (33, 1)]


def test_leading_and_trailing_gaps_take_the_nearest_valid_value():
    x = _linear(20, 2)
    x[:3, 0] = np.nan
    x[-4:, 1] = np.nan
    first, last = x[3, 0], x[-5, 1]
    out, report = interpolate_nans(x)
    np.testing.assert_array_equal(out[:3, 0], [first] * 3)
    np.testing.assert_array_equal(out[-4:, 1], [last] * 4)
    assert report == [
        {"dimension": 0, "start": 0, "length": 3, "kind": "leading"},
        {"dimension": 1, "start": 16, "length": 4, "kind": "trailing"},
    ]


def test_a_single_valid_value_fills_its_column():
    x = np.full((6, 1), np.nan)
    x[2, 0] = 7.0
    out, report = interpolate_nans(x)
    np.testing.assert_array_equal(out[:, 0], np.full(6, 7.0))
    assert [r["kind"] for r in report] == ["leading", "trailing"]


def test_no_nan_returns_a_copy_and_an_empty_report():
    x = _linear()
    out, report = interpolate_nans(x)
    assert report == []
    np.testing.assert_array_equal(out, x)
    out[0, 0] = -1.0
    assert x[0, 0] != -1.0


def test_all_nan_column_is_refused_with_its_dimension():
    x = _linear(10, 3)
    x[:, 1] = np.nan
    with pytest.raises(LapsimError, match="demo 4: dimension 1 is NaN in every sample"):
        interpolate_nans(x, name="demo 4")


@pytest.mark.parametrize(
    "bad, match",
    [
        (np.array([[1.0, np.inf], [2.0, 3.0]]), "infinite value at sample 0, dimension 1"),
        ([[1.0, 2.0], [3.0]], "ragged"),
        (np.zeros((0, 3)), "empty"),
        (np.zeros((2, 2, 2)), "expected shape"),
    ],
)
def test_bad_arrays_are_refused(bad, match):
    with pytest.raises(LapsimError, match=match):
        interpolate_nans(bad)


def test_unknown_method_is_refused():
    with pytest.raises(LapsimError, match="method"):
        interpolate_nans(_linear(), "quadratic")


def test_nan_gaps_against_a_plain_loop():
    rng = np.random.default_rng(3)
    for _ in range(50):
        mask = rng.random(rng.integers(1, 30)) < 0.4
        expect, s = [], None
        for i, v in enumerate(mask):
            if v and s is None:
                s = i
            if not v and s is not None:
                expect.append((s, i - s))
                s = None
        if s is not None:
            expect.append((s, len(mask) - s))
        assert nan_gaps(mask) == expect
