"""What every node of the graph shares: the topic contract, QoS per topic, parameters, diagnostics.

Topic names are relative, so they sit under the node's namespace (``/sag`` by default, set with
``-r __ns:=/mill1``) and can be remapped (``-r process/sample:=/dcs/mill1/sample``). ``/clock``
and ``/diagnostics`` are absolute, as in every ROS 2 system.

QoS (see the README's topic contract):

- measurements and every per-instant stream (samples, CVs, MVs, setpoints, forecasts, errors,
  detector status, retrain events): RELIABLE, VOLATILE, KEEP_LAST 1000. The deep queue lets a
  recorder or a detector fall behind for a few seconds at ``--max`` rate without losing data;
- limits y^LIM and model info: RELIABLE, TRANSIENT_LOCAL, KEEP_LAST 1 (latched: a late joiner
  gets the value in force);
- ``/clock``: BEST_EFFORT, KEEP_LAST 1 (what rclpy's time source subscribes with);
- ``/diagnostics``: RELIABLE, VOLATILE, KEEP_LAST 10.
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
ADVISORY_LIMITS = "advisory/limits"  #: Limits suggested to the operators (future optimiser)
RETRAIN_SERVICE = "retrain"  #: Retrain service of narx_plant
CLOCK = "/clock"
DIAGNOSTICS = "/diagnostics"

# ---------------------------------------------------------------------------------- QoS
QOS_STREAM = QoSProfile(
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
    history=HistoryPolicy.KEEP_LAST,
    depth=1000,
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
    depth=10,
)

#: topic -> (message type name, QoS name) of the graph, for the README and the tests
CONTRACT: dict[str, tuple[str, str]] = {
    SAMPLE: ("sagtwin_msgs/msg/ProcessSample", "stream"),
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

    Lists of floats/strings are declared with ``dynamic_typing`` off and their array type.
    """
    desc = ParameterDescriptor(description=description, read_only=read_only, dynamic_typing=dynamic_typing)
    if type(default) in _TYPES:
        desc.type = _TYPES[type(default)]
    elif isinstance(default, list) and default and all(isinstance(v, float) for v in default):
        desc.type = ParameterType.PARAMETER_DOUBLE_ARRAY
    elif isinstance(default, list) and all(isinstance(v, str) for v in default):
        desc.type = ParameterType.PARAMETER_STRING_ARRAY
    return node.declare_parameter(name, default, desc).value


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


# ---------------------------------------------------------------------------------- main()
def spin_node(
    factory: Callable[..., Node],
    args: Sequence[str] | None = None,
    finished: Callable[[Node], bool] | None = None,
    linger_s: float = 1.0,
) -> int:
    """Run one node in its own process until Ctrl-C/SIGTERM or until ``finished(node)`` (default:
    the node's ``finished`` attribute, for nodes that end their job).

    User mistakes raised while building the node (:class:`~sagtwin_ros.errors.SagtwinError`) are
    printed as one line and give exit status 2. SIGTERM is handled like SIGINT (clean shutdown).
    """
    from sagtwin_ros.errors import SagtwinError

    rclpy.init(args=list(args) if args is not None else None)
    signal.signal(signal.SIGTERM, lambda *_: (_ for _ in ()).throw(KeyboardInterrupt()))
    node: Node | None = None
    code = 0
    try:
        node = factory()
        ex = SingleThreadedExecutor()
        ex.add_node(node)
        while rclpy.ok():
            ex.spin_once(timeout_sec=0.1)
            if finished(node) if finished is not None else getattr(node, "finished", False):
                # linger so that reliable subscribers (the recorder) get the last messages
                end = time.monotonic() + linger_s
                while rclpy.ok() and time.monotonic() < end:
                    ex.spin_once(timeout_sec=0.05)
                break
    except SagtwinError as exc:
        print(f"{getattr(node, 'get_name', lambda: 'node')()}: error: {exc}", file=sys.stderr)
        code = 2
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
        if rclpy.ok():
            rclpy.try_shutdown()
    return code


def as_list(values: Iterable[float]) -> list[float]:
    """A list of plain floats (for message arrays and parameters)."""
    return [float(v) for v in values]


class GraphReady:
    """Waits for other nodes to be configured: a node counts as ready once it has published a
    status on ``/diagnostics`` (every node of the graph does so, at 1 Hz, once it has loaded its
    models and created its topics). Seeing the node's name in the graph is not enough: names appear
    before the constructor has created the subscriptions, and early messages would be lost."""

    def __init__(self, node: Node, names: Iterable[str], timeout_s: float = 120.0) -> None:
        self.want = {n for n in names if n}
        self.seen: set[str] = set()
        self.timeout_s = float(timeout_s)
        self._t0 = time.monotonic()
        self._node = node
        self._sub = node.create_subscription(DiagnosticArray, DIAGNOSTICS, self._on_diag, QOS_DIAGNOSTICS)

    def _on_diag(self, msg: DiagnosticArray) -> None:
        for st in msg.status:
            self.seen.add(st.name.split(":", 1)[0].strip())

    def subscribed(self, publisher: Any, names: Iterable[str]) -> bool:
        """The nodes ``names`` (of those awaited) subscribe to ``publisher``'s topic."""
        want = {n for n in names if n} & self.want
        have = {i.node_name for i in self._node.get_subscriptions_info_by_topic(publisher.topic_name)}
        if want <= have:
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
