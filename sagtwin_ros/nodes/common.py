"""What every node of the graph shares: the topic contract, QoS per topic, parameters, diagnostics.

Topic names are relative, so they sit under the node's namespace (``/sag`` by default, set with
``-r __ns:=/mill1``) and can be remapped (``-r process/sample:=/dcs/mill1/sample``). ``/clock``
and ``/diagnostics`` are absolute, as in every ROS 2 system.

QoS (see the README's topic contract):

- every per-instant stream (CVs, MVs, setpoints, forecasts, errors, detector status, retrain
  events): RELIABLE, TRANSIENT_LOCAL, KEEP_LAST 1000 (:data:`QOS_STREAM`). The deep queue lets a
  recorder or a detector fall behind for a few seconds at ``--max`` rate without losing data, and
  the publisher keeps its last 1000 messages for a late joiner: a respawned node (or recorder)
  rebuilds its state from them and makes up what it missed while it was down;
- the measurements ``process/sample``: the same with a deeper history, ``sample_history`` samples
  (:func:`sample_qos`; parameter of the publishers and subscribers, default
  :data:`SAMPLE_HISTORY`): enough for a respawned ``narx_plant`` to rebuild its history window and
  its retrain windows. A subscriber can take ``sample_durability:=volatile`` for a source of its
  own that publishes VOLATILE (a TRANSIENT_LOCAL subscription does not match a VOLATILE publisher;
  the node says so on ``/diagnostics``);
- limits y^LIM and model info: RELIABLE, TRANSIENT_LOCAL, KEEP_LAST 1 (latched: a late joiner
  gets the value in force);
- ``/clock``: BEST_EFFORT, KEEP_LAST 1 (what rclpy's time source subscribes with);
- ``/diagnostics``: RELIABLE, VOLATILE, KEEP_LAST 100.
"""

from __future__ import annotations

import math
import signal
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from typing import Any

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import ParameterDescriptor, ParameterType
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

# ---------------------------------------------------------------------------------- topic names
SAMPLE = "process/sample"  #: ProcessSample, measured by the process / a DCS bridge / a bag replay
CV = "cv"  #: ControlledVariables, the twin's CVs (simulation mode)
MV = "mv"  #: ManipulatedVariables, the regulatory model's MVs
SETPOINTS = "setpoints"  #: Setpoints, the expert model's setpoints
LIMITS = "limits"  #: Limits y^LIM in force (latched)
FORECAST = "forecast"  #: Forecast, the N-step closed-loop forecast (tracking mode)
PREDICTION_ERROR = "prediction_error"  #: PredictionError, one-step errors (tracking mode)
DETECTOR_STATUS = "detector/status"  #: DetectorStatus, one per CV per instant
RETRAIN_EVENTS = "retrain/events"  #: RetrainEvent, outcome of every retrain job
MODEL_INFO = "model_info"  #: ModelInfo of the live NARX (latched)
ADVISORY_LIMITS = "advisory/limits"  #: Limits the supervisor advises (latched; the DCS bridge's)
SUPERVISOR_ADVICE = "supervisor/advice"  #: SupervisorAdvice, the supervisor's advice per instant
RETRAIN_SERVICE = "retrain"  #: Retrain service of narx_plant
CLOCK = "/clock"
DIAGNOSTICS = "/diagnostics"

# ---------------------------------------------------------------------------------- QoS
STREAM_HISTORY = 1000  #: messages of every stream a publisher keeps for a late joiner
SAMPLE_HISTORY = 3600  #: default samples of ``process/sample`` kept (5 h of 5-s samples)
QOS_STREAM = QoSProfile(
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
    history=HistoryPolicy.KEEP_LAST,
    depth=STREAM_HISTORY,
)

QOS_STREAM_LIVE = QoSProfile(
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
    history=HistoryPolicy.KEEP_LAST,
    depth=STREAM_HISTORY,
)
"""A subscription to a stream that wants only what is published from now on (no history when it
joins late: e.g. the DCS bridge writing the latest forecast to the DCS). Matches QOS_STREAM."""


