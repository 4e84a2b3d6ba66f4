"""``regulatory`` node: the state-space model of the MV loops (setpoints -> MVs, Eqs. 2, 4, 6),
beside the measured process (:class:`~sagtwin_ros.online.RegulatoryTracker`).

At every measured instant (``process/sample``) it re-estimates the state and the bias over the
last N_E instants (Eq. 6) and publishes the MVs it predicts for the instant from the measured
setpoints on ``mv``; the error against the measured MVs is on ``/diagnostics``. A thin window
(after a stop, an outage) means "warming up", not an error. A respawned process rebuilds its
window from the samples the source keeps and publishes the MVs after the last ones the dead
process published (its checkpoint).

The twin's closed loop alone (what-if runs) is :mod:`sagtwin_ros.nodes.regulatory_simulation`.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from sagtwin_msgs.msg import ManipulatedVariables
from sagtwin_ros.nodes import common as c
from sagtwin_ros.nodes.inputs import SampleInput
from sagtwin_ros.nodes.managed import ManagedNode
from sagtwin_ros.nodes.messages import mv_msg
from sagtwin_ros.online import RegulatoryTracker


class RegulatoryNode(ManagedNode):
    """The regulatory model node (see the module docstring): configure loads the model, activate
    subscribes the samples."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__("regulatory", **kwargs)
        self.model_dir = c.declare(self, "model_dir", "runs/default/model", "model directory", read_only=True)

    def configure(self) -> None:
        """The regulatory model, the resume point and the sample input."""
        from sagtwin_ros.online import model_instant_s
        from sagtwin_ros.twin.model_dir import load_model

        tm = load_model(self.model_dir)
        self.model = tm.regulatory
        # a plant-only model has no regulatory model: the node idles and says why
        self.idle_reason = tm.closed_loop_reason
        if self.idle_reason:
            self.get_logger().warning(f"no regulatory model for this mill: {self.idle_reason}; idle")
        # Eq. 6 window: the N_E instants before the current one, plus the current one
        dt = model_instant_s(tm)
        n_e = int(tm.metadata["twin"]["n_e"])
        self.tracker = RegulatoryTracker(self.model, n_e, dt) if self.model is not None else None
        self.counts = {"published": 0, "absorbed": 0, "warming_up": 0}
        self.resume_t = c.resumed_after(self, self.diag, "MVs")
        self.pub = self.create_lifecycle_publisher(ManipulatedVariables, c.MV, c.QOS_STREAM)
        step = c.guarded(self, self.diag, "regulatory_model", self._instant)
        self.input = SampleInput(
            self, self.diag, lambda insts: [step(i) for i in insts], counts=self.counts, instant_s=dt
        )

    def activate(self) -> None:
        self.input.subscribe()
        c.wall_timer(self, 1.0, self._diag_tick)

    def _instant(self, inst: Any) -> None:
        if self.tracker is None:
            return
        u = self.tracker.update(inst)
        if u is None:
            if self.tracker.note.startswith("warming up"):
                self.counts["warming_up"] += 1
                self._warming = f"warming up at {inst.t_s:.0f} s: {self.tracker.note}"
            return
        self._warming = ""
        if self.resume_t is not None and inst.t_s <= self.resume_t + 1e-6:
            self.counts["absorbed"] += 1  # published by the process that died
            return
        self.pub.publish(mv_msg(u, inst.t_s))
        self.counts["published"] += 1
        c.checkpoint(t_s=inst.t_s)

    def _diag_tick(self) -> None:
        if self.model is None:
            self.diag.set(
                "regulatory_model", c.OK, f"idle: no regulatory model for this mill ({self.idle_reason})"
            )
        else:
            err = self.tracker.err if self.tracker is not None else []
            e = np.array(err) if err else np.full((1, 3), np.nan)
            self.diag.set(
                "regulatory_model",
                c.OK,
                getattr(self, "_warming", "") or "predicting MVs",
                {
                    "instants": len(err),
                    "rmse_pct[feed,solids,speed]": np.round(np.sqrt((e**2).mean(axis=0)), 4),
                    **self.counts,
                },
            )
        self.diag.publish()


def main(args: list[str] | None = None) -> int:
    """Console entry point ``regulatory``."""
    return c.spin_node(RegulatoryNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
