"""The measurement input every tracking node shares: ``process/sample`` -> instants (30 s, or the
model's own instant period)."""

from __future__ import annotations

import time
from collections.abc import Callable

from rclpy.node import Node

from sagtwin_msgs.msg import ProcessSample
from sagtwin_ros.nodes import common as c
from sagtwin_ros.nodes.messages import sample_values, stamp_s
from sagtwin_ros.tracking import Instant, InstantBuilder


class SampleInput:
    """Subscribes ``process/sample``, groups the samples into instants
    (:class:`~sagtwin_ros.tracking.InstantBuilder`, parameter ``sample_period_s``) and hands the
    instants each sample closes to ``on_instants``. Rejected samples (out of order, duplicated,
    late) are reported on ``/diagnostics``, and so are bad fields when ``report_bad`` (one node of
    the graph reports them, not every one). ``counts["samples"]``/``counts["rejected"]`` count them;
    ``last_wall`` is the steady-clock time of the last sample (for staleness).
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
        self.builder = InstantBuilder(float(instant_s), period)
        self.diag = diag
        self.on_instants = on_instants
        self.counts = counts if counts is not None else {}
        self.counts.setdefault("samples", 0)
        self.counts.setdefault("rejected", 0)
        self.report_bad = report_bad
        self.last_wall = time.monotonic()
        node.create_subscription(ProcessSample, c.SAMPLE, self._on_sample, c.QOS_STREAM)

    def _on_sample(self, msg: ProcessSample) -> None:
        self.counts["samples"] += 1
        self.last_wall = time.monotonic()
        t = stamp_s(msg)
        v = self.builder.push(t, sample_values(msg), msg.expert_online, msg.mill_running)
        if v.rejected:
            self.counts["rejected"] += 1
            self.diag.report("input", c.WARN, v.rejected, {"stamp_s": f"{t:.3f}"})
        if v.bad_fields and self.report_bad:
            self.diag.report(
                "input", c.WARN, f"bad value(s) in {', '.join(v.bad_fields)} at {t:.1f} s: treated as missing"
            )
        self.on_instants(v.instants)
