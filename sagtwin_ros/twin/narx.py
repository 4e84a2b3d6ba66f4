"""The SAG mill model: a NARX neural network (paper Eq. 3), trained by Eq. 5, with order selection.

Model
-----
For each CV ``j`` (0 = bearing pressure kPa, 1 = motor power kW) a separate network with one
hidden tanh layer and a linear bypass (the standard NARX structure)::

    y_j[k] = g_j(y[k-1], ..., y[k-m], u[k], u[k-1], ..., u[k-n+1]),   m = n = lags
    g_j(x) = x_n @ L_j + tanh(x_n @ W1_j + b1_j) @ W2_j + b2_j      (x_n, y_j normalised)

with the regressor ``x`` of :mod:`sagtwin_ros.twin.lags` (``5 * lags`` values, newest first) and
``neurons`` tanh units per CV (``neurons`` counts the hidden tanh units only; the bypass ``L`` is
the linear term). With ``W2 = 0`` the network *is* the linear ARX: the tanh units model what the
linear part cannot, and away from the training data the prediction falls back on the linear part
instead of extrapolating saturating units. *One network per CV* (no shared hidden units): the two
one-step fits are independent problems (the Eq. 5 sum of squared errors of the normalised CVs
decomposes into one sum per CV). Inputs and outputs are normalised with the mean and standard
deviation of the *training* rows, per variable (each of the 2 CVs and 3 MVs has one mean/std,
shared by all its lags; a constant variable gets std 1); the scaling is stored with the model.

Forward pass
------------
:func:`forward` is the single implementation of the network arithmetic (``@``, ``+`` and the given
``tanh``). Training calls it with torch tensors (autograd) on normalised data; inference
(:meth:`NarxModel.predict_next`) calls it with numpy arrays and the normalisation folded into the
weights (``L / std_x * std_y``, ``W1 / std_x``, ``b1 - (mean_x / std_x) @ W1``, ``W2 * std_y``,
``(b2 - (mean_x / std_x) @ L) * std_y + mean_y``), both CVs at once with their hidden units side
by side and a block-diagonal output layer, so a prediction is three small matrix products and one
``tanh``: a few microseconds for one regressor and no torch in the hot path. The regressors are
multiplied as a stack of ``(1, d)`` rows, which makes every row's arithmetic independent of the
batch size: batched and one-by-one predictions are bit-identical (a plain ``(B, d) @ (d, h)`` BLAS
product is not: its kernels depend on ``B``).

Training (Eq. 5)
----------------
Minimise the mean squared one-step-ahead error of the normalised CV over the training rows plus
``weight_decay`` (default 1e-5) times the squared weights of the tanh units, ``|W1|^2 + |W2|^2``
(not the bypass ``L``, not the biases: the linear part is free, a unit must pay for itself), full
batch, float64, with L-BFGS (strong-Wolfe line search) in chunks of ``chunk`` iterations. The last
``val_fraction`` (default 20 %) of the segment's instants is held out: the validation MSE is
computed at the start and after each chunk, the best parameters are kept, and training stops after
``patience`` chunks without a relative improvement of ``min_improvement`` or after ``max_iter``
iterations. ``restarts`` initialisations (default 3) are trained per CV and the one with the
lowest validation MSE is kept.

Initialisation (``linear_init``, default): ``L`` and ``b2`` are the least-squares ARX solution of
the training rows (normalised units) and the tanh part is small (``W1 ~ N(0, 1/d)``,
``b1 ~ N(0, 0.25)``, ``W2 ~ 1e-3 N(0, 1/h)``, off the saddle at zero): every restart starts as the
ARX, restarts differ in the random directions of their units, and the starting point is a
candidate of the early stopping. ``linear_init=False`` is *nonlinear first*: a full-scale random
tanh network (``W2 ~ N(0, 1/h)``) trained with ``L`` held at 0 until early-stopped, then every
weight; meant for strongly nonlinear plants (on a pure tanh network the linear-first start often
ends in a local minimum near the ARX). Restart ``r`` of CV ``j`` uses a torch generator seeded from
``(seed, j, r)``: restart ``r`` is the same whatever the number of restarts.

Pruning (``prune``, default on): the kept network is compared on the validation rows with the
least-squares ARX of the same training rows; its tanh units are kept only when its validation MSE
is more than ``tolerance`` (2 %) below the ARX's *and* the improvement is significant
(Diebold-Mariano, ``p < alpha`` = 0.05: the rule by which order selection admits a larger order).
Otherwise ``W1``, ``b1``, ``W2`` are set to zero and the CV's model is that ARX. On the default
data (``runs/default``) the units improve the one-step validation error by < 1 % at 12-16 lags
and, kept, make the 30-150 s test forecasts worse (the test segment sits at another operating
point, where tanh units fitted to the training range extrapolate badly): pruned, the NARX is the
ARX there.

Why the NARX is the ARX on the default data (measured, ``runs/default``, 16 lags; closed-loop
test RMSE relative to the ARX at 30 .. 150 s). The issue's target "better than the ARX at every
horizon step" was attempted and is not reachable there by a real modelling gain:

* units kept (``prune=False``, weight decay 1e-5): 1 unit bp +0.5 .. +2.1 %, power +4 .. +10 %;
  2 units bp +3 .. +14 %, power +23 .. +45 % (the one-step validation gain is < 1 %);
* stronger weight decay on the units (1e-3 .. 1e-1, 1 .. 4 units): at best bp -0.3 .. -1.2 %
  (1 unit, 1e-3) with power unchanged (-0.08 .. +0.11 %), never better for both CVs at every step;
* multi-step training (the parallel-mode refinement below, 5 steps, measured MVs): it never lowers
  the validation free-run error; run without early stopping on the training windows it lowers
  the training loss and raises the validation and test errors at every step (bp +7 .. +33 %,
  power +2.5 .. +13 %): the segments are not stationary (hardness, rock fraction and liner wear
  are unmeasured), and the one-step least squares is the more robust estimate;
* the noise floor: the simulated sensors (``config/plant.yaml: sensors``) through the 30-s medians
  leave an unforeseeable one-step error of bp 0.0455 %, power 0.219 % (Monte Carlo,
  ``benchmarks/bench_narx.py`` prints it); the ARX's 30-s RMSE is bp 0.0539 %, power 0.265 %, so
  sensor noise alone is 71 % and 69 % of its mean squared error; the rest is mostly the noise of
  the lagged CVs and MVs in the regressor (see the noise-free copy), and the best linear one-step
  predictor on those regressors is the least-squares ARX itself;
* a noise-free copy (same seed, sensor noise off, prepared without the stuck-sensor check): the
  ARX's 30-s error drops to bp 0.0007 %, power 0.052 % (plant only), and there 2 units, kept,
  beat it at every step (plant only bp -1.5 .. -5.8 %, power -0.35 .. -2.6 %): the mill's
  nonlinearity is real but worth <= 0.0005 (bp) and <= 0.0033 (power) percentage points of RMSE
  at 150 s, two orders of magnitude below the sensor-noise floor of the measured data.

So pruning keeps the ARX (the honest parsimony verdict) and the evaluation reports NARX = ARX.

Refit (``refit``; default on in :func:`select_order`, off in :func:`train_narx`): after the
validated fit, ``L`` and ``b2`` are re-solved by least squares on *all* rows (training and
validation) with the tanh units fixed (the exact minimiser of Eq. 5 in the bypass). The ARX peer
is fitted on the whole training segment; without the refit the NARX's linear part would see 20 %
less data, which on the default data alone costs ~30 % of RMSE at 150 s (the beginning and the end
of the segment hold the widest operating range).

Refinement (``refine_steps``, default 0 = off; beyond the paper's Eq. 5): after the one-step
(series-parallel) fit, pruning and refit, both CVs' networks are trained jointly in parallel
(simulation) mode on the mean squared free-run error over ``refine_steps`` instants with the
measured MVs, from every instant of the training part whose ``refine_steps`` rows are NaN-free (a
batch of windows unrolled ``refine_steps`` times in torch, predictions fed back as the newest CV
values), with the same weight decay and with early stopping on the free-run error of the
validation windows (the starting point, i.e. the one-step model, is a candidate). On the default
data it never improved the validation free-run error (the one-step model is kept unchanged), so it
is off by default.

Determinism: training sets ``torch.use_deterministic_algorithms(True)`` and
``torch.set_num_threads(threads)`` (both restored afterwards). The default is **one** thread per
fit: the problems are small (~10^4 rows x 80 inputs), so a second intra-op thread gains at most 2x
on an idle machine and loses 4-6x as soon as another process competes for a core (OpenMP
barriers); :func:`select_order` instead fits grid points in ``workers`` (default 2) spawned
processes, one thread each. Results are bit-identical for the same data, seed, thread count, torch
version and CPU kind (the number of workers does not matter); another thread count splits the
reductions differently and gives slightly different, equally good weights.

Order selection
---------------
:func:`select_order` trains every ``(lags, neurons)`` of a grid (default lags 2, 4, 6, 8, 12, 16 and
neurons 1, 2, 4, 8; ``grid_restarts`` = 2 restarts each, pruned, no refit and no refinement) and
selects **one order for both CVs jointly**, as the paper reports one (lags, neurons) for the mill
model. The joint loss of an instant is the sum over the CVs of the squared one-step error divided
by the CV's training variance, on the validation instants common to the whole grid (those valid
for the largest lag). Combinations are ordered by fewest lags, then fewest neurons; the selected
one is the first in that order whose validation fit is not significantly worse than the best
combination's:

* the paired test is a one-sided **Diebold-Mariano** test of ``H0: E[d_t] <= 0`` on the loss
  differential ``d_t = L_candidate,t - L_best,t``, with a Newey-West (Bartlett kernel, bandwidth
  ``floor(4 (N/100)^(2/9))``) long-run variance and the Harvey-Leybourne-Newbold small-sample
  correction, referred to ``scipy.stats.t`` with ``N - 1`` degrees of freedom. DM tests exactly the
  criterion of Eq. 5 (a difference of *mean* squared errors), and the HAC variance accounts for the
  strong autocorrelation of one-step errors at 30 s; a Wilcoxon signed-rank test would test a
  median and assume independent differences, overstating significance. (For nested models the DM
  distribution is only approximate; it is used here as the usual practical check.)
* a candidate is accepted when ``p >= alpha`` (default 0.05) **or** its validation loss is within
  ``tolerance`` (default 2 %) of the best: on months of data every tiny difference is significant,
  so a practically negligible improvement must not buy a larger model.

The paper compares a combination with the *larger* ones ("whose fit does not significantly improve
compared to models with larger combinations"); with "larger" meaning later in the order above,
that is the same as comparing with the overall best: the best is among the larger combinations of
every combination before it, and it is always accepted itself, so the scan never passes it. When
pruning has switched a combination's units off, every neuron count of that lag fits alike and the
scan takes the fewest neurons. After selection the chosen order is retrained with ``restarts``
restarts (its first ``grid_restarts`` are the grid's), refit and, if asked, refined.
:func:`select_order` returns the model and a table (one dict per combination, see
:data:`TABLE_COLUMNS`) for JSON/CSV (:func:`save_table`). "MSE in % of the mean" is reported as the
RMSE in % of the CV's training mean (``*_rmse_pct_*``), next to the MSE of the normalised CV
(``*_mse_norm_*``); ``tanh_rms_*`` is the RMS over the training rows of the tanh units'
contribution in units of the CV's training std (0: pruned, the ARX).

Files
-----
:meth:`NarxModel.save` writes ``narx.pt`` (a torch state dict of float64 tensors ``L (2, d)``,
``W1 (2, d, h)``, ``b1 (2, h)``, ``W2 (2, h)``, ``b2 (2,)``: the per-CV networks on normalised
data) and ``narx.json`` (format, version 2, lags, neurons, scaling, ``constant_inputs``, fit
metrics, torch version; a file without ``constant_inputs`` has none).

Constant inputs (``constant_inputs``): MVs that were constant over the training data (a
fixed-speed mill's speed) are held at one value for the fit (their normalised regressor columns
are exactly 0) and their rows of ``L`` and ``W1`` are set to exactly 0, in training and in
:meth:`NarxModel.adapted`; :class:`NarxModel` refuses a model whose weights on them are not 0.
:meth:`NarxModel.load` uses ``torch.load(weights_only=True)`` and raises
:class:`~sagtwin_ros.errors.SagtwinError` with a one-line message for a missing, corrupt or
incompatible model, including a version-1 model (no bypass): retrain it.
"""

