"""Recorder node: writes every (selected) topic of the ROS graph into one rosbag2-compatible MCAP.

The node discovers topics periodically (``get_topic_names_and_types``), subscribes to each
selected topic *raw* (the callback receives the serialized CDR bytes and appends them to the
:class:`~sagtwin_ros.bag.writer.BagWriter`: no deserialisation, so it keeps up at full rate), with
a QoS compatible with all publishers at subscription time:

- reliable if every publisher is reliable, else best effort (``/clock`` is usually best effort);
- transient local if every publisher offers it (latched setpoints, limits, model info), else
  volatile;
- keep last ``queue_depth`` (1000).

A publisher that appears later with a QoS the subscription cannot match is reported once (a
warning naming it), on the subscription's incompatible-QoS event. The recorders of one process
can share one graph query (``graph_cache_s``; a fleet sets it).

Each channel stores the publishers' offered QoS profiles and the RIHS01 type hash. A message's
log time is its receive time (the middleware's reception timestamp, system clock, ns since the
epoch) and its publish time the publisher's source timestamp when the middleware gives one
(``message_info`` true, the default; false under rclpy's EventsExecutor, which cannot hand it
over: then both are the time the recorder took the message).

The bag is ``<output_dir>/<bag_name>`` (default ``sagtwin_<UTC start>_<mode>.mcap``), written as
``<bag>.active`` until the node stops (see :mod:`sagtwin_ros.bag.writer`); after a crash,
``sagtwin bag recover <bag>.active`` restores every complete chunk.

Diagnostics: ``diagnostic_msgs/DiagnosticArray`` on ``/diagnostics`` every 1 s, status
``recorder: bag`` with values ``file``, ``active_file``, ``messages``, ``messages_in_file`` (already
in the file, i.e. safe from a crash), ``topics``, then one value per recorded topic (key: the
topic name, value: its message count).

Respawn: after every chunk written the node tells the launcher its checkpoint: the ``.active``
file and, per topic, the publish time of the newest message already in the file (what a crash
would keep). A recorder respawned after a crash (SIGKILL: the open chunk is lost) recovers the
dead process's ``.active`` file into its finished bag (:func:`sagtwin_ros.bag.recover.recover`, in
the background; the ``.active`` input is kept, as always) and records into a new part beside it,
``<bag stem>_part<N>.mcap``. The streams of the graph are TRANSIENT_LOCAL (the publishers keep
their last messages), so the new part gets again what the lost chunk and the time the recorder was
down held; it skips the messages the recovered part already has (publish time not after the
newest of that topic in the dead part: the checkpoint's, or a later chunk's read from the file, as
a checkpoint may not have reached the launcher before the kill). Nothing the recorder had
acknowledged (in the file) is lost, and of the streams nothing published while it was down
either, as long as the publishers' history covers it; the VOLATILE topics (``/diagnostics``,
``/clock``) of that time are lost.

Caught up: a respawned recorder reports ``caught_up`` ``yes`` on ``/diagnostics`` only once it has
what the publishers keep: the previous part is recovered, and every topic of the dead part has a
subscription matched to every publisher of the topic in the graph whose history (the
TRANSIENT_LOCAL burst at the match) is in: a message published after this recorder started came
(the history of that publisher precedes it), or the topic's messages stopped for
:data:`CATCH_UP_QUIET_S` (the burst is over), or nothing came :data:`CATCH_UP_EMPTY_S` after the
match (a publisher with an empty history, e.g. one respawned meanwhile). Until then the value
says what it waits for (``no: ...``). A recorder that did not resume reports ``yes`` from the
start. A second fault before ``yes`` can lose what only the dead publishers' history held.

Run: ``python -m sagtwin_ros.nodes.recorder --ros-args -p output_dir:=bags -p mode:=run``.
"""

from __future__ import annotations

import importlib
import json
import re
import signal
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.clock import Clock, ClockType
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.exceptions import InvalidHandle
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from rclpy.subscription import Subscription

from sagtwin_ros.bag.recover import MCAP_MAGIC, newest_published
from sagtwin_ros.bag.schema import message_definition
from sagtwin_ros.bag.schema import type_hash as installed_type_hash
from sagtwin_ros.bag.writer import DEFAULT_CHUNK_INTERVAL_S, BagWriter, default_bag_name, utc_now
from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.launcher import lifeline
from sagtwin_ros.live_view import DEFAULT_HOST, DEFAULT_PORT, LiveView

