"""``supervisor`` node: y^LIM advised through the twin on a moving horizon (Eq. 1), or the
operator's held when the twin is not trustworthy (:mod:`sagtwin_ros.supervisor`).

A thin shell over :class:`~sagtwin_ros.supervisor.tracking.InstantSupervisor`, the code the
in-process closed loop runs (``sagtwin supervise``):

- configure: the model (``model_dir``), ``supervisor_config`` (default config/supervisor.yaml),
  the critical limits (``critical_limits``; else the file's; else the simulated ``plant``'s; else
  none and the ``no_critical_limits`` rule holds), the prediction intervals (fitted on the data
  set's test set, as ``sagtwin supervise`` does) and the advice's ceiling (from the training set);
- activate: subscribes ``process/sample`` (the instants, as every node builds them; the operator's
  y^LIM are each instant's logged ones, or the latched ``limits`` topic with
  ``operator_limits:=topic``), ``detector/status`` and
  ``retrain/events``; publishes ``supervisor/advice`` (SupervisorAdvice, one per instant) and
  ``advisory/limits`` (Limits, latched: the advice while advising, the operator's while holding
  or the hand-back's ramp up to them; published when it changes; what ``dcs_bridge`` writes to
  the DCS through its whitelist and ``write_enabled``), and ``/diagnostics`` (``supervisor:
  advice``: advising or holding and why).

Determinism: the advice after instant k is decided only once the detector's two statuses of k
have arrived (matched by stamp, ``wait_for_detector``), so a graph run gives the in-process
numbers. Statuses that do not come within ``detector_timeout_s`` (wall) make it hold (rule
``detector``). An accepted retrain (RetrainEvent) makes it load the live version of
``versions_dir`` (the model version store narx_plant writes) and hold for
``trust.hold_after_swap_s``; without a store it holds until restarted, and says why.

Respawn: the node tells the launcher the stamp of the last instant it published advice on (its
checkpoint). A respawned process rebuilds its history from the samples the source keeps, decides
the instants up to the checkpoint again without publishing them (nor waiting for their detector
statuses) and publishes from the next one: no instant's advice twice, none missing.
"""

from __future__ import annotations

import math
import time
from collections import deque
from typing import Any

import numpy as np

from sagtwin_msgs.msg import DetectorStatus, Limits, RetrainEvent, SupervisorAdvice
from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.nodes import common as c
from sagtwin_ros.nodes.inputs import LimitsInput, SampleInput
from sagtwin_ros.nodes.managed import ManagedNode
from sagtwin_ros.nodes.messages import limits_msg, set_stamp, stamp_s
from sagtwin_ros.signals import CV_NAMES
from sagtwin_ros.supervisor.tracking import DetectorView