def sample_qos(depth: int = SAMPLE_HISTORY, durability: str = "transient_local") -> QoSProfile:
    """The QoS of ``process/sample``: :data:`QOS_STREAM` with ``depth`` samples of history
    (``durability`` ``"volatile"`` for a subscription to a VOLATILE source of one's own)."""
    if durability not in ("transient_local", "volatile"):
        from sagtwin_ros.errors import SagtwinError

        raise SagtwinError(f"sample_durability must be transient_local or volatile, got {durability!r}")
    if not (isinstance(depth, int) and depth >= 1):
        from sagtwin_ros.errors import SagtwinError

        raise SagtwinError(f"sample_history must be an integer >= 1 (samples), got {depth!r}")
    return QoSProfile(
        reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL
        if durability == "transient_local"
        else DurabilityPolicy.VOLATILE,
        history=HistoryPolicy.KEEP_LAST,
        depth=int(depth),
    )


QOS_LATCHED = QoSProfile(
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
    history=HistoryPolicy.KEEP_LAST,
    depth=1,
)
QOS_CLOCK = QoSProfile(
    reliability=ReliabilityPolicy.BEST_EFFORT,
    durability=DurabilityPolicy.VOLATILE,
    history=HistoryPolicy.KEEP_LAST,
    depth=1,
)
QOS_DIAGNOSTICS = QoSProfile(
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
    history=HistoryPolicy.KEEP_LAST,
    depth=100,
)
"""``/diagnostics``: reliable, volatile, 100 statuses deep. Events (a rejected sample, an ignored
limit) come in bursts: a node that rejects five samples in a row publishes five statuses at once,
and several nodes share one listener. Ten deep, a listener busy for a moment lost some of them."""

#: topic -> (message type name, QoS name) of the graph, for the README and the tests
CONTRACT: dict[str, tuple[str, str]] = {
    SAMPLE: ("sagtwin_msgs/msg/ProcessSample", "samples"),
    CV: ("sagtwin_msgs/msg/ControlledVariables", "stream"),
    MV: ("sagtwin_msgs/msg/ManipulatedVariables", "stream"),
    SETPOINTS: ("sagtwin_msgs/msg/Setpoints", "stream"),
    LIMITS: ("sagtwin_msgs/msg/Limits", "latched"),
    FORECAST: ("sagtwin_msgs/msg/Forecast", "stream"),
    PREDICTION_ERROR: ("sagtwin_msgs/msg/PredictionError", "stream"),
    DETECTOR_STATUS: ("sagtwin_msgs/msg/DetectorStatus", "stream"),
    RETRAIN_EVENTS: ("sagtwin_msgs/msg/RetrainEvent", "stream"),
    MODEL_INFO: ("sagtwin_msgs/msg/ModelInfo", "latched"),
    ADVISORY_LIMITS: ("sagtwin_msgs/msg/Limits", "latched"),
    SUPERVISOR_ADVICE: ("sagtwin_msgs/msg/SupervisorAdvice", "stream"),
    CLOCK: ("rosgraph_msgs/msg/Clock", "clock"),
    DIAGNOSTICS: ("diagnostic_msgs/msg/DiagnosticArray", "diagnostics"),
}

# ---------------------------------------------------------------------------------- time stamps
NS_PER_S = 1_000_000_000


def stamp_to_ns(stamp: Any) -> int:
    """``builtin_interfaces/Time`` -> integer nanoseconds."""
    return int(stamp.sec) * NS_PER_S + int(stamp.nanosec)


def ns_to_stamp(ns: int, stamp: Any) -> Any:
    """Write integer nanoseconds into a ``builtin_interfaces/Time`` and return it."""
    stamp.sec, stamp.nanosec = divmod(int(ns), NS_PER_S)
    return stamp


def seconds_to_ns(t_s: float) -> int:
    """Seconds (e.g. epoch s of a 30-s instant) -> integer ns, rounded to the microsecond so that
    stamps made from the same instant on different nodes are identical."""
    return int(round(float(t_s) * 1e6)) * 1000


def finite(*values: float) -> bool:
    """True when every value is a finite float."""
    return all(math.isfinite(v) for v in values)


# ---------------------------------------------------------------------------------- parameters
_TYPES = {
    bool: ParameterType.PARAMETER_BOOL,
    int: ParameterType.PARAMETER_INTEGER,
    float: ParameterType.PARAMETER_DOUBLE,
    str: ParameterType.PARAMETER_STRING,
}


