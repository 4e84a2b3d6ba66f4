"""``expert`` node: the fuzzy (Sugeno) model of the plant's expert control system.

Simulation mode (:class:`~sagtwin_ros.online.simulation.ExpertHop`): it drives the twin's closed loop.
Once the graph is up it publishes the setpoints of the first instant; then, each time it has
both the CVs (``cv``) and the MVs (``mv``) of instant ``t_i``, it publishes the setpoints of
``t_{i+1}`` on ``setpoints``. y^LIM comes from the ``limits`` parameter ([kPa, kW], changeable
live with ``ros2 param set``) and from the latched ``limits`` topic (the latest of the two wins).

Tracking mode (:class:`~sagtwin_ros.online.ExpertTracker`): from the measured instants
(``process/sample``) it proposes the setpoints of the next instant, as the real expert would, and
publishes them on ``setpoints``; the agreement with the setpoints the plant then applied is
reported on ``/diagnostics``. A respawned process rebuilds its window from the samples the source
keeps and publishes the setpoints after the last ones the dead process published (its checkpoint
with the launcher), so the instants it was down are made up.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
from rcl_interfaces.msg import SetParametersResult
from rclpy.node import Node

from sagtwin_msgs.msg import ControlledVariables, Limits, ManipulatedVariables, Setpoints
from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.nodes import common as c
from sagtwin_ros.nodes.inputs import SampleInput
from sagtwin_ros.nodes.messages import cv_array, limits_array, mv_array, sp_msg, stamp_s
from sagtwin_ros.online import ExpertTracker
from sagtwin_ros.signals import RANGES


class ExpertNode(Node):
    """The expert model node (see the module docstring)."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__("expert", **kwargs)
        self.mode = c.declare(self, "mode", "tracking", "tracking or simulation", read_only=True)
        model_dir = c.declare(self, "model_dir", "runs/default/model", "model directory", read_only=True)
        self.diag = c.Diagnostics(self)
        self.finished = False
        self.pub = self.create_publisher(Setpoints, c.SETPOINTS, c.QOS_STREAM)
        self.lim: np.ndarray | None = None
        self.create_subscription(Limits, c.LIMITS, self._on_limits, c.QOS_LATCHED)
        if self.mode == "simulation":
            self._init_simulation(model_dir)
        elif self.mode == "tracking":
            self._init_tracking(model_dir)
        else:
            raise SagtwinError(f"mode must be tracking or simulation, got {self.mode!r}")
        c.wall_timer(self, 1.0, self._diag_tick)

    # ---- y^LIM -----------------------------------------------------------------------------------
    def _check_limits(self, lim: np.ndarray) -> str:
        if lim.shape != (2,) or not np.isfinite(lim).all() or (lim <= 0).any():
            return f"limits must be two positive finite numbers [kPa, kW], got {lim.tolist()}"
        hi = np.array([RANGES["bp_limit_kpa"][1], RANGES["power_limit_kw"][1]])
        if (lim > hi).any():  # the plausibility ranges every measured limit is checked against
            return f"limits {lim.tolist()} [kPa, kW] are above the plausible {hi.tolist()}"
        return ""

    def _on_limits(self, msg: Limits) -> None:
        lim = limits_array(msg)
        bad = self._check_limits(lim)
        if bad:
            self.diag.report("limits", c.WARN, f"limits message ignored: {bad}")
            return
        self.lim = lim
        self.get_logger().info(f"y^LIM from topic: {lim[0]:.0f} kPa, {lim[1]:.0f} kW")

    def _on_params(self, params: list[Any]) -> SetParametersResult:
        for prm in params:
            if prm.name == "limits":
                lim = np.asarray(prm.value, dtype=float)
                bad = self._check_limits(lim) if lim.size else ""
                if bad:
                    return SetParametersResult(successful=False, reason=bad)
                if lim.size:
                    self.lim = lim
                    self.get_logger().info(f"y^LIM from parameter: {lim[0]:.0f} kPa, {lim[1]:.0f} kW")
        return SetParametersResult(successful=True)

    # ---- simulation ------------------------------------------------------------------------------
    def _init_simulation(self, model_dir: str) -> None:
        from sagtwin_ros.nodes.simulation import sim_setup
        from sagtwin_ros.online import ExpertHop

        self.tm, self.twin, self.start, self.n_steps = sim_setup(self, model_dir)
        lim = c.declare(self, "limits", [0.0, 0.0], "y^LIM [kPa, kW]; [0, 0] = the data set's at the start")
        self.wait_for = [
            n for n in c.declare(self, "wait_for", [""], "nodes to wait for before starting") if n
        ]
        self.settle_s = c.declare(self, "settle_s", 1.0, "extra wait after the graph is up, s (wall)")
        self.lim = self.start.lim.copy() if not any(lim) else np.asarray(lim, dtype=float)
        bad = self._check_limits(self.lim)
        if bad:
            raise SagtwinError(f"parameter limits: {bad}")
        self.add_on_set_parameters_callback(self._on_params)
        self.hop = ExpertHop(self.twin, self.start.start, self.n_steps)
        self.i = 0
        self.cv: dict[float, np.ndarray] = {}
        self.mv: dict[float, np.ndarray] = {}
        self._up_at: float | None = None
        self._created = time.monotonic()
        self.started = False
        self.create_subscription(ControlledVariables, c.CV, self._on_cv, c.QOS_STREAM)
        self.create_subscription(ManipulatedVariables, c.MV, self._on_mv, c.QOS_STREAM)
        self.ready = c.GraphReady(self, self.wait_for)
        self._start_timer = c.wall_timer(self, 0.05, self._try_start)

    def _t(self, i: int) -> float:
        return self.start.t0_s + i * self.start.dt_s

    def _try_start(self) -> None:
        if self.started:
            return
        if not self.ready.ready():
            return
        if not self.ready.subscribed(self.pub, ("regulatory", "recorder")):
            return
        now = time.monotonic()
        if self._up_at is None:
            self._up_at = now
        if now - self._up_at < self.settle_s:
            return
        self.started = True
        self._start_timer.cancel()
        self.get_logger().info(f"simulation: {self.n_steps} steps from {self._t(0):.0f} s")
        self._propose()

    def _propose(self) -> None:
        assert self.lim is not None
        sp = self.hop.propose(self.lim)
        self.pub.publish(sp_msg(sp, self._t(self.i)))

    def _on_cv(self, msg: ControlledVariables) -> None:
        self.cv[round(stamp_s(msg), 3)] = cv_array(msg)
        self._advance()

    def _on_mv(self, msg: ManipulatedVariables) -> None:
        self.mv[round(stamp_s(msg), 3)] = mv_array(msg)
        self._advance()

    def _advance(self) -> None:
        key = round(self._t(self.i), 3)
        if self.finished or key not in self.cv or key not in self.mv:
            return
        y, u = self.cv.pop(key), self.mv.pop(key)
        if not (np.isfinite(y).all() and np.isfinite(u).all()):
            self.diag.report("input", c.ERROR, f"non-finite CV/MV at {key:.0f} s: simulation holds")
            return
        self.hop.observe(y, u)
        self.i += 1
        if self.i >= self.n_steps:
            self.finished = True
            self.get_logger().info("simulation done")
            return
        self._propose()

    # ---- tracking --------------------------------------------------------------------------------
    def _init_tracking(self, model_dir: str) -> None:
        from sagtwin_ros.online import model_instant_s
        from sagtwin_ros.twin.model_dir import load_model

        tm = load_model(model_dir)
        self.expert = tm.expert
        self.instant_s = model_instant_s(tm)
        # a plant-only model (a mill without setpoints) has no expert model to run: the node idles,
        # says why on /diagnostics, and still takes the samples (the graph waits for its subscription)
        self.idle_reason = tm.closed_loop_reason
        self.tracker = ExpertTracker(self.expert, self.instant_s)
        self.counts = {"published": 0, "absorbed": 0}
        resume = c.resume_point()
        self.resume_t: float | None = float(resume["t_s"]) if "t_s" in resume else None
        if self.resume_t is not None:
            text = f"respawned: resuming after the setpoints of {self.resume_t:.0f} s"
            self.get_logger().warning(text)
            self.diag.report("resume", c.WARN, text)
        step = c.guarded(self, self.diag, "expert_model", self._instant)
        self.input = SampleInput(
            self,
            self.diag,
            lambda insts: [step(i) for i in insts],
            counts=self.counts,
            instant_s=self.instant_s,
        )
        if self.idle_reason:
            self.get_logger().warning(f"no expert model for this mill: {self.idle_reason}; idle")

    def _instant(self, inst: Any) -> None:
        if self.idle_reason:
            return
        out = self.tracker.update(inst, self.lim)
        if out is None:
            return
        t_next, sp = out
        if self.resume_t is not None and t_next <= self.resume_t + 1e-6:
            self.counts["absorbed"] += 1  # published by the process that died
            return
        self.pub.publish(sp_msg(sp, t_next))
        self.counts["published"] += 1
        c.checkpoint(t_s=t_next)

    def _diag_tick(self) -> None:
        if self.mode == "tracking" and self.idle_reason:
            self.diag.set("expert_model", c.OK, f"idle: no expert model for this mill ({self.idle_reason})")
        elif self.mode == "tracking":
            agree = self.tracker.agree
            a = np.array(agree) if agree else np.full((1, 3), np.nan)
            self.diag.set(
                "expert_model",
                c.OK,
                "proposing setpoints",
                {
                    "instants": len(agree),
                    "mean_abs_diff_pct[feed,solids,speed]": np.round(a.mean(axis=0), 4),
                    **self.counts,
                },
            )
        else:
            self.diag.set("simulation", c.OK, "done" if self.finished else "running", {"steps": self.i})
        self.diag.publish()


def main(args: list[str] | None = None) -> int:
    """Console entry point ``expert``."""
    return c.spin_node(ExpertNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
