"""``expert_simulation`` node (named ``expert``): the fuzzy (Sugeno) expert model in the twin's
closed loop alone, for what-if runs (:class:`~sagtwin_ros.online.simulation.ExpertHop`).

Once the graph is up it publishes the setpoints of the first instant; then, each time it has both
the CVs (``cv``) and the MVs (``mv``) of instant ``t_i``, it publishes the setpoints of ``t_{i+1}``
on ``setpoints``. y^LIM comes from the ``limits`` parameter ([kPa, kW], changeable live with
``ros2 param set``) and from the latched ``limits`` topic (the latest of the two wins). The run's
start and length are the parameters of :mod:`sagtwin_ros.nodes.simulation`.

The expert beside a measured process is :mod:`sagtwin_ros.nodes.expert`.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from sagtwin_msgs.msg import ControlledVariables, ManipulatedVariables, Setpoints
from sagtwin_ros.nodes import common as c
from sagtwin_ros.nodes.inputs import LimitsInput
from sagtwin_ros.nodes.messages import cv_array, mv_array, sp_msg, stamp_s
from sagtwin_ros.nodes.simulation import SimulationNode
from sagtwin_ros.online import ExpertHop


class ExpertSimulationNode(SimulationNode):
    """The expert model in a simulation run (see the module docstring)."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__("expert", **kwargs)
        self.wait_for = [
            n for n in c.declare(self, "wait_for", [""], "nodes to wait for before starting") if n
        ]
        self.settle_s = c.declare(self, "settle_s", 1.0, "extra wait after the graph is up, s (wall)")

    def configure(self) -> None:
        super().configure()
        self.pub = self.create_lifecycle_publisher(Setpoints, c.SETPOINTS, c.QOS_STREAM)
        self.limits = LimitsInput(self, self.diag)
        self.limits.declare_parameter(self.start.lim)
        self.hop = ExpertHop(self.twin, self.start.start, self.n_steps)
        self.cv: dict[float, np.ndarray] = {}
        self.mv: dict[float, np.ndarray] = {}
        self._up_at: float | None = None
        self.started = False

    def activate(self) -> None:
        super().activate()
        self.limits.subscribe()
        self.create_subscription(ControlledVariables, c.CV, self._on_cv, c.QOS_STREAM)
        self.create_subscription(ManipulatedVariables, c.MV, self._on_mv, c.QOS_STREAM)
        self.ready = c.GraphReady(self, self.wait_for)
        self._start_timer = c.wall_timer(self, 0.05, self._try_start)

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
        self.get_logger().info(f"simulation: {self.n_steps} steps from {self.t_of(0):.0f} s")
        self._propose()

    def _propose(self) -> None:
        assert self.limits.lim is not None
        sp = self.hop.propose(self.limits.lim)
        self.pub.publish(sp_msg(sp, self.t_of(self.i)))

    def _on_cv(self, msg: ControlledVariables) -> None:
        self.cv[round(stamp_s(msg), 3)] = cv_array(msg)
        self._advance()

    def _on_mv(self, msg: ManipulatedVariables) -> None:
        self.mv[round(stamp_s(msg), 3)] = mv_array(msg)
        self._advance()

    def _advance(self) -> None:
        key = round(self.t_of(self.i), 3)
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


def main(args: list[str] | None = None) -> int:
    """Console entry point ``expert_simulation``."""
    return c.spin_node(ExpertSimulationNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
