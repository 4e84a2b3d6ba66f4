"""``process`` node: the simulated real mill, publishing measured samples as a DCS bridge would.

Publishes ``process/sample`` (ProcessSample, stamped with the sample time), ``limits`` (latched,
whenever y^LIM changes) and ``/clock`` (the sample time, like ``ros2 bag play --clock``). The
stream comes from :mod:`sagtwin_ros.measurements` (a prepared test set with a scenario, a fresh
plant simulation, or -- source ``bag`` -- the ProcessSample messages of a recorded bag: a replay,
optionally of a time window ``start_s`` .. ``end_s`` and in a ``loop`` whose every pass is
shifted by the bag's span so that stamps keep increasing).

Pacing: ``rate`` x real time, or 0 for as fast as the graph takes it: then at
most ``max_in_flight`` instants are published ahead of the last prediction error seen on
``prediction_error`` (flow control, so no queue overflows and nothing is lost). The flow control
never waits forever: ``narx_plant`` is watched (:class:`~sagtwin_ros.nodes.common.PeerWatchdog`);
silent for ``peer_timeout_s`` (dead, and not respawned in that time) the node stops waiting for
its acknowledgements, says so on ``/diagnostics`` and goes on at the pace of the last minute of
acknowledgements, and waits again once ``narx_plant`` is heard again (a respawned ``narx_plant``
then makes up the instants the source's history still holds).

The samples are published TRANSIENT_LOCAL with ``sample_history`` samples kept
(:func:`~sagtwin_ros.nodes.common.sample_qos`): a respawned node rebuilds its history from them.

A managed node (:mod:`sagtwin_ros.nodes.managed`): configure loads the stream, activate starts the
run. ``sagtwin launch`` activates it last, once the nodes named in ``wait_for`` are active; started
alone it waits for them itself (:class:`~sagtwin_ros.nodes.common.GraphReady`). It publishes
``settle_s`` after that and finishes (``finished``; exit status 0) after the last sample has been
acknowledged or ``drain_timeout_s`` has passed.

Backfill: with a ``rate``, the first ``backfill_hours`` of plant time are published as at rate 0
(as fast as the graph takes them, flow-controlled), then the pacing at ``rate`` begins from there:
a live start after the historian's last hours, so the twin's 1-h warm-up is behind it when real
time begins.

Hold: the parameter ``hold`` (bool, settable at run time: ``ros2 param set /sag/process hold
true``) pauses the source, as a pause of ``ros2 bag play``: no sample is published while it is
true, and at a ``rate`` the pacing resumes where it stopped (the held time is not made up in a
burst). The chaos run holds the source while a killed node comes back, so that what it measures
does not depend on the machine's load. A held source is paused, not stalled: the launcher's stall
watchdog does not count the held time.

Respawn: the node tells the launcher the stamp of every sample it publishes (its checkpoint); a
process respawned after a crash loads the same stream and resumes with the next sample, so that
no sample is published twice or skipped.
"""

from __future__ import annotations

import math
import time
from collections import deque
from typing import Any

import numpy as np
from rosgraph_msgs.msg import Clock

from sagtwin_msgs.msg import Limits, PredictionError, ProcessSample
from sagtwin_ros.measurements import InFlight, load_stream
from sagtwin_ros.nodes import common as c
from sagtwin_ros.nodes.managed import ManagedNode
from sagtwin_ros.nodes.messages import limits_msg, sample_msg, stamp_s
from sagtwin_ros.signals import LIMIT_COLS
from sagtwin_ros.twin.model_dir import model_dir_instant_s