def declare_stamp_guard(node: Node, period: str, item: str) -> tuple[float, int]:
    """Declare the far-future stamp guard's parameters of a node (:class:`~sagtwin_ros.stamps.JumpGuard`)
    and return ``(stamp_jump_periods, stamp_confirm)``; ``period`` names the unit of the node's input
    stream (``sample periods``, ``instants``) and ``item`` what it takes (plural)."""
    from sagtwin_ros.stamps import CONFIRM, JUMP_PERIODS

    jump = declare(
        node,
        "stamp_jump_periods",
        JUMP_PERIODS,
        f"{item} stamped more than this many {period} after the last one are held until stamp_confirm "
        "later ones confirm them (a bad stamp far ahead is then dropped)",
        read_only=True,
    )
    confirm = declare(
        node,
        "stamp_confirm",
        CONFIRM,
        f"{item} that must continue a far forward jump before it is taken (its delay)",
        read_only=True,
    )
    return float(jump), int(confirm)


STAMP_COUNT_KEYS = {"held": "stamps_held", "dropped": "stamps_dropped", "confirmed": "jumps_confirmed"}
"""A :class:`~sagtwin_ros.stamps.JumpGuard`'s counts -> the names a node's status gives them."""


def stamp_counts(guard_counts: dict[str, int]) -> dict[str, int]:
    """A stamp guard's counts under the names of a node's status (:data:`STAMP_COUNT_KEYS`)."""
    return {name: int(guard_counts[key]) for key, name in STAMP_COUNT_KEYS.items()}


def declare(
    node: Node,
    name: str,
    default: Any,
    description: str,
    *,
    read_only: bool = False,
    dynamic_typing: bool = False,
) -> Any:
    """Declare a parameter with a descriptor (description, type, read-only) and return its value.

    Lists of floats/strings are declared with ``dynamic_typing`` off and their array type. A
    parameter declared already (a managed node configured again) keeps its value.
    """
    if node.has_parameter(name):  # declared by an earlier configure of a managed node
        return node.get_parameter(name).value
    desc = ParameterDescriptor(description=description, read_only=read_only, dynamic_typing=dynamic_typing)
    if type(default) in _TYPES:
        desc.type = _TYPES[type(default)]
    elif isinstance(default, list) and default and all(isinstance(v, float) for v in default):
        desc.type = ParameterType.PARAMETER_DOUBLE_ARRAY
    elif isinstance(default, list) and all(isinstance(v, str) for v in default):
        desc.type = ParameterType.PARAMETER_STRING_ARRAY
    from rclpy.exceptions import InvalidParameterTypeException

    try:
        return node.declare_parameter(name, default, desc).value
    except InvalidParameterTypeException as exc:  # a user's value of the wrong type: exit 2
        from sagtwin_ros.errors import SagtwinError

        hint = f" (write e.g. {default!r})" if isinstance(default, float) else ""
        raise SagtwinError(f"parameter {name}: {str(exc).rsplit(': ', 1)[0]}{hint}") from None


# ---------------------------------------------------------------------------------- diagnostics
# diagnostic levels as ints (DiagnosticStatus.OK etc. are 1-byte ``bytes`` in rclpy)
OK = 0
WARN = 1
ERROR = 2
STALE = 3


