"""``detector`` node: the disturbance detectors of both CVs on the prediction-error topic.

Subscribes ``prediction_error`` (PredictionError: the errors of an instant and its measured CVs
and MVs, the explanatory variables) and ``retrain/events``. Runs
:class:`~sagtwin_ros.online.DetectorBank` (four hypothesis tests per CV against the training
errors, counter M, threshold M_D from the model's calibration) and publishes one
``detector/status`` (DetectorStatus) per CV per instant. When M > M_D it calls narx_plant's
``retrain`` service (asynchronously; the executor never blocks).

Determinism: errors are handled in stamp order; while a request is unanswered, and from a
job's swap instant until its outcome (RetrainEvent) has arrived, later errors wait in a queue.
An error stamped far ahead (more than ``stamp_jump_periods`` instants) is held until
``stamp_confirm`` later ones confirm it, else dropped as a bad stamp
(:class:`~sagtwin_ros.stamps.JumpGuard`); narx_plant's periodic status naming that instant (or a
later one) as its last confirms it at once, since with detector_sync it sends no later error
before the report.
NaN errors (dropouts, refused forecasts) are skipped and counted, never a rejection.

Sensor faults: the measured CVs and MVs of every error are checked first
(:mod:`sagtwin_ros.detector.sensor_faults`, key ``sensor_faults`` of the detector config). While a
fault is suspected the instant is skipped (no test, no retrain), every status names the fault
(``sensor_faults``) and each change of the suspicions is said on ``/diagnostics``
(``detector: sensor_faults``).

Never waits forever: an unanswered request is dropped after ``request_timeout_s``; a job whose
outcome does not come within ``outcome_timeout_s`` of its swap instant, or whose ``narx_plant``
was respawned meanwhile (the job died with it: a new process id on its ``process`` status), is
dropped with a diagnostic and the detectors that asked for it reset. An error on an input is
reported and the instant's statuses are published as skipped (``narx_plant`` waits for them).

Respawn: the node tells the launcher the stamp of the last instant it reported on (its
checkpoint). A respawned process rebuilds its windows and counters from the prediction errors and
retrain events ``narx_plant`` keeps (TRANSIENT_LOCAL, the last 1000): the errors up to the
checkpoint are taken without publishing anything (a retrain they would ask for counts as asked),
the later ones are reported as usual.
"""

from __future__ import annotations

import math
import time
from collections import deque
from typing import Any

import numpy as np

from sagtwin_msgs.msg import DetectorStatus, PredictionError, RetrainEvent
from sagtwin_msgs.srv import Retrain
from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.nodes import common as c
from sagtwin_ros.nodes.managed import ManagedNode
from sagtwin_ros.nodes.messages import cv_array, mv_array, set_stamp, stamp_s
from sagtwin_ros.online import load_detector_bank, model_instant_s
from sagtwin_ros.signals import CV_NAMES
from sagtwin_ros.stamps import JumpGuard, StampVerdict


