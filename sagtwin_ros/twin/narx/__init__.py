"""The SAG mill model: a NARX neural network (paper Eq. 3), trained by Eq. 5, with order selection.

For each CV (bearing pressure kPa, motor power kW) one network with a linear bypass and one hidden
tanh layer predicts the CV one instant ahead from its past values and the MVs' (the regressor of
:mod:`sagtwin_ros.twin.lags`). The parts, a module each:

- :mod:`~sagtwin_ros.twin.narx.base`: names, defaults and :func:`forward`, the one implementation
  of the network arithmetic (torch in training, numpy in inference);
- :mod:`~sagtwin_ros.twin.narx.model`: :class:`NarxModel` (prediction, saving, loading);
- :mod:`~sagtwin_ros.twin.narx.training`: :func:`train_narx` (Eq. 5, refinement, unit pruning);
- :mod:`~sagtwin_ros.twin.narx.order`: :func:`select_order` over lags x neurons, :func:`save_table`.

The structure, the normalisation, the training and pruning choices and what they were measured to
be worth: ``docs/narx-model.md``.
"""

from __future__ import annotations

from sagtwin_ros.twin.narx.base import (
    DEFAULT_LAGS,
    DEFAULT_NEURONS,
    FORMAT,
    FORMAT_VERSION,
    META_FILE,
    TABLE_COLUMNS,
    WEIGHTS_FILE,
    forward,
    n_params,
)
from sagtwin_ros.twin.narx.model import NarxModel
from sagtwin_ros.twin.narx.order import save_table, select_order
from sagtwin_ros.twin.narx.training import split_rows, train_narx

__all__ = [
    "DEFAULT_LAGS",
    "DEFAULT_NEURONS",
    "FORMAT",
    "FORMAT_VERSION",
    "META_FILE",
    "TABLE_COLUMNS",
    "WEIGHTS_FILE",
    "NarxModel",
    "forward",
    "n_params",
    "save_table",
    "select_order",
    "split_rows",
    "train_narx",
]
