"""Retraining the mill model on recent data, and the gate that decides whether the candidate goes live.

:func:`retrain_narx` refits the NARX (Eq. 5, with a prior at the live model) on the last ``N_E``
instants and accepts the candidate only if a one-sided Diebold-Mariano test finds it significantly
better on a held-out recent tail (:mod:`sagtwin_ros.statistics`). The online tracker, the batched
runs and the experiments all call it.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.signals import CV_NAMES, percent_error
from sagtwin_ros.statistics import diebold_mariano
from sagtwin_ros.twin.dataset import Segment

if TYPE_CHECKING:
    pass


#: Defaults of the retrain gate (``config/detector.yaml``: ``retrain_*``); the ROS tracking node calls
#: :func:`retrain_narx` without them, so they must equal the shipped configuration's values.
RETRAIN_HOLDOUT = 0.25


RETRAIN_MIN_HOLDOUT = 30


RETRAIN_ALPHA = 0.05


@dataclass
class RetrainResult:
    """Outcome of one retrain: ``accepted`` with the held-out RMSE (%) of live and candidate."""

    accepted: bool
    reason: str
    live_rmse_pct: list[float]
    candidate_rmse_pct: list[float]
    model: Any = None
    train_s: float = 0.0
    p_value: float = math.nan  # one-sided p-value of the gate's paired test (NaN: not reached)


def retrain_narx(
    live: Any,
    seg: Segment,
    end: int,
    n_e: int,
    holdout: float = RETRAIN_HOLDOUT,
    *,
    alpha: float = RETRAIN_ALPHA,
    min_holdout: int = RETRAIN_MIN_HOLDOUT,
    cv: str | None = None,
) -> RetrainResult:
    """Retrain the NARX on the ``n_e`` instants before ``end`` (Eq. 5 with a prior at the live
    model, :meth:`~sagtwin_ros.twin.narx.NarxModel.adapted`) and gate it on a held-out tail.

    The gate (issue 4: a candidate replaces the live model only if it is finite and does better on
    held-out recent data) is a **significance test**, not a comparison of two sample RMSEs:

    * the candidate is fitted on the first part of the window and both models predict one step
      ahead over the held-out tail, the last ``max(min_holdout, holdout * n)`` instants of the
      ``n`` in the window (``min_holdout`` = 30 by default = one detector window N_D: a tail of
      25 instants, as with ``N_E = 100`` and 25 %, cannot tell a persistent change from the
      slow nominal drifts the errors carry);
    * the per-instant loss is the sum over both CVs of the squared percent error divided by the
      live model's mean squared error of that CV on the fitting part (weights known before the
      tail is seen, common to both models, so each CV counts equally whatever its error level);
    * the candidate is accepted only if the one-sided Diebold-Mariano test
      (:func:`~.statistics.diebold_mariano`, HAC variance) finds the mean loss differential live -
      candidate positive at significance ``alpha`` (default 0.05). Why: on nominal data the detector
      still fires now and then (the calibrated false-alarm rate is not zero), and a candidate
      adapted to a window always fits that window's local bias and "wins" the raw comparison about
      half the time or more; the raw gate accepted 72 of 78 such nominal requests over a 30-day
      soak, each one making the nominal errors worse. A real disturbance (a level change that
      persists) gives a large, consistent improvement, which the test accepts.

    ``cv`` (a CV column name): the retrain asked for by that CV's detector re-estimates only that
    CV's model (the NARX has separate weights per CV) and the gate judges only that CV's loss: a
    change detected on the pressure model does not put the power model, which passed its own
    tests, at stake. ``None``: both CVs (a manual request).

    The accepted model is then refitted on the whole window. ``live_rmse_pct`` /
    ``candidate_rmse_pct`` are the held-out one-step RMSE (%) per CV; ``p_value`` the test's.
    """
    t0 = time.perf_counter()
    a = max(0, end - n_e)
    y, u = seg.y[a:end], seg.u[a:end]
    lags = live.lags
    n_hold = max(int(min_holdout), int(round(holdout * len(y))))
    if len(y) - n_hold < lags + 10:
        return RetrainResult(
            False,
            f"too little qualifying data: {len(y)} instants for {lags} lags and a held-out tail of {n_hold}",
            [],
            [],
        )
    prior = float(len(y))  # the live model weighs as much as the recent window
    if cv is not None and cv not in CV_NAMES:
        raise SagtwinError(f"retrain: unknown CV {cv!r}; expected one of {', '.join(CV_NAMES)}")
    outputs = None if cv is None else (CV_NAMES.index(cv),)
    try:
        cand = live.adapted(y[:-n_hold], u[:-n_hold], prior, outputs)
    except SagtwinError as exc:
        return RetrainResult(False, f"training failed: {exc}", [], [])

    def errors(model: Any) -> np.ndarray:
        pred = model.simulate_one_step(y, u)
        return percent_error(pred, y)

    e_live, e_cand = errors(live), errors(cand)
    tail_live, tail_cand = e_live[-n_hold:], e_cand[-n_hold:]
    r_live = [float(np.sqrt(np.nanmean(tail_live[:, j] ** 2))) for j in range(2)]
    r_cand = [float(np.sqrt(np.nanmean(tail_cand[:, j] ** 2))) for j in range(2)]
    dt = time.perf_counter() - t0
    if not (all(math.isfinite(v) for v in r_cand) and np.isfinite(tail_cand).all()):
        return RetrainResult(False, "candidate predictions are not finite", r_live, r_cand, None, dt)
    scale = np.nanmean(e_live[:-n_hold] ** 2, axis=0)
    if not (np.isfinite(scale).all() and (scale > 0).all()):
        scale = np.nanmean(tail_live**2, axis=0)
    scale = np.where(np.isfinite(scale) & (scale > 0), scale, 1.0)
    judged = list(range(2)) if outputs is None else list(outputs)
    test = diebold_mariano(((tail_live**2 - tail_cand**2) / scale)[:, judged].sum(axis=1))
    numbers = (
        f"RMSE {r_cand[0]:.3f}/{r_cand[1]:.3f} % vs live {r_live[0]:.3f}/{r_live[1]:.3f} %, "
        f"Diebold-Mariano t={test.statistic:.2f}, p={test.p_value:.3g}"
    )
    if not test.p_value < alpha:
        return RetrainResult(
            False,
            f"candidate not better on the held-out {n_hold} instants at alpha={alpha:g} ({numbers})",
            r_live,
            r_cand,
            None,
            dt,
            test.p_value,
        )
    final = live.adapted(y, u, prior, outputs)
    return RetrainResult(
        True,
        f"candidate significantly better on the held-out {n_hold} instants ({numbers})",
        r_live,
        r_cand,
        final,
        time.perf_counter() - t0,
        test.p_value,
    )


def retrain_kwargs(det_cfg: Any) -> dict[str, Any]:
    """The retrain gate's keyword arguments of :func:`retrain_narx` from a detector config
    (``retrain_holdout``, ``retrain_min_holdout``, ``retrain_alpha``; the defaults if absent)."""
    return {
        "holdout": float(getattr(det_cfg, "retrain_holdout", RETRAIN_HOLDOUT)),
        "min_holdout": int(getattr(det_cfg, "retrain_min_holdout", RETRAIN_MIN_HOLDOUT)),
        "alpha": float(getattr(det_cfg, "retrain_alpha", RETRAIN_ALPHA)),
    }
