"""``narx_plant_simulation`` node (named ``narx_plant``): the mill model (NARX) in the twin's closed
loop alone, for what-if runs (:class:`~sagtwin_ros.online.simulation.MillModelHop`).

It subscribes ``mv`` and publishes the CVs of the same instant on ``cv`` and the instant on
``/clock`` (it owns sim time): ``hours`` of plant time from instant ``start_index`` of the data
set's test set (:mod:`sagtwin_ros.nodes.simulation`), at ``rate`` x real time (0 = as fast as the
graph takes it). The model's description is on ``model_info`` (latched). The run ends with it.

The mill model beside a measured process is :mod:`sagtwin_ros.nodes.narx_plant`.
"""

from __future__ import annotations

import time
from typing import Any

from rosgraph_msgs.msg import Clock

from sagtwin_msgs.msg import ControlledVariables, ManipulatedVariables, ModelInfo
from sagtwin_ros.nodes import common as c
from sagtwin_ros.nodes.messages import cv_msg, model_info_msg, mv_array
from sagtwin_ros.nodes.simulation import SimulationNode
from sagtwin_ros.online import MillModelHop


class NarxPlantSimulationNode(SimulationNode):
    """The mill model in a simulation run (see the module docstring)."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__("narx_plant", horizon_param=True, **kwargs)
        self.rate = c.declare(self, "rate", 0.0, "x real time; 0 = as fast as possible")

    def configure(self) -> None:
        super().configure()
        self.hop = MillModelHop(self.twin, self.start.start, self.n_steps)
        self._t0_wall: float | None = None
        self.pub_info = self.create_lifecycle_publisher(ModelInfo, c.MODEL_INFO, c.QOS_LATCHED)
        self.pub_cv = self.create_lifecycle_publisher(ControlledVariables, c.CV, c.QOS_STREAM)
        self.pub_clock = self.create_lifecycle_publisher(Clock, c.CLOCK, c.QOS_CLOCK)

    def activate(self) -> None:
        super().activate()
        self.create_subscription(ManipulatedVariables, c.MV, self._on_mv, c.QOS_STREAM)
        info = model_info_msg(self.tm, self.tm.narx, 1, "loaded")
        info.header.stamp = self.get_clock().now().to_msg()
        self.pub_info.publish(info)

    def _on_mv(self, msg: ManipulatedVariables) -> None:
        if self.finished:
            return
        u = mv_array(msg)
        if not self.take(msg, u, "MVs"):
            return
        t = self.t_of(self.i)
        if self._t0_wall is None:
            self._t0_wall = time.monotonic()
        if self.rate > 0:
            due = self._t0_wall + (self.i + 1) * self.start.dt_s / self.rate
            delay = due - time.monotonic()
            if delay > 0:
                time.sleep(min(delay, 5.0))
        y = self.hop.step(u)
        self.i += 1
        clk = Clock()
        c.ns_to_stamp(c.seconds_to_ns(t), clk.clock)
        self.pub_clock.publish(clk)
        self.pub_cv.publish(cv_msg(y, t))
        if self.i >= self.n_steps:
            self.get_logger().info(f"simulation done: {self.n_steps} steps")
            self.finished = True


def main(args: list[str] | None = None) -> int:
    """Console entry point ``narx_plant_simulation``."""
    return c.spin_node(NarxPlantSimulationNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
