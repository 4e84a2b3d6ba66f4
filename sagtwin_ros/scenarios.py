"""Disturbance scenarios, calibration of M_D, and detection-triggered retraining (paper section 3.2).

The twin runs in tracking mode over a test segment: at every instant ``k`` it forecasts from the
measured history (closed loop: expert -> regulatory -> NARX), the error of the configured horizon
step ``h`` feeds one :class:`~sagtwin_ros.detector.DisturbanceDetector` per CV, and when ``M``
exceeds ``M_D`` the NARX is retrained (Eq. 5) on the most recent ``N_E = M_D + N_E^+`` instants. A
candidate replaces the live model only if it is finite and predicts a held-out recent tail (at least
``retrain_min_holdout`` = 30 instants) *significantly* better: a one-sided Diebold-Mariano test with
HAC variance at ``retrain_alpha`` (:func:`retrain_narx`, :func:`~.statistics.diebold_mariano`);
otherwise the refusal is logged with numbers. A refused request is not a retrain. The detectors keep
the original training errors T as their reference, as in the paper: with ``M_D`` extrapolated to the
deployment horizon (:func:`run_calibrate`, ``false_alarm_target``) and the significance gate, no
nominal request was raised in the test set or in 30 simulated days, so refreshing T after a retrain
was not needed (requests after an accepted retrain in the disturbance scenarios are themselves
accepted at the gate's significance, i.e. real residual mismatch, not drift of the reference).
Forecasting never stops: in this offline runner the forecasts after a swap are simply recomputed
with the new model.

Scenarios (onset at ``onset_fraction`` of the test segment, 0.25 by default):

``nominal``
    the test data as measured.
``liner_wear_1m``, ``liner_wear_5m``
    the paper's multiplicative liner-wear disturbance: 2 % per month, compressed so that the
    months' worth of wear accumulates linearly from the onset to the end of the test set; it is
    inversely proportional to the bearing pressure and directly proportional to the mill speed:
    ``bp' = bp / (1 - d(t) * N(t) / N_ref)`` with ``d`` ramping to ``0.02 * months`` and
    ``N_ref`` the mean speed before the onset. (The paper's Fig. 3A reports that the model then
    underestimates the pressure, by 10 % after 5 months, which this form reproduces.)
``ore_hardness_10``
    +10 % ore hardness, directly proportional to pressure and power: both CVs are multiplied by
    ``1 + 0.10 r(t)`` with ``r`` ramping from 0 to 1 over one hour from the onset (stockpile blend).
``physics_liner_wear``, ``physics_ore_hardness`` (beyond the paper)
    the simulated mill itself changes and the expert reacts in closed loop: a fresh simulation
    (events off) in which, from the onset, the ore hardness multiplier rises by 10 % (blended over
    one hour), or the liner wears 30 times faster than normal (a month of wear per simulated day).
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from sagtwin_ros.config import default_config_path
from sagtwin_ros.detector import (
    DisturbanceDetector,
    TrainingReference,
    calibrate,
    constant_columns,
    load_detector_config,
)
from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.files import write_json_atomic, write_text_atomic
from sagtwin_ros.signals import CV_NAMES, percent_error
from sagtwin_ros.statistics import diebold_mariano, error_summary
from sagtwin_ros.twin.dataset import Segment, load_dataset, segment_from_historian
from sagtwin_ros.twin.evaluate import Forecasts, run_forecasts
from sagtwin_ros.twin.forecast import DigitalTwin

if TYPE_CHECKING:
    from sagtwin_ros.twin.model_dir import TwinModel

SCENARIOS: tuple[str, ...] = (
    "nominal",
    "liner_wear_1m",
    "liner_wear_5m",
    "ore_hardness_10",
    "physics_liner_wear",
    "physics_ore_hardness",
)


# ---------------------------------------------------------------------------------- error streams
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


# ---------------------------------------------------------------------------------- disturbances
def disturb(name: str, seg: Segment, onset: int) -> Segment:
    """A copy of ``seg`` with the paper's multiplicative disturbance of ``name`` from ``onset``."""
    y = seg.y.copy()
    t = seg.epoch_s - seg.epoch_s[onset]
    if name == "nominal":
        pass
    elif name in ("liner_wear_1m", "liner_wear_5m"):
        months = 1.0 if name.endswith("1m") else 5.0
        span = max(seg.epoch_s[-1] - seg.epoch_s[onset], 1.0)
        d = np.clip(t / span, 0.0, 1.0) * 0.02 * months
        n_ref = float(np.nanmean(seg.u[:onset, 2])) if onset > 0 else float(np.nanmean(seg.u[:, 2]))
        y[:, 0] = y[:, 0] / (1.0 - d * seg.u[:, 2] / n_ref)
    elif name == "ore_hardness_10":
        r = np.clip(t / 3600.0, 0.0, 1.0)
        y *= (1.0 + 0.10 * r)[:, None]
    else:
        raise SagtwinError(f"unknown data scenario '{name}'")
    return Segment(seg.epoch_s, y, seg.u, seg.usp, seg.lim, seg.source + f" [{name}]", seg.sha256)