DEFAULT_EXCLUDE = r"^/(rosout|parameter_events)$"
DIAGNOSTICS_PERIOD_S = 1.0
SHUTDOWN_DRAIN_S = 0.2
"""After SIGINT/SIGTERM the recorder takes what is still coming until none has come for this long, s."""
SHUTDOWN_DRAIN_MAX_S = 2.0
"""... but for at most this long after the signal, s; then the bag is closed."""
DRAIN_MAX = 1000
"""Most messages a callback takes from its queue beyond the one it was called with."""
STATUS_NAME = "recorder: bag"
CATCH_UP_QUIET_S = 1.0
"""A respawned recorder: a topic's history burst is over after this long without a message, s."""
CATCH_UP_EMPTY_S = 5.0
"""A respawned recorder: a matched topic with nothing at all after this long has an empty history, s."""
CHECKPOINT_MAX_BYTES = 3500
"""A checkpoint longer than this (JSON, bytes) goes without the file size and channels: a lifeline
line must fit in ``PIPE_BUF`` (4 KiB)."""


def qos_to_dict(qos: QoSProfile) -> dict[str, Any]:
    """An rclpy QoS profile as the dict :class:`BagWriter` stores (Jazzy strings, durations in ns)."""
    return {
        "history": qos.history.name.lower(),
        "depth": int(qos.depth),
        "reliability": qos.reliability.name.lower(),
        "durability": qos.durability.name.lower(),
        "deadline": int(qos.deadline.nanoseconds),
        "lifespan": int(qos.lifespan.nanoseconds),
        "liveliness": qos.liveliness.name.lower(),
        "liveliness_lease_duration": int(qos.liveliness_lease_duration.nanoseconds),
        "avoid_ros_namespace_conventions": bool(qos.avoid_ros_namespace_conventions),
    }


def subscription_qos(offered: list[QoSProfile], depth: int) -> QoSProfile:
    """A subscription QoS that matches every offered profile (see the module docstring)."""
    reliable = bool(offered) and all(q.reliability == ReliabilityPolicy.RELIABLE for q in offered)
    latched = bool(offered) and all(q.durability == DurabilityPolicy.TRANSIENT_LOCAL for q in offered)
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=depth,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE,
    )


def _message_class(type_name: str) -> Any:
    """``pkg/msg/Type`` -> the generated Python class (SagtwinError if it is not importable)."""
    parts = type_name.split("/")
    if len(parts) != 3:
        raise SagtwinError(f"unexpected type name {type_name!r}")
    pkg, ns, name = parts
    try:
        return getattr(importlib.import_module(f"{pkg}.{ns}"), name)
    except (ImportError, AttributeError):
        raise SagtwinError(f"the Python module of {type_name} is not installed") from None


#: float parameters that may be 0
ZERO_ALLOWED = ("graph_cache_s",)


class GraphSnapshot:
    """The DDS graph's topics (names and types) as one recorder of a process last asked for them,
    shared by the process's recorders for ``max_age_s``.

    A graph query walks every endpoint of the graph, and every recorder of a fleet's process asks
    for the same graph: one query a period instead of one per recorder."""

    _lock = threading.Lock()
    _by_context: dict[int, GraphSnapshot] = {}

    def __init__(self, node: Node) -> None:
        self.taken = time.monotonic()
        self.topics = node.get_topic_names_and_types()

    @classmethod
    def of(cls, node: Node, max_age_s: float) -> GraphSnapshot:
        """A snapshot no older than ``max_age_s`` (s) of ``node``'s context's graph (a new one if
        ``max_age_s`` is 0)."""
        key = id(node.context)
        with cls._lock:
            snap = cls._by_context.get(key)
            if max_age_s > 0 and snap is not None and time.monotonic() - snap.taken < max_age_s:
                return snap
            snap = cls(node)
            if max_age_s > 0:
                cls._by_context[key] = snap
            return snap