class DetectorNode(ManagedNode):
    """The detector node (see the module docstring): configure loads the model and the detectors'
    references (the training errors) and M_D, activate subscribes the errors and the outcomes."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__("detector", **kwargs)
        self.model_dir = c.declare(
            self, "model_dir", "runs/default/model", "calibrated model directory", read_only=True
        )
        self.dataset = c.declare(
            self, "dataset", "runs/default/dataset", "the model's training data set", read_only=True
        )
        self.detector_config = c.declare(
            self,
            "detector_config",
            "",
            "detector YAML ('' = the one calibrate stored in the model, else config/detector.yaml)",
            read_only=True,
        )
        self.request_timeout_s = c.declare(
            self, "request_timeout_s", 10.0, "retrain service answer timeout, s"
        )
        self.outcome_timeout_s = c.declare(
            self,
            "outcome_timeout_s",
            60.0,
            "wall s to wait, once at a job's swap instant, for its outcome before dropping the job",
        )
        self.jump = c.declare_stamp_guard(self, "instants", "prediction errors")

    def configure(self) -> None:
        """The detector bank (references, M_D), the stamp guard, the resume point, the publisher."""
        from sagtwin_ros.twin.model_dir import load_model

        jump, confirm = self.jump
        tm = load_model(self.model_dir)
        self.bank = load_detector_bank(tm, self.dataset, self.detector_config)
        self.guard: JumpGuard[PredictionError] = JumpGuard(
            model_instant_s(tm), jump_periods=jump, confirm=confirm, what="prediction error"
        )
        if int(self.bank.cfg.horizon_step) != 1:
            raise SagtwinError("the detector node takes the one-step errors (config horizon_step must be 1)")
        self.pub = self.create_lifecycle_publisher(DetectorStatus, c.DETECTOR_STATUS, c.QOS_STREAM)
        self.queue: deque[PredictionError] = deque()
        self.last_t = -math.inf
        # a request in flight: [future (None until sent), wall time, cv, request]
        self.waiting: list[Any] | None = None
        self.jobs: dict[int, float] = {}  # job id -> swap instant (s) of accepted requests
        self._blocked_since: dict[int, float] = {}  # job id -> wall time its outcome became due
        self.events: dict[int, RetrainEvent] = {}  # outcomes not applied yet
        self.counts = {
            "instants": 0,
            "skipped": 0,
            "requests": 0,
            "refused": 0,
            "out_of_order": 0,
            "absorbed": 0,
            "dropped_jobs": 0,
            "errors": 0,
            "sensor_blocked": 0,
            "outside_validity": 0,
            **dict.fromkeys(c.STAMP_COUNT_KEYS.values(), 0),
        }
        resume = c.resume_point()
        self.resume_t: float | None = float(resume["t_s"]) if "t_s" in resume else None
        # the counters beyond the windows as the previous process left them (see DetectorBank.state)
        self._resume_state: Any = resume.get("bank") if self.resume_t is not None else None
        self._hold_until: float | None = None  # a respawned process: let the history arrive first
        self._faults_said: list[str] = []  # the suspected sensor faults last said on /diagnostics
        if self.resume_t is not None:
            text = f"respawned: resuming after instant {self.resume_t:.0f} s (rebuilding from the history)"
            self.get_logger().warning(text)
            self.diag.report("resume", c.WARN, text)

    def activate(self) -> None:
        self.create_subscription(
            PredictionError,
            c.PREDICTION_ERROR,
            c.guarded(self, self.diag, "input", self._on_error),
            c.QOS_STREAM,
        )
        self.create_subscription(
            RetrainEvent, c.RETRAIN_EVENTS, c.guarded(self, self.diag, "input", self._on_event), c.QOS_STREAM
        )
        self.client = self.create_client(Retrain, c.RETRAIN_SERVICE)
        self.peers = c.PeerWatchdog(
            self,
            ["narx_plant"],
            30.0,
            diag=self.diag,
            on_restart=self._restarted,
            on_status=c.guarded(self, self.diag, "input", self._peer_status),
        )
        c.poll_timer(self, 0.01, c.guarded(self, self.diag, "detectors", self._drain), "the held errors")
        c.wall_timer(self, 1.0, self._diag_tick)

    def _on_error(self, msg: PredictionError) -> None:
        self._guarded(self.guard.update(stamp_s(msg), msg))

    def _peer_status(self, peer: str, task: str, values: dict[str, str]) -> None:
        """narx_plant's periodic status says which instant it has published last: a jump of the
        prediction errors up to there is real (with detector_sync narx_plant waits for the report
        on it and sends no later error to confirm it)."""
        if not (peer == "narx_plant" and task == "tracking" and self.guard.candidates):
            return
        try:
            t = float(values.get("last_instant_s", ""))
        except ValueError:
            return
        if math.isfinite(t):
            self._guarded(self.guard.vouch(t))

    def _guarded(self, g: StampVerdict[PredictionError]) -> None:
        if g.events:
            self.counts.update(c.stamp_counts(self.guard.counts))
            for text in g.events:
                self.diag.report("input", c.WARN, text, {"held": self.guard.n_held, **self.guard.counts})
        for t, m in g.take:
            self._take(m, t)

    def _take(self, msg: PredictionError, t: float) -> None:
        """One prediction error the stamp guard passed on: into the queue, in stamp order."""
        if t <= self.last_t or any(abs(stamp_s(q) - t) < 1e-6 for q in self.queue):
            self.counts["out_of_order"] += 1
            self.diag.report(
                "input", c.WARN, f"prediction error stamped {t:.1f} s is out of order or duplicated"
            )
            return
        if self.resume_t is not None and self._hold_until is None:
            self._hold_until = time.monotonic() + 1.0  # the retrain events of the history too
        self.queue.append(msg)
        self._drain()

    def _on_event(self, msg: RetrainEvent) -> None:
        self.events[int(msg.job_id)] = msg
        self._drain()

    def _restarted(self, peer: str, old_pid: str, new_pid: str) -> None:
        """narx_plant was respawned: the jobs it had not answered died with it."""
        if self.waiting is not None and self.waiting[0] is not None and not self.waiting[0].done():
            self.waiting[0] = None  # sent to the dead process: send it again to the new one
            self.waiting[1] = time.monotonic()
            self.diag.report(
                "retrain", c.WARN, "narx_plant was respawned: the unanswered request is sent again"
            )
        for job_id in [j for j in self.jobs if j not in self.events]:
            self._drop_job(job_id, f"it died with narx_plant (respawned: pid {old_pid} -> {new_pid})")

    def _drop_job(self, job_id: int, why: str) -> None:
        self.jobs.pop(job_id, None)
        self._blocked_since.pop(job_id, None)
        self.bank.outcome(False)
        self.counts["dropped_jobs"] += 1
        text = f"retrain job {job_id} dropped: {why}; its outcome will never come, the detectors reset"
        self.get_logger().warning(text)
        self.diag.report("retrain", c.WARN, text)

    def _apply_outcomes(self, t: float) -> None:
        """Apply every outcome that applies at or before instant ``t`` (in swap-instant order)."""
        for job_id, ev in sorted(self.events.items(), key=lambda kv: stamp_s(kv[1])):
            if stamp_s(ev) > t + 1e-6:
                break
            self.bank.outcome(bool(ev.accepted))
            del self.events[job_id]
            self.jobs.pop(job_id, None)
            self._blocked_since.pop(job_id, None)

    def _blocked(self, t: float) -> bool:
        if self.waiting is not None:
            fut, since, cv, request = self.waiting
            if fut is None and self.client.service_is_ready():
                fut = self.waiting[0] = self.client.call_async(request)
            if fut is None or not fut.done():
                if time.monotonic() - since > self.request_timeout_s:
                    what = "did not answer" if fut is not None else "is not available"
                    self.diag.report("retrain", c.ERROR, f"the retrain service {what}: request dropped")
                    if fut is not None:
                        self.client.remove_pending_request(fut)
                    self.bank.refused_now(cv)
                    self.waiting = None
                    return False
                return True
            self.waiting = None
            resp = fut.result()
            if resp.accepted:
                self.jobs[int(resp.job_id)] = c.stamp_to_ns(resp.effective) / 1e9
            else:
                self.counts["refused"] += 1
                self.bank.refused_now(cv)
                self.get_logger().info(f"retrain request refused: {resp.message}")
        self._apply_outcomes(t)
        now = time.monotonic()
        for job_id, t_apply in sorted(self.jobs.items(), key=lambda kv: kv[1]):
            if t >= t_apply - 1e-6:
                since = self._blocked_since.setdefault(job_id, now)
                if now - since > self.outcome_timeout_s:
                    self._drop_job(job_id, f"no outcome {self.outcome_timeout_s:g} s after its swap instant")
                    continue
                return True
        return False

    def _drain(self) -> None:
        if self._hold_until is not None and time.monotonic() < self._hold_until:
            return
        while self.queue:
            msg = self.queue[0]
            t = stamp_s(msg)
            if self.resume_t is not None and t <= self.resume_t + 1e-6:
                self.queue.popleft()
                self._absorb(msg, t)
                continue
            if self._blocked(t):
                return
            self.queue.popleft()
            if self._resume_state is not None:
                self._restore_state()
            try:
                self._process(msg, t)
            except Exception as exc:  # noqa: BLE001 - degrade: the instant is reported as skipped
                self.counts["errors"] += 1
                self.diag.report("detectors", c.ERROR, f"instant {t:.0f} s skipped: {c.one_line(exc)}")
                self._publish_skipped(t, msg)
            c.checkpoint(t_s=t, bank=self.bank.state())

    def _restore_state(self) -> None:
        """After the history is absorbed: M, the CUSUMs and the held requests as the previous
        process left them (its window-independent state), before the first new instant."""
        state, self._resume_state = self._resume_state, None
        try:
            self.bank.restore(state)
        except SagtwinError as exc:
            self.diag.report("resume", c.WARN, f"the previous process's counters not restored: {exc}")

    def _absorb(self, msg: PredictionError, t: float) -> None:
        """An instant the previous process reported on: into the windows, nothing published."""
        self.last_t = t
        self._apply_outcomes(t)
        err = _tested_errors(msg)
        _, req = self.bank.update(0, err, cv_array(msg.measured), mv_array(msg.measured_mv), t)
        if req is not None and not any(stamp_s(ev) > t for ev in self.events.values()):
            self.bank.refused_now(req.cv)  # asked by the previous process; no outcome in the history
        self.counts["absorbed"] += 1

    def _publish_skipped(self, t: float, msg: PredictionError) -> None:
        for cv in CV_NAMES:
            d = self.bank.detectors[cv]
            out = DetectorStatus(
                cv=cv,
                m=0,
                m_d=int(self.bank.m_d[cv]),
                error_pct=math.nan,
                p_correlation=math.nan,
                p_pdf=math.nan,
                p_variance=math.nan,
                p_mean=math.nan,
                retrain_pending=bool(getattr(d, "retrain_pending", False)),
                skipped=True,
                **self._cusum_fields(cv),
            )
            self.pub.publish(set_stamp(out, t))

    def _report_sensor_faults(self, t: float, faults: list[str]) -> None:
        """Say on ``/diagnostics`` when the suspected sensor faults change (each is also in every
        status while it holds)."""
        self.counts["sensor_blocked"] = int(self.bank.sensor_blocked)
        keys = sorted(f.split(":", 1)[0] for f in faults)
        if keys == self._faults_said:
            return
        self._faults_said = keys
        if faults:
            self.diag.report(
                "sensor_faults",
                c.WARN,
                f"suspected sensor fault(s) at {t:.0f} s, kept out of the tests and of retraining: "
                + "; ".join(faults),
            )
        else:
            self.diag.report("sensor_faults", c.OK, f"no sensor fault suspected any more at {t:.0f} s")

    def _process(self, msg: PredictionError, t: float) -> None:
        self.last_t = t
        err = _tested_errors(msg)
        if msg.validity:
            self.counts["outside_validity"] += 1
        statuses, req = self.bank.update(0, err, cv_array(msg.measured), mv_array(msg.measured_mv), t)
        self.counts["instants"] += 1
        if not np.isfinite(err).all():
            self.counts["skipped"] += 1
        faults = [f"{f.signal} {f.kind}: {f.detail}" for f in self.bank.sensor_faults]
        self._report_sensor_faults(t, faults)
        if req is not None:
            self.counts["requests"] += 1
            r = Retrain.Request(cv=req.cv, reason=req.reason, m=int(req.n_e))
            set_stamp(r, t)
            # sent now, or as soon as the service is there (a respawning narx_plant), within the timeout
            fut = self.client.call_async(r) if self.client.service_is_ready() else None
            self.waiting = [fut, time.monotonic(), req.cv, r]
            self.get_logger().info(f"retrain requested for {req.cv} at {t:.0f} s: {req.reason}")
        for cv, st, e in zip(CV_NAMES, statuses, err, strict=True):
            out = DetectorStatus(
                cv=cv,
                m=int(st.m),
                m_d=int(st.m_d),
                error_pct=float(e),
                p_correlation=float(st.p_correlation),
                p_pdf=float(st.p_pdf),
                p_variance=float(st.p_variance),
                p_mean=float(st.p_mean),
                tests_rejected=list(st.rejected),
                retrain_requested=bool(req is not None and req.cv == cv and self.waiting is not None),
                retrain_pending=bool(st.retrain_pending),
                insufficient_data=bool(st.insufficient),
                skipped=bool(st.skipped),
                valid_samples=int(st.n_valid),
                nan_count=int(st.n_nan),
                sensor_faults=faults,
                **self._cusum_fields(cv),
            )
            self.pub.publish(set_stamp(out, t))

    def _cusum_fields(self, cv: str) -> dict[str, Any]:
        """The CUSUM's fields of a DetectorStatus (NaN and False when it is off)."""
        cu = self.bank.cusum_status.get(cv)
        if cu is None:
            return {"cusum": math.nan, "cusum_h": math.nan}
        located = bool(self.bank.located(cv))
        return {
            "cusum": float(cu.statistic),
            "cusum_h": float(cu.h),
            "change_located": located,
            "instants_since_change": int(cu.since) if located else 0,
        }

    def _diag_tick(self) -> None:
        self.diag.set(
            "detectors",
            c.OK,
            "waiting for a retrain outcome" if self.jobs or self.waiting else "monitoring",
            {
                **self.counts,
                **{f"M_D {cv}": self.bank.m_d[cv] for cv in CV_NAMES},
                **{f"CUSUM h {cv}": f"{d.h:.3f}" for cv, d in self.bank.cusums.items()},
                "changes_located": len(self.bank.changes),
                "last_instant_s": f"{self.last_t:.3f}" if math.isfinite(self.last_t) else "",
            },
        )
        self.diag.publish()


def _tested_errors(msg: PredictionError) -> np.ndarray:
    """The errors of an instant the tests take: NaN (skipped, as a dropout) for an instant outside
    the model's validity (``validity``: a feed deficit, an upset recovery)."""
    if msg.validity:
        return np.full(2, np.nan)
    return np.array([msg.bearing_pressure_pct, msg.motor_power_pct], dtype=float)


def main(args: list[str] | None = None) -> int:
    """Console entry point ``detector``."""
    return c.spin_node(DetectorNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
