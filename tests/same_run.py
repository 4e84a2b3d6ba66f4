"""The check that two graph runs are the same run (the graph is deterministic): every prediction
error, every forecast and every detector counter of :func:`sagtwin_ros.graph_report.read_bag`."""

from __future__ import annotations

from typing import Any

import numpy as np

from sagtwin_ros.signals import CV_NAMES


def assert_same_run(got: dict[str, Any], ref: dict[str, Any]) -> None:
    """``got`` and ``ref`` (two decoded bags) hold exactly the same twin outputs."""
    np.testing.assert_array_equal(got["errors"], ref["errors"])
    assert len(got["forecasts"]) == len(ref["forecasts"])
    for (t1, y1), (t2, y2) in zip(got["forecasts"], ref["forecasts"], strict=True):
        assert t1 == t2
        np.testing.assert_array_equal(y1, y2)
    for cv in CV_NAMES:
        assert got["status"][cv] == ref["status"][cv]