class Diagnostics:
    """Publishes ``diagnostic_msgs/DiagnosticArray`` on ``/diagnostics`` for one node.

    Status names follow diagnostic_updater: ``"<node>: <task>"``. :meth:`report` publishes one
    status at once (for events such as a rejected message); :meth:`set` keeps a periodic status
    that :meth:`publish` sends (call it from a 1-s timer).
    """

    def __init__(self, node: Node, hardware_id: str = "sag_mill") -> None:
        self._node = node
        self._pub = node.create_publisher(DiagnosticArray, DIAGNOSTICS, QOS_DIAGNOSTICS)
        self._hw = hardware_id
        self._periodic: dict[str, DiagnosticStatus] = {}
        self.counts: dict[str, int] = {}

    def _status(self, task: str, level: int, message: str, values: dict[str, Any] | None) -> DiagnosticStatus:
        st = DiagnosticStatus()
        st.level = level if isinstance(level, bytes) else bytes([int(level)])
        st.name = f"{self._node.get_name()}: {task}"
        st.message = message
        st.hardware_id = self._hw
        st.values = [KeyValue(key=str(k), value=str(v)) for k, v in (values or {}).items()]
        return st

    def report(self, task: str, level: int, message: str, values: dict[str, Any] | None = None) -> None:
        """Publish one status now (and count it per task); warnings and errors are also logged."""
        self.counts[task] = self.counts.get(task, 0) + 1
        msg = DiagnosticArray()
        msg.header.stamp = self._node.get_clock().now().to_msg()
        msg.status = [self._status(task, level, message, values)]
        self._pub.publish(msg)
        if level >= WARN:
            self._node.get_logger().warning(f"{task}: {message}", throttle_duration_sec=5.0)

    def set(self, task: str, level: int, message: str, values: dict[str, Any] | None = None) -> None:
        """Set the periodic status of ``task``."""
        self._periodic[task] = self._status(task, level, message, values)

    def publish(self) -> None:
        """Publish the periodic statuses."""
        if not self._periodic:
            return
        msg = DiagnosticArray()
        msg.header.stamp = self._node.get_clock().now().to_msg()
        msg.status = list(self._periodic.values())
        self._pub.publish(msg)


# ---------------------------------------------------------------------------------- timers
def wall_timer(node: Node, period_s: float, callback: Callable[[], None]) -> Any:
    """A timer on the steady (wall) clock. Nodes with ``use_sim_time`` would otherwise have timers
    that only run while ``/clock`` advances, and the graph could not start (the process waits
    for the other nodes' diagnostics before it publishes the first ``/clock``)."""
    from rclpy.clock import Clock, ClockType

    return node.create_timer(period_s, callback, clock=Clock(clock_type=ClockType.STEADY_TIME))


def poll_timer(node: Node, default_s: float, callback: Callable[[], None], what: str) -> Any:
    """The node's polling timer (:func:`wall_timer`) with the period of its parameter
    ``poll_period_s`` (default ``default_s``, s): how often ``what`` is checked besides the message
    callbacks. Every tick wakes the executor, whose cost grows with the entities it serves: a
    fleet of mills composed in one process sets a longer period."""
    from sagtwin_ros.errors import SagtwinError

    period = declare(
        node, "poll_period_s", float(default_s), f"how often {what} is checked, s (wall; > 0)", read_only=True
    )
    if not period > 0:
        raise SagtwinError(f"parameter poll_period_s must be > 0 s, got {period!r}")
    return wall_timer(node, period, callback)


# ---------------------------------------------------------------------------------- main()
def _node_name(factory: Callable[..., Node], args: Sequence[str] | None) -> str:
    """The name a node will have (``-r __node:=NAME`` or its module's name), for early errors."""
    for arg in list(args) if args is not None else sys.argv:
        if arg.startswith("__node:="):  # -r / --remap __node:=NAME
            return arg.split(":=", 1)[1]
    return getattr(factory, "__module__", "node").rsplit(".", 1)[-1]


def announce_start(node: Node) -> dict[str, Any]:
    """Put the node's start in its periodic diagnostics: status ``"<node>: process"``.

    Level OK and message ``started`` for the first process of the node in its launch; WARN and
    ``respawned by the launcher ...`` for a respawned one, with the values ``pid``, ``start``
    (1 = first), ``respawns`` and ``last_exit`` (how the previous process ended), so that a bag
    of the run says which node was respawned when (:func:`sagtwin_ros.graph_report.read_bag`).
    Needs the node's :class:`Diagnostics` as ``node.diag`` (every node of the graph has one);
    returns the values (:func:`sagtwin_ros.launcher.lifeline.start_info` plus the PID).
    """
    import os

    from sagtwin_ros.launcher import lifeline

    info = {"pid": os.getpid(), **lifeline.start_info()}
    info.pop("checkpoint", None)  # the node says where it resumed itself
    diag = getattr(node, "diag", None)
    if isinstance(diag, Diagnostics):
        if info["respawns"]:
            text = f"respawned by the launcher: start {info['start']}"
            if info["last_exit"]:
                text += f" (the previous process ended with {info['last_exit']})"
            diag.set("process", WARN, text, info)
            node.get_logger().warning(text)
        else:
            diag.set("process", OK, "started", info)
    return info