class RecorderNode(Node):
    """Records the selected topics into one MCAP bag (see the module docstring).

    Keyword arguments are passed to :class:`rclpy.node.Node` (e.g. ``context=``,
    ``cli_args=[...]``, ``parameter_overrides=``). Call :meth:`close` (or ``destroy_node``) to
    finish the bag.

    Raises
    ------
    SagtwinError
        A bad parameter value, or the bag file cannot be created.
    """

    def __init__(self, **kwargs: Any) -> None:
        self._closed = True  # until the bag is open (destroy_node before that is harmless)
        self._error: str | None = None
        self._subs: dict[str, Subscription] = {}
        super().__init__("recorder", **kwargs)
        p = self._declare_parameters()
        try:
            self._include = re.compile(p["include_regex"]) if p["include_regex"] else None
            self._exclude = re.compile(p["exclude_regex"]) if p["exclude_regex"] else None
        except re.error as exc:
            raise SagtwinError(f"bad include_regex/exclude_regex: {exc}") from None
        self._depth = p["queue_depth"]
        self._message_info = p["message_info"]
        self._graph_cache_s = p["graph_cache_s"]
        name = p["bag_name"] or default_bag_name(p["mode"], utc_now())
        if not name.endswith(".mcap"):
            name += ".mcap"
        info = lifeline.start_info()
        self._resume = info["checkpoint"] if isinstance(info["checkpoint"].get("in_file"), dict) else {}
        self._skip_until: dict[str, int] = {}
        self._started_ns = time.time_ns()
        self._started_mono = time.monotonic()
        self._matched_at: dict[str, float] = {}  # topic -> monotonic s when all its publishers matched
        self._taken_at: dict[str, float] = {}  # topic -> monotonic s of its last message taken
        self._newest_ns: dict[str, int] = {}  # topic -> newest publish time taken, ns
        self._caught_up: str | None = None  # respawned: "yes" once caught up (see the docstring)
        self.skipped = 0
        """Messages not recorded again: the recovered part of a dead recorder has them."""
        out_dir = Path(p["output_dir"])
        if self._resume:
            first = Path(str(self._resume.get("final") or out_dir / name))
            stem = first.name[: -len(".mcap")] if first.name.endswith(".mcap") else first.name
            stem = re.sub(r"_part\d+$", "", stem)
            name = f"{stem}_part{info['start']}.mcap"
            out_dir = first.parent
            self._skip_until = self._in_dead_part(self._resume)
        self._lock = threading.Lock()
        self._notified = -1
        self._writer = BagWriter(
            out_dir / name,
            chunk_size=p["chunk_size_kib"] * 1024,
            chunk_interval_s=p["chunk_interval_s"],
            custom_data={
                "recorder": "sagtwin_ros",
                "mode": p["mode"],
                "node": self.get_fully_qualified_name(),
            },
        )
        self._closed = False
        self._sub_qos: dict[str, QoSProfile] = {}
        self._ignored: set[str] = set()
        self._warned: set[str] = set()
        self.get_logger().info(
            f"recording to {self._writer.path} "
            f"(written as {self._writer.active_path.name} until the recorder stops)"
        )
        self._live: LiveView | None = None
        self._live_error = ""
        if p["foxglove"]:
            self._start_live_view(p["foxglove_host"], p["foxglove_port"])
        self._recovery: threading.Thread | None = None
        self.recovered: dict[str, Any] | None = None
        if self._resume:
            self._start_recovery(Path(str(self._resume.get("active", ""))))
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self._discovery_periods = (
            p["discovery_period_s"],
            max(p["discovery_period_s"], p["discovery_max_period_s"]),
        )
        self._discover_gap = p["discovery_period_s"]
        self._discovery_timer = self.create_timer(p["discovery_period_s"], self._discover, clock=steady)
        self._diag_timer = self.create_timer(DIAGNOSTICS_PERIOD_S, self._on_diag_timer, clock=steady)
        self._discover()

    def _start_recovery(self, active: Path) -> None:
        """Recover the dead recorder's unfinished file in the background (see the module docstring)."""
        from sagtwin_ros.bag.recover import recover
        from sagtwin_ros.bag.writer import active_in_use

        text = f"respawned: recording into {self._writer.path.name}"
        if not active.name or not active.is_file():
            self.get_logger().warning(f"{text} (the previous part {active} is not there to recover)")
            return
        if active_in_use(active):
            self.get_logger().warning(f"{text}; {active} is still being written by another process")
            return

        def run() -> None:
            try:
                self.recovered = recover(active)
                self._log_info(f"recovered the previous part: {self.recovered['text']}")
            except (OSError, SagtwinError) as exc:
                self.recovered = {"error": str(exc)}
                self._log_error(f"cannot recover the previous part {active}: {exc}")

        self.get_logger().warning(f"{text}; recovering the previous part {active}")
        self._recovery = threading.Thread(target=run, name="recover-part", daemon=True)
        self._recovery.start()

    def _start_live_view(self, host: str, port: int) -> None:
        """Serve the recorded topics to Foxglove (see :mod:`sagtwin_ros.live_view`). A server that
        cannot start is an ERROR diagnostic, not a stop: the bag matters more than the view."""
        try:
            self._live = LiveView(host, port, name=f"sagtwin {self.get_namespace().strip('/') or 'graph'}")
        except SagtwinError as exc:
            self._live_error = str(exc)
            self._log_error(f"{exc}; recording goes on without it")
            return
        self.get_logger().info(
            f"live view: {self._live.url} (Foxglove or Lichtblick: open a Foxglove WebSocket connection)"
        )

    def _checkpoint(self) -> None:
        """After a chunk reached the file: tell the launcher what is safe (call with the lock).

        With the file's size and channels, so that a respawned recorder reads what reached the file
        after the last checkpoint the launcher got (see :meth:`_in_dead_part`)."""
        w = self._writer
        if w.messages_in_file == self._notified or w.closed:
            return
        self._notified = w.messages_in_file
        fields: dict[str, Any] = {
            "active": str(w.active_path.resolve()),
            "final": str(w.path.resolve()),
            "in_file": dict(w.published_in_file),
        }
        with_scan_start = {**fields, "file_bytes": w.bytes_in_file, "channels": w.channel_topics()}
        if len(json.dumps(with_scan_start, separators=(",", ":"))) < CHECKPOINT_MAX_BYTES:
            fields = with_scan_start  # else the respawned recorder reads the dead part from its start
        lifeline.checkpoint(**fields)

    def _in_dead_part(self, resume: dict[str, Any]) -> dict[str, int]:
        """Per topic, the newest publish time (ns) in the dead recorder's file: its last checkpoint's,
        and what reached the file after it (a chunk written just before the kill, a checkpoint the
        launcher did not get), read from the file: the messages the new part must not record again."""
        skip = {str(k): int(v) for k, v in resume["in_file"].items()}
        try:
            start = int(resume["file_bytes"])
            channels = {int(k): str(v) for k, v in dict(resume["channels"]).items()}
        except (KeyError, TypeError, ValueError):
            start, channels = 0, {}
        later = newest_published(Path(str(resume.get("active", ""))), max(start, len(MCAP_MAGIC)), channels)
        newer = {t: v for t, v in later.items() if v > skip.get(t, -1)}
        if newer:
            self.get_logger().info(
                f"the previous part holds newer messages than its last checkpoint on {len(newer)} topic(s)"
                " (not recorded again)"
            )
        return {**skip, **newer}

    def _declare_parameters(self) -> dict[str, Any]:
        """Declare the (read-only) parameters and return their checked values.

        Numbers are declared with dynamic typing so that ``-p chunk_interval_s:=30`` (an integer
        on the command line) is accepted for a float; the values are checked here.
        """
        specs: list[tuple[str, Any, str]] = [
            ("output_dir", "bags", "directory of the bag file (created if missing)"),
            ("bag_name", "", "bag file name; empty: sagtwin_<YYYYmmddTHHMMSSZ>_<mode>.mcap (UTC start)"),
            ("mode", "run", "word used in the default bag name, e.g. run, replay, test"),
            ("include_regex", "", "record topics matching this Python regex (re.search); empty: all"),
            ("exclude_regex", DEFAULT_EXCLUDE, "do not record topics matching this Python regex (re.search)"),
            ("discovery_period_s", 0.2, "period of the topic discovery, s (> 0)"),
            (
                "discovery_max_period_s",
                2.0,
                "the discovery's period doubles while it finds nothing new, up to this, s (>= "
                "discovery_period_s; a graph query costs with the graph's size: a fleet sets more)",
            ),
            (
                "graph_cache_s",
                0.0,
                "the recorders of one process share one graph query (the topics) for this long, s "
                "(>= 0; 0: each queries itself; a fleet sets it: a query walks every endpoint of the graph)",
            ),
            (
                "queue_depth",
                4000,
                "subscription queue depth (keep last), messages (>= 1; at least the publishers' "
                "history, so that a respawned recorder gets all they keep)",
            ),
            (
                "chunk_size_kib",
                256,
                "uncompressed MCAP chunk size, KiB (>= 1; a crash loses at most one chunk)",
            ),
            (
                "chunk_interval_s",
                DEFAULT_CHUNK_INTERVAL_S,
                "a chunk is written at the latest after this, s (> 0)",
            ),
        ]
        out: dict[str, Any] = {}
        info = ParameterDescriptor(
            description="take each message with its DDS info (publish_time = the publisher's source "
            "timestamp); false under an executor that cannot hand it over (rclpy's EventsExecutor: a "
            "fleet): publish_time = log_time, when the recorder took the message",
            read_only=True,
        )
        out["message_info"] = self.declare_parameter("message_info", True, info).value
        if not isinstance(out["message_info"], bool):
            raise SagtwinError(f"parameter message_info must be true or false, got {out['message_info']!r}")
        live = ParameterDescriptor(
            description="serve the recorded topics over the Foxglove WebSocket protocol (live view)",
            read_only=True,
        )
        out["foxglove"] = self.declare_parameter("foxglove", False, live).value
        if not isinstance(out["foxglove"], bool):
            raise SagtwinError(f"parameter foxglove must be true or false, got {out['foxglove']!r}")
        host = ParameterDescriptor(
            description="address the live view binds to (127.0.0.1: this host only)", read_only=True
        )
        out["foxglove_host"] = self.declare_parameter("foxglove_host", DEFAULT_HOST, host).value
        if not isinstance(out["foxglove_host"], str) or not out["foxglove_host"]:
            raise SagtwinError(f"parameter foxglove_host must be an address, got {out['foxglove_host']!r}")
        port = ParameterDescriptor(
            description="TCP port of the live view (0: any free port)", read_only=True, dynamic_typing=True
        )
        out["foxglove_port"] = self.declare_parameter("foxglove_port", DEFAULT_PORT, port).value
        fp = out["foxglove_port"]
        if isinstance(fp, bool) or not isinstance(fp, int) or not 0 <= fp <= 65535:
            raise SagtwinError(f"parameter foxglove_port must be an integer 0..65535, got {fp!r}")
        for name, default, description in specs:
            numeric = isinstance(default, int | float)
            desc = ParameterDescriptor(description=description, read_only=True, dynamic_typing=numeric)
            value = self.declare_parameter(name, default, desc).value
            if isinstance(default, str):
                if not isinstance(value, str):
                    raise SagtwinError(f"parameter {name} must be a string, got {value!r}")
            elif isinstance(default, float):
                zero_ok = name in ZERO_ALLOWED
                number = not isinstance(value, bool) and isinstance(value, int | float)
                if not number or not (value >= 0 if zero_ok else value > 0):
                    bound = ">= 0" if zero_ok else "> 0"
                    raise SagtwinError(f"parameter {name} must be a number {bound}, got {value!r}")
                value = float(value)
            elif isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise SagtwinError(f"parameter {name} must be an integer >= 1, got {value!r}")
            out[name] = value
        return out

    # -- public API --------------------------------------------------------------------------

    @property
    def bag_path(self) -> Path:
        """The final bag file (``*.mcap``); data go to ``<bag_path>.active`` until :meth:`close`."""
        return self._writer.path

    def recorded_counts(self) -> dict[str, int]:
        """Messages recorded per subscribed topic."""
        with self._lock:
            return self._writer.counts()

    def close(self) -> Path | None:
        """Stop recording and finish the bag (idempotent); returns the bag path, or None on failure."""
        if self._closed:
            writer = getattr(self, "_writer", None)
            return None if self._error or writer is None else writer.path
        for sub in list(self._subs.values()):
            try:
                self.destroy_subscription(sub)
            except Exception:  # the context may already be shut down; the handle goes with it
                pass
        self._subs.clear()
        with self._lock:
            self._closed = True
            if self._error:
                self._writer.abort()
                self._log_error(f"bag not finished ({self._error}); recover {self._writer.active_path}")
                return None
            try:
                path = self._writer.close()
            except (OSError, SagtwinError) as exc:
                self._error = str(exc)
                self._log_error(f"cannot finish the bag: {exc}; recover {self._writer.active_path}")
                return None
        if self._live is not None:
            self._live.close()
        counts = self._writer.counts()
        self._log_info(f"bag finished: {path} ({sum(counts.values())} messages on {len(counts)} topics)")
        if self._recovery is not None:
            self._recovery.join(timeout=600.0)  # the previous part must be finished before we exit
        return path

    def destroy_node(self) -> None:
        """Finish the bag, then destroy the node."""
        self.close()
        super().destroy_node()

    # -- discovery ---------------------------------------------------------------------------

    def _selected(self, topic: str) -> bool:
        if self._include is not None and not self._include.search(topic):
            return False
        return not (self._exclude is not None and self._exclude.search(topic))

    def _warn_once(self, key: str, text: str) -> None:
        if key not in self._warned:
            self._warned.add(key)
            self.get_logger().warning(text)

    def _discover(self) -> None:
        """One discovery pass: every ``discovery_period_s`` while topics appear, then
        at a period doubling up to ``discovery_max_period_s`` while nothing changes."""
        if self._closed:
            return
        seen = (len(self._subs), len(self._ignored))
        for topic, types in GraphSnapshot.of(self, self._graph_cache_s).topics:
            if topic in self._ignored or topic in self._subs:
                continue
            if not self._selected(topic):
                self._ignored.add(topic)
                continue
            if len(types) != 1:
                self._warn_once(
                    f"types:{topic}", f"topic {topic} has several types {types}: recording {types[0]}"
                )
            self._subscribe(topic, types[0])
        changed = seen != (len(self._subs), len(self._ignored))
        base, top = self._discovery_periods
        gap = base if changed else min(top, 2.0 * self._discover_gap)
        if gap != self._discover_gap:  # the timer itself slows down: an idle tick wakes the executor
            self._discover_gap = gap
            self._discovery_timer.timer_period_ns = int(gap * 1e9)

    def _subscribe(self, topic: str, type_name: str) -> None:
        infos = [i for i in self.get_publishers_info_by_topic(topic) if i.topic_type == type_name]
        if not infos:
            return  # no publisher yet: its QoS is unknown; try again on the next discovery
        try:
            msg_class = _message_class(type_name)
            hash_text = str(infos[0].topic_type_hash)
            if not hash_text.startswith("RIHS"):
                try:
                    hash_text = installed_type_hash(type_name)
                except SagtwinError:
                    hash_text = ""
            offered = [i.qos_profile for i in infos]
            with self._lock:
                channel_id = self._writer.add_topic(
                    topic, type_name, [qos_to_dict(q) for q in offered], hash_text
                )
        except SagtwinError as exc:
            self._ignored.add(topic)
            self.get_logger().warning(f"not recording {topic} ({type_name}): {exc}")
            return
        qos = subscription_qos(offered, self._depth)
        self._sub_qos[topic] = qos
        if self._live is not None:
            try:
                self._live.advertise(topic, type_name, message_definition(type_name))
            except SagtwinError as exc:
                self._warn_once(f"live:{topic}", f"live view: not serving {topic}: {exc}")
        # a publisher that appears later with a QoS the subscription cannot match: DDS tells
        events = SubscriptionEventCallbacks(incompatible_qos=lambda _e, t=topic: self._check_publishers(t))
        self._subs[topic] = self.create_subscription(
            msg_class, topic, self._make_callback(channel_id, topic), qos, raw=True, event_callbacks=events
        )
        self.get_logger().info(
            f"recording {topic} [{type_name}] ({qos.reliability.name.lower()}, "
            f"{qos.durability.name.lower()}, {len(infos)} publisher(s))"
        )

    def _check_publishers(self, topic: str) -> None:
        """Warn once per publisher of ``topic`` whose QoS the recording subscription cannot match
        (called on the subscription's incompatible-QoS event: a publisher appeared later)."""
        qos = self._sub_qos[topic]
        for info in self.get_publishers_info_by_topic(topic):
            q = info.qos_profile
            if (
                qos.reliability == ReliabilityPolicy.RELIABLE and q.reliability != ReliabilityPolicy.RELIABLE
            ) or (
                qos.durability == DurabilityPolicy.TRANSIENT_LOCAL
                and q.durability != DurabilityPolicy.TRANSIENT_LOCAL
            ):
                self._warn_once(
                    f"qos:{topic}:{info.node_namespace}/{info.node_name}",
                    f"publisher {info.node_namespace.rstrip('/')}/{info.node_name} of {topic} offers "
                    f"{q.reliability.name.lower()}/{q.durability.name.lower()}, incompatible with the "
                    f"recording subscription ({qos.reliability.name.lower()}/{qos.durability.name.lower()}): "
                    "its messages are not recorded",
                )

    # -- data path ---------------------------------------------------------------------------

    def _make_callback(self, channel_id: int, topic: str) -> Callable[..., None]:
        """The raw callback of one topic: append the bytes to the bag, then drain the queue.

        The executor hands over one message per wait; taking the messages already queued
        (up to ``DRAIN_MAX``) in the same callback saves a wait-set round trip per message, so a
        burst of thousands of messages does not overflow the subscription queue. With
        ``message_info`` false the callback takes the message alone (log and publish time: now).
        """
        write = self._writer.write_channel
        lock = self._lock
        now_ns = time.time_ns

        skip_until = self._skip_until.get(topic)
        live = self._live

        def record(data: bytes, info: dict) -> bool:
            received = info.get("received_timestamp") or now_ns()
            published = info.get("source_timestamp") or received
            with lock:
                if self._closed or self._error:
                    return False
                self._taken_at[topic] = time.monotonic()
                if published > self._newest_ns.get(topic, 0):
                    self._newest_ns[topic] = published
                if skip_until is not None and published <= skip_until:
                    self.skipped += 1  # in the recovered part already
                    return True
                try:
                    write(channel_id, received, data, published)
                    if live is not None:  # under the lock: the view gets the bag's order
                        live.log(topic, data, received)  # only queued: the server sends on its threads
                    if self._writer.messages_in_file != self._notified:
                        self._checkpoint()
                except (OSError, SagtwinError) as exc:
                    self._error = str(exc)
                    self._log_error(
                        f"recording stopped: {exc}; recover the data with 'sagtwin bag recover "
                        f"{self._writer.active_path}'"
                    )
                    return False
            return True

        def on_message(data: bytes, info: dict) -> None:
            if not record(data, info):
                return
            drain()

        def on_message_alone(data: bytes) -> None:
            # (no drain: taking more here would give them info the first lacked; an executor that
            # cannot pass info wakes per message at a cost independent of the process's entities)
            record(data, {})

        def drain() -> None:
            sub = self._subs.get(topic)
            if sub is None:
                return
            try:
                with sub.handle:
                    for _ in range(DRAIN_MAX):
                        taken = sub.handle.take_message(sub.msg_type, True)
                        if taken is None or not record(taken[0], taken[1]):
                            break
            except InvalidHandle:  # destroyed meanwhile
                pass

        return on_message if self._message_info else on_message_alone

    def last_taken(self) -> float:
        """:func:`time.monotonic` of the last message taken (the node's start if none yet), s."""
        with self._lock:
            return max(self._taken_at.values(), default=self._started_mono)

    def caught_up(self) -> str:
        """``yes`` once a respawned recorder has the publishers' history (see the module docstring),
        else ``no: <what it waits for>``; ``yes`` for a recorder that did not resume."""
        if not self._resume or self._caught_up == "yes":
            return "yes"
        if self._recovery is not None and self._recovery.is_alive():
            return "no: recovering the previous part"
        now = time.monotonic()
        waiting = []
        for topic in sorted(self._skip_until):
            sub = self._subs.get(topic)
            n_pub = self.count_publishers(topic)
            if sub is None or n_pub == 0 or sub.get_publisher_count() < n_pub:
                self._matched_at.pop(topic, None)
                waiting.append(f"{topic} (publishers)")
                continue
            matched = self._matched_at.setdefault(topic, now)
            taken = self._taken_at.get(topic)
            if taken is None:
                if now - matched < CATCH_UP_EMPTY_S:
                    waiting.append(f"{topic} (history)")
            elif self._newest_ns.get(topic, 0) <= self._started_ns and now - taken < CATCH_UP_QUIET_S:
                waiting.append(f"{topic} (history)")
        if waiting:
            return "no: " + ", ".join(waiting)
        self._caught_up = "yes"
        self._log_info("caught up: every publisher of the recorded topics matched and its history in")
        return "yes"

    def _on_diag_timer(self) -> None:
        caught_up = self.caught_up() if not self._closed else "yes"
        with self._lock:
            if not self._closed and not self._error:
                try:
                    self._writer.flush_if_due()
                    self._checkpoint()
                except (OSError, SagtwinError) as exc:
                    self._error = str(exc)
                    self._log_error(f"recording stopped: {exc}")
            w = self._writer
            values = {
                "file": str(w.path),
                "active_file": "" if w.closed else str(w.active_path),
                "messages": str(w.message_count),
                "messages_in_file": str(w.messages_in_file),
                "topics": str(len(self._subs)),
                "caught_up": caught_up,
            }
            if self._live is not None:
                values["live_view"] = self._live.url
                values["live_view_forwarded"] = str(self._live.forwarded)
            elif self._live_error:
                values["live_view"] = f"off: {self._live_error}"
            if self._resume:
                values["skipped_already_recorded"] = str(self.skipped)
                rec = self.recovered
                values["previous_part"] = (
                    "recovering" if rec is None else rec.get("output", f"not recovered: {rec.get('error')}")
                )
            values.update((topic, str(n)) for topic, n in w.counts().items())
        status = DiagnosticStatus(
            level=DiagnosticStatus.ERROR
            if self._error
            else (DiagnosticStatus.WARN if self._live_error else DiagnosticStatus.OK),
            name=STATUS_NAME,
            message=self._error or ("recording; live view off" if self._live_error else "recording"),
            hardware_id=self.get_fully_qualified_name(),
            values=[KeyValue(key=k, value=v) for k, v in values.items()],
        )
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = self.get_clock().now().to_msg()
        self._diag_pub.publish(msg)

    # -- logging that also works after the context is shut down -----------------------------

    def _log_info(self, text: str) -> None:
        try:
            self.get_logger().info(text)
        except Exception:  # rclpy logging already finalised
            print(f"[recorder] {text}", file=sys.stderr)

    def _log_error(self, text: str) -> None:
        try:
            self.get_logger().error(text)
        except Exception:
            print(f"[recorder] error: {text}", file=sys.stderr)


