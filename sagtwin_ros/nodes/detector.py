"""``detector`` node: the disturbance detectors of both CVs on the prediction-error topic.

Subscribes ``prediction_error`` (PredictionError: the errors of an instant and its measured CVs
and MVs, the explanatory variables) and ``retrain/events``. Runs
:class:`~sagtwin_ros.tracking.DetectorBank` (four hypothesis tests per CV against the training
errors, counter M, threshold M_D from the model's calibration) and publishes one
``detector/status`` (DetectorStatus) per CV per instant. When M > M_D it calls narx_plant's
``retrain`` service (asynchronously; the executor never blocks).

Determinism: errors are handled in stamp order; while a request is unanswered, and from a
job's swap instant until its outcome (RetrainEvent) has arrived, later errors wait in a queue.
NaN errors (dropouts, refused forecasts) are skipped and counted, never a rejection.
"""

from __future__ import annotations

import math
import time
from collections import deque
from typing import Any

import numpy as np
from rclpy.node import Node

from sagtwin_msgs.msg import DetectorStatus, PredictionError, RetrainEvent
from sagtwin_msgs.srv import Retrain
from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.nodes import common as c
from sagtwin_ros.nodes.messages import cv_array, mv_array, set_stamp, stamp_s
from sagtwin_ros.tracking import CV_NAMES, detector_bank


class DetectorNode(Node):
    """The detector node (see the module docstring)."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__("detector", **kwargs)
        model_dir = c.declare(
            self, "model_dir", "runs/default/model", "calibrated model directory", read_only=True
        )
        dataset = c.declare(
            self, "dataset", "runs/default/dataset", "the model's training data set", read_only=True
        )
        cfg = c.declare(
            self,
            "detector_config",
            "",
            "detector YAML ('' = the one calibrate stored in the model, else config/detector.yaml)",
            read_only=True,
        )
        self.request_timeout_s = c.declare(
            self, "request_timeout_s", 10.0, "retrain service answer timeout, s"
        )
        from sagtwin_ros.twin.model_dir import load_model

        self.bank = detector_bank(load_model(model_dir), dataset, cfg)
        if int(self.bank.cfg.horizon_step) != 1:
            raise SagtwinError("the detector node takes the one-step errors (config horizon_step must be 1)")
        self.pub = self.create_publisher(DetectorStatus, c.DETECTOR_STATUS, c.QOS_STREAM)
        self.create_subscription(PredictionError, c.PREDICTION_ERROR, self._on_error, c.QOS_STREAM)
        self.create_subscription(RetrainEvent, c.RETRAIN_EVENTS, self._on_event, c.QOS_STREAM)
        self.client = self.create_client(Retrain, c.RETRAIN_SERVICE)
        self.diag = c.Diagnostics(self)
        self.queue: deque[PredictionError] = deque()
        self.last_t = -math.inf
        self.waiting: tuple[Any, float, str] | None = None  # (future, wall time, cv)
        self.jobs: dict[int, float] = {}  # job id -> swap instant (s) of accepted requests
        self.events: dict[int, RetrainEvent] = {}
        self.counts = {"instants": 0, "skipped": 0, "requests": 0, "refused": 0, "out_of_order": 0}
        c.wall_timer(self, 0.01, self._drain)
        c.wall_timer(self, 1.0, self._diag_tick)

    def _on_error(self, msg: PredictionError) -> None:
        t = stamp_s(msg)
        if t <= self.last_t or any(abs(stamp_s(q) - t) < 1e-6 for q in self.queue):
            self.counts["out_of_order"] += 1
            self.diag.report(
                "input", c.WARN, f"prediction error stamped {t:.1f} s is out of order or duplicated"
            )
            return
        self.queue.append(msg)
        self._drain()

    def _on_event(self, msg: RetrainEvent) -> None:
        self.events[int(msg.job_id)] = msg
        self._drain()

    def _blocked(self, t: float) -> bool:
        if self.waiting is not None:
            fut, since, cv = self.waiting
            if not fut.done():
                if time.monotonic() - since > self.request_timeout_s:
                    self.diag.report("retrain", c.ERROR, "retrain service did not answer: request dropped")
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
        for job_id, t_apply in sorted(self.jobs.items(), key=lambda kv: kv[1]):
            if t >= t_apply - 1e-6:
                ev = self.events.get(job_id)
                if ev is None:
                    return True
                self.bank.outcome(bool(ev.accepted))
                del self.jobs[job_id]
        return False

    def _drain(self) -> None:
        while self.queue:
            msg = self.queue[0]
            t = stamp_s(msg)
            if self._blocked(t):
                return
            self.queue.popleft()
            self._process(msg, t)

    def _process(self, msg: PredictionError, t: float) -> None:
        self.last_t = t
        err = np.array([msg.bearing_pressure_pct, msg.motor_power_pct], dtype=float)
        statuses, req = self.bank.update(0, err, cv_array(msg.measured), mv_array(msg.measured_mv))
        self.counts["instants"] += 1
        if not np.isfinite(err).all():
            self.counts["skipped"] += 1
        if req is not None:
            self.counts["requests"] += 1
            r = Retrain.Request(cv=req.cv, reason=req.reason, m=int(req.n_e))
            set_stamp(r, t)
            if not self.client.service_is_ready():
                self.diag.report("retrain", c.ERROR, "retrain service not available: request dropped")
                self.bank.refused_now(req.cv)
            else:
                self.waiting = (self.client.call_async(r), time.monotonic(), req.cv)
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
            )
            self.pub.publish(set_stamp(out, t))

    def _diag_tick(self) -> None:
        self.diag.set(
            "detectors",
            c.OK,
            "waiting for a retrain outcome" if self.jobs or self.waiting else "monitoring",
            {**self.counts, **{f"M_D {cv}": self.bank.m_d[cv] for cv in CV_NAMES}},
        )
        self.diag.publish()


def main(args: list[str] | None = None) -> int:
    """Console entry point ``detector``."""
    return c.spin_node(DetectorNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