def report_progress(
    node: Node,
    done: int,
    total: int | None,
    started: bool,
    period_s: float = 0.0,
    rate: float = 0.0,
    unit: str = "samples published",
) -> bool:
    """Tell the launcher how far the node's job is, for its stall watchdog (call it every second).

    ``done`` counts the work done (samples published), ``total`` is the whole job (``None`` if
    open-ended), ``started`` is True once the work began. The job is *running* (``done`` should
    grow) while started and ``done < total``; the watchdog does not judge the wait for the graph
    before the start nor the drain after the last sample. At ``rate`` x real time with a sample
    period ``period_s`` (s) one step takes ``period_s / rate`` s of wall time: the launcher then
    allows at least 4 steps without progress. ``unit`` names what ``done`` counts, in the
    launcher's messages. Returns False when no launcher listens
    (``ros2 launch``, a node run by hand).
    """
    from sagtwin_ros.launcher import lifeline

    interval = float(period_s) / float(rate) if rate and rate > 0 and period_s > 0 else 0.0
    return lifeline.notify(
        node=node.get_name(),
        progress=int(done),
        total=None if total is None else int(total),
        running=bool(started) and (total is None or done < total),
        unit=unit,
        interval_s=interval,
    )


def resume_point() -> dict[str, Any]:
    """The checkpoint the previous process of this node left with the launcher (``{}`` for a first
    start, or when the node runs outside ``sagtwin launch``): where a respawned node resumes. See
    :func:`sagtwin_ros.launcher.lifeline.checkpoint`."""
    from sagtwin_ros.launcher import lifeline

    return dict(lifeline.start_info()["checkpoint"])


def resumed_after(node: Node, diag: Diagnostics, outputs: str) -> float | None:
    """The stamp (s since 1970) after which a respawned node resumes publishing its ``outputs``
    (e.g. "MVs"), said in the log and on ``/diagnostics``; ``None`` for a first start."""
    resume = resume_point()
    if "t_s" not in resume:
        return None
    t_s = float(resume["t_s"])
    diag.report("resume", WARN, f"respawned: resuming after the {outputs} of {t_s:.0f} s")  # (logged)
    return t_s


def checkpoint(**fields: Any) -> None:
    """Tell the launcher where this node's work stands (e.g. ``t_s``: the stamp of the last instant
    whose outputs it published); a respawned process gets it from :func:`resume_point`. Call it
    right after publishing: a process killed between the two publishes at most that instant twice."""
    from sagtwin_ros.launcher import lifeline

    lifeline.checkpoint(**fields)


def one_line(exc: BaseException) -> str:
    """``"Type: message"`` of an exception on one line (at most 300 characters)."""
    text = " ".join(str(exc).split())
    name = type(exc).__name__
    return (name if not text else text if name == "SagtwinError" else f"{name}: {text}")[:300]


