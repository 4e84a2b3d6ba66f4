"""``regulatory`` node: the state-space model of the MV loops (setpoints -> MVs, Eqs. 2, 4, 6).

Simulation mode (:class:`~sagtwin_ros.online.simulation.RegulatoryHop`): subscribes ``setpoints`` and
publishes the MVs of the same instant on ``mv``; state and bias from Eq. 6 at the start instant.

Tracking mode (:class:`~sagtwin_ros.online.RegulatoryTracker`): at every measured instant
(``process/sample``) it re-estimates the state and the bias over the last N_E instants (Eq. 6)
and publishes the MVs it predicts for the instant from the measured setpoints on ``mv``; the error
against the measured MVs is on ``/diagnostics``. A thin window (after a stop, an outage) means
"warming up", not an error. A respawned process rebuilds its window from the samples the source
keeps and publishes the MVs after the last ones the dead process published (its checkpoint).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from rclpy.node import Node

from sagtwin_msgs.msg import ManipulatedVariables, Setpoints
from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.nodes import common as c
from sagtwin_ros.nodes.inputs import SampleInput
from sagtwin_ros.nodes.messages import mv_msg, sp_array, stamp_s
from sagtwin_ros.online import RegulatoryTracker


class RegulatoryNode(Node):
    """The regulatory model node (see the module docstring)."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__("regulatory", **kwargs)
        self.mode = c.declare(self, "mode", "tracking", "tracking or simulation", read_only=True)
        model_dir = c.declare(self, "model_dir", "runs/default/model", "model directory", read_only=True)
        self.diag = c.Diagnostics(self)
        self.finished = False
        self.pub = self.create_publisher(ManipulatedVariables, c.MV, c.QOS_STREAM)
        if self.mode == "simulation":
            from sagtwin_ros.nodes.simulation import sim_setup
            from sagtwin_ros.online import RegulatoryHop

            _, twin, self.start, self.n_steps = sim_setup(self, model_dir)
            self.hop = RegulatoryHop(twin, self.start.start)
            self.i = 0
            self.create_subscription(Setpoints, c.SETPOINTS, self._on_setpoints, c.QOS_STREAM)
        elif self.mode == "tracking":
            from sagtwin_ros.online import model_instant_s
            from sagtwin_ros.twin.model_dir import load_model

            tm = load_model(model_dir)
            self.model = tm.regulatory
            # a plant-only model has no regulatory model: the node idles and says why
            self.idle_reason = tm.closed_loop_reason
            if self.idle_reason:
                self.get_logger().warning(f"no regulatory model for this mill: {self.idle_reason}; idle")
            # Eq. 6 window: the N_E instants before the current one, plus the current one
            dt = model_instant_s(tm)
            self.tracker = (
                RegulatoryTracker(self.model, int(tm.metadata["twin"]["n_e"]), dt)
                if self.model is not None
                else None
            )
            self.counts = {"published": 0, "absorbed": 0, "warming_up": 0}
            resume = c.resume_point()
            self.resume_t: float | None = float(resume["t_s"]) if "t_s" in resume else None
            if self.resume_t is not None:
                text = f"respawned: resuming after the MVs of {self.resume_t:.0f} s"
                self.get_logger().warning(text)
                self.diag.report("resume", c.WARN, text)
            step = c.guarded(self, self.diag, "regulatory_model", self._instant)
            self.input = SampleInput(
                self, self.diag, lambda insts: [step(i) for i in insts], counts=self.counts, instant_s=dt
            )
        else:
            raise SagtwinError(f"mode must be tracking or simulation, got {self.mode!r}")
        c.wall_timer(self, 1.0, self._diag_tick)

    # ---- simulation ------------------------------------------------------------------------------
    def _on_setpoints(self, msg: Setpoints) -> None:
        if self.finished:
            return
        t = self.start.t0_s + self.i * self.start.dt_s
        ts = stamp_s(msg)
        if abs(ts - t) > 1e-3:
            self.diag.report(
                "input", c.WARN, f"setpoints stamped {ts:.1f} s while expecting {t:.1f} s: dropped"
            )
            return
        sp = sp_array(msg)
        if not np.isfinite(sp).all():
            self.diag.report("input", c.ERROR, f"non-finite setpoints at {ts:.1f} s: simulation holds")
            return
        u = self.hop.step(sp)
        self.i += 1
        self.pub.publish(mv_msg(u, t))
        if self.i >= self.n_steps:
            self.finished = True

    # ---- tracking --------------------------------------------------------------------------------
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
        if self.mode == "tracking" and self.model is None:
            self.diag.set(
                "regulatory_model", c.OK, f"idle: no regulatory model for this mill ({self.idle_reason})"
            )
        elif self.mode == "tracking":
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
        else:
            self.diag.set("simulation", c.OK, "done" if self.finished else "running", {"steps": self.i})
        self.diag.publish()


def main(args: list[str] | None = None) -> int:
    """Console entry point ``regulatory``."""
    return c.spin_node(RegulatoryNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
