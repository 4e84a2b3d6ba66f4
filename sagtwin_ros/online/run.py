"""The tracking loop: instants through the tracker and the detectors, retraining on demand.

Two entry points over the same parts (:class:`~sagtwin_ros.online.detection.DetectorBank`'s
hand-shake, :func:`~sagtwin_ros.online.retrain.retrain_narx`'s gate):

- :func:`run_tracking`: one instant at a time through :class:`MillModelTracker` (errors and N-step
  forecasts), exactly as the ROS graph does it (the graph's reference);
- :func:`track`: the batched fast path over a prepared segment (the errors of all instants from
  one model computed at once, recomputed after each swap; no forecasts). With ``swap_delay = 0``
  it gives the detections and retrains of :func:`run_tracking` (a test checks it). Scenarios,
  soaks and the detector peers call it.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from sagtwin_ros.online.detection import DetectorBank, RetrainRequest
from sagtwin_ros.online.instants import Instant
from sagtwin_ros.online.prediction_errors import error_stream
from sagtwin_ros.online.retrain import retrain_kwargs, retrain_narx
from sagtwin_ros.online.tracker import MillModelTracker, RetrainJob, TrackStep
from sagtwin_ros.signals import CV_NAMES
from sagtwin_ros.twin.dataset import Segment

if TYPE_CHECKING:
    from sagtwin_ros.twin.model_dir import TwinModel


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
    sensor_fault_instants: int = 0  # instants kept out of the detectors for a suspected sensor fault
    sensor_fault_first_s: dict[str, float] = field(default_factory=dict)  # "<signal> <kind>" -> s
    changes: list[dict[str, Any]] = field(default_factory=list)  # the CUSUM's located changes (epoch s)


def track(
    tm: TwinModel,
    seg: Segment,
    bank: DetectorBank,
    retrain: bool = True,
    log: Callable[[str], None] | None = None,
) -> TrackingRun:
    """The batched tracking run over a prepared segment: detect, retrain on demand, continue.

    The errors of the detector's horizon step from the live model are computed for the rest of the
    segment at once (:func:`~sagtwin_ros.online.prediction_errors.error_stream`) and fed to
    ``bank`` instant by instant until it asks for a retrain; the retrain (``retrain=False``: none,
    the request is only recorded) trains on the segment up to the detection, its outcome applies
    at once (``swap_delay = 0``), and the errors are recomputed from the next instant with the live
    model. Events are dicts (``cv``, ``t_s`` s since the segment's start, ``M``, the tests
    rejected, the p-values, and with ``retrain`` the gate's outcome).
    """
    det_cfg = bank.cfg
    horizon = int(det_cfg.horizon_step)
    narx = tm.narx
    twin = tm.twin(plant=narx, steps=horizon)
    start = 0
    measured = np.column_stack([seg.y, seg.u])  # the sensor-fault check's rows, once per segment
    t_all, e_all, m_all = [], [], []
    events: list[dict[str, Any]] = []
    versions = 1
    while True:
        es = error_stream(twin, seg, horizon, bank.names, start=start, mode=det_cfg.error_mode)
        if len(es.ks) == 0:
            break
        m = np.zeros((len(es.ks), 2), dtype=np.int64)
        fired: tuple[int, RetrainRequest] | None = None
        for i in range(len(es.ks)):
            k_i = int(es.ks[i])
            statuses, req = bank.update_values(
                k_i, es.err[i], es.expl[i], measured[k_i], float(seg.epoch_s[k_i])
            )
            m[i] = [s.m for s in statuses]
            if req is not None:
                fired = (i, req)
                break
        last = len(es.ks) if fired is None else fired[0] + 1
        t_all.append(es.t_s[:last])
        e_all.append(es.err[:last])
        m_all.append(m[:last])
        if fired is None:
            break
        i, req = fired
        cv, st = req.cv, req.status
        k = int(es.ks[i])
        ev: dict[str, Any] = {
            "cv": cv,
            "t_s": float(es.t_s[i]),
            "M": int(st.m),
            "request_reason": req.reason,
            "n_e": int(req.n_e),
            "tests_rejected": list(st.rejected),
            "p_values": {key: float(v) for key, v in st.p_values.items()},
        }
        if retrain:
            res = retrain_narx(narx, seg, k + 1, req.n_e, **retrain_kwargs(det_cfg), cv=cv)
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
        bank.outcome(bool(ev.get("accepted")))
        start = k + 1
    t = np.concatenate(t_all) if t_all else np.empty(0)
    return TrackingRun(
        t_s=t,
        err=np.concatenate(e_all) if e_all else np.empty((0, 2)),
        m=np.concatenate(m_all) if m_all else np.empty((0, 2), dtype=np.int64),
        m_d=np.array([bank.m_d[cv] for cv in CV_NAMES]),
        events=events,
        model_versions=versions,
        narx=narx,
        sensor_fault_instants=int(bank.sensor_blocked),
        sensor_fault_first_s=dict(bank.sensor_first),
        changes=list(bank.changes),
    )


@dataclass
class TrackingResult:
    """Per-instant outputs of :func:`run_tracking` (K instants processed)."""

    k: np.ndarray
    t_s: np.ndarray
    err: np.ndarray  # (K, 2) percent
    m: np.ndarray  # (K, 2)
    forecast: np.ndarray  # (K, N, 2), NaN where refused
    version: np.ndarray  # (K,)
    events: list[dict[str, Any]]
    validity: np.ndarray | None = None  # (K,) str: "" or the VALIDITY category of the instant


def event_dict(job: RetrainJob, version: int) -> dict[str, Any]:
    """A retrain job's outcome as a JSON-able dict (the RetrainEvent message's fields)."""
    res = job.result
    return {
        "job_id": job.job_id,
        "cv": job.cv,
        "reason": job.reason,
        "k_end": job.k_end,
        "k_apply": job.k_apply,
        "t_end_s": job.t_end_s,
        "accepted": bool(res.accepted),
        "message": res.reason,
        "live_rmse_pct": list(res.live_rmse_pct),
        "candidate_rmse_pct": list(res.candidate_rmse_pct),
        "model_version": version,
    }


def track_instant(
    tracker: MillModelTracker, bank: DetectorBank | None, inst: Instant, retrain: bool = True
) -> tuple[TrackStep, list[Any], dict[str, Any] | None]:
    """One instant through the tracker and the detectors (the body of :func:`run_tracking`):
    ``(step, detector statuses (empty without a bank), the retrain event it applied or None)``.
    With ``retrain=False`` a retrain request is refused at once (the model stays as it is)."""
    due = tracker.due(inst.t_s)
    if due is not None and due.result is None:
        tracker.train(due)
    step = tracker.update(inst)
    event = None
    if step.swapped is not None:
        event = event_dict(step.swapped, tracker.version)
        if bank is not None:
            bank.outcome(bool(step.swapped.result.accepted))
    statuses: list[Any] = []
    if bank is not None:
        # an instant outside the model's validity (a feed deficit, an upset recovery) is kept out
        # of the tests, as a dropout
        err = step.error_pct if not step.validity else np.full(2, np.nan)
        statuses, req = bank.update(step.k, err, step.instant.y, step.instant.u, step.t_s)
        if req is not None:
            job = tracker.schedule(req.cv, req.reason, req.k, req.n_e)[0] if retrain else None
            if job is None:
                bank.refused_now(req.cv)
            elif tracker.swap_delay == 0:
                tracker.train(job)
    return step, statuses, event


def run_tracking(
    tracker: MillModelTracker,
    bank: DetectorBank | None,
    instants: list[Instant],
    progress: Callable[[int], None] | None = None,
) -> TrackingResult:
    """Feed ``instants`` through tracker and detectors in one process (the graph's reference)."""
    ks, ts, errs, ms, fcs, vers, valid = [], [], [], [], [], [], []
    events: list[dict[str, Any]] = []
    n = tracker.steps
    for i, inst in enumerate(instants):
        step, statuses, event = track_instant(tracker, bank, inst)
        if event is not None:
            events.append(event)
        m = np.array([s.m for s in statuses]) if statuses else np.zeros(2, dtype=np.int64)
        ks.append(step.k)
        ts.append(step.t_s)
        errs.append(step.error_pct)
        ms.append(m)
        fcs.append(step.forecast.y if step.forecast is not None else np.full((n, 2), np.nan))
        vers.append(step.model_version)
        valid.append(step.validity)
        if progress is not None:
            progress(i)
    return TrackingResult(
        np.array(ks, dtype=np.int64),
        np.array(ts),
        np.array(errs).reshape(-1, 2),
        np.array(ms).reshape(-1, 2),
        np.array(fcs).reshape(-1, n, 2),
        np.array(vers),
        events,
        np.array(valid, dtype=object),
    )
