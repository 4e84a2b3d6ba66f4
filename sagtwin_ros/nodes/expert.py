"""``expert`` node: the fuzzy (Sugeno) model of the plant's expert control system, beside the
measured process (:class:`~sagtwin_ros.online.ExpertTracker`).

From the measured instants (``process/sample``) it proposes the setpoints of the next instant, as
the real expert would, and publishes them on ``setpoints``; the agreement with the setpoints the
plant then applied is reported on ``/diagnostics``. y^LIM comes from the latched ``limits`` topic
(else each instant's measured limits). A respawned process rebuilds its window from the samples
the source keeps and publishes the setpoints after the last ones the dead process published (its
checkpoint with the launcher), so the instants it was down are made up.

The twin's closed loop alone (what-if runs) is :mod:`sagtwin_ros.nodes.expert_simulation`.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from sagtwin_msgs.msg import Setpoints
from sagtwin_ros.nodes import common as c
from sagtwin_ros.nodes.inputs import LimitsInput, SampleInput
from sagtwin_ros.nodes.managed import ManagedNode
from sagtwin_ros.nodes.messages import sp_msg
from sagtwin_ros.online import ExpertTracker


class ExpertNode(ManagedNode):
    """The expert model node (see the module docstring): configure loads the model, activate
    subscribes the samples and y^LIM."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__("expert", **kwargs)
        self.model_dir = c.declare(self, "model_dir", "runs/default/model", "model directory", read_only=True)

    def configure(self) -> None:
        """The expert model, the resume point and the sample input."""
        from sagtwin_ros.online import model_instant_s
        from sagtwin_ros.twin.model_dir import load_model

        tm = load_model(self.model_dir)
        self.expert = tm.expert
        self.instant_s = model_instant_s(tm)
        # a plant-only model (a mill without setpoints) has no expert model to run: the node idles,
        # says why on /diagnostics, and still takes the samples (the graph waits for its subscription)
        self.idle_reason = tm.closed_loop_reason
        self.tracker = ExpertTracker(self.expert, self.instant_s)
        self.counts = {"published": 0, "absorbed": 0}
        self.resume_t = c.resumed_after(self, self.diag, "setpoints")
        self.pub = self.create_lifecycle_publisher(Setpoints, c.SETPOINTS, c.QOS_STREAM)
        self.limits = LimitsInput(self, self.diag)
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

    def activate(self) -> None:
        self.limits.subscribe()
        self.input.subscribe()
        c.wall_timer(self, 1.0, self._diag_tick)

    def _instant(self, inst: Any) -> None:
        if self.idle_reason:
            return
        out = self.tracker.update(inst, self.limits.lim)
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
        if self.idle_reason:
            self.diag.set("expert_model", c.OK, f"idle: no expert model for this mill ({self.idle_reason})")
        else:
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
        self.diag.publish()


def main(args: list[str] | None = None) -> int:
    """Console entry point ``expert``."""
    return c.spin_node(ExpertNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
