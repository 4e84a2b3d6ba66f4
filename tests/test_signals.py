"""The signal vocabulary: the row layout and its column groups, and the rule for a missing y^LIM."""

from __future__ import annotations

import numpy as np

from sagtwin_ros import signals as s


def test_the_row_layout_and_its_groups_agree():
    assert s.FIELDS == (*s.CV_NAMES, *s.MV_NAMES, *s.SP_NAMES, *s.LIMIT_NAMES)
    assert s.FIELDS[s.CV_COLS] == s.CV_NAMES and s.FIELDS[s.MV_COLS] == s.MV_NAMES
    assert s.FIELDS[s.SP_COLS] == s.SP_NAMES and s.FIELDS[s.LIMIT_COLS] == s.LIMIT_NAMES
    assert s.FIELDS[s.MEASURED_COLS] == (*s.CV_NAMES, *s.MV_NAMES)
    assert set(s.RANGES) == set(s.FIELDS) and all(lo < hi for lo, hi in s.RANGES.values())
    assert all(name in s.UNITS for name in s.FIELDS)


def test_a_missing_limit_is_the_default_in_force():
    default = np.array([6300.0, 20000.0])
    logged = np.array([[6000.0, np.nan], [np.inf, 19000.0], [6100.0, 19500.0]])
    np.testing.assert_array_equal(
        s.fill_limits(logged, default), [[6000.0, 20000.0], [6300.0, 19000.0], [6100.0, 19500.0]]
    )
    assert s.fill_limits(None, default, 3).shape == (3, 2)
    np.testing.assert_array_equal(s.fill_limits(None, default, 2), [default, default])
    assert np.isnan(s.fill_limits(logged, np.full(2, np.nan))[0, 1])  # unknown default: stays missing
    np.testing.assert_array_equal(s.fill_limits(default, [1.0, 2.0]), default)  # one row, complete


def test_percent_error_is_of_the_measured_value():
    np.testing.assert_allclose(
        s.percent_error(np.array([101.0, 99.0]), np.array([100.0, 100.0])), [1.0, -1.0]
    )
    assert np.isinf(s.percent_error(1.0, 0.0)) and np.isnan(s.percent_error(np.nan, 5.0))
