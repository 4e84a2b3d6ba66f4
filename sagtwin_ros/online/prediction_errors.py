"""The twin's prediction errors over a prepared segment, batched, and the detectors' explanatory values.

:func:`error_stream` runs the twin's forecasts over a whole segment at once
(:func:`sagtwin_ros.twin.evaluate.run_forecasts`) and keeps the errors (percent) of one horizon
step; :func:`explanatory_values` lays out the variables the detectors correlate them with (the CV
itself and the MVs).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from sagtwin_ros.signals import CV_NAMES
from sagtwin_ros.twin.dataset import Segment
from sagtwin_ros.twin.evaluate import Forecasts, run_forecasts
from sagtwin_ros.twin.forecast import DigitalTwin

if TYPE_CHECKING:
    pass


@dataclass
class ErrorStream:
    """Horizon-``h`` errors of forecasts made at ``ks - h + 1`` for instants ``ks``.

    ``err`` (K, 2) percent; ``expl`` (K, 2, J) explanatory variables at the target instants, per CV
    (in the order of the detector config); ``t_s`` (K,) seconds since the segment's start.
    """

    ks: np.ndarray
    err: np.ndarray
    expl: np.ndarray
    t_s: np.ndarray


def explanatory_values(y: np.ndarray, u: np.ndarray, names: list[str]) -> np.ndarray:
    """The detectors' explanatory variables ``(K, 2, J)`` of instants with CVs ``y (K, 2)`` and MVs
    ``u (K, 3)``: for CV j, ``"cv"`` is the CV itself, the others are MV columns."""
    cols = {"feed_tph": u[:, 0], "solids_pct": u[:, 1], "speed_rpm": u[:, 2]}
    out = np.empty((len(y), 2, len(names)))
    for j in range(len(CV_NAMES)):
        for i, name in enumerate(names):
            out[:, j, i] = y[:, j] if name == "cv" else cols[name]
    return out


def error_stream(
    twin: DigitalTwin, seg: Segment, horizon: int, names: list[str], start: int = 0, mode: str = "closed_loop"
) -> ErrorStream:
    """The twin's errors at ``horizon`` over ``seg`` (targets from ``start`` on); ``mode`` is
    ``closed_loop`` or ``plant_only`` (see ``config/detector.yaml: error_mode``)."""
    fc, _ = run_forecasts(twin, seg, horizon, mode)
    keep = fc.ks + horizon - 1 >= start
    fc = Forecasts(fc.ks[keep], fc.pred[keep], fc.truth[keep], fc.refused)
    target = fc.ks + horizon - 1
    err = fc.errors_pct()[:, horizon - 1, :]
    return ErrorStream(
        ks=target,
        err=err,
        expl=explanatory_values(seg.y[target], seg.u[target], names),
        t_s=seg.epoch_s[target] - seg.epoch_s[0],
    )