class SupervisorNode(ManagedNode):
    """The supervisor node (see the module docstring): configure loads the model, the config, the
    intervals and the ceiling; activate subscribes the inputs and publishes the advice."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__("supervisor", **kwargs)
        d = c.declare
        self.model_dir = d(self, "model_dir", "runs/default/model", "model directory", read_only=True)
        self.dataset = d(
            self, "dataset", "runs/default/dataset", "the model's data set (intervals, ceiling)",
            read_only=True,
        )  # fmt: skip
        self.config_path = d(
            self, "supervisor_config", "", "supervisor YAML ('' = config/supervisor.yaml)", read_only=True
        )
        self.critical_param = d(
            self,
            "critical_limits",
            [0.0, 0.0],
            "the mill's critical limits [kPa, kW] ([0, 0] = supervisor.yaml's, else the plant's)",
            read_only=True,
        )
        self.plant = d(
            self,
            "plant",
            "",
            "a simulated plant whose critical limits are taken when none are set ('' = none)",
            read_only=True,
        )
        self.versions_dir = d(
            self, "versions_dir", "", "narx_plant's model version store, to follow retrains", read_only=True
        )
        self.wait_for_detector = d(
            self, "wait_for_detector", True, "decide after instant k only once its detector statuses came"
        )
        self.operator_source = d(
            self,
            "operator_limits",
            "measured",
            "the operator's y^LIM: measured (each instant's logged y^LIM: the DCS's operator setting) or "
            "topic (the latched limits topic)",
            read_only=True,
        )
        self.detector_timeout_s = d(
            self, "detector_timeout_s", 30.0, "wall s to wait for an instant's statuses before holding"
        )

    def configure(self) -> None:
        """Model, configuration, critical limits, intervals, ceiling; the inputs and publishers."""
        from sagtwin_ros.online import MillModelTracker, model_instant_s
        from sagtwin_ros.supervisor.config import load_supervisor_config
        from sagtwin_ros.supervisor.evaluation import calibrate_supervisor
        from sagtwin_ros.supervisor.optimiser import LimitSupervisor
        from sagtwin_ros.supervisor.tracking import InstantSupervisor
        from sagtwin_ros.twin.dataset import load_dataset
        from sagtwin_ros.twin.model_dir import load_model

        self.tm = tm = load_model(self.model_dir)
        cfg = load_supervisor_config(self.config_path or None)
        crit = np.asarray(self.critical_param, dtype=float)
        if crit.shape != (2,):
            raise SagtwinError(f"parameter critical_limits: expected [kPa, kW], got {crit.tolist()}")
        if crit.any():
            cfg = cfg.with_critical(crit)
        elif cfg.critical is None and self.plant:
            from sagtwin_ros.plant import load_plant

            cfg = cfg.with_critical(load_plant(self.plant).critical.as_array())
        if self.operator_source not in ("measured", "topic"):
            raise SagtwinError(f"parameter operator_limits: measured or topic, got {self.operator_source!r}")
        self.instant_s = model_instant_s(tm)
        self.intervals = None
        self.ceiling: dict[str, Any] = {}
        self.idle_reason = tm.closed_loop_reason
        if cfg.critical is not None and not self.idle_reason:
            train, test = load_dataset(self.dataset, tm.default_limits)
            cfg, self.intervals, self.ceiling, _ = calibrate_supervisor(tm, train, test, cfg)
        self.cfg = cfg
        self.sup = LimitSupervisor(tm.twin(steps=cfg.horizon_steps), cfg, self.intervals)
        # the supervisor's own view of the instants (history, validity, why no forecast); it never
        # retrains, it follows narx_plant's swaps
        self.tracker = MillModelTracker(tm, steps=1, swap_delay=0, instant_s=self.instant_s)
        self.core = InstantSupervisor(tm, self.sup, self.instant_s)
        self.pending: deque[tuple[Any, float]] = deque()  # (step, wall time it was queued)
        self.statuses: dict[float, dict[str, DetectorStatus]] = {}
        self.last_advice: SupervisorAdvice | None = None
        self._published_limits: tuple[float, float] | None = None
        self.counts = {
            "instants": 0, "advising": 0, "holding": 0, "decisions": 0, "swaps_followed": 0, "absorbed": 0,
        }  # fmt: skip
        # a respawned process rebuilds its state from the samples' history and publishes the advice
        # of the instants after the last one the dead process published (its checkpoint)
        self.resume_t = c.resumed_after(self, self.diag, "advice")
        self.rules: dict[str, int] = {}
        self.pub = self.create_lifecycle_publisher(SupervisorAdvice, c.SUPERVISOR_ADVICE, c.QOS_STREAM)
        self.pub_limits = self.create_lifecycle_publisher(Limits, c.ADVISORY_LIMITS, c.QOS_LATCHED)
        self.limits = LimitsInput(self, self.diag)
        step = c.guarded(self, self.diag, "advice", self._instant)
        self.input = SampleInput(
            self, self.diag, lambda insts: [step(i) for i in insts], counts=self.counts,
            instant_s=self.instant_s,
        )  # fmt: skip
        if self.idle_reason:
            self.get_logger().warning(f"no closed loop for this mill: {self.idle_reason}; holding")
        if cfg.critical is None:
            self.get_logger().warning("no critical limits set (critical_limits, supervisor.yaml): holding")

    def activate(self) -> None:
        if self.operator_source == "topic":
            self.limits.subscribe()
        self.create_subscription(
            DetectorStatus, c.DETECTOR_STATUS, c.guarded(self, self.diag, "input", self._on_status),
            c.QOS_STREAM,
        )  # fmt: skip
        self.create_subscription(
            RetrainEvent, c.RETRAIN_EVENTS, c.guarded(self, self.diag, "input", self._on_event), c.QOS_STREAM
        )
        self.input.subscribe()
        c.poll_timer(self, 0.05, c.guarded(self, self.diag, "advice", self._drain), "the held instants")
        c.wall_timer(self, 1.0, self._diag_tick)

    # ---- inputs --------------------------------------------------------------------------------
    def _instant(self, inst: Any) -> None:
        self.pending.append((self.tracker.update(inst), time.monotonic()))
        self._drain()

    def _on_status(self, msg: DetectorStatus) -> None:
        t = round(stamp_s(msg), 3)
        if self.pending and t < round(self.pending[0][0].t_s, 3) - 1e-6:
            return  # an instant decided already (a late status, or the history of a late joiner)
        self.statuses.setdefault(t, {})[msg.cv] = msg
        self._drain()

    def _on_event(self, msg: RetrainEvent) -> None:
        if not msg.accepted:
            return
        t = stamp_s(msg)
        if not self.versions_dir:
            self.core.model_note = (
                f"the mill model was retrained at {t:.0f} s (version {msg.model_version}) and this node "
                "has no versions_dir to load it from: holding until restarted with one"
            )
            self.diag.report("models", c.WARN, self.core.model_note)
            return
        from sagtwin_ros.twin.versions import VersionStore

        try:
            live = VersionStore(self.versions_dir, self.tm).load_live()
        except SagtwinError as exc:
            self.core.model_note = f"cannot load the retrained mill model: {exc}"
            self.diag.report("models", c.ERROR, self.core.model_note)
            return
        self.tracker.use_model(live.narx, live.version)
        self.core.follow(live.narx, live.version, t)
        self.core.model_note = ""
        self.counts["swaps_followed"] += 1
        self.diag.report("models", c.OK, f"following mill model version {live.version} from {t:.0f} s")

    # ---- decisions -----------------------------------------------------------------------------
    def _detector_view(self, t_s: float, waited_s: float) -> DetectorView | None:
        got = self.statuses.get(round(t_s, 3), {})
        replay = self.resume_t is not None and t_s <= self.resume_t + 1e-6
        if all(cv in got for cv in CV_NAMES):
            s = [got[cv] for cv in CV_NAMES]
            faults = ", ".join(f for m in s for f in m.sensor_faults)
            return DetectorView(
                (float(s[0].m), float(s[1].m)),
                (float(s[0].m_d), float(s[1].m_d)),
                any(m.retrain_pending for m in s),
                faults,
            )
        if not self.wait_for_detector or replay:  # (a replayed instant's statuses may be gone)
            return DetectorView()
        if waited_s < float(self.detector_timeout_s):
            return None  # wait
        return DetectorView(note=f"no status of instant {t_s:.0f} s within {self.detector_timeout_s:g} s")

    def _drain(self) -> None:
        while self.pending:
            step, since = self.pending[0]
            view = self._detector_view(step.t_s, time.monotonic() - since)
            if view is None:
                return
            self.pending.popleft()
            t = round(step.t_s, 3)
            for old in [k for k in self.statuses if k <= t]:
                del self.statuses[old]
            self._decide(step, view)

    def _decide(self, step: Any, view: Any) -> None:
        inst = step.instant
        measured = np.asarray(inst.values[8:10], dtype=float)
        operator = self.limits.lim if self.operator_source == "topic" else measured
        if operator is None or not np.isfinite(operator).all() or (np.asarray(operator) <= 0).any():
            return  # no y^LIM known at this instant: nothing to advise against (and no DCS write)
        seg = self.tracker.segment(step.k + 1)
        adv = self.core.update(step, seg, np.asarray(operator, dtype=float), view)
        self.counts["instants"] += 1
        self.counts["advising" if adv.advising else "holding"] += 1
        self.counts["decisions"] = self.sup.decisions
        if not adv.advising:
            self.rules[adv.hold_rule] = self.rules.get(adv.hold_rule, 0) + 1
        msg = SupervisorAdvice(
            limits=limits_msg(adv.limits),
            operator_limits=limits_msg(np.asarray(operator, dtype=float)),
            advising=bool(adv.advising),
            hold_rule=adv.hold_rule,
            hold_rules=list(adv.hold_rules),
            reason=adv.reason,
            decided=bool(adv.decided),
            predicted_gain_tph=float(adv.gain_tph),
            upper_max=[float(v) for v in np.nan_to_num(adv.upper_max, nan=math.nan)],
            evaluations=int(adv.evaluations),
            model_version=int(self.core.version),
        )
        set_stamp(msg, step.t_s)
        self.last_advice = msg
        lim = (round(float(adv.limits[0]), 6), round(float(adv.limits[1]), 6))
        if self.resume_t is not None and step.t_s <= self.resume_t + 1e-6:
            self.counts["absorbed"] += 1  # published by the process that died
            self._published_limits = lim
            return
        self.pub.publish(msg)
        if lim != self._published_limits:
            self.pub_limits.publish(limits_msg(adv.limits, adv.t_s))
            self._published_limits = lim
        c.checkpoint(t_s=step.t_s)

    def _diag_tick(self) -> None:
        a = self.last_advice
        if self.idle_reason:
            level, text = c.OK, f"holding: no closed loop for this mill ({self.idle_reason})"
        elif a is None:
            level, text = c.OK, "waiting for instants"
        elif a.advising:
            level, text = c.OK, f"advising: {a.reason}"
        else:
            level, text = c.WARN, f"holding the operator's y^LIM ({a.hold_rule}): {a.reason}"
        values: dict[str, Any] = {**self.counts, **{f"held {k}": v for k, v in self.rules.items()}}
        if a is not None:
            values["advice [kPa, kW]"] = [a.limits.bearing_pressure_limit_kpa, a.limits.motor_power_limit_kw]
        if self.ceiling:
            values["ceiling [kPa, kW]"] = np.round(self.ceiling["ceiling"], 1)
        values["waiting_instants"] = len(self.pending)
        self.diag.set("advice", level, text, values)
        self.diag.publish()


def main(args: list[str] | None = None) -> int:
    """Console entry point ``supervisor``."""
    return c.spin_node(SupervisorNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