def physics_segment(
    name: str, days: float, onset_day: float, seed: int, default_limits: np.ndarray
) -> tuple[Segment, float]:
    """A fresh simulation (events off) where the mill itself changes ``onset_day`` days after its
    first recorded sample; returns the longest prepared segment and the onset time (epoch s)."""
    from sagtwin_ros.historian import HistorianData
    from sagtwin_ros.plant import load_plant
    from sagtwin_ros.prepare import load_prepare_config, prepare_data

    plant = load_plant()
    cfg = plant.cfg
    for ev in ("trip", "manual", "starvation", "valve_fault", "comm_outage", "stuck_sensor"):
        cfg["events"][ev]["per_day"] = 0.0
    cfg["limits"]["change_per_day"] = 0.0

    def modify(d: Any, dt: float, n_warm: int) -> None:
        k0 = n_warm + int(onset_day * 86400.0 / dt)
        n = len(d.hardness)
        ramp = np.clip((np.arange(n) - k0) * dt / 3600.0, 0.0, 1.0)
        if name == "physics_ore_hardness":
            d.hardness *= 1.0 + 0.10 * ramp
        elif name == "physics_liner_wear":
            extra = np.clip((np.arange(n) - k0) * dt, 0.0, None) * 29.0 / (120.0 * 86400.0)
            d.wear[:] = np.minimum(d.wear + extra, 1.0)
        else:
            raise SagtwinError(f"unknown physics scenario '{name}'")

    res = plant.simulate(days=days + 1.0, seed=seed, modify=modify)
    # events are off, so the whole run is one segment; prepare it as the plant data are prepared
    data = HistorianData(epoch_s=res.epoch_s, columns=res.columns, source=f"simulated [{name}]")
    segs = prepare_data(data, load_prepare_config(), keep_segments=1).segments
    if not segs:
        raise SagtwinError(f"{name}: the simulation left no valid segment")
    return segment_from_historian(segs[0], default_limits), float(res.epoch_s[0] + onset_day * 86400.0)


# ---------------------------------------------------------------------------------- retraining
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


# ---------------------------------------------------------------------------------- the runner
@dataclass
class TrackingRun:
    """What happened over a tracking run: errors, detector indicators, retrain events."""

    t_s: np.ndarray
    err: np.ndarray
    m: np.ndarray
    m_d: np.ndarray
    events: list[dict[str, Any]] = field(default_factory=list)
    model_versions: int = 1
    narx: Any = None  # the live NARX at the end of the run (the last accepted retrain's)


def references(
    tm: TwinModel, train: Segment, horizon: int, names: list[str], mode: str = "closed_loop"
) -> dict[str, TrainingReference]:
    """The training errors T of the twin at ``horizon`` and their explanatory variables, per CV."""
    twin = tm.twin(steps=horizon)
    es = error_stream(twin, train, horizon, names, mode=mode)
    # An explanatory variable constant over the training errors (the speed of a fixed-speed mill)
    # has no correlation with them: it is dropped for both CVs (see explanatory_names).
    flat = np.zeros(len(names), dtype=bool)
    for j in range(len(CV_NAMES)):
        ok = np.isfinite(es.err[:, j]) & np.isfinite(es.expl[:, j, :]).all(axis=1)
        flat |= constant_columns(es.expl[ok, j, :])
    keep = np.flatnonzero(~flat)
    if keep.size == 0:
        raise SagtwinError(
            f"{train.source}: every explanatory variable of the detector ({', '.join(names)}) is constant "
            "over the training data; set 'explanatory' in detector.yaml"
        )
    kept = [names[i] for i in keep]
    return {cv: TrainingReference(es.err[:, j], es.expl[:, j, keep], kept) for j, cv in enumerate(CV_NAMES)}


