"""The inputs the nodes share: the measurements (``process/sample`` -> instants of 30 s, or the
model's own instant period) and y^LIM (the latched ``limits`` topic, and a ``limits`` parameter)."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np
from rcl_interfaces.msg import SetParametersResult
from rclpy.node import Node

from sagtwin_msgs.msg import Limits, ProcessSample
from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.nodes import common as c
from sagtwin_ros.nodes.messages import limits_array, sample_values, stamp_s
from sagtwin_ros.online import Instant, InstantBuilder
from sagtwin_ros.signals import RANGES


class SampleInput:
    """Subscribes ``process/sample`` (:meth:`subscribe`), groups the samples into instants
    (:class:`~sagtwin_ros.online.InstantBuilder`, parameter ``sample_period_s``) and hands the
    instants each sample closes to ``on_instants``. Rejected samples (out of order, duplicated,
    late) are reported on ``/diagnostics``, and so are bad fields when ``report_bad`` (one node of
    the graph reports them, not every one). ``counts["samples"]``/``counts["rejected"]`` count them;
    ``last_wall`` is the steady-clock time of the last sample (for staleness). A stamp far ahead
    is held until later samples confirm it (:class:`~sagtwin_ros.stamps.JumpGuard`, parameters
    ``stamp_jump_periods`` and ``stamp_confirm``): each candidate held, dropped as a bad stamp or
    confirmed is reported on ``/diagnostics`` and counted in ``counts["stamps_held"]``,
    ``counts["stamps_dropped"]`` (samples) and ``counts["jumps_confirmed"]``.

    The subscription is TRANSIENT_LOCAL with ``sample_history`` samples (:func:`~common.sample_qos`):
    a node that starts late (a respawned one) gets the last samples the source keeps and rebuilds
    its history from them. ``sample_durability:=volatile`` subscribes VOLATILE instead (for a
    source of one's own that does not keep a history); a source whose QoS does not match is
    reported on ``/diagnostics``.
    """

    def __init__(
        self,
        node: Node,
        diag: c.Diagnostics,
        on_instants: Callable[[list[Instant]], None],
        *,
        counts: dict[str, int] | None = None,
        report_bad: bool = False,
        instant_s: float = 30.0,
    ) -> None:
        period = c.declare(
            node, "sample_period_s", 0.0, "sample period of the source, s (0 = learn)", read_only=True
        )
        self.history = c.declare(
            node,
            "sample_history",
            c.SAMPLE_HISTORY,
            "samples of process/sample a late joiner gets from the source (as the source keeps)",
            read_only=True,
        )
        durability = c.declare(
            node,
            "sample_durability",
            "transient_local",
            "transient_local (resume from the source's history) or volatile",
            read_only=True,
        )
        jump, confirm = c.declare_stamp_guard(node, "sample periods", "samples")
        self.builder = InstantBuilder(float(instant_s), period, jump_periods=jump, confirm=confirm)
        self.diag = diag
        self.on_instants = on_instants
        self.counts = counts if counts is not None else {}
        self.counts.setdefault("samples", 0)
        self.counts.setdefault("rejected", 0)
        for key in c.STAMP_COUNT_KEYS.values():
            self.counts.setdefault(key, 0)
        self.report_bad = report_bad
        self.last_wall = time.monotonic()
        self.last_t: float | None = None
        """Stamp of the last sample taken, s since 1970."""
        self._node = node
        self._durability = str(durability)

    def subscribe(self) -> None:
        """Subscribe ``process/sample`` (a managed node: when it is activated)."""
        from rclpy.event_handler import SubscriptionEventCallbacks

        self._node.create_subscription(
            ProcessSample,
            c.SAMPLE,
            c.guarded(self._node, self.diag, "input", self._on_sample),
            c.sample_qos(int(self.history), self._durability),
            event_callbacks=SubscriptionEventCallbacks(incompatible_qos=self._incompatible),
        )

    def _incompatible(self, event: object) -> None:
        self.diag.report(
            "input",
            c.ERROR,
            f"a publisher of {c.SAMPLE} has a QoS this node's subscription cannot match (it asks "
            "RELIABLE, TRANSIENT_LOCAL): its samples are not received; publish with "
            "sagtwin_ros.nodes.common.sample_qos() or set the node's sample_durability:=volatile",
        )

    def _on_sample(self, msg: ProcessSample) -> None:
        self.counts["samples"] += 1
        self.last_wall = time.monotonic()
        t = stamp_s(msg)
        self.last_t = t
        v = self.builder.update(t, sample_values(msg), msg.expert_online, msg.mill_running)
        if v.stamp_events:
            g = self.builder.guard
            self.counts.update(c.stamp_counts(g.counts))
            for text in v.stamp_events:
                self.diag.report(
                    "input", c.WARN, text, {"stamp_s": f"{t:.3f}", "samples_held": g.n_held, **g.counts}
                )
        if v.rejected:
            self.counts["rejected"] += 1
            self.diag.report("input", c.WARN, v.rejected, {"stamp_s": f"{t:.3f}"})
        if v.bad_fields and self.report_bad:
            self.diag.report(
                "input", c.WARN, f"bad value(s) in {', '.join(v.bad_fields)} at {t:.1f} s: treated as missing"
            )
        self.on_instants(v.instants)


class LimitsInput:
    """y^LIM [kPa, kW] for a node that runs the expert model: the latched ``limits`` topic
    (:meth:`subscribe`) and,
    with :meth:`declare_parameter`, a ``limits`` parameter changeable live (``ros2 param set``);
    the latest of the two wins. ``lim`` is ``None`` until one has given limits (the expert then
    uses each instant's measured ones). A bad value (not two positive finite numbers, or above the
    plausible ranges of :data:`~sagtwin_ros.signals.RANGES`) is ignored: a message with a
    diagnostic, a parameter with a refused ``set``."""

    def __init__(self, node: Node, diag: c.Diagnostics) -> None:
        self._node = node
        self.diag = diag
        self.lim: np.ndarray | None = None

    def subscribe(self) -> None:
        """Subscribe the ``limits`` topic (a managed node: when it is activated)."""
        self._node.create_subscription(Limits, c.LIMITS, self._on_limits, c.QOS_LATCHED)

    @staticmethod
    def check(lim: np.ndarray) -> str:
        """Why ``lim`` is no y^LIM ('' when it is one)."""
        if lim.shape != (2,) or not np.isfinite(lim).all() or (lim <= 0).any():
            return f"limits must be two positive finite numbers [kPa, kW], got {lim.tolist()}"
        hi = np.array([RANGES["bp_limit_kpa"][1], RANGES["power_limit_kw"][1]])
        if (lim > hi).any():  # the plausibility ranges every measured limit is checked against
            return f"limits {lim.tolist()} [kPa, kW] are above the plausible {hi.tolist()}"
        return ""

    def declare_parameter(self, default: np.ndarray) -> None:
        """Declare the ``limits`` parameter; ``[0, 0]`` (its default) means ``default``."""
        value = c.declare(
            self._node, "limits", [0.0, 0.0], "y^LIM [kPa, kW]; [0, 0] = the data set's at the start"
        )
        lim = np.asarray(default, dtype=float).copy() if not any(value) else np.asarray(value, dtype=float)
        bad = self.check(lim)
        if bad:
            raise SagtwinError(f"parameter limits: {bad}")
        self.lim = lim
        self._node.add_on_set_parameters_callback(self._on_params)

    def _on_limits(self, msg: Limits) -> None:
        lim = limits_array(msg)
        bad = self.check(lim)
        if bad:
            self.diag.report("limits", c.WARN, f"limits message ignored: {bad}")
            return
        self.lim = lim
        self._node.get_logger().info(f"y^LIM from topic: {lim[0]:.0f} kPa, {lim[1]:.0f} kW")

    def _on_params(self, params: list[Any]) -> SetParametersResult:
        for prm in params:
            if prm.name == "limits":
                lim = np.asarray(prm.value, dtype=float)
                bad = self.check(lim) if lim.size else ""
                if bad:
                    return SetParametersResult(successful=False, reason=bad)
                if lim.size:
                    self.lim = lim
                    self._node.get_logger().info(f"y^LIM from parameter: {lim[0]:.0f} kPa, {lim[1]:.0f} kW")
        return SetParametersResult(successful=True)