def main(args: list[str] | None = None) -> int:
    """Run the recorder until SIGINT/SIGTERM, then finish the bag; returns the exit status.

    ``args`` are the command-line arguments for rclpy (``--ros-args ...``); default
    ``sys.argv``. Exit status 0 on a clean stop, 1 if the bag could not be finished, 2 on a bad
    parameter.
    """
    stop = threading.Event()

    def on_signal(signum: int, frame: Any) -> None:
        stop.set()

    # Our own handlers: a signal only sets a flag (no KeyboardInterrupt in the middle of a write);
    # the spin loop below wakes at least every 0.1 s and then finishes the bag.
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    lifeline.watch_launcher()  # a launcher that dies sends us SIGTERM: the bag is finished
    node: RecorderNode | None = None
    status = 0
    try:
        node = RecorderNode()
        lifeline.notify(ready=True, node=node.get_name())
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        while not stop.is_set() and rclpy.ok():
            executor.spin_once(timeout_sec=0.1)
        # take what the middleware has delivered or is still delivering before finishing the bag
        # (the launcher stops the recorder after the other nodes: their last messages are in flight)
        stopped = time.monotonic()
        end = stopped + SHUTDOWN_DRAIN_MAX_S
        while rclpy.ok() and time.monotonic() < min(end, max(stopped, node.last_taken()) + SHUTDOWN_DRAIN_S):
            executor.spin_once(timeout_sec=0.02)
    except SagtwinError as exc:
        print(f"recorder: error: {exc}", file=sys.stderr)
        status = 2
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            if node.close() is None:
                status = status or 1
            node.destroy_node()
        rclpy.try_shutdown()
        for s, handler in previous.items():
            signal.signal(s, handler)
    return status


if __name__ == "__main__":
    sys.exit(main())