def guarded(
    node: Node,
    diag: Diagnostics,
    task: str,
    fn: Callable[..., Any],
    on_error: Callable[[BaseException], None] | None = None,
) -> Callable[..., Any]:
    """``fn`` (a callback on data) that never raises: an exception becomes an ERROR status
    ``"<node>: <task>"`` on ``/diagnostics`` (counted in ``diag.counts``; the first traceback of
    each task is logged), ``on_error(exc)`` runs (e.g. to publish the instant's output with the
    reason), and the node goes on with its next input. A node of the graph never dies on data."""
    logged: set[str] = set()

    def run(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except Exception as exc:  # noqa: BLE001 - degrade, never die (the reason is reported)
            diag.report(task, ERROR, f"error on an input, skipped: {one_line(exc)}")
            if task not in logged:
                import traceback

                logged.add(task)
                node.get_logger().error(f"{task}: {traceback.format_exc()}")
            if on_error is not None:
                try:
                    on_error(exc)
                except Exception as exc2:  # noqa: BLE001
                    diag.report(task, ERROR, f"error while reporting an error: {one_line(exc2)}")
            return None

    return run


def spin_node(
    factory: Callable[..., Node],
    args: Sequence[str] | None = None,
    finished: Callable[[Node], bool] | None = None,
    linger_s: float = 1.0,
) -> int:
    """Run one node in its own process until Ctrl-C/SIGTERM or until ``finished(node)`` (default:
    the node's ``finished`` attribute, for nodes that end their job).

    A :class:`~sagtwin_ros.nodes.managed.ManagedNode` is configured and activated here when its
    ``autostart`` parameter is true; else it waits for a lifecycle manager (``sagtwin launch``).

    Exit status: 0 for a clean end (finished, SIGINT, SIGTERM, or the launcher gone); 2 for a
    :class:`~sagtwin_ros.errors.SagtwinError` raised while the node is built or configured (a
    configuration error: a user mistake that would happen again, so ``sagtwin launch`` does not
    respawn it and ends the launch with status 2); 1 for one raised later, while the node runs (a
    run-time failure on data: the launcher may respawn the node). Both are printed as one line
    ``<node>: error: ...``. SIGTERM is handled like SIGINT.

    Under ``sagtwin launch`` the process also stops when the launcher dies
    (:func:`sagtwin_ros.launcher.lifeline.watch_launcher`), tells the launcher once it is built
    (a managed node: that it waits unconfigured, then once it is configured), and records its
    start (:func:`announce_start`).
    """
    from sagtwin_ros.errors import SagtwinError
    from sagtwin_ros.launcher import lifeline
    from sagtwin_ros.nodes.managed import ManagedNode, bring_up

    lifeline.watch_launcher()
    rclpy.init(args=list(args) if args is not None else None)
    signal.signal(signal.SIGTERM, lambda *_: (_ for _ in ()).throw(KeyboardInterrupt()))
    node: Node | None = None
    built = False
    code = 0
    try:
        node = factory()
        managed = isinstance(node, ManagedNode)
        if managed and node.autostart:
            bring_up(node)
        built = not managed or node.autostart
        announce_start(node)
        if built:
            lifeline.notify(ready=True, node=node.get_name())
        else:  # a lifecycle manager (sagtwin launch) configures and activates it
            lifeline.notify(lifecycle="unconfigured", node=node.get_name(), namespace=node.get_namespace())
        ex = SingleThreadedExecutor()
        ex.add_node(node)
        while rclpy.ok():
            ex.spin_once(timeout_sec=0.1)
            if managed and not built:
                if node.crash is not None:
                    raise node.crash
                if node.config_error:
                    raise SagtwinError(node.config_error)
                if node.state in ("inactive", "active"):
                    built = True  # configured: as a plain node once it is built
                    lifeline.notify(ready=True, node=node.get_name())
            if finished(node) if finished is not None else getattr(node, "finished", False):
                # linger so that reliable subscribers (the recorder) get the last messages
                end = time.monotonic() + linger_s
                while rclpy.ok() and time.monotonic() < end:
                    ex.spin_once(timeout_sec=0.05)
                break
    except SagtwinError as exc:
        name = node.get_name() if node is not None else _node_name(factory, args)
        print(f"{name}: error: {exc}", file=sys.stderr)
        code = 1 if built else 2
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception:
        if rclpy.ok():
            raise
        # stopped (SIGINT/SIGTERM shut the context down) while the node was still being built
    finally:
        if node is not None:
            close = getattr(node, "close", None)
            if close is not None:
                close()
            node.destroy_node()
        try:
            rclpy.try_shutdown()
        except RuntimeError:  # (RCLError) the SIGINT handler shut the context down meanwhile
            pass
    return code


def as_list(values: Iterable[float]) -> list[float]:
    """A list of plain floats (for message arrays and parameters)."""
    return [float(v) for v in values]


class GraphReady:
    """Waits for the nodes ``names`` to be up before this node starts, and (:meth:`subscribed`)
    for DDS to have matched their subscriptions to this node's publisher.

    Under a lifecycle manager (``sagtwin launch``: the node's ``autostart`` is false) the manager
    activates this node only once those nodes are active, so they count as up at once. Without one
    (``ros2 launch``, ``ros2 run``) a node counts as up once it has published a status on
    ``/diagnostics`` (every node of the graph does so, at 1 Hz, once it is active). Seeing the
    node's name in the graph is not enough: names appear before the subscriptions exist, and early
    messages would be lost."""

    def __init__(self, node: Node, names: Iterable[str], timeout_s: float = 120.0) -> None:
        self.want = {n for n in names if n}
        self.seen: set[str] = set()
        self.timeout_s = float(timeout_s)
        self._t0 = time.monotonic()
        self._node = node
        self._matched: set[tuple[str, frozenset[str]]] = set()
        if getattr(node, "autostart", True) is False:
            self.seen = set(self.want)  # the manager activated this node after them
        else:
            node.create_subscription(DiagnosticArray, DIAGNOSTICS, self._on_diag, QOS_DIAGNOSTICS)

    def _on_diag(self, msg: DiagnosticArray) -> None:
        for st in msg.status:
            self.seen.add(st.name.split(":", 1)[0].strip())

    def subscribed(self, publisher: Any, names: Iterable[str]) -> bool:
        """The nodes ``names`` (of those awaited) subscribe to ``publisher``'s topic.

        Once true for a topic and names, true from then on without asking again: a graph query
        walks every endpoint of the DDS graph (in a fleet, thousands), and what comes after the
        start is the peers' and the streams' business (watchdogs, durable history)."""
        want = {n for n in names if n} & self.want
        key = (publisher.topic_name, frozenset(want))
        if key in self._matched:
            return True
        have = {i.node_name for i in self._node.get_subscriptions_info_by_topic(publisher.topic_name)}
        if want <= have:
            self._matched.add(key)
            return True
        if time.monotonic() - self._t0 > self.timeout_s:
            self._node.get_logger().error(
                f"nodes {sorted(want - have)} never subscribed to {publisher.topic_name}; starting anyway"
            )
            self.want -= want - have
            return True
        return False

    def missing(self) -> list[str]:
        """Nodes not yet ready."""
        return sorted(self.want - self.seen)

    def ready(self) -> bool:
        """All nodes ready, or the timeout passed (logged as an error)."""
        if not self.missing():
            return True
        now = time.monotonic()
        if now - self._t0 > self.timeout_s:
            self._node.get_logger().error(f"nodes {self.missing()} never became ready; starting without them")
            self.want = set()
            return True
        return False


class PeerWatchdog:
    """Tells when a peer of a node falls silent: "peer X silent for T s", on ``/diagnostics``.

    A peer is another node of the graph. It is *heard* whenever it publishes a status on
    ``/diagnostics`` (every node of the graph does, at 1 Hz, from a wall timer; so a peer that
    died, hangs in a callback or lost its DDS link falls silent), and whenever the owner calls
    :meth:`heard` (e.g. from the callback of a topic the peer publishes, to watch the data flow
    itself). A peer not heard for ``timeout_s`` (wall time; counted from the watchdog's creation
    for a peer never heard) is *silent*. Name a peer as its status names start: the node name
    without namespace (as :class:`GraphReady`).

    Every ``period_s`` the watchdog updates the periodic status ``"<node>: <task>"`` of ``diag``
    (WARN ``"narx_plant silent for 12 s"`` while a peer is silent, OK ``"all 3 peers heard"``
    otherwise; values: seconds since each peer was heard), reports each change at once
    (:meth:`Diagnostics.report`, which also logs it) and calls ``on_change(peer, silent,
    silent_s)``, where the node decides what to do (stop waiting for the peer, degrade, end its
    job with a clear status). Usage in a node::

        self.peers = c.PeerWatchdog(self, ["narx_plant"], 10.0, diag=self.diag, on_change=self._peer)

        def _peer(self, peer: str, silent: bool, silent_s: float) -> None:
            ...  # e.g. flow control: stop waiting for narx_plant's acknowledgements

        self.peers.alive("narx_plant")  # anywhere: bool

    The timeout should span several heartbeats (default 10 s = 10 diagnostics periods), longer if
    the peer has callbacks that legitimately block its executor for longer.

    ``on_restart(peer, old_pid, new_pid)`` is called when a peer announces another process id than
    before (its ``"<peer>: process"`` status): it was respawned, and what it held in memory (e.g.
    a retrain job in progress) is gone. ``on_status(peer, task, values)`` is called for every
    status of a watched peer (its key/values as a dict), e.g. to read where the peer has got to.
    """

    def __init__(
        self,
        node: Node,
        peers: Iterable[str],
        timeout_s: float = 10.0,
        *,
        diag: Diagnostics | None = None,
        on_change: Callable[[str, bool, float], None] | None = None,
        period_s: float = 1.0,
        task: str = "peers",
        on_restart: Callable[[str, str, str], None] | None = None,
        on_status: Callable[[str, str, dict[str, str]], None] | None = None,
    ) -> None:
        if not (timeout_s > 0 and math.isfinite(timeout_s)):
            raise ValueError(f"timeout_s must be a positive number of seconds, got {timeout_s}")
        self.timeout_s = float(timeout_s)
        self.task = task
        self._node = node
        self._diag = diag
        self._on_change = on_change
        self._t0 = time.monotonic()
        self._last: dict[str, float | None] = {p: None for p in peers if p and p != node.get_name()}
        self._silent: set[str] = set()
        self._on_restart = on_restart
        self._on_status = on_status
        self.pids: dict[str, str] = {}
        """The process id each peer announced (its ``"<peer>: process"`` status, :func:`announce_start`)."""
        self.transitions: list[tuple[str, bool, float]] = []
        """Every change seen: ``(peer, silent, seconds silent)``."""
        self._sub = node.create_subscription(DiagnosticArray, DIAGNOSTICS, self._on_diag, QOS_DIAGNOSTICS)
        self._timer = wall_timer(node, period_s, self.check)

    @property
    def peers(self) -> list[str]:
        """The watched peers."""
        return sorted(self._last)

    def _on_diag(self, msg: DiagnosticArray) -> None:
        for st in msg.status:
            name, _, task = st.name.partition(":")
            name = name.strip()
            if name not in self._last:
                continue
            self._last[name] = time.monotonic()
            if task.strip() == "process":
                pid = next((kv.value for kv in st.values if kv.key == "pid"), "")
                old = self.pids.get(name)
                if pid and pid != old:
                    self.pids[name] = pid
                    if old is not None and self._on_restart is not None:
                        self._on_restart(name, old, pid)
            if self._on_status is not None:
                self._on_status(name, task.strip(), {kv.key: kv.value for kv in st.values})

    def heard(self, peer: str) -> None:
        """Note that ``peer`` was heard now (a watched peer; others are ignored)."""
        if peer in self._last:
            self._last[peer] = time.monotonic()

    def silent_for(self, peer: str) -> float:
        """Seconds since ``peer`` was last heard (since the watchdog started, if never)."""
        last = self._last.get(peer)
        return time.monotonic() - (self._t0 if last is None else last)

    def alive(self, peer: str) -> bool:
        """``peer`` was heard within the timeout."""
        return self.silent_for(peer) <= self.timeout_s

    def silent(self) -> dict[str, float]:
        """The peers silent now, with the seconds since each was heard."""
        return {p: s for p in self._last if (s := self.silent_for(p)) > self.timeout_s}

    def check(self) -> None:
        """Find the peers that fell silent or came back; update and report the status."""
        silent = self.silent()
        changes = [(p, True) for p in silent if p not in self._silent]
        changes += [(p, False) for p in self._silent if p not in silent]
        for peer, is_silent in changes:
            seconds = self.silent_for(peer)
            self.transitions.append((peer, is_silent, seconds))
            if self._diag is not None:
                if is_silent:
                    self._diag.report(self.task, WARN, self._silent_text(peer, seconds), {"peer": peer})
                else:
                    self._diag.report(self.task, OK, f"{peer} heard again", {"peer": peer})
            if self._on_change is not None:
                self._on_change(peer, is_silent, seconds)
        self._silent = set(silent)
        if self._diag is not None:
            values = {p: f"{self.silent_for(p):.1f}" for p in self.peers}
            if silent:
                text = "; ".join(self._silent_text(p, s) for p, s in sorted(silent.items()))
                self._diag.set(self.task, WARN, text, values)
            else:
                self._diag.set(self.task, OK, f"all {len(self._last)} peers heard", values)

    def _silent_text(self, peer: str, seconds: float) -> str:
        if self._last.get(peer) is None:
            return f"{peer} never heard in {seconds:.0f} s"
        return f"{peer} silent for {seconds:.0f} s"
