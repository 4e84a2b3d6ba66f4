"""``regulatory_simulation`` node (named ``regulatory``): the state-space model of the MV loops in
the twin's closed loop alone, for what-if runs (:class:`~sagtwin_ros.online.simulation.RegulatoryHop`).

It subscribes ``setpoints`` and publishes the MVs of the same instant on ``mv``; state and bias
from Eq. 6 at the start instant. The run's start and length are the parameters of
:mod:`sagtwin_ros.nodes.simulation`.

The regulatory model beside a measured process is :mod:`sagtwin_ros.nodes.regulatory`.
"""

from __future__ import annotations

from typing import Any

from sagtwin_msgs.msg import ManipulatedVariables, Setpoints
from sagtwin_ros.nodes import common as c
from sagtwin_ros.nodes.messages import mv_msg, sp_array
from sagtwin_ros.nodes.simulation import SimulationNode
from sagtwin_ros.online import RegulatoryHop


class RegulatorySimulationNode(SimulationNode):
    """The regulatory model in a simulation run (see the module docstring)."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__("regulatory", **kwargs)

    def configure(self) -> None:
        super().configure()
        self.pub = self.create_lifecycle_publisher(ManipulatedVariables, c.MV, c.QOS_STREAM)
        self.hop = RegulatoryHop(self.twin, self.start.start)

    def activate(self) -> None:
        super().activate()
        self.create_subscription(Setpoints, c.SETPOINTS, self._on_setpoints, c.QOS_STREAM)

    def _on_setpoints(self, msg: Setpoints) -> None:
        if self.finished:
            return
        sp = sp_array(msg)
        if not self.take(msg, sp, "setpoints"):
            return
        t = self.t_of(self.i)
        u = self.hop.step(sp)
        self.i += 1
        self.pub.publish(mv_msg(u, t))
        if self.i >= self.n_steps:
            self.finished = True


def main(args: list[str] | None = None) -> int:
    """Console entry point ``regulatory_simulation``."""
    return c.spin_node(RegulatorySimulationNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
