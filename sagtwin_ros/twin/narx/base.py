"""Names, defaults and the network arithmetic shared by the NARX mill model's modules.

The model format, the order grid's defaults, the order-selection table's columns, and
:func:`forward`: the one implementation of ``x @ L + tanh(x @ W1 + b1) @ W2 + b2`` that training
(torch) and inference (numpy) both call.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.twin import lags as lagmod

FORMAT = "sagtwin-narx"
FORMAT_VERSION = 2
WEIGHTS_FILE = "narx.pt"
META_FILE = "narx.json"

DEFAULT_LAGS: tuple[int, ...] = (2, 4, 6, 8, 12, 16)
DEFAULT_NEURONS: tuple[int, ...] = (1, 2, 4, 8)
DEFAULT_THREADS = 1
DEFAULT_WEIGHT_DECAY = 1e-5

#: Short CV names used in metric keys and table columns (same order as ``CV_NAMES``).
CV_KEYS: tuple[str, ...] = ("bp", "power")

#: Columns of the order-selection table (one dict per (lags, neurons)).
TABLE_COLUMNS: tuple[str, ...] = (
    "lags",
    "neurons",
    "n_params",
    "train_mse_norm_bp",
    "train_mse_norm_power",
    "val_mse_norm_bp",
    "val_mse_norm_power",
    "train_rmse_pct_bp",
    "train_rmse_pct_power",
    "val_rmse_pct_bp",
    "val_rmse_pct_power",
    "tanh_rms_bp",
    "tanh_rms_power",
    "val_loss",
    "p_value",
    "within_tolerance",
    "acceptable",
    "selected",
    "fit_s",
)

_TINY_GAIN = 1e-3  # output weights of the initial tanh units (times N(0, 1/h)): a NARX starts as the ARX


def forward(x: Any, L: Any, W1: Any, b1: Any, W2: Any, b2: Any, tanh: Callable[[Any], Any]) -> Any:
    """Linear bypass plus one hidden tanh layer: ``x @ L + tanh(x @ W1 + b1) @ W2 + b2``, any namespace.

    ``x (..., d)``, ``L (d, c)``, ``W1 (d, h)``, ``b1 (h,)``, ``W2 (h, c)``, ``b2 (c,)`` -> ``(..., c)``;
    numpy arrays with ``tanh=np.tanh`` or torch tensors with ``tanh=torch.tanh``.
    """
    return x @ L + tanh(x @ W1 + b1) @ W2 + b2


def n_params(lags: int, neurons: int) -> int:
    """Trainable parameters of the two per-CV networks: ``2 * (d + (d + 1) * h + h + 1)``."""
    d = lagmod.n_features(lags)
    return lagmod.N_CV * (d + (d + 1) * neurons + neurons + 1)


def check_neurons(neurons: object) -> int:
    """``neurons`` as an int >= 1, or SagtwinError."""
    if isinstance(neurons, bool) or not isinstance(neurons, int | np.integer) or int(neurons) < 1:
        raise SagtwinError(f"neurons must be an integer >= 1, got {neurons!r}")
    return int(neurons)


def check_refine_steps(refine_steps: object) -> int:
    """``refine_steps`` as an int >= 0 (0: no refinement), or SagtwinError."""
    if (
        isinstance(refine_steps, bool)
        or not isinstance(refine_steps, int | np.integer)
        or int(refine_steps) < 0
    ):
        raise SagtwinError(f"refine_steps must be an integer >= 0 (0: off), got {refine_steps!r}")
    return int(refine_steps)


def _one_line(text: object) -> str:
    return " ".join(str(text).split())