def explanatory_names(refs: dict[str, TrainingReference]) -> list[str]:
    """The explanatory variables the detectors of ``refs`` use (those of the config that are not
    constant over the training data; :func:`references` drops the constant ones)."""
    return list(refs[CV_NAMES[0]].names)


def dropped_explanatory(refs: dict[str, TrainingReference], configured: list[str]) -> list[str]:
    """One-line notes for the configured explanatory variables that :func:`references` dropped."""
    used = set(explanatory_names(refs))
    return [
        f"explanatory variable {n} is constant over the training data (e.g. a fixed-speed mill): "
        "dropped from the detectors' correlation test"
        for n in configured
        if n not in used
    ]


def track(
    tm: TwinModel,
    seg: Segment,
    refs: dict[str, TrainingReference],
    det_cfg: Any,
    m_d: dict[str, int],
    n_e: dict[str, int],
    retrain: bool = True,
    log: Callable[[str], None] | None = None,
) -> TrackingRun:
    """Tracking mode over ``seg``: forecast, detect, retrain on demand, continue."""
    horizon = int(det_cfg.horizon_step)
    names = explanatory_names(refs)
    detectors = {
        cv: DisturbanceDetector.from_config(refs[cv], det_cfg, cv=cv, m_d=m_d[cv]) for cv in CV_NAMES
    }
    narx = tm.narx
    twin = tm.twin(plant=narx, steps=horizon)
    start = 0
    t_all, e_all, m_all = [], [], []
    events: list[dict[str, Any]] = []
    versions = 1
    while True:
        es = error_stream(twin, seg, horizon, names, start=start, mode=det_cfg.error_mode)
        if len(es.ks) == 0:
            break
        m = np.zeros((len(es.ks), 2), dtype=np.int64)
        fired: tuple[int, str, Any] | None = None
        for i in range(len(es.ks)):
            for j, cv in enumerate(CV_NAMES):
                st = detectors[cv].update(float(es.err[i, j]), es.expl[i, j])
                m[i, j] = st.m
                if st.retrain and fired is None:
                    fired = (i, cv, st)
            if fired is not None:
                break
        last = len(es.ks) if fired is None else fired[0] + 1
        t_all.append(es.t_s[:last])
        e_all.append(es.err[:last])
        m_all.append(m[:last])
        if fired is None:
            break
        i, cv, st = fired
        k = int(es.ks[i])
        ev: dict[str, Any] = {
            "cv": cv,
            "t_s": float(es.t_s[i]),
            "M": int(st.m),
            "tests_rejected": list(st.rejected),
            "p_values": {key: float(v) for key, v in st.p_values.items()},
        }
        if retrain:
            res = retrain_narx(narx, seg, k + 1, n_e[cv], **retrain_kwargs(det_cfg), cv=cv)
            ev.update(
                {
                    "accepted": res.accepted,
                    "reason": res.reason,
                    "live_rmse_pct": res.live_rmse_pct,
                    "candidate_rmse_pct": res.candidate_rmse_pct,
                    "gate_p_value": res.p_value if math.isfinite(res.p_value) else None,
                    "train_s": round(res.train_s, 2),
                }
            )
            if res.accepted:
                narx = res.model
                versions += 1
                ev["model_version"] = versions
                twin = tm.twin(plant=narx, steps=horizon)
        if log is not None:
            log(
                f"  retrain request: {cv} at t={ev['t_s']:.0f} s, M={ev['M']}, "
                f"rejected {ev['tests_rejected']}"
                + (
                    f" -> {'accepted' if ev.get('accepted') else 'refused'}: {ev.get('reason', '')}"
                    if retrain
                    else ""
                )
            )
        events.append(ev)
        for d in detectors.values():
            if d.retrain_pending or ev.get("accepted"):
                d.reset(clear_window=bool(ev.get("accepted")))
        start = k + 1
    t = np.concatenate(t_all) if t_all else np.empty(0)
    return TrackingRun(
        t_s=t,
        err=np.concatenate(e_all) if e_all else np.empty((0, 2)),
        m=np.concatenate(m_all) if m_all else np.empty((0, 2), dtype=np.int64),
        m_d=np.array([m_d[cv] for cv in CV_NAMES]),
        events=events,
        model_versions=versions,
        narx=narx,
    )