from __future__ import annotations

import csv
import json
import math
import os
import sys
import time
import warnings
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Executor
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.signals import CV_NAMES, MV_NAMES
from sagtwin_ros.statistics import diebold_mariano
from sagtwin_ros.twin import lags as lagmod
from sagtwin_ros.twin.jobs import JobResult, Note, completed, job_pool, run_job, summarise_notes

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


# --------------------------------------------------------------------------------------- the model
@dataclass
class NarxModel:
    """A trained NARX mill model (see the module docstring).

    Attributes:
        lags: m = n, previous instants of the CVs and MVs.
        neurons: hidden tanh units per CV.
        L: ``(2, d)`` linear bypass weights per CV, on normalised regressors (``d = 5 * lags``).
        W1: ``(2, d, h)`` input weights of the tanh units per CV.
        b1: ``(2, h)`` hidden biases.
        W2: ``(2, h)`` output weights of the tanh units.
        b2: ``(2,)`` output biases (normalised units).
        y_mean, y_std: ``(2,)`` CV scaling (kPa, kW).
        u_mean, u_std: ``(3,)`` MV scaling (t/h, %, rpm).
        metrics: fit summary (training/validation MSE, times, settings); JSON-serialisable.
        constant_inputs: MVs (0 feed, 1 solids, 2 speed) that were constant over the training data
            and are dropped from the regressors: their columns of ``L`` and ``W1`` are exactly 0,
            so their value never moves a prediction (it must still be finite).
    """

    lags: int
    neurons: int
    L: np.ndarray
    W1: np.ndarray
    b1: np.ndarray
    W2: np.ndarray
    b2: np.ndarray
    y_mean: np.ndarray
    y_std: np.ndarray
    u_mean: np.ndarray
    u_std: np.ndarray
    metrics: dict[str, Any] = field(default_factory=dict)
    constant_inputs: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        self.lags = lagmod.check_lags(self.lags)
        self.neurons = check_neurons(self.neurons)
        self.constant_inputs = lagmod.check_mvs(self.constant_inputs)
        c, d, h = lagmod.N_CV, lagmod.n_features(self.lags), self.neurons
        shapes = {
            "L": (c, d),
            "W1": (c, d, h),
            "b1": (c, h),
            "W2": (c, h),
            "b2": (c,),
            "y_mean": (c,),
            "y_std": (c,),
            "u_mean": (lagmod.N_MV,),
            "u_std": (lagmod.N_MV,),
        }
        for name, shape in shapes.items():
            arr = np.array(getattr(self, name), dtype=float)
            if arr.shape != shape:
                raise SagtwinError(
                    f"NARX {name} has shape {arr.shape}, expected {shape} for lags={self.lags}, neurons={h}"
                )
            if not np.isfinite(arr).all():
                raise SagtwinError(f"NARX {name} contains non-finite values")
            setattr(self, name, arr)
        if (self.y_std <= 0).any() or (self.u_std <= 0).any():
            raise SagtwinError("NARX scaling has a non-positive standard deviation")
        cols = lagmod.mv_columns(self.lags, self.constant_inputs)
        if cols.size and (np.any(self.L[:, cols]) or np.any(self.W1[:, cols, :])):
            names = ", ".join(MV_NAMES[j] for j in self.constant_inputs)
            raise SagtwinError(f"NARX weights of the dropped constant input(s) {names} are not zero")
        self._build_inference()

    # -- inference
    def _build_inference(self) -> None:
        c, h, d = lagmod.N_CV, self.neurons, self.n_features
        x_mean, x_std = self.x_scaling()
        z = x_mean / x_std
        li = np.empty((d, c))
        wi = np.empty((d, c * h))
        bi = np.empty(c * h)
        wo = np.zeros((c * h, c))
        bo = np.empty(c)
        for j in range(c):
            cols = slice(j * h, (j + 1) * h)
            li[:, j] = self.L[j] / x_std * self.y_std[j]
            wi[:, cols] = self.W1[j] / x_std[:, None]
            bi[cols] = self.b1[j] - z @ self.W1[j]
            wo[cols, j] = self.W2[j] * self.y_std[j]
            bo[j] = (self.b2[j] - z @ self.L[j]) * self.y_std[j] + self.y_mean[j]
        self._li, self._wi, self._bi, self._wo, self._bo = li, wi, bi, wo, bo

    def x_scaling(self) -> tuple[np.ndarray, np.ndarray]:
        """Mean and std ``(5 * lags,)`` of every regressor element (the per-variable scaling tiled)."""
        return _x_scaling(self.lags, self.y_mean, self.y_std, self.u_mean, self.u_std)

    @property
    def n_features(self) -> int:
        """Regressor length ``5 * lags``."""
        return lagmod.n_features(self.lags)

    @property
    def n_params(self) -> int:
        """Trainable parameters of both networks."""
        return n_params(self.lags, self.neurons)

    def predict_next(self, y_hist: np.ndarray, u_hist: np.ndarray) -> np.ndarray:
        """CVs ``(..., 2)`` of instant k (kPa, kW) from CVs ``(..., m, 2)`` and MVs ``(..., n, 3)``.

        ``y_hist[..., 0, :]`` is ``y[k-1]`` (newest first) and ``u_hist[..., 0, :]`` is ``u[k]``;
        leading dimensions are a batch. Numpy only; bit-identical batched or one at a time.
        """
        x = lagmod.regressor(y_hist, u_hist)
        if x.shape[-1] != self._wi.shape[0]:
            raise SagtwinError(
                f"NARX with lags={self.lags} needs y_hist (..., {self.lags}, 2) and u_hist "
                f"(..., {self.lags}, 3), got {np.shape(y_hist)} and {np.shape(u_hist)}"
            )
        return self.predict_regressor(x)

    def predict_regressor(self, x: np.ndarray) -> np.ndarray:
        """CVs ``(..., 2)`` from regressors ``x (..., 5 * lags)`` of :func:`lags.regressor` (unchecked)."""
        xs = x[..., None, :]
        return forward(xs, self._li, self._wi, self._bi, self._wo, self._bo, np.tanh)[..., 0, :]

    def tanh_part(self, y_hist: np.ndarray, u_hist: np.ndarray) -> np.ndarray:
        """The tanh units' contribution ``(..., 2)`` to :meth:`predict_next` (kPa, kW)."""
        x = lagmod.regressor(y_hist, u_hist)[..., None, :]
        return (np.tanh(x @ self._wi + self._bi) @ self._wo)[..., 0, :]

    def adapted(
        self, y: np.ndarray, u: np.ndarray, prior_rows: float, outputs: tuple[int, ...] | None = None
    ) -> NarxModel:
        """A copy retrained on a short recent segment: Eq. 5 with a Gaussian prior at this model.

        For each CV the linear bypass ``L`` and the bias ``b2`` are re-estimated by least squares on
        the regression rows of ``y (T, 2)``, ``u (T, 3)`` (normalised as in training), with the tanh
        units held fixed and a ridge penalty ``prior_rows * ||L - L_live||^2`` pulling the weights
        toward the live ones (the bias is not penalised, so a level shift is learnt in full).
        ``prior_rows`` says how many instants of evidence the live model counts for: the update is
        well posed with fewer recent instants than weights, as after a detection (N_E = M_D + N_E^+).
        ``outputs``: the CVs (0 pressure, 1 power) to re-estimate; the others keep the live weights
        (default: both). Each CV has its own weights, so this is exact, not an approximation.
        """
        ci = self.constant_inputs
        reg = lagmod.regression_matrix(y, lagmod.hold_constant(u, ci, self.u_mean), self.lags)
        rows = reg.valid
        if int(rows.sum()) < 10:
            raise SagtwinError(f"retrain: only {int(rows.sum())} valid regression rows (lags {self.lags})")
        x_mean, x_std = self.x_scaling()
        xn = (reg.x[rows] - x_mean) / x_std
        keep = np.ones(self.n_features, bool)
        keep[lagmod.mv_columns(self.lags, ci)] = False
        L = self.L.copy()
        b2 = self.b2.copy()
        lam = float(prior_rows)
        for j in range(lagmod.N_CV) if outputs is None else outputs:
            hidden = np.tanh(xn @ self.W1[j] + self.b1[j]) @ self.W2[j] if self.neurons else 0.0
            r = (reg.y[rows, j] - self.y_mean[j]) / self.y_std[j] - hidden
            xa = xn[:, keep] if ci else xn  # the dropped inputs stay out (their weights stay 0)
            a = np.column_stack([xa, np.ones(len(xa))])
            pen = np.full(a.shape[1], lam)
            pen[-1] = 0.0
            theta0 = np.concatenate([self.L[j][keep] if ci else self.L[j], [self.b2[j]]])
            theta = np.linalg.solve(a.T @ a + np.diag(pen), a.T @ r + pen * theta0)
            if ci:
                L[j, keep] = theta[:-1]
            else:
                L[j] = theta[:-1]
            b2[j] = theta[-1]
        metrics = dict(self.metrics) | {"adapted_rows": int(rows.sum()), "adapted_prior_rows": lam}
        return NarxModel(
            lags=self.lags,
            neurons=self.neurons,
            L=L,
            W1=self.W1.copy(),
            b1=self.b1.copy(),
            W2=self.W2.copy(),
            b2=b2,
            y_mean=self.y_mean.copy(),
            y_std=self.y_std.copy(),
            u_mean=self.u_mean.copy(),
            u_std=self.u_std.copy(),
            metrics=metrics,
            constant_inputs=self.constant_inputs,
        )

    def simulate_one_step(self, y: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Series-parallel one-step-ahead predictions ``(T, 2)`` over a segment (NaN where undefined)."""
        return lagmod.one_step(self.predict_next, y, u, self.lags)

    def multi_step(self, y: np.ndarray, u: np.ndarray, k: int | np.ndarray, steps: int) -> np.ndarray:
        """``steps`` instants from ``k`` with predictions fed back (see :func:`lags.multi_step`)."""
        return lagmod.multi_step(self.predict_next, y, u, self.lags, k, steps)

    # -- files
    def state_dict(self) -> dict[str, Any]:
        """The weights as a torch state dict (float64 tensors)."""
        import torch

        return {name: torch.tensor(getattr(self, name), dtype=torch.float64) for name in _WEIGHTS}

    def meta(self) -> dict[str, Any]:
        """The ``narx.json`` content."""
        import torch

        return {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "structure": "y = x L + tanh(x W1 + b1) W2 + b2 per CV, normalised units",
            "lags": self.lags,
            "neurons": self.neurons,
            "cv_names": list(CV_NAMES),
            "mv_names": list(MV_NAMES),
            "constant_inputs": [MV_NAMES[j] for j in self.constant_inputs],
            "scaling": {name: getattr(self, name).tolist() for name in _SCALING},
            "metrics": self.metrics,
            "torch_version": torch.__version__,
        }

    def save(self, dirpath: str | os.PathLike[str]) -> Path:
        """Write ``narx.pt`` and ``narx.json`` into ``dirpath`` (created if needed); returns it."""
        import torch

        out = Path(dirpath)
        try:
            out.mkdir(parents=True, exist_ok=True)
            tmp = out / (WEIGHTS_FILE + ".tmp")
            torch.save(self.state_dict(), tmp)
            os.replace(tmp, out / WEIGHTS_FILE)
            tmp = out / (META_FILE + ".tmp")
            tmp.write_text(json.dumps(self.meta(), indent=2, allow_nan=False) + "\n", encoding="utf-8")
            os.replace(tmp, out / META_FILE)
        except (OSError, ValueError, TypeError) as exc:  # ValueError/TypeError: metrics not JSON
            raise SagtwinError(f"cannot write the NARX model to {out}: {_one_line(exc)}") from None
        return out

    @classmethod
    def load(cls, dirpath: str | os.PathLike[str]) -> NarxModel:
        """Read a model written by :meth:`save`; SagtwinError (one line) if missing/corrupt/incompatible."""
        import torch

        src = Path(dirpath)
        meta_path, weights_path = src / META_FILE, src / WEIGHTS_FILE
        for p in (meta_path, weights_path):
            if not p.is_file():
                raise SagtwinError(f"no NARX model in {src}: {p.name} is missing")
        try:
            meta = json.loads(meta_path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise SagtwinError(f"{meta_path}: not a valid NARX description ({_one_line(exc)})") from None
        if not isinstance(meta, dict) or meta.get("format") != FORMAT:
            raise SagtwinError(f"{meta_path}: not a NARX model description (format != {FORMAT!r})")
        version = meta.get("format_version")
        if version != FORMAT_VERSION:
            why = " (version 1 has no linear bypass)" if version == 1 else ""
            raise SagtwinError(
                f"{meta_path}: format_version {version!r} is not supported{why} "
                f"(this version reads {FORMAT_VERSION}); retrain the model with 'sagtwin identify'"
            )
        try:
            state = torch.load(weights_path, map_location="cpu", weights_only=True)
        except Exception as exc:  # any unpickling / zip / tensor error means a corrupt file
            raise SagtwinError(
                f"{weights_path}: corrupt or unreadable weights "
                f"({type(exc).__name__}: {_one_line(exc)[:120]})"
            ) from None
        if not isinstance(state, dict) or set(state) != set(_WEIGHTS):
            keys = sorted(state) if isinstance(state, dict) else type(state).__name__
            raise SagtwinError(f"{weights_path}: expected tensors {list(_WEIGHTS)}, got {keys}")
        arrays: dict[str, Any] = {}
        for name in _WEIGHTS:
            t = state[name]
            if not isinstance(t, torch.Tensor):
                raise SagtwinError(f"{weights_path}: {name} is not a tensor")
            arrays[name] = t.detach().to(torch.float64).numpy().copy()
        scaling = meta.get("scaling")
        if not isinstance(scaling, dict) or set(scaling) != set(_SCALING):
            raise SagtwinError(f"{meta_path}: scaling must have {list(_SCALING)}")
        constant = meta.get("constant_inputs", [])
        if not isinstance(constant, list) or not all(c in MV_NAMES for c in constant):
            raise SagtwinError(
                f"{meta_path}: 'constant_inputs' must be a list of {list(MV_NAMES)}, got {constant!r}"
            )
        try:
            for name in _SCALING:
                arrays[name] = np.array(scaling[name], dtype=float)
            model = cls(
                lags=meta.get("lags"),
                neurons=meta.get("neurons"),
                metrics=dict(meta.get("metrics") or {}),
                constant_inputs=tuple(MV_NAMES.index(c) for c in constant),
                **arrays,
            )
        except SagtwinError as exc:
            raise SagtwinError(f"{src}: incompatible NARX model: {exc}") from None
        except (TypeError, ValueError) as exc:
            raise SagtwinError(f"{meta_path}: malformed NARX description ({_one_line(exc)})") from None
        return model


_WEIGHTS: tuple[str, ...] = ("L", "W1", "b1", "W2", "b2")
_SCALING: tuple[str, ...] = ("y_mean", "y_std", "u_mean", "u_std")


def _x_scaling(
    lags: int, y_mean: np.ndarray, y_std: np.ndarray, u_mean: np.ndarray, u_std: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    m = int(lags)
    mean = np.concatenate((np.tile(y_mean, m), np.tile(u_mean, m)))
    std = np.concatenate((np.tile(y_std, m), np.tile(u_std, m)))
    return mean, std


# ------------------------------------------------------------------------------------- training
@contextmanager
def torch_settings(threads: int) -> Iterator[None]:
    """Deterministic algorithms and ``threads`` intra-op threads for the block; restored afterwards."""
    import torch

    prev_threads = torch.get_num_threads()
    prev_det = torch.are_deterministic_algorithms_enabled()
    torch.set_num_threads(max(1, int(threads)))
    torch.use_deterministic_algorithms(True)
    try:
        yield
    finally:
        torch.set_num_threads(prev_threads)
        torch.use_deterministic_algorithms(prev_det)


@dataclass
class _Prepared:
    """A segment turned into normalised regression rows, split into training and validation."""

    lags: int
    x: np.ndarray  # (R, d) every regression row, normalised (NaN where the row is invalid)
    y: np.ndarray  # (R, 2) targets, normalised
    k: np.ndarray  # (R,) target instants
    valid: np.ndarray  # (R,) NaN-free rows
    train: np.ndarray  # (R,) valid rows before the split
    val: np.ndarray  # (R,) valid rows from the split on
    y_mean: np.ndarray
    y_std: np.ndarray
    u_mean: np.ndarray
    u_std: np.ndarray
    k_split: int  # first validation instant of a tail split; -1 for a validation mask
    n_instants: int
    constant_inputs: tuple[int, ...] = ()

    @property
    def x_train(self) -> np.ndarray:
        return self.x[self.train]

    @property
    def y_train(self) -> np.ndarray:
        return self.y[self.train]

    @property
    def x_val(self) -> np.ndarray:
        return self.x[self.val]

    @property
    def y_val(self) -> np.ndarray:
        return self.y[self.val]


def split_index(n_instants: int, val_fraction: float) -> int:
    """First validation instant: the last ``val_fraction`` of the segment is held out."""
    return int(round((1.0 - float(val_fraction)) * n_instants))


def _safe_std(a: np.ndarray) -> np.ndarray:
    s = a.std(axis=0)
    return np.where(s > 1e-12 * np.maximum(1.0, np.abs(a.mean(axis=0))), s, 1.0)


def check_validation(validation: Any, n_instants: int) -> np.ndarray:
    """A validation mask as a bool array ``(n_instants,)`` (True: a held-out instant), or SagtwinError."""
    v = np.asarray(validation)
    if v.shape != (n_instants,) or v.dtype != bool:
        raise SagtwinError(
            f"the validation mask must be a bool array of one value per instant ({n_instants}), "
            f"got {v.dtype} {v.shape}"
        )
    return v


def split_rows(reg: lagmod.Regression, validation: np.ndarray, lags: int) -> tuple[np.ndarray, np.ndarray]:
    """``(train, val)`` row masks of a regression for a validation mask over its instants.

    A valid row is a validation row when its target instant is held out, a training row when none
    of the instants it touches (``k - lags .. k``) is: the rows whose history reaches into a
    held-out block are in neither part, so no held-out value enters a training row.
    """
    held = np.concatenate(([0], np.cumsum(validation, dtype=np.int64)))
    touched = held[reg.k + 1] - held[reg.k - lags]  # held-out instants among k - lags .. k
    return reg.valid & (touched == 0), reg.valid & validation[reg.k]


def _prepare(
    y: np.ndarray,
    u: np.ndarray,
    lags: int,
    val_fraction: float,
    constant_inputs: tuple[int, ...] = (),
    validation: np.ndarray | None = None,
) -> _Prepared:
    """The regression rows of a segment, normalised; constant inputs held at one value (their median).

    ``validation`` (bool per instant) holds those instants out (:func:`split_rows`); without it the
    last ``val_fraction`` of the instants is held out. A held input's normalised columns are
    exactly 0 (mean = the value, std 1), so its weights have no effect on the fit;
    :func:`train_narx` sets them to 0.
    """
    if not 0.0 <= float(val_fraction) < 1.0:
        raise SagtwinError(f"val_fraction must be in [0, 1), got {val_fraction}")
    y_arr, u_arr = lagmod.check_series(y, u)
    u_arr = lagmod.hold_constant(u_arr, constant_inputs)
    reg = lagmod.regression_matrix(y_arr, u_arr, lags)
    t = len(y_arr)
    if validation is not None:
        k_split = -1
        tr, va = split_rows(reg, check_validation(validation, t), lags)
        held_out = bool(validation.any())
    else:
        k_split = split_index(t, val_fraction)
        tr = reg.valid & (reg.k < k_split)
        va = reg.valid & (reg.k >= k_split)
        held_out = val_fraction > 0
    need = lagmod.n_features(lags) + 1
    if tr.sum() < need or (held_out and va.sum() < 1):
        raise SagtwinError(
            f"lags={lags} need at least {need} NaN-free training regression rows and one validation row; "
            f"the data have {t} instants ({int(tr.sum())} and {int(va.sum())} usable rows)"
        )
    k_tr = reg.k[tr]
    y_mean, y_std = y_arr[k_tr].mean(axis=0), _safe_std(y_arr[k_tr])
    u_mean, u_std = u_arr[k_tr].mean(axis=0), _safe_std(u_arr[k_tr])
    for j in constant_inputs:  # exactly the held value: the normalised column is exactly 0
        u_mean[j], u_std[j] = u_arr[0, j], 1.0
    x_mean, x_std = _x_scaling(lags, y_mean, y_std, u_mean, u_std)
    return _Prepared(
        lags=lags,
        x=(reg.x - x_mean) / x_std,
        y=(reg.y - y_mean) / y_std,
        k=reg.k,
        valid=reg.valid,
        train=tr,
        val=va,
        y_mean=y_mean,
        y_std=y_std,
        u_mean=u_mean,
        u_std=u_std,
        k_split=k_split,
        n_instants=t,
        constant_inputs=tuple(constant_inputs),
    )


def _drop_constant(net: list[np.ndarray], cols: np.ndarray) -> list[np.ndarray]:
    """One CV's network with the rows of ``L`` and ``W1`` of the dropped inputs set to exactly 0."""
    if not cols.size:
        return net
    L, W1, b1, W2, b2 = (np.array(a) for a in net)
    L[cols] = 0.0
    W1[cols] = 0.0
    return [L, W1, b1, W2, b2]


def _restart_generator(seed: int, cv: int, restart: int) -> Any:
    import torch

    state = np.random.SeedSequence([int(seed), int(cv), int(restart)]).generate_state(2, dtype=np.uint32)
    return torch.Generator().manual_seed(int(state[0]) << 32 | int(state[1]))


def arx_solution(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, float]:
    """Least-squares ``(coef (d,), intercept)`` of ``y ~ x @ coef + intercept`` (normalised rows)."""
    a = np.column_stack((x, np.ones(len(x))))
    coef = np.linalg.lstsq(a, y, rcond=None)[0]
    return coef[:-1], float(coef[-1])


def _init_params(x: np.ndarray, y: np.ndarray, neurons: int, linear: bool, gen: Any) -> list:
    """Initial ``[L (d, 1), W1 (d, h), b1 (h,), W2 (h, 1), b2 (1,)]`` (float64 tensors) for one CV.

    ``linear``: the bypass at the least-squares ARX solution of the rows and the tanh part small
    (output weights ``1e-3 N(0, 1/h)``): the network starts as the ARX. Else ``L = 0`` and a
    full-scale random tanh part. Either way ``W1 ~ N(0, 1/d)``, ``b1 ~ N(0, 0.25)``, drawn first.
    """
    import torch

    d, h = x.shape[1], neurons
    f64 = torch.float64
    W1 = torch.randn(d, h, generator=gen, dtype=f64) / math.sqrt(d)
    b1 = 0.5 * torch.randn(h, generator=gen, dtype=f64)
    W2 = torch.randn(h, 1, generator=gen, dtype=f64) / math.sqrt(h)
    if linear:
        coef, intercept = arx_solution(x, y)
        L = torch.from_numpy(coef.copy())[:, None]
        b2 = torch.tensor([intercept], dtype=f64)
        W2 = W2 * _TINY_GAIN
    else:
        L = torch.zeros(d, 1, dtype=f64)
        b2 = torch.zeros(1, dtype=f64)
    return [p.requires_grad_() for p in (L, W1, b1, W2, b2)]


def _penalty(params: Sequence[Any]) -> Any:
    """Weight decay of one CV's network: squared W1 and W2 (not the bypass L, not the biases)."""
    return (params[1] ** 2).sum() + (params[3] ** 2).sum()


@dataclass
class _Optimised:
    iterations: int  # L-BFGS iterations run
    best_iteration: int  # iterations at the kept parameters
    best_val: float  # validation loss of the kept parameters (inf without validation)


def _optimise(
    params: list[Any],
    objective: Callable[[], Any],
    validate: Callable[[], float] | None,
    max_iter: int,
    chunk: int,
    patience: int,
    min_improvement: float,
) -> _Optimised:
    """Full-batch L-BFGS on ``objective()`` in chunks, keeping the best parameters (in place).

    With ``validate``: the validation loss is computed at the start and after each chunk, the best
    parameters are kept and the run stops after ``patience`` chunks without a relative improvement
    of ``min_improvement``. Without: exactly ``max_iter`` iterations (or until converged).
    """
    import torch

    opt = torch.optim.LBFGS(
        params,
        lr=1.0,
        max_iter=chunk,
        history_size=20,
        line_search_fn="strong_wolfe",
        tolerance_grad=1e-10,
        tolerance_change=1e-14,
    )

    def closure() -> Any:
        opt.zero_grad()
        loss = objective()
        loss.backward()
        return loss

    def snapshot() -> list[Any]:
        return [p.detach().clone() for p in params]

    best_val = validate() if validate is not None else math.inf
    best, best_iter, bad, iters = snapshot(), 0, 0, 0
    prev_loss = math.inf
    while iters < max_iter:
        opt.param_groups[0]["max_iter"] = min(chunk, max_iter - iters)
        loss = float(opt.step(closure).detach())
        iters = int(opt.state[params[0]].get("n_iter", iters + chunk))
        if not math.isfinite(loss):
            break
        if validate is None:
            best, best_iter = snapshot(), iters
        else:
            val = validate()
            if val < best_val * (1.0 - min_improvement):
                best_val, best, best_iter, bad = val, snapshot(), iters, 0
            else:
                bad += 1
                if bad >= patience:
                    break
        if abs(prev_loss - loss) <= 1e-13 * max(1.0, abs(loss)):
            break  # L-BFGS converged
        prev_loss = loss
    with torch.no_grad():
        for p, v in zip(params, best):
            p.copy_(v)
    return _Optimised(iterations=iters, best_iteration=best_iter, best_val=best_val)


@dataclass
class _CvFit:
    params: list[np.ndarray]
    train_mse: float
    val_mse: float
    iterations: list[int]  # per phase
    best_iteration: list[int]  # per phase: iterations at the kept parameters
    restart: int


def _fit_cv(
    prep: _Prepared,
    j: int,
    neurons: int,
    restart: int,
    linear_init: bool,
    gen: Any,
    weight_decay: float,
    max_iter: int,
    chunk: int,
    patience: int,
    min_improvement: float,
) -> _CvFit:
    """Train one CV's network (Eq. 5) from one initialisation, with validation early stopping.

    ``linear_init``: *linear first*, it starts as the ARX and trains every weight. Else
    *nonlinear first*: a random tanh network trained with the bypass held at ``L = 0``, then every
    weight (two early-stopped phases). ``restart`` only labels the fit (``gen`` draws the weights).
    """
    import torch

    xt = torch.from_numpy(prep.x_train)
    yt = torch.from_numpy(np.ascontiguousarray(prep.y_train[:, j : j + 1]))
    xv = torch.from_numpy(prep.x_val)
    yv = torch.from_numpy(np.ascontiguousarray(prep.y_val[:, j : j + 1]))
    has_val = len(xv) > 0
    linear = bool(linear_init)
    params = _init_params(prep.x_train, prep.y_train[:, j], neurons, linear, gen)

    def mse(x: Any, y: Any) -> Any:
        return ((forward(x, *params, torch.tanh) - y) ** 2).mean()

    def objective() -> Any:
        loss = mse(xt, yt)
        return loss + weight_decay * _penalty(params) if weight_decay else loss

    def validate() -> float:
        with torch.no_grad():
            return float(mse(xv, yv))

    phases = [params] if linear else [params[1:], params]
    iterations, best = [], []
    for free in phases:
        res = _optimise(
            free, objective, validate if has_val else None, max_iter, chunk, patience, min_improvement
        )
        iterations.append(res.iterations)
        best.append(res.best_iteration)
    with torch.no_grad():
        train_mse = float(mse(xt, yt))
        val_mse = float(mse(xv, yv)) if len(xv) else math.nan
    return _CvFit(
        params=[p.detach().numpy().copy() for p in params],
        train_mse=train_mse,
        val_mse=val_mse,
        iterations=iterations,
        best_iteration=best,
        restart=restart,
    )


def _windows(prep: _Prepared, steps: int, part: str) -> np.ndarray:
    """First rows of the free-run windows (``steps`` consecutive rows, all of one part)."""
    if len(prep.k) < steps:
        return np.empty(0, dtype=np.int64)
    rows = prep.train if part == "train" else prep.val
    return np.flatnonzero(np.lib.stride_tricks.sliding_window_view(rows, steps).all(axis=1))


def _free_run(nets: Sequence[Sequence[Any]], xw: Any, m: int) -> Any:
    """Parallel (simulation) mode of both CVs' networks over windows ``xw (B, S, d)`` (torch).

    ``xw[:, s]`` is the measured normalised regressor of the window's instant ``s``. Its CV part is
    used at ``s = 0`` only: each prediction is shifted in as the newest CV values (the oldest
    dropped) for the next instant; the MV part is always the measured one. Returns the
    predictions ``(B, S, 2)``.
    """
    import torch

    hist = xw[:, 0, : lagmod.N_CV * m]
    preds = []
    for s in range(xw.shape[1]):
        x = torch.cat((hist, xw[:, s, lagmod.N_CV * m :]), 1)
        p = torch.cat([forward(x, *net, torch.tanh) for net in nets], 1)
        preds.append(p)
        hist = torch.cat((p, hist[:, : -lagmod.N_CV]), 1)
    return torch.stack(preds, 1)


def _refine(
    prep: _Prepared,
    nets_in: list[list[np.ndarray]],
    steps: int,
    weight_decay: float,
    max_iter: int,
    chunk: int,
    patience: int,
    min_improvement: float,
) -> tuple[list[list[np.ndarray]], dict[str, Any]]:
    """Second stage: both CVs' networks on the multi-step free-run error (parallel mode)."""
    import torch

    m = prep.lags
    x = torch.from_numpy(np.nan_to_num(prep.x))
    y = torch.from_numpy(np.nan_to_num(prep.y))
    tr = _windows(prep, steps, "train")
    va = _windows(prep, steps, "val")
    if len(tr) == 0:
        raise SagtwinError(f"refine_steps={steps}: no window of {steps} NaN-free rows in the training part")
    offs = np.arange(steps)
    xw_tr, yw_tr = x[tr[:, None] + offs], y[tr[:, None] + offs]
    xw_va, yw_va = x[va[:, None] + offs], y[va[:, None] + offs]
    params = [torch.from_numpy(a.copy()).requires_grad_() for net in nets_in for a in net]
    nets = [params[5 * j : 5 * j + 5] for j in range(lagmod.N_CV)]

    def msm(xw: Any, yw: Any) -> Any:  # mean multi-step squared error, summed over the CVs
        return ((_free_run(nets, xw, m) - yw) ** 2).mean(dim=(0, 1)).sum()

    def objective() -> Any:
        loss = msm(xw_tr, yw_tr)
        return loss + weight_decay * sum(_penalty(n) for n in nets) if weight_decay else loss

    def validate() -> float:
        with torch.no_grad():
            return float(msm(xw_va, yw_va))

    has_val = len(va) > 0
    start_val = validate() if has_val else None
    with torch.no_grad():
        start_train = float(msm(xw_tr, yw_tr))
    res = _optimise(
        params, objective, validate if has_val else None, max_iter, chunk, patience, min_improvement
    )
    with torch.no_grad():
        end_train = float(msm(xw_tr, yw_tr))
    info = {
        "steps": int(steps),
        "train_windows": len(tr),
        "val_windows": len(va),
        "train_msm_before": start_train,
        "train_msm_after": end_train,
        "val_msm_before": start_val,
        "val_msm_after": res.best_val if has_val else None,
        "iterations": res.iterations,
        "best_iteration": res.best_iteration,
    }
    return [[p.detach().numpy().copy() for p in net] for net in nets], info


def _refit_bypass(net: Sequence[np.ndarray], x: np.ndarray, y: np.ndarray) -> list[np.ndarray]:
    """One CV's network with ``L`` and ``b2`` re-solved by least squares on rows ``x``, ``y``.

    The tanh units are kept; the bypass is the exact minimiser of the one-step squared error of
    Eq. 5 given them (it is not weight-decayed).
    """
    L, W1, b1, W2, b2 = net
    coef, intercept = arx_solution(x, y - (np.tanh(x @ W1 + b1) @ W2)[:, 0])
    return [coef[:, None], W1, b1, W2, np.array([intercept])]


def _rmse_pct(mse_norm: float, prep: _Prepared, j: int) -> float | None:
    """RMSE in % of the CV's training mean, from a normalised MSE (None if undefined)."""
    if not math.isfinite(mse_norm):
        return None
    return 100.0 * math.sqrt(mse_norm) * float(prep.y_std[j]) / float(prep.y_mean[j])


def _prune(
    prep: _Prepared, j: int, net: list[np.ndarray], alpha: float, tolerance: float
) -> tuple[list[np.ndarray], dict[str, Any]]:
    """Switch one CV's tanh units off unless they earn their place on the validation rows.

    The network is compared with the least-squares ARX of the same training rows (its own linear
    part alone): the units are kept only when the network's validation MSE is more than
    ``tolerance`` below the ARX's **and** significantly so (one-sided Diebold-Mariano
    ``p < alpha``), the rule by which :func:`select_order` admits a larger order. Otherwise the
    result is that ARX (``W1``, ``b1``, ``W2`` zero).
    """
    coef, intercept = arx_solution(prep.x_train, prep.y_train[:, j])
    e_lin = (prep.x_val @ coef + intercept - prep.y_val[:, j]) ** 2
    e_net = (forward(prep.x_val, *net, np.tanh)[:, 0] - prep.y_val[:, j]) ** 2
    mse_lin, mse_net = float(e_lin.mean()), float(e_net.mean())
    p = diebold_mariano(e_lin - e_net).p_value
    keep = mse_net < (1.0 - tolerance) * mse_lin and p < alpha
    info = {"kept": bool(keep), "val_mse_net": mse_net, "val_mse_arx": mse_lin, "p_value": p}
    if keep:
        return net, info
    L, W1, b1, W2, b2 = net
    off = [
        coef[:, None].copy(),
        np.zeros_like(W1),
        np.zeros_like(b1),
        np.zeros_like(W2),
        np.array([intercept]),
    ]
    return off, info


def train_narx(
    y: np.ndarray,
    u: np.ndarray,
    lags: int = 12,
    neurons: int = 2,
    *,
    restarts: int = 3,
    seed: int = 0,
    val_fraction: float = 0.2,
    weight_decay: float = DEFAULT_WEIGHT_DECAY,
    max_iter: int = 2000,
    chunk: int = 25,
    patience: int = 4,
    min_improvement: float = 1e-4,
    threads: int = DEFAULT_THREADS,
    linear_init: bool = True,
    refine_steps: int = 0,
    refine_max_iter: int = 500,
    refit: bool = False,
    prune: bool = True,
    alpha: float = 0.05,
    tolerance: float = 0.02,
    constant_inputs: tuple[int, ...] = (),
    validation: np.ndarray | None = None,
) -> NarxModel:
    """Train the NARX of one segment ``y (T, 2)``, ``u (T, 3)`` (see the module docstring).

    Args:
        lags: m = n.
        neurons: tanh units per CV.
        restarts: initialisations per CV; the lowest validation MSE wins.
        seed: seeds every restart's torch generator.
        val_fraction: last fraction of the instants held out for early stopping and selection
            (0: no validation, train to convergence or ``max_iter``).
        weight_decay: L2 penalty on the tanh units' weights ``W1`` and ``W2`` (normalised units;
            not on the linear bypass ``L`` nor the biases).
        max_iter: L-BFGS iterations per restart at most; ``chunk`` iterations between validations,
            stop after ``patience`` validations without a relative improvement ``min_improvement``.
        threads: torch intra-op threads (determinism holds per thread count).
        linear_init: every restart starts as the ARX (least-squares bypass, small tanh part);
            else *nonlinear first* (random tanh network with ``L = 0``, then every weight).
        refine_steps: 0 (default: the paper's Eq. 5 only) or the horizon, in instants, of the
            second, parallel-mode stage (free-run error with the measured MVs, early stopping on
            the validation windows); ``refine_max_iter`` L-BFGS iterations at most.
        refit: re-solve the bypass ``L``, ``b2`` by least squares on all rows (training and
            validation) with the tanh units fixed, before any refinement; needs ``val_fraction``
            in (0, 1). The validation metrics are then in-sample for the bypass.
        prune: switch a CV's tanh units off (the model becomes the ARX of the training rows)
            unless its validation MSE beats that ARX's by more than ``tolerance`` with one-sided
            Diebold-Mariano ``p < alpha``.
        constant_inputs: MVs (0 feed, 1 solids, 2 speed) dropped from the regressors: held at
            their median over the segment for the fit, their weights exactly 0 in the model.
        validation: bool per instant, True where held out (e.g. :func:`lags.blocked_validation`
            over segments joined by :func:`~sagtwin_ros.twin.dataset.join_segments`); replaces the
            tail split of ``val_fraction`` for early stopping, restarts and pruning (:func:`split_rows`).

    Raises SagtwinError for malformed data or a segment too short for ``lags`` (message names both).
    """
    lags = lagmod.check_lags(lags)
    constant_inputs = lagmod.check_mvs(constant_inputs)
    neurons = check_neurons(neurons)
    refine_steps = check_refine_steps(refine_steps)
    if restarts < 1:
        raise SagtwinError(f"restarts must be >= 1, got {restarts}")
    if refit and validation is None and not 0.0 < float(val_fraction) < 1.0:
        raise SagtwinError(f"refit needs a validation fraction in (0, 1), got {val_fraction}")
    t0 = time.perf_counter()
    prep = _prepare(y, u, lags, val_fraction, constant_inputs, validation)
    u = lagmod.hold_constant(np.asarray(u, dtype=float), constant_inputs)
    dropped = lagmod.mv_columns(lags, constant_inputs)
    c = lagmod.N_CV
    fits: list[_CvFit] = []
    per_restart: list[list[float | None]] = []
    opt_kw = dict(max_iter=max_iter, chunk=chunk, patience=patience, min_improvement=min_improvement)
    refine_info: dict[str, Any] | None = None
    with torch_settings(threads):
        for j in range(c):
            cands = [
                _fit_cv(
                    prep, j, neurons, r, linear_init, _restart_generator(seed, j, r), weight_decay, **opt_kw
                )
                for r in range(int(restarts))
            ]
            scores = [f.val_mse if len(prep.x_val) else f.train_mse for f in cands]
            fits.append(cands[int(np.argmin([v if math.isfinite(v) else math.inf for v in scores]))])
            per_restart.append([v if math.isfinite(v) else None for v in scores])
        nets = [f.params for f in fits]
        prune_info: list[dict[str, Any]] | None = None
        if prune and len(prep.x_val):
            pruned = [_prune(prep, j, net, alpha, tolerance) for j, net in enumerate(nets)]
            nets, prune_info = [p[0] for p in pruned], [p[1] for p in pruned]
        t1 = time.perf_counter()
        if refit:
            rows = prep.valid
            nets = [_refit_bypass(net, prep.x[rows], prep.y[rows, j]) for j, net in enumerate(nets)]
        if refine_steps:
            ref_kw = dict(opt_kw, max_iter=refine_max_iter)
            nets, refine_info = _refine(prep, nets, refine_steps, weight_decay, **ref_kw)
    nets = [_drop_constant(net, dropped) for net in nets]
    params = {
        name: np.stack([net[i][..., 0] if name in ("L", "W2") else net[i] for net in nets])
        for i, name in enumerate(_WEIGHTS)
    }
    params["b2"] = params["b2"].reshape(c)
    for name, arr in params.items():
        if not np.isfinite(arr).all():
            raise SagtwinError(f"NARX training diverged (lags={lags}, neurons={neurons}): non-finite {name}")
    model = NarxModel(
        lags=lags,
        neurons=neurons,
        **params,
        y_mean=prep.y_mean,
        y_std=prep.y_std,
        u_mean=prep.u_mean,
        u_std=prep.u_std,
        constant_inputs=constant_inputs,
    )
    # Fit metrics of the final model on the validated split (normalised by the training rows).
    y_arr, _ = lagmod.check_series(y, u)
    err = (model.simulate_one_step(y, u) - y_arr)[prep.k] / prep.y_std
    mse_tr = (err[prep.train] ** 2).mean(axis=0)
    mse_va = (err[prep.val] ** 2).mean(axis=0) if prep.val.any() else np.full(c, math.nan)
    y_hist, u_hist = lagmod.windows(*lagmod.check_series(y, u), lags)
    tanh = model.tanh_part(y_hist[prep.train], u_hist[prep.train]) / prep.y_std
    model.metrics = {
        "train_mse_norm": [float(v) for v in mse_tr],
        "val_mse_norm": [float(v) if math.isfinite(v) else None for v in mse_va],
        "train_rmse_pct": [_rmse_pct(float(v), prep, j) for j, v in enumerate(mse_tr)],
        "val_rmse_pct": [_rmse_pct(float(v), prep, j) for j, v in enumerate(mse_va)],
        "tanh_rms_norm": [float(v) for v in np.sqrt((tanh**2).mean(axis=0))],
        "restart_scores": per_restart,
        "chosen_restart": [f.restart for f in fits],
        "iterations": [f.iterations for f in fits],
        "best_iteration": [f.best_iteration for f in fits],
        "n_train_rows": int(prep.train.sum()),
        "n_val_rows": int(prep.val.sum()),
        "n_instants": prep.n_instants,
        "val_start_instant": prep.k_split if validation is None else None,
        "validation": "tail" if validation is None else "mask",
        "restarts": int(restarts),
        "seed": int(seed),
        "val_fraction": float(val_fraction),
        "weight_decay": float(weight_decay),
        "threads": int(threads),
        "linear_init": bool(linear_init),
        "prune": prune_info,
        "refine_steps": refine_steps,
        "refine": refine_info,
        "refit": bool(refit),
        "stage1_s": t1 - t0,
        "train_s": time.perf_counter() - t0,
    }
    return model


# ------------------------------------------------------------------------------- order selection
def _progress_bar(total: int, enabled: bool) -> Any:
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc="NARX order", unit="fit", file=sys.stderr, leave=False)


