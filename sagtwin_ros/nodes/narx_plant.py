"""``narx_plant`` node: the mill model (NARX), its forecasts, the retrain service and model swaps,
beside a measured process.

It subscribes ``process/sample``, groups samples into
30-s instants (:class:`~sagtwin_ros.online.InstantBuilder`) and at every instant runs
:class:`~sagtwin_ros.online.MillModelTracker`: publishes the instant's one-step prediction error
(``prediction_error``) and the N-step closed-loop forecast (``forecast``). Serves ``retrain``
(Retrain): it returns at once; a worker thread trains the candidate while forecasting goes on, and
the outcome applies at the job's swap instant (``swap_delay`` instants after the detection). If
the job is not trained by then (faster than real time), the node holds that instant until it is:
no instant is dropped and the numbers do not depend on the speed. Outcomes go to
``retrain/events``; the live model's description to ``model_info`` (latched).

With ``detector_sync`` the node processes an instant only after the detector has reported on the
previous one (and, if that report asked for a retrain, after the request arrived), so detection,
retrain and swap instants are deterministic. The wait is bounded: after
``detector_sync_timeout_s`` without the report the node goes on without it and does not wait again
until the detector reports (a dead or respawning detector).

Degrade, never die: every instant gets its ``prediction_error`` message (the acknowledgement the
process node's flow control waits for). When there is no forecast its note says why
(``forecast [warming_up]: no forecast yet, warming up after a mill stop (12 of 60 instants)``;
categories in :data:`sagtwin_ros.online.NO_FORECAST`), and the forecasts resume by themselves
when enough valid instants have arrived. An error on an input is reported on ``/diagnostics`` and
the instant is acknowledged with the reason; the node goes on.

Versions and respawn: every accepted retrain is kept durably in the version store
``versions_dir`` (:mod:`sagtwin_ros.twin.versions`: saved when the candidate passes the gate, made
live at its swap instant, before any output of the new model). A process respawned by the
launcher reloads the live version and resumes after the last instant the dead process published
(its checkpoint, :func:`sagtwin_ros.nodes.common.resume_point`): it rebuilds its history from the
samples the source keeps (``process/sample`` is TRANSIENT_LOCAL), absorbs the instants already
published without publishing them again, and publishes the instants after them, so a crash costs
no instant as long as the source's history reaches back to the checkpoint.

Bad input: NaN/Inf/out-of-range fields, out-of-order or duplicated stamps and stale input give a
diagnostic on ``/diagnostics``; the sample (or field) is skipped, the forecast refused; no NaN
forecast is ever published. A sample stamped far ahead is held until later samples confirm it
(:class:`~sagtwin_ros.stamps.JumpGuard`), else dropped as a bad stamp; a detector status stamped
after the last instant published is ignored (it would end the detector_sync wait for good).

The twin's closed loop alone (what-if runs) is :mod:`sagtwin_ros.nodes.narx_plant_simulation`.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from typing import Any

from sagtwin_msgs.msg import (
    DetectorStatus,
    Forecast,
    ModelInfo,
    PredictionError,
    RetrainEvent,
)
from sagtwin_msgs.srv import Retrain
from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.nodes import common as c
from sagtwin_ros.nodes.inputs import SampleInput
from sagtwin_ros.nodes.managed import ManagedNode
from sagtwin_ros.nodes.messages import (
    cv_msg,
    forecast_msg,
    model_info_msg,
    mv_msg,
    set_stamp,
    stamp_s,
)
from sagtwin_ros.online import Instant, MillModelTracker, step_note
from sagtwin_ros.signals import CV_NAMES
from sagtwin_ros.twin.model_dir import load_model
from sagtwin_ros.twin.versions import VersionStore, crash_point


class NarxPlantNode(ManagedNode):
    """The mill model node (see the module docstring): configure loads the model (the live
    version of the store on a respawn) and the detector's settings, activate subscribes the
    samples and the detector, serves ``retrain`` and publishes ``model_info``."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__("narx_plant", **kwargs)
        self.model_dir = c.declare(self, "model_dir", "runs/default/model", "model directory", read_only=True)
        self.steps = c.declare(
            self, "steps", 0, "forecast horizon N, instants (0: the model's)", read_only=True
        )
        self.det_path = c.declare(
            self,
            "detector_config",
            "",
            "detector YAML ('' = the one calibrate stored in the model, else config/detector.yaml)",
            read_only=True,
        )
        self.swap_delay = c.declare(
            self, "swap_delay", 4, "instants from detection to model swap", read_only=True
        )
        self.detector_sync = c.declare(
            self, "detector_sync", True, "wait for the detector before each instant"
        )
        self.sync_timeout_s = c.declare(
            self, "detector_sync_timeout_s", 30.0, "give up waiting for it, s (wall)"
        )
        self.stale_s = c.declare(self, "stale_timeout_s", 120.0, "no sample for this long is stale, s (wall)")
        self._stale = False
        self.versions_dir = c.declare(
            self,
            "versions_dir",
            "",
            "model version store: every accepted retrain kept, and the live one ('' = none)",
            read_only=True,
        )
        self.resume_model = c.declare(
            self,
            "resume_model",
            "respawn",
            "respawn: a respawned process reloads the live version (the first starts a new lineage); "
            "always: the first process of a launch too",
            read_only=True,
        )

    def _intervals(self, steps: int) -> Any:
        """The forecast's prediction intervals stored by ``sagtwin calibrate`` (None: none, said)."""
        from sagtwin_ros.supervisor.intervals import ForecastIntervals

        stored = self.tm.metadata.get("intervals")
        why = ""
        if self.tracker.forecast_mode != "closed_loop":
            why = f"the forecast is {self.tracker.forecast_mode} (the intervals are the closed loop's)"
        elif stored is None:
            why = "none stored with the model (run sagtwin calibrate)"
        else:
            try:
                iv = ForecastIntervals.from_dict(stored, f"{self.tm.path}/metadata.json: intervals")
            except SagtwinError as exc:
                why = str(exc)
            else:
                if iv.steps >= steps:
                    return iv
                why = f"stored for {iv.steps} steps, the forecast has {steps}"
        self.diag.report("forecast", c.WARN, f"forecasts without prediction intervals: {why}")
        return None

    def configure(self) -> None:
        """The model (the live version of the store on a respawn), the tracker and the publishers."""
        from sagtwin_ros.online import model_detector_config

        resume_model, det_path, steps = self.resume_model, self.det_path, self.steps
        if resume_model not in ("respawn", "always"):
            raise SagtwinError(f"resume_model must be respawn or always, got {resume_model!r}")
        self.tm = load_model(self.model_dir)
        twin = self.tm.twin(steps=int(steps) or None)
        det_cfg = model_detector_config(self.tm, det_path or None)
        self.n_e = {
            cv: int(self.tm.metadata.get("detector", {}).get("n_e", {}).get(cv, 0) or 0) for cv in CV_NAMES
        }
        self.error_mode = det_cfg.error_mode
        resume = c.resume_point()
        self.resume_t: float | None = float(resume["t_s"]) if "t_s" in resume else None
        narx, version = self.tm.narx, 1
        self.store: VersionStore | None = None
        self.resume_note = ""
        if self.versions_dir:
            self.store = VersionStore(self.versions_dir, self.tm)
            if resume or resume_model == "always":
                live = self.store.load_live()
                narx, version, self.resume_note = live.narx, live.version, live.note
            else:
                self.store.start_lineage()
            self.store.prune_temporaries()
        elif resume:
            self.resume_note = "no versions_dir: a respawned process starts again from the initial model"
        self.tracker = MillModelTracker(
            self.tm,
            twin.steps,
            det_cfg.error_mode,
            self.swap_delay,
            narx=narx,
            version=version,
            next_job=int(resume.get("next_job", 1) or 1),
        )
        self.intervals = self._intervals(twin.steps)
        self.queue: deque[Instant] = deque()
        self.status_seen: dict[str, float] = {cv: -math.inf for cv in CV_NAMES}
        self.requests_expected: set[float] = set()
        self.requests_seen: set[float] = set()
        self.last_t: float | None = None
        self._wait_since: float | None = None
        self._lock = threading.Lock()
        self._workers: list[threading.Thread] = []
        self.counts = {
            "instants": 0,
            "forecasts": 0,
            "refused": 0,
            "samples": 0,
            "rejected": 0,
            "held": 0,
            "absorbed": 0,
            "errors": 0,
            "statuses_ignored": 0,
        }
        self.refused_by: dict[str, int] = {}
        self.outside: dict[str, int] = {}  # forecasts outside the model's validity, per category
        self._sync_lost_at: float | None = None  # instant whose detector report never came
        self._resumed_logged = False
        self.pub_info = self.create_lifecycle_publisher(ModelInfo, c.MODEL_INFO, c.QOS_LATCHED)
        self.pub_err = self.create_lifecycle_publisher(PredictionError, c.PREDICTION_ERROR, c.QOS_STREAM)
        self.pub_fc = self.create_lifecycle_publisher(Forecast, c.FORECAST, c.QOS_STREAM)
        self.pub_ev = self.create_lifecycle_publisher(RetrainEvent, c.RETRAIN_EVENTS, c.QOS_STREAM)
        self.input = SampleInput(
            self,
            self.diag,
            self._on_instants,
            counts=self.counts,
            report_bad=True,
            instant_s=self.tracker.instant_s,
        )
        if resume:
            where = f"after instant {self.resume_t:.0f} s" if self.resume_t is not None else "from the start"
            text = f"respawned: resuming {where} with model version {version}"
            self.get_logger().warning(text + (f" ({self.resume_note})" if self.resume_note else ""))
            self.diag.report("resume", c.WARN, text, {"note": self.resume_note})
        elif self.resume_note:
            self.get_logger().info(self.resume_note)

    def activate(self) -> None:
        self.input.subscribe()
        self.create_subscription(
            DetectorStatus,
            c.DETECTOR_STATUS,
            c.guarded(self, self.diag, "detector_sync", self._on_status),
            c.QOS_STREAM,
        )
        self.create_service(Retrain, c.RETRAIN_SERVICE, self._on_retrain)
        # with detector_sync, instants wait (queued, up to 60 s) until the detector is configured
        self.det_ready = c.GraphReady(self, ["detector"] if self.detector_sync else [], 60.0)
        c.poll_timer(self, 0.005, c.guarded(self, self.diag, "tracking", self._drain), "the held instants")
        self._publish_info("loaded")
        c.wall_timer(self, 1.0, self._diag_tick)

    def _on_instants(self, instants: list[Instant]) -> None:
        self.queue.extend(instants)
        self._drain()

    def _on_status(self, msg: DetectorStatus) -> None:
        t = stamp_s(msg)
        if self.last_t is not None and t > self.last_t + 1e-6:
            # the detector reports on the instants this node published: a status stamped later is
            # bogus, and as the newest one seen it would end the detector_sync wait for good
            self.counts["statuses_ignored"] += 1
            self.diag.report(
                "detector_sync",
                c.WARN,
                f"detector status stamped {t:.1f} s is after the last instant published "
                f"({self.last_t:.1f} s): ignored",
            )
            return
        if msg.cv in self.status_seen:
            self.status_seen[msg.cv] = max(self.status_seen[msg.cv], t)
        if msg.retrain_requested and (self.resume_t is None or t > self.resume_t + 1e-6):
            # (a request for an instant the dead process had published went to that process)
            self.requests_expected.add(round(t, 3))
        self._drain()

    def _on_retrain(self, req: Retrain.Request, resp: Retrain.Response) -> Retrain.Response:
        try:
            return self._retrain_request(req, resp)
        except Exception as exc:  # noqa: BLE001 - a bad request must not kill the node
            self.diag.report("retrain", c.ERROR, f"retrain request failed: {c.one_line(exc)}")
            resp.accepted, resp.message = False, f"the request failed: {c.one_line(exc)}"
            return resp

    def _retrain_request(self, req: Retrain.Request, resp: Retrain.Response) -> Retrain.Response:
        t = stamp_s(req)
        self.requests_seen.add(round(t, 3))
        with self._lock:
            k = self.tracker.index_of(t) if t > 0 else (self.tracker.next_k - 1)
            if k is None:
                resp.accepted, resp.message = False, f"instant {t:.1f} s is not in the kept history"
                return resp
            cv = req.cv if req.cv in CV_NAMES else CV_NAMES[0]
            n_e = int(req.m) or self.n_e.get(cv) or 240
            job, message = self.tracker.schedule(req.cv, req.reason, k, n_e)
        if job is not None and self.last_t is not None:
            c.checkpoint(t_s=self.last_t, next_job=self.tracker.next_job)
        resp.message = message
        if job is None:
            resp.accepted = False
            self.get_logger().info(f"retrain request refused: {message}")
            return resp
        resp.accepted, resp.job_id = True, job.job_id
        t_apply = job.t_end_s + (job.k_apply - job.k_end) * self.tracker.instant_s
        c.ns_to_stamp(c.seconds_to_ns(float(t_apply)), resp.effective)
        self.get_logger().info(
            f"retrain job {job.job_id} ({req.cv}: {req.reason}) applies at {t_apply:.0f} s"
        )
        w = threading.Thread(target=self._train, args=(job,), name=f"retrain-{job.job_id}", daemon=True)
        self._workers = [t for t in self._workers if t.is_alive()]
        self._workers.append(w)
        w.start()
        return resp

    def _train(self, job: Any) -> None:
        from sagtwin_ros.online import RetrainResult

        t0 = time.perf_counter()
        try:
            res = self.tracker.train(job, assign=False)
            if res.accepted and self.store is not None:
                # step 1 of the swap: the candidate is kept durably before its swap instant
                try:
                    self.store.save(
                        self.tracker.version + 1,
                        res.model,
                        job.job_id,
                        {"cv": job.cv, "reason": job.reason, "t_end_s": job.t_end_s},
                    )
                except SagtwinError as exc:
                    res = RetrainResult(
                        False,
                        f"the candidate passed the gate ({res.reason}) but could not be kept ({exc}): "
                        "the live model stays",
                        res.live_rmse_pct,
                        res.candidate_rmse_pct,
                    )
        except Exception as exc:  # noqa: BLE001 - a failed training must not kill the node
            res = RetrainResult(False, f"training failed: {c.one_line(exc)}", [], [])
        res.train_s = time.perf_counter() - t0
        job.result = res  # set last: the swap instant waits for it (and for the kept files)

    def _ready(self, inst: Instant) -> bool:
        """May ``inst`` be processed now (see detector_sync and the swap rule)?"""
        due = self.tracker.due(inst.t_s)
        if due is not None and due.result is None:
            return False
        if self.detector_sync and not (
            self.det_ready.ready() and self.det_ready.subscribed(self.pub_err, ["detector"])
        ):
            return False
        if not self.detector_sync or self.last_t is None:
            return True
        lt = self.last_t
        ok = all(seen >= lt - 1e-6 for seen in self.status_seen.values())
        if ok and round(lt, 3) in self.requests_expected and round(lt, 3) not in self.requests_seen:
            ok = False
        if self._sync_lost_at is not None:
            if min(self.status_seen.values()) > self._sync_lost_at + 1e-6:
                self._sync_lost_at = None  # the detector reports again: wait for it again
                self.diag.report("detector_sync", c.OK, "the detector reports again: detector_sync on")
            else:
                return True
        if ok:
            self._wait_since = None
            return True
        now = time.monotonic()
        if self._wait_since is None:
            self._wait_since = now
        if now - self._wait_since > self.sync_timeout_s:
            self.diag.report(
                "detector_sync",
                c.WARN,
                f"no detector status for instant {lt:.0f} s within {self.sync_timeout_s:g} s: going on "
                "without the detector until it reports again",
            )
            self._wait_since = None
            self._sync_lost_at = lt
            return True
        return False

    def _drain(self) -> None:
        while self.queue:
            inst = self.queue[0]
            if self.resume_t is not None and inst.t_s <= self.resume_t + 1e-6:
                # published by the process that died: into the history, not published again
                self.queue.popleft()
                with self._lock:
                    self.tracker.absorb(inst)
                self.counts["absorbed"] += 1
                continue
            if not self._ready(inst):
                due = self.tracker.due(inst.t_s)
                if due is not None and due.result is None:
                    self.counts["held"] += 1
                return
            self.queue.popleft()
            if self.resume_t is not None and not self._resumed_logged:
                self._resumed_logged = True
                self._log_resume(inst)
            due = self.tracker.due(inst.t_s)
            if due is not None and self.store is not None and due.result is not None and due.result.accepted:
                # step 2 of the swap: the new version is live before any of its outputs is published
                try:
                    self.store.set_live(self.tracker.version + 1, due.job_id)
                except SagtwinError as exc:
                    self.diag.report("versions", c.ERROR, f"cannot make the new version live: {exc}")
            try:
                with self._lock:
                    step = self.tracker.update(inst)
            except Exception as exc:  # noqa: BLE001 - degrade, never die: the instant is acknowledged
                self._publish_failed(inst, exc)
                continue
            if step.swapped is not None:
                crash_point("swap_applied")
            self._publish_step(step)
            if step.swapped is not None:
                crash_point("swap_published")
            c.checkpoint(t_s=step.t_s, next_job=self.tracker.next_job)

    def _log_resume(self, inst: Instant) -> None:
        gap = inst.t_s - float(self.resume_t or inst.t_s) - self.tracker.instant_s
        text = (
            f"resumed at instant {inst.t_s:.0f} s after absorbing {self.counts['absorbed']} instants of "
            "the source's history"
        )
        if gap > 1e-3:
            n = int(round(gap / self.tracker.instant_s))
            text += (
                f"; {n} instant(s) after the last published one ({self.resume_t:.0f} s) are lost: the "
                "source's history does not reach back that far (sample_history)"
            )
            self.diag.report("resume", c.WARN, text)
        else:
            self.diag.report("resume", c.OK, text)
        self.get_logger().info(text)

    def _publish_failed(self, inst: Instant, exc: BaseException) -> None:
        """Acknowledge an instant the tracker failed on: NaN errors and the reason."""
        self.counts["errors"] += 1
        self.counts["instants"] += 1
        self.counts["refused"] += 1
        self.refused_by["internal_error"] = self.refused_by.get("internal_error", 0) + 1
        why = f"internal error: {c.one_line(exc)}"
        self.diag.report("tracking", c.ERROR, f"instant {inst.t_s:.0f} s: {why}")
        e = PredictionError(
            horizon_step=1,
            mode=self.error_mode,
            bearing_pressure_pct=math.nan,
            motor_power_pct=math.nan,
            measured=cv_msg(inst.y, inst.t_s),
            measured_mv=mv_msg(inst.u, inst.t_s),
            model_version=self.tracker.version,
            note=step_note(why, "internal_error", why),
        )
        self.last_t = inst.t_s
        self.pub_err.publish(set_stamp(e, inst.t_s))
        c.checkpoint(t_s=inst.t_s, next_job=self.tracker.next_job)

    def _publish_step(self, step: Any) -> None:
        """Publish an instant's outputs: the retrain outcome that applies at it, the forecast, and
        last the prediction error (the acknowledgement; the caller then checkpoints it)."""
        self.last_t = step.t_s
        self.counts["instants"] += 1
        if step.swapped is not None:
            self._publish_event(step.swapped, step.t_s)
        inst = step.instant
        if step.forecast is None:
            self.counts["refused"] += 1
            reason = step.forecast_reason or "model"
            self.refused_by[reason] = self.refused_by.get(reason, 0) + 1
            if (
                reason != "warming_up"
                or self.tracker.next_k > self.tracker.twin.warmup + self.tracker.base + 1
            ):
                self.diag.report(
                    "forecast", c.WARN, f"no forecast at {step.t_s:.0f} s [{reason}]: {step.forecast_note}"
                )
        else:
            fc = step.forecast
            self.pub_fc.publish(
                forecast_msg(
                    step.t_s,
                    self.tracker.instant_s,
                    inst.y,
                    inst.u,
                    inst.sp,
                    fc.y,
                    fc.u,
                    fc.sp,
                    inst.lim,
                    step.model_version,
                    self.tracker.forecast_mode,
                    step.validity,
                    step.validity_note,
                    self.intervals,
                )
            )
            if step.validity:
                self.outside[step.validity] = self.outside.get(step.validity, 0) + 1
            self.counts["forecasts"] += 1
        e = PredictionError(
            horizon_step=1,
            mode=self.error_mode,
            bearing_pressure_pct=float(step.error_pct[0]),
            motor_power_pct=float(step.error_pct[1]),
            measured=cv_msg(inst.y, step.t_s),
            measured_mv=mv_msg(inst.u, step.t_s),
            model_version=step.model_version,
            note=step_note(step.note, step.forecast_reason, step.forecast_note),
            validity=step.validity,
        )
        self.pub_err.publish(set_stamp(e, step.t_s))

    def _publish_event(self, job: Any, t_s: float) -> None:
        res = job.result
        ev = RetrainEvent(
            job_id=job.job_id,
            cv=job.cv,
            reason=job.reason,
            instants=len(job.window) if job.window is not None else job.n_e,
            accepted=bool(res.accepted),
            message=res.reason,
            live_rmse_pct=[float(v) for v in res.live_rmse_pct],
            candidate_rmse_pct=[float(v) for v in res.candidate_rmse_pct],
            train_s=float(res.train_s),
            model_version=self.tracker.version,
        )
        c.ns_to_stamp(c.seconds_to_ns(job.t_end_s), ev.data_end)
        self.pub_ev.publish(set_stamp(ev, t_s))
        self.get_logger().info(
            f"retrain job {job.job_id} {'accepted' if res.accepted else 'refused'} at {t_s:.0f} s: "
            f"{res.reason}"
            f" (live {res.live_rmse_pct}, candidate {res.candidate_rmse_pct} %, {res.train_s:.2f} s)"
        )
        if res.accepted:
            self._publish_info(f"retrained ({job.cv}: {job.reason})")

    def _publish_info(self, reason: str) -> None:
        m = model_info_msg(self.tm, self.tracker.narx, self.tracker.version, reason)
        m.header.stamp = self.get_clock().now().to_msg()
        self.pub_info.publish(m)

    def _diag_tick(self) -> None:
        stale = time.monotonic() - self.input.last_wall > self.stale_s
        if stale != self._stale:  # said once per change: the operator sees when and for how long
            self._stale = stale
            if stale:
                self.get_logger().warning(f"tracking STALE: no sample for more than {self.stale_s:g} s")
            else:
                self.get_logger().info("tracking: samples again after the STALE period")
        self.diag.set(
            "tracking",
            c.STALE if stale else c.OK,
            f"no sample for more than {self.stale_s:g} s" if stale else "tracking",
            {
                **self.counts,
                **{f"no forecast: {k}": v for k, v in sorted(self.refused_by.items())},
                **{f"outside validity: {k}": v for k, v in sorted(self.outside.items())},
                "model_version": self.tracker.version,
                "queue": len(self.queue),
                "last_instant_s": "" if self.last_t is None else f"{self.last_t:.3f}",
            },
        )
        self.diag.publish()

    def close(self) -> None:
        """Wait briefly for running retrain workers (daemon threads) at shutdown."""
        for w in getattr(self, "_workers", []):
            w.join(timeout=2.0)


def main(args: list[str] | None = None) -> int:
    """Console entry point ``narx_plant``."""
    return c.spin_node(NarxPlantNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