#: The detector settings a model was calibrated with, copied into its directory by calibrate.
DETECTOR_FILE = "detector.yaml"


def model_detector_config(tm: TwinModel, config: str | os.PathLike[str] | None = None) -> Any:
    """The detector settings of a model: ``config`` if given, else the file calibrate stored in the
    model directory, else the shipped default."""
    if config is None and (Path(tm.path) / DETECTOR_FILE).is_file():
        config = Path(tm.path) / DETECTOR_FILE
    return load_detector_config(config)


def _detector_setup(
    tm: TwinModel, config: str | os.PathLike[str] | None
) -> tuple[Any, dict[str, int], dict[str, int]]:
    det_cfg = model_detector_config(tm, config)
    stored = tm.metadata.get("detector", {}).get("m_d", {})
    if not isinstance(stored, dict):
        raise SagtwinError(f"{tm.path}/metadata.json: detector.m_d must be a mapping CV -> instants")
    m_d: dict[str, int] = {}
    for cv in CV_NAMES:
        value = stored.get(cv)
        if value is None:
            value = det_cfg.m_d.get(cv) or 0
        if isinstance(value, bool) or not isinstance(value, int) or value < 0:
            raise SagtwinError(
                f"{tm.path}/metadata.json: detector.m_d.{cv} must be a non-negative integer, got {value!r}"
                " (re-run 'sagtwin calibrate')"
            )
        m_d[cv] = int(value)
    if not all(m_d.values()):
        raise SagtwinError(
            f"{tm.path}: no M_D stored; run 'sagtwin calibrate --model {tm.path} --dataset DIR' first"
        )
    n_e = {cv: m_d[cv] + int(det_cfg.n_e_plus) for cv in CV_NAMES}
    return det_cfg, m_d, n_e


def nominal_segments(
    tm: Any, dataset: str | os.PathLike[str], train: Segment, test: Segment, det_cfg: Any, min_instants: int
) -> tuple[list[Segment], dict[str, Any]]:
    """The nominal data ``sagtwin calibrate`` runs Algorithm 1 on, and a summary of them.

    Always the test set. With ``calibration_data: held_out`` also every run of at least
    ``min_instants`` consecutive instants of ``pool.csv`` that are not in the mill model's fitting
    series (:func:`~sagtwin_ros.twin.identify.mill_model_data`: its validation segments count as
    fitted, since the refit of the linear part uses them) nor in ``train.csv`` (the detectors'
    reference T): the parts of the history ``narx.max_instants`` left out, in time order, until
    ``calibration_max_instants`` instants. Their errors are out of sample, as the test set's are:
    in-sample errors would make the runs of rejections short and M_D low. A model without
    the mill-model settings in its metadata, or a data set without ``pool.csv``, gives the test
    set alone (the summary's ``note`` says why).
    """
    from sagtwin_ros.twin.dataset import load_pool
    from sagtwin_ros.twin.identify import mill_model_data

    segs = [test]
    info: dict[str, Any] = {
        "data": det_cfg.calibration_data,
        "test_instants": len(test),
        "held_out_segments": 0,
        "held_out_instants": 0,
    }
    if det_cfg.calibration_data == "test":
        return segs, info
    pool = load_pool(dataset, tm.default_limits)
    nx = (tm.metadata.get("config") or {}).get("narx") or {}
    if not pool:
        info["note"] = "no pool.csv in the data set: the test set alone"
        return segs, info
    if not {"data", "max_instants", "validation", "lags"} <= set(nx):
        info["note"] = "the model's metadata has no mill-model data settings: the test set alone"
        return segs, info
    dt = train.dt_s if len(train) > 1 else float(tm.metadata.get("training", {}).get("dt_s", 30.0))
    fit, _, _ = mill_model_data(dataset, train, tm.default_limits, nx, dt)
    fitted = fit.epoch_s[~(np.isnan(fit.y).all(axis=1) & np.isnan(fit.u).all(axis=1))]
    budget = int(det_cfg.calibration_max_instants) - len(test)
    for seg in pool:
        out = ~np.isin(seg.epoch_s, fitted) & ~np.isin(seg.epoch_s, train.epoch_s)
        edges = np.diff(np.concatenate(([0], out.view(np.int8), [0])))
        for a, b in zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1), strict=True):
            if b - a < min_instants or budget < min_instants:
                continue
            b = min(int(b), int(a) + budget)
            part = seg.slice(int(a), b)
            segs.append(part)
            budget -= len(part)
            info["held_out_segments"] += 1
            info["held_out_instants"] += len(part)
    return segs, info