def _run_grid(
    y: np.ndarray,
    u: np.ndarray,
    combos: Sequence[tuple[int, int]],
    kw: dict[str, Any],
    executor: Executor,
    done: Callable[[tuple[int, int], JobResult], None],
) -> dict[tuple[int, int], JobResult]:
    """Fit every grid point through ``executor`` (largest fits first: that balances the workers)."""
    order = sorted(combos, key=lambda k: (-k[0] * k[1], k))
    futures = {
        executor.submit(run_job, f"NARX lags {m} neurons {h}", train_narx, y, u, m, h, **kw): (m, h)
        for m, h in order
    }
    out: dict[tuple[int, int], JobResult] = {}
    for fut in completed(futures):
        key = futures[fut]
        out[key] = fut.result()
        done(key, out[key])
    return out


def select_order(
    y: np.ndarray,
    u: np.ndarray,
    lags_grid: Sequence[int] = DEFAULT_LAGS,
    neurons_grid: Sequence[int] = DEFAULT_NEURONS,
    *,
    alpha: float = 0.05,
    tolerance: float = 0.02,
    grid_restarts: int = 2,
    restarts: int = 3,
    seed: int = 0,
    val_fraction: float = 0.2,
    threads: int = DEFAULT_THREADS,
    workers: int | None = None,
    progress: bool | Callable[[str], None] = False,
    refine_steps: int = 0,
    refit: bool = True,
    constant_inputs: tuple[int, ...] = (),
    executor: Executor | None = None,
    notes: list[Note] | None = None,
    validation: np.ndarray | None = None,
    **train_kw: Any,
) -> tuple[NarxModel, list[dict[str, Any]]]:
    """Select (lags, neurons) jointly for both CVs and train the chosen order (module docstring).

    Args:
        lags_grid, neurons_grid: candidate orders.
        alpha: significance level of the Diebold-Mariano test against the best combination
            (also used by the pruning of every fit).
        tolerance: relative validation-loss margin within which a combination is always accepted
            (also the margin the tanh units must beat the ARX by to be kept).
        grid_restarts: restarts per grid point; ``max(restarts, grid_restarts)`` for the retrained
            chosen order.
        threads: torch threads per fit; workers: processes fitting grid points in parallel
            (default ``min(2, cpu_count)``; results do not depend on it).
        progress: tqdm bar on stderr (True), or a callable given one line per finished fit.
        refine_steps: parallel-mode refinement horizon of the chosen order (default 0: off; the
            grid is always compared on the one-step fits of Eq. 5). ``refine_steps=5`` matches
            the twin's horizon.
        refit: re-solve the chosen order's bypass on all rows (default on, as the ARX peer is
            fitted on the whole segment).
        constant_inputs: MVs dropped from the regressors (see :func:`train_narx`).
        executor: run the fits (the grid and the chosen order) through this executor (e.g. the
            identification's :func:`~sagtwin_ros.twin.jobs.job_pool`, shared with the regulatory
            order selection) instead of a pool of ``workers`` made here.
        validation: bool per instant, True where held out (see :func:`train_narx`): the grid is
            compared, early-stopped and pruned on those instants instead of the last
            ``val_fraction`` of the series.
        notes: the warnings raised by the fits are appended here as
            :class:`~sagtwin_ros.twin.jobs.Note`; without it, those raised in worker processes
            are re-issued here as ``RuntimeWarning`` (one per kind, counted).
        train_kw: further :func:`train_narx` arguments (e.g. ``prune``, ``weight_decay``,
            ``linear_init``), for the grid and the chosen order.

    Returns the chosen model (trained with ``restarts``) and the grid table (:data:`TABLE_COLUMNS`;
    ``val_loss`` is the joint normalised validation MSE, ``p_value`` the DM p-value against the
    best, ``selected`` marks the choice).
    """
    if validation is None and not 0.0 < float(val_fraction) < 1.0:
        raise SagtwinError(f"order selection needs a validation fraction in (0, 1), got {val_fraction}")
    refine_steps = check_refine_steps(refine_steps)
    lags_list = sorted({lagmod.check_lags(v) for v in lags_grid})
    neurons_list = sorted({int(v) for v in neurons_grid})
    if not lags_list or not neurons_list or neurons_list[0] < 1:
        raise SagtwinError("order selection needs non-empty grids of lags >= 1 and neurons >= 1")
    constant_inputs = lagmod.check_mvs(constant_inputs)
    y_arr, u_arr = lagmod.check_series(y, u)
    u_held = lagmod.hold_constant(u_arr, constant_inputs)
    t = len(y_arr)
    max_lag = lags_list[-1]
    reg_max = lagmod.regression_matrix(y_arr, u_held, max_lag)
    if validation is not None:
        held = check_validation(validation, t)
    else:
        held = np.arange(t) >= split_index(t, val_fraction)
    k_val = reg_max.k[reg_max.valid & held[reg_max.k]]
    if k_val.size < 2:
        raise SagtwinError(
            f"lags={max_lag} leave {k_val.size} NaN-free validation instants in data of {t} instants"
        )
    # Common scale of the joint loss: the CVs' spread over the training instants.
    y_fit = y_arr[~held]
    y_fit = y_fit[~np.isnan(y_fit).any(axis=1)]
    scale = _safe_std(y_fit)
    mean = y_fit.mean(axis=0)

    combos = [(m, h) for m in lags_list for h in neurons_list]
    kw = dict(
        train_kw,
        restarts=grid_restarts,
        seed=seed,
        val_fraction=val_fraction,
        threads=threads,
        alpha=alpha,
        tolerance=tolerance,
        constant_inputs=constant_inputs,
    )
    if validation is not None:
        kw["validation"] = held
    for m, _ in combos:  # fail early (with the lags and length) rather than in a worker
        _prepare(y_arr, u_arr, m, val_fraction, constant_inputs, kw.get("validation"))
    if executor is None:
        with job_pool(workers) as pool:
            return select_order(
                y_arr, u_arr, lags_list, neurons_list, alpha=alpha, tolerance=tolerance,
                grid_restarts=grid_restarts, restarts=restarts, seed=seed, val_fraction=val_fraction,
                threads=threads, progress=progress, refine_steps=refine_steps, refit=refit,
                constant_inputs=constant_inputs, executor=pool, notes=notes, validation=validation,
                **train_kw,
            )  # fmt: skip
    collected: list[Note] = []
    bar = _progress_bar(len(combos), progress is True)

    def done(key: tuple[int, int], res: JobResult) -> None:
        collected.extend(res.notes)
        if bar is not None:
            bar.set_postfix_str(f"lags={key[0]} neurons={key[1]}")
            bar.update(1)
        elif callable(progress):
            progress(f"NARX lags {key[0]} neurons {key[1]}: {res.seconds:.1f} s")

    try:
        fitted = _run_grid(y_arr, u_arr, combos, kw, executor, done)
    finally:
        if bar is not None:
            bar.close()

    rows: list[dict[str, Any]] = []
    losses: dict[tuple[int, int], np.ndarray] = {}
    for m, h in combos:
        model, fit_s = fitted[(m, h)].value, fitted[(m, h)].seconds
        err = (model.simulate_one_step(y_arr, u_held) - y_arr) / scale
        k_tr = np.flatnonzero(~held)
        k_tr = k_tr[k_tr >= m]
        k_tr = k_tr[~np.isnan(err[k_tr]).any(axis=1)]
        mse_tr = (err[k_tr] ** 2).mean(axis=0)
        mse_va = (err[k_val] ** 2).mean(axis=0)
        losses[(m, h)] = (err[k_val] ** 2).sum(axis=1)
        row: dict[str, Any] = {"lags": m, "neurons": h, "n_params": model.n_params}
        for prefix, values in (("train_mse_norm", mse_tr), ("val_mse_norm", mse_va)):
            for j, key in enumerate(CV_KEYS):
                row[f"{prefix}_{key}"] = float(values[j])
        for prefix, values in (("train_rmse_pct", mse_tr), ("val_rmse_pct", mse_va)):
            for j, key in enumerate(CV_KEYS):
                row[f"{prefix}_{key}"] = float(100.0 * math.sqrt(values[j]) * scale[j] / mean[j])
        for j, key in enumerate(CV_KEYS):
            row[f"tanh_rms_{key}"] = float(model.metrics["tanh_rms_norm"][j])
        row["val_loss"] = float(losses[(m, h)].mean())
        row["fit_s"] = fit_s
        rows.append(row)

    best = min(combos, key=lambda c: (losses[c].mean(), c))
    best_loss = float(losses[best].mean())
    chosen = None
    for row, c in zip(rows, combos):
        p = 1.0 if c == best else diebold_mariano(losses[c] - losses[best]).p_value
        within = float(row["val_loss"]) <= (1.0 + tolerance) * best_loss
        row["p_value"] = p
        row["within_tolerance"] = bool(within)
        row["acceptable"] = bool(p >= alpha or within)
        row["selected"] = False
        if chosen is None and row["acceptable"]:
            chosen = c
            row["selected"] = True
    assert chosen is not None  # the best is always acceptable
    rows = [{k: r[k] for k in TABLE_COLUMNS} for r in rows]

    m, h = chosen
    final_restarts = max(int(restarts), int(grid_restarts))
    if final_restarts > grid_restarts or refine_steps or refit:
        final_kw = dict(kw, restarts=final_restarts, refine_steps=refine_steps, refit=bool(refit))
        res = executor.submit(
            run_job, "NARX chosen order", train_narx, y_arr, u_arr, m, h, **final_kw
        ).result()
        collected.extend(res.notes)
        model = res.value
        if callable(progress):
            progress(f"NARX chosen order retrained: {res.seconds:.1f} s")
    else:
        model = fitted[chosen].value
    if notes is not None:
        notes.extend(collected)
    else:
        for note in summarise_notes(collected):
            warnings.warn(note.text(), RuntimeWarning, stacklevel=2)
    model.metrics["order_selection"] = {
        "lags_grid": lags_list,
        "neurons_grid": neurons_list,
        "alpha": float(alpha),
        "tolerance": float(tolerance),
        "grid_restarts": int(grid_restarts),
        "best": {"lags": best[0], "neurons": best[1], "val_loss": best_loss},
        "selected": {"lags": m, "neurons": h},
        "n_val_instants": int(k_val.size),
        "validation": "tail" if validation is None else "mask",
        "test": "one-sided Diebold-Mariano, Newey-West HAC variance, HLN correction, t(N-1)",
        "final": {"restarts": final_restarts, "refit": bool(refit), "refine_steps": refine_steps},
    }
    return model, rows


def save_table(table: Sequence[dict[str, Any]], path: str | os.PathLike[str]) -> Path:
    """Write the order-selection table as JSON (``.json``) or CSV (any other suffix)."""
    p = Path(path)
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
        if p.suffix.lower() == ".json":
            p.write_text(json.dumps(list(table), indent=2) + "\n", encoding="utf-8")
        else:
            with p.open("w", newline="", encoding="utf-8") as fh:
                w = csv.DictWriter(fh, fieldnames=list(TABLE_COLUMNS), extrasaction="ignore")
                w.writeheader()
                w.writerows(table)
    except OSError as exc:
        raise SagtwinError(f"cannot write the order-selection table {p}: {_one_line(exc)}") from None
    return p