class ProcessNode(ManagedNode):
    """The simulated mill as a measurement source (see the module docstring)."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__("process", **kwargs)
        p = {
            "source": c.declare(
                self,
                "source",
                "dataset",
                "dataset (prepared test set), simulation or bag (replay of 'bag')",
                read_only=True,
            ),
            "bag": c.declare(self, "bag", "", "source bag: the MCAP / rosbag2 bag to replay", read_only=True),
            "bag_topic": c.declare(
                self,
                "bag_topic",
                "process/sample",
                "source bag: topic(s) to read, comma separated (suffix under any namespace, or /exact)",
                read_only=True,
            ),
            "start_s": c.declare(
                self,
                "start_s",
                0.0,
                "source bag: from this many s after the bag's first sample",
                read_only=True,
                dynamic_typing=True,
            ),
            "end_s": c.declare(
                self,
                "end_s",
                0.0,
                "source bag: until this many s after it (0 = to the end)",
                read_only=True,
                dynamic_typing=True,
            ),
            "loop": c.declare(self, "loop", False, "source bag: replay again (times shifted by the span)"),
            "salvage": c.declare(
                self, "salvage", False, "source bag: read what is readable of a bad MCAP", read_only=True
            ),
            "dataset": c.declare(
                self, "dataset", "runs/default/dataset", "sagtwin prepare directory", read_only=True
            ),
            "scenario": c.declare(
                self, "scenario", "nominal", "scenario applied from the onset", read_only=True
            ),
            "onset_fraction": c.declare(self, "onset_fraction", 0.25, "scenario onset, fraction of the run"),
            "hours": c.declare(
                self, "hours", 24.0, "hours of plant time to publish (0 = all)", read_only=True
            ),
            "seed": c.declare(self, "seed", 11, "seed of the simulation source", read_only=True),
            "rate": c.declare(self, "rate", 0.0, "x real time; 0 = as fast as the graph takes it"),
            "backfill_hours": c.declare(
                self,
                "backfill_hours",
                0.0,
                "with a rate: plant hours published first as fast as the graph takes them, h",
                read_only=True,
            ),
            "max_in_flight": c.declare(
                self, "max_in_flight", 20, "instants ahead of the acknowledged one (rate 0)"
            ),
            "wait_for": c.declare(self, "wait_for", [""], "node names that must be up before the start"),
            "ack_supervisor": c.declare(
                self,
                "ack_supervisor",
                False,
                "rate 0: an instant counts as acknowledged once the supervisor's advice on it came too",
                read_only=True,
            ),
            "hold": c.declare(self, "hold", False, "pause the source (settable at run time)"),
            "settle_s": c.declare(self, "settle_s", 1.0, "extra wait after the graph is up, s (wall)"),
            "start_timeout_s": c.declare(self, "start_timeout_s", 60.0, "give up waiting for wait_for, s"),
            "drain_timeout_s": c.declare(
                self, "drain_timeout_s", 30.0, "wait for the last acknowledgement, s"
            ),
            "peer_timeout_s": c.declare(
                self,
                "peer_timeout_s",
                30.0,
                "rate 0: narx_plant silent this long (wall s) -> stop waiting for its acknowledgements",
            ),
            "sample_history": c.declare(
                self,
                "sample_history",
                c.SAMPLE_HISTORY,
                "samples kept for a late joiner (a respawned node rebuilds its history from them)",
                read_only=True,
            ),
            "model_dir": c.declare(
                self,
                "model_dir",
                "",
                "the twin's model: its instant period (training dt_s) is what the flow control counts "
                "and the last instant awaited; empty = 30-s instants",
                read_only=True,
            ),
        }
        self.params = p

    def configure(self) -> None:
        """The measurement stream (data set, simulation or bag), the resume point, the publishers."""
        p = self.params
        self.instant_s = model_dir_instant_s(str(p["model_dir"]))
        if p["source"] == "bag":
            start, end = float(p["start_s"]), float(p["end_s"])
            self.stream = load_stream(
                "bag",
                bag=p["bag"],
                bag_topic=p["bag_topic"],
                start_s=start if start > 0 else None,
                end_s=end if end > 0 else None,
                salvage=bool(p["salvage"]),
            )
        else:
            self.stream = load_stream(
                p["source"], p["dataset"], p["scenario"], p["onset_fraction"], p["hours"], p["seed"]
            )
        if len(self.stream) == 0:
            from sagtwin_ros.errors import SagtwinError

            raise SagtwinError("the measurement stream is empty")
        self.get_logger().info(
            f"{len(self.stream):,} samples ({self.stream.description}), period {self.stream.period_s:g} s"
            + ("" if math.isnan(self.stream.onset_s) else f", onset at {self.stream.onset_s:.0f} s epoch")
        )
        for note in self.stream.notes:
            self.get_logger().warning(note)
        # loop (bag source): pass number and the time shift of one pass (span + one period)
        self._pass = 0
        st = self.stream
        self._shift_s = float(st.t_s[-1] - st.t_s[0]) + st.period_s if len(st) else 0.0
        self.pub = self.create_lifecycle_publisher(
            ProcessSample, c.SAMPLE, c.sample_qos(int(p["sample_history"]))
        )
        self.pub_lim = self.create_lifecycle_publisher(Limits, c.LIMITS, c.QOS_LATCHED)
        self.pub_clock = self.create_lifecycle_publisher(Clock, c.CLOCK, c.QOS_CLOCK)
        self.i = 0
        self.acked_t = -math.inf
        self.acks_ignored = 0  #: acknowledgements not newer than the last, or after the samples published
        self.in_flight = InFlight(int(p["max_in_flight"]), self.instant_s)
        self._acks: deque[tuple[float, float]] = deque()  # (wall, acked stamp) over the last minute
        self.flow_control = True
        self._backfill_end = -float("inf")  # plant s: published as at rate 0 until then
        self._unacked_from: tuple[float, float] | None = None  # (wall, stamp) where flow control stopped
        self.resumed_at: float | None = None
        resume = c.resume_point()
        if "t_s" in resume:
            self._resume(resume)
        self._started_wall: float | None = None
        self._graph_ok_at: float | None = None
        self._done_at: float | None = None
        self._last_lim: np.ndarray | None = None
        self._flow_t0: float | None = None  # stamp of the first sample this process publishes
        self._held_since: float | None = None  # wall s when a hold began

    def activate(self) -> None:
        """Start the run: the acknowledgements, the peer watch, the graph wait, the publishing."""
        p = self.params
        # the acknowledgements: only the newest counts; latched, so a respawned process gets it
        self.create_subscription(PredictionError, c.PREDICTION_ERROR, self._on_ack, c.QOS_LATCHED)
        self._advised_t = -math.inf if p["ack_supervisor"] else math.inf
        self._errors_t = -math.inf
        if p["ack_supervisor"]:
            from sagtwin_msgs.msg import SupervisorAdvice

            self.create_subscription(SupervisorAdvice, c.SUPERVISOR_ADVICE, self._on_advice, c.QOS_LATCHED)
        self.peers = c.PeerWatchdog(self, ["narx_plant"], float(p["peer_timeout_s"]), diag=self.diag)
        self._created = time.monotonic()
        self.ready = c.GraphReady(self, p["wait_for"], p["start_timeout_s"])
        c.poll_timer(self, 0.002, self._tick, "the next sample due")
        c.wall_timer(self, 1.0, self._diag_tick)

    def _resume(self, resume: dict[str, Any]) -> None:
        """A respawned process: go on after the last sample the dead one published."""
        t_cp = float(resume["t_s"])
        self._pass = int(resume.get("pass", 0) or 0)
        t = self.stream.t_s + self._pass * self._shift_s
        self.i = int(np.searchsorted(t, t_cp + 1e-6, side="left"))
        self.resumed_at = t_cp
        text = (
            f"respawned: resuming after the sample of {t_cp:.1f} s (sample {self.i:,} of "
            f"{len(self.stream):,}{f', pass {self._pass + 1}' if self._pass else ''})"
        )
        self.get_logger().warning(text)
        self.diag.report("resume", c.WARN, text)

    # ---- acknowledgements (flow control at rate 0) ------------------------------------------
    def _on_advice(self, msg: Any) -> None:
        """The supervisor's advice on an instant (``ack_supervisor``): an instant is acknowledged
        once both its prediction error and its advice have come."""
        self._advised_t = max(self._advised_t, stamp_s(msg))
        t = min(self._errors_t, self._advised_t)
        if t > self.acked_t:
            self._acknowledge(t)

    def _on_ack(self, msg: PredictionError) -> None:
        self.peers.heard("narx_plant")
        t = stamp_s(msg)
        self._errors_t = max(self._errors_t, t)
        if math.isfinite(self._advised_t):  # ack_supervisor: the older of the two
            t = min(t, self._advised_t)
            if t <= self.acked_t:
                return  # waiting for the supervisor
        self._acknowledge(t)

    def _acknowledge(self, t: float) -> None:
        s = self.stream
        j = min(self.i, len(s) - 1)  # the next sample to publish (a respawn's may be out already)
        newest = float(s.t_s[j]) + self._pass * self._shift_s
        if t > newest + 1e-6:
            # no instant after the samples published can be acknowledged: a bogus stamp would open
            # the flow control for good
            self.acks_ignored += 1
            self.diag.report(
                "flow_control",
                c.WARN,
                f"acknowledgement stamped {t:.1f} s is after the samples published (up to {newest:.1f} s): "
                "ignored",
            )
            return
        if t <= self.acked_t:
            self.acks_ignored += 1  # older than (or equal to) the newest: nothing new acknowledged
            return
        self.acked_t = t
        self.in_flight.acknowledged(t)
        now = time.monotonic()
        self._acks.append((now, t))
        while self._acks and now - self._acks[0][0] > 60.0:
            self._acks.popleft()

    def _check_peer(self) -> None:
        """Rate 0: stop waiting for a silent narx_plant's acknowledgements; wait again once heard."""
        alive = self.peers.alive("narx_plant")
        if self.flow_control and not alive:
            self.flow_control = False
            t = float(self.stream.t_s[min(self.i, len(self.stream) - 1)]) + self._pass * self._shift_s
            self._unacked_from = (time.monotonic(), t)
            text = (
                f"narx_plant silent for {self.peers.silent_for('narx_plant'):.0f} s: flow control off, "
                f"publishing without its acknowledgements at {self._pace():,.0f} x real time (the last "
                "minute's pace); the instants it misses are counted in the run's report"
            )
            self.get_logger().warning(text)
            self.diag.report("flow_control", c.WARN, text)
        elif alive and not self.flow_control:
            self.flow_control = True
            self._unacked_from = None
            self.get_logger().info("narx_plant heard again: flow control on")
            self.diag.report("flow_control", c.OK, "narx_plant heard again: flow control on")

    def _pace(self) -> float:
        """Plant seconds per wall second of the last minute's acknowledgements (100 if unknown)."""
        if len(self._acks) >= 2:
            (w0, t0), (w1, t1) = self._acks[0], self._acks[-1]
            if w1 - w0 > 0.5 and t1 > t0:
                return (t1 - t0) / (w1 - w0)
        return 100.0

    # ---- start condition ---------------------------------------------------------------------
    def _graph_up(self) -> bool:
        return self.ready.ready() and self.ready.subscribed(self.pub, ("narx_plant", "recorder", "expert"))

    # ---- publishing ----------------------------------------------------------------------------
    def _publish(self, i: int) -> None:
        s = self.stream
        t = float(s.t_s[i]) + self._pass * self._shift_s
        v = s.values[i]
        lim = v[LIMIT_COLS]
        if np.isfinite(lim).all() and (self._last_lim is None or not np.array_equal(lim, self._last_lim)):
            self.pub_lim.publish(limits_msg(lim, t))
            self._last_lim = lim.copy()
        quality = 0 if s.quality is None else int(s.quality[i])
        self.pub.publish(sample_msg(t, v, bool(s.expert_online[i]), bool(s.mill_running[i]), quality))
        c.checkpoint(t_s=t, i=i, **({"pass": self._pass} if self._pass else {}))
        clk = Clock()
        c.ns_to_stamp(c.seconds_to_ns(t), clk.clock)
        self.pub_clock.publish(clk)

    def _tick(self) -> None:
        if self.finished:
            return
        now = time.monotonic()
        if self._started_wall is None:
            if not self._graph_up():
                return
            if self._graph_ok_at is None:
                self._graph_ok_at = now
            if now - self._graph_ok_at < self.params["settle_s"]:
                return
            self._started_wall = now
            self.get_logger().info("graph is up: publishing")
        if self._held(now):
            return
        s = self.stream
        n = len(s)
        if self.i >= n and self.params["source"] == "bag" and self.get_parameter("loop").value:
            self._pass += 1
            self.i = 0
            self.get_logger().info(f"loop: pass {self._pass + 1} (times shifted by {self._shift_s:.0f} s)")
        if self.i >= n:
            last_t = self.in_flight.key(float(s.t_s[-1]) + self._pass * self._shift_s)
            if self._done_at is None:
                self._done_at = now
            if self.acked_t >= last_t - 1e-6 or now - self._done_at > self.params["drain_timeout_s"]:
                self.get_logger().info(f"all {n:,} samples published; done")
                self.finished = True
            return
        rate = float(self.params["rate"])
        budget = 200
        if self._flow_t0 is None and self.i < n:
            self._flow_t0 = float(s.t_s[self.i]) + self._pass * self._shift_s
            self._backfill_end = self._flow_t0 + 3600.0 * max(0.0, float(self.params["backfill_hours"]))
        backfill = rate > 0 and self._backfill_end > self._flow_t0
        if rate <= 0 or backfill:
            self._check_peer()
        while self.i < n and budget > 0:
            t = float(s.t_s[self.i]) + self._pass * self._shift_s
            if backfill and t >= self._backfill_end:  # the backfill is in: real pacing from here
                self.get_logger().info(
                    f"backfill of {self.params['backfill_hours']:g} h done: x{rate:g} from here"
                )
                self._started_wall, self._flow_t0, self._backfill_end = now, t, t
                backfill = False
            if rate > 0 and not backfill:
                due = self._started_wall + (t - self._flow_t0) / rate
                if now < due:
                    break
            elif not self.flow_control and self._unacked_from is not None:
                w0, t0 = self._unacked_from
                if t > t0 + self._pace() * (now - w0):
                    break
            elif not self.in_flight.may_publish(t):
                break
            self._publish(self.i)
            self.in_flight.published(t)
            self.i += 1
            budget -= 1

    def _held(self, now: float) -> bool:
        """The ``hold`` parameter: True while held; on release the pacing goes on where it stopped."""
        held = bool(self.get_parameter("hold").value)
        if held and self._held_since is None:
            self._held_since = now
            self.get_logger().info(f"held at sample {self.i:,}")
        elif not held and self._held_since is not None:
            if self._started_wall is not None:
                self._started_wall += now - self._held_since
            if self._done_at is not None:
                self._done_at += now - self._held_since
            self.get_logger().info(f"released after {now - self._held_since:.1f} s")
            self._held_since = None
        return held

    def _diag_tick(self) -> None:
        n = len(self.stream)
        self.diag.set(
            "stream",
            c.OK,
            "finished"
            if self.finished
            else (
                "held"
                if self._held_since is not None
                else ("publishing" if self._started_wall else "waiting for the graph")
            ),
            {
                "published": self.i,
                "samples": n,
                "source": self.stream.description,
                "acknowledged_s": f"{self.acked_t:.3f}" if math.isfinite(self.acked_t) else "",
                "acks_ignored": self.acks_ignored,
                "flow_control": "on" if self.flow_control else "off (narx_plant silent)",
            },
        )
        self.diag.publish()
        c.report_progress(  # held: paused on purpose, not a stall
            self,
            self.i,
            n,
            bool(self._started_wall) and self._held_since is None,
            self.stream.period_s,
            self.params["rate"],
        )


def main(args: list[str] | None = None) -> int:
    """Console entry point ``process``."""
    return c.spin_node(ProcessNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