def held_text(info: dict[str, Any]) -> str:
    """`` and K held-out segments (N instants)`` for a :func:`nominal_segments` summary, or its note."""
    if info.get("held_out_segments"):
        return (
            f" and {info['held_out_segments']} segments of pool.csv the mill model was not fitted on "
            f"({info['held_out_instants']:,} instants)"
        )
    if info.get("data") == "held_out":
        return f" alone ({info.get('note', 'every other nominal instant is in the fit')})"
    return ""


def run_calibrate(
    model: str | os.PathLike[str],
    dataset: str | os.PathLike[str],
    config: str | os.PathLike[str] | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """``sagtwin calibrate``: Algorithm 1 on the nominal errors; M_D stored in the model.

    The nominal data are the test set and, with ``calibration_data: held_out`` (default), the
    parts of the history the mill model was not fitted on (:func:`nominal_segments`); the
    detector starts afresh on each segment.

    With ``false_alarm_target`` in the detector config (default 0.1 expected false requests per
    86,400 instants = 30 days), ``M_D = max(Algorithm 1's M_D, the geometric run-length tail's)``
    (:func:`~sagtwin_ros.detector.calibrate`); both are printed and stored (``m_d_algorithm1``).
    The training errors are never nominal data here: they are the reference T itself, and the
    detector rejects far less on in-sample errors, so adding them would bias the run lengths low.
    """
    from sagtwin_ros.twin.model_dir import load_model

    tm = load_model(model)
    det_cfg = load_detector_config(config)
    train, test = load_dataset(dataset, tm.default_limits)
    horizon = int(det_cfg.horizon_step)
    refs = references(tm, train, horizon, list(det_cfg.explanatory), det_cfg.error_mode)
    names = explanatory_names(refs)
    notes = dropped_explanatory(refs, list(det_cfg.explanatory))
    twin = tm.twin(steps=horizon)
    nominal, nominal_info = nominal_segments(
        tm, dataset, train, test, det_cfg, min_instants=twin.history + horizon + det_cfg.n_d
    )
    streams = [error_stream(twin, seg, horizon, names, mode=det_cfg.error_mode) for seg in nominal]
    n_nominal = sum(len(es.ks) for es in streams)
    out: dict[str, Any] = {
        "n_d": det_cfg.n_d,
        "alpha": det_cfg.alpha,
        "horizon_step": horizon,
        "m_d": {},
        "n_e": {},
        "trace": {},
        "max_m": {},
        "rejection_rate": {},
        "m_d_algorithm1": {},
        "tail": {},
        "false_alarm_target": det_cfg.false_alarm_target,
        "false_alarm_horizon": det_cfg.false_alarm_horizon,
        "paper_m_d": {"bearing_pressure_kpa": 103, "motor_power_kw": 181},
    }
    for j, cv in enumerate(CV_NAMES):
        res = calibrate(
            [es.err[:, j] for es in streams],
            [es.expl[:, j, :] for es in streams],
            det_cfg.n_d,
            reference=refs[cv],
            alpha=det_cfg.alpha,
            min_valid=det_cfg.min_valid,
            n_e_plus=det_cfg.n_e_plus,
            variance_test=det_cfg.variance_test,
            correlation_reference=det_cfg.correlation_reference,
            serial_correction=det_cfg.serial_correction,
            false_alarm_target=det_cfg.false_alarm_target,
            false_alarm_horizon=det_cfg.false_alarm_horizon,
            tail_fraction=det_cfg.tail_fraction,
        )
        out["m_d"][cv] = int(res.m_d)
        out["m_d_algorithm1"][cv] = int(res.m_d_algorithm1)
        out["tail"][cv] = None if res.tail is None else asdict(res.tail)
        out["n_e"][cv] = int(res.n_e)
        out["max_m"][cv] = int(res.max_m)
        out["rejection_rate"][cv] = float(res.rejection_rates.get("any", float("nan")))
        out["trace"][cv] = res.trace
    out["notes"] = notes
    out["nominal"] = nominal_info
    limit = int(det_cfg.max_m_d_windows) * int(det_cfg.n_d)
    over = {cv: out["m_d"][cv] for cv in CV_NAMES if out["m_d"][cv] > limit}
    if over:
        rates = "; ".join(
            f"{cv} M_D {m} (longest run of rejections {out['max_m'][cv]} instants, "
            f"{100 * out['rejection_rate'][cv]:.0f} % of the instants rejected)"
            for cv, m in over.items()
        )
        raise SagtwinError(
            f"calibrate: {rates} exceeds max_m_d_windows x n_d = {limit} instants: the nominal data "
            f"({test.source}{held_text(nominal_info)}) are not nominal for this model (a stop transient, "
            "a disturbance, or a poor fit: see 'sagtwin evaluate'); nothing stored. Prepare with stop "
            "margins, set calibration_data: test, or set m_d in detector.yaml"
        )
    meta_p = Path(tm.path) / "metadata.json"
    meta = json.loads(meta_p.read_text())
    keys = ("n_d", "alpha", "horizon_step", "m_d", "n_e", "m_d_algorithm1", "false_alarm_target")
    meta["detector"] = {k: out[k] for k in keys} | {
        "calibrated_on": test.source,
        "test_instants": len(test),
        "nominal": nominal_info,
    }
    # the settings the thresholds were calibrated with travel with the model (nodes, replay, soak)
    cfg_src = Path(config) if config is not None else default_config_path("detector.yaml")
    write_text_atomic(Path(tm.path) / DETECTOR_FILE, cfg_src.read_text(encoding="utf-8"))
    write_json_atomic(meta_p, meta, sort_keys=True)
    lines = [
        f"calibrated M_D on {test.source}{held_text(nominal_info)} ({n_nominal:,} nominal instants, "
        f"N_D={det_cfg.n_d}, alpha={det_cfg.alpha})"
    ]
    for cv in CV_NAMES:
        lines.append(
            f"  {cv}: M_D = {out['m_d'][cv]} (Algorithm 1 alone: {out['m_d_algorithm1'][cv]}; paper: "
            f"{out['paper_m_d'][cv]}), N_E = {out['n_e'][cv]}"
        )
        lines.extend("    " + line for line in str(out["trace"][cv]).splitlines())
    lines.extend(f"  note: {n}" for n in notes)
    lines.append(f"  stored in {meta_p} (the detector settings used: {Path(tm.path) / DETECTOR_FILE})")
    out["text"] = "\n".join(lines)
    return out


def run_scenario(
    name: str,
    model: str | os.PathLike[str],
    dataset: str | os.PathLike[str],
    json_out: str | os.PathLike[str] | None = None,
    plots: str | os.PathLike[str] | None = None,
    onset_fraction: float = 0.25,
    config: str | os.PathLike[str] | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """``sagtwin scenario NAME``: run one scenario in tracking mode and report detection."""
    if name not in SCENARIOS:
        raise SagtwinError(f"unknown scenario '{name}' (known: {', '.join(SCENARIOS)})")
    if not 0.0 < onset_fraction < 1.0:
        raise SagtwinError("--onset must be a fraction of the test set in (0, 1)")
    from sagtwin_ros.twin.model_dir import load_model

    t0 = time.perf_counter()
    tm = load_model(model)
    det_cfg, m_d, n_e = _detector_setup(tm, config)
    train, test = load_dataset(dataset, tm.default_limits)
    refs = references(tm, train, int(det_cfg.horizon_step), list(det_cfg.explanatory), det_cfg.error_mode)
    if name.startswith("physics_"):
        seg, onset_epoch = physics_segment(
            name, days=3.0, onset_day=1.5, seed=7, default_limits=tm.default_limits
        )
        onset = int(np.searchsorted(seg.epoch_s, onset_epoch))
    else:
        onset = int(len(test) * onset_fraction)
        seg = disturb(name, test, onset)
    onset_s = float(seg.epoch_s[onset] - seg.epoch_s[0])

    def log(msg: str) -> None:
        if progress:
            print(msg, flush=True)

    log(f"scenario {name}: {len(seg):,} instants, onset at {onset_s:.0f} s; M_D {m_d}")
    run = track(tm, seg, refs, det_cfg, m_d, n_e, retrain=True, log=log)
    events = run.events
    first: dict[str, float | None] = {}
    for cv in CV_NAMES:
        after = [e["t_s"] for e in events if e["cv"] == cv and e["t_s"] >= onset_s]
        first[cv] = (after[0] - onset_s) if after and name != "nominal" else None
    false_retrains = sum(1 for e in events if e["t_s"] < onset_s or name == "nominal")
    before_after: dict[str, Any] = {}
    accepted = [e for e in events if e.get("accepted")]
    for j, cv in enumerate(CV_NAMES):
        mine = [e["t_s"] for e in accepted if e["cv"] == cv and e["t_s"] >= onset_s]
        if not mine:
            continue
        t_first, t_last = mine[0], mine[-1]
        before_after[cv] = {
            "first_retrain_t_s": t_first,
            "last_retrain_t_s": t_last,
            "nominal_before_onset": error_summary(run.err[run.t_s < onset_s, j]),
            "before": error_summary(run.err[(run.t_s >= onset_s) & (run.t_s <= t_first), j]),
            "after": error_summary(run.err[run.t_s > t_first, j]),
            "after_last_retrain": error_summary(run.err[run.t_s > t_last, j]),
        }
    report: dict[str, Any] = {
        "scenario": name,
        "onset_s": onset_s,
        "retrain_events": events,
        "first_detection_delay_s": first,
        "false_retrains": int(false_retrains),
        "errors_before_after_retrain": before_after,
        "instants": int(len(run.t_s)),
        "m_d": m_d,
        "model_versions": run.model_versions,
        "elapsed_s": round(time.perf_counter() - t0, 1),
    }
    if json_out is not None:
        write_json_atomic(json_out, report)
    if plots is not None:
        from sagtwin_ros.twin.plots import figure3

        report["plot"] = str(figure3(run, onset_s, name, Path(plots)))
    lines = [f"scenario {name}: {report['instants']:,} instants tracked, onset at {onset_s / 3600:.2f} h"]
    for cv in CV_NAMES:
        d = first[cv]
        lines.append(
            f"  {cv}: M_D {m_d[cv]}, first detection delay " + ("none" if d is None else f"{d:.0f} s")
        )
    lines.append(
        f"  retrain requests {len(events)} (accepted {len(accepted)}), false retrains {false_retrains}"
    )
    for cv, ba in before_after.items():
        lines.append(
            f"  {cv} error after onset, before -> after the retrain: mean {ba['before']['mean']:+.3f} -> "
            f"{ba['after']['mean']:+.3f} %, std {ba['before']['std']:.3f} -> {ba['after']['std']:.3f} % "
            f"(nominal {ba['nominal_before_onset']['mean']:+.3f} / {ba['nominal_before_onset']['std']:.3f} %)"
            if ba["after"]["mean"] is not None and ba["before"]["mean"] is not None
            else f"  {cv}: -"
        )
    report["text"] = "\n".join(lines)
    return report
