"""A small real rclpy node for the launcher tests (not a test module itself).

It publishes a JSON counter on ``counter`` (a relative topic, so namespaces and remaps apply) every
``period_s`` seconds: ``{"node": fqn, "pid": ..., "count": n, "label": ..., "gain": ...,
"ints": [...]}``, so a test can see which process sent it and which parameter values reached it.

Parameters: ``period_s`` (float), ``label`` (string), ``gain`` (float), ``ints`` (integer array),
``crash_after_s`` (float, 0 = never: a callback then raises, so the process exits 1 with a
traceback), ``crash_marker`` (string, "" = none: crash only when this file does not exist yet,
and create it first, so that only the first process crashes and its respawn runs on),
``finish_after_s`` (float, 0 = never: sets ``finished = True`` and, run as a process,
exits 0), ``progress_for_s`` (float, 0 = no progress reports: reports a progress count to the
launcher with :func:`sagtwin_ros.nodes.common.report_progress` that grows for that long, then
stays the same while the node says it is still running, as a graph waiting for a dead peer),
``last_message_delay_s`` (float, 0 = none: on SIGINT/SIGTERM the process publishes one more counter
message, with ``"last": true``, that long after the signal, then exits 0: a node still finishing
its last instant when the launch stops).

Follows the node contract of the project: the class forwards ``**kwargs`` to
:class:`rclpy.node.Node` (so the launcher can compose it) and ``main(args=None) -> int``.
"""

from __future__ import annotations

import json
import os
import signal
import sys
import threading
import time

import rclpy
from rclpy.duration import Duration
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions
from std_msgs.msg import String


class FixtureNode(Node):
    """Counter publisher with optional planned crash or finish."""

    def __init__(self, **kwargs) -> None:
        super().__init__("launch_fixture", **kwargs)
        self.period_s = float(self.declare_parameter("period_s", 0.1).value)
        self.label = str(self.declare_parameter("label", "").value)
        self.gain = float(self.declare_parameter("gain", 1.0).value)
        self.ints = list(self.declare_parameter("ints", [0]).value)
        self.crash_after_s = float(self.declare_parameter("crash_after_s", 0.0).value)
        self.crash_marker = str(self.declare_parameter("crash_marker", "").value)
        self.finish_after_s = float(self.declare_parameter("finish_after_s", 0.0).value)
        self.progress_for_s = float(self.declare_parameter("progress_for_s", 0.0).value)
        self.last_message_delay_s = float(self.declare_parameter("last_message_delay_s", 0.0).value)
        self.finished = False
        self.count = 0
        self.progressed = 0
        self.t0 = time.monotonic()
        self.pub = self.create_publisher(String, "counter", 10)
        self.timer = self.create_timer(self.period_s, self._tick)

    def payload(self) -> dict:
        return {
            "node": self.get_fully_qualified_name(),
            "pid": os.getpid(),
            "count": self.count,
            "label": self.label,
            "gain": self.gain,
            "ints": self.ints,
        }

    def _tick(self) -> None:
        if self.finished:
            return
        elapsed = time.monotonic() - self.t0
        if self.crash_after_s > 0 and elapsed >= self.crash_after_s:
            if self.crash_marker:
                if os.path.exists(self.crash_marker):
                    self.crash_after_s = 0.0  # crashed once already: this respawn runs on
                    return
                open(self.crash_marker, "w").close()
            print(f"fixture {self.get_name()}: about to crash", file=sys.stderr, flush=True)
            raise RuntimeError("fixture crash on purpose")
        if self.finish_after_s > 0 and elapsed >= self.finish_after_s:
            self.get_logger().info("finished")
            self.finished = True
            return
        self.pub.publish(String(data=json.dumps(self.payload())))
        self.count += 1
        if self.progress_for_s > 0:
            from sagtwin_ros.nodes.common import report_progress

            if elapsed < self.progress_for_s:
                self.progressed = self.count
            report_progress(self, self.progressed, None, True, unit="ticks")


def main(args: list[str] | None = None) -> int:
    """Run one FixtureNode until it finishes or the process gets SIGINT/SIGTERM."""
    from sagtwin_ros.launcher.lifeline import notify

    stop = threading.Event()
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    node = FixtureNode()
    notify(ready=True)  # built: as spin_node tells the launcher
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    try:
        while rclpy.ok() and not node.finished and not stop.is_set():
            executor.spin_once(timeout_sec=0.1)
        if stop.is_set() and node.last_message_delay_s > 0:
            end = time.monotonic() + node.last_message_delay_s
            while time.monotonic() < end:
                executor.spin_once(timeout_sec=0.05)
            node.timer.cancel()
            node.pub.publish(String(data=json.dumps({**node.payload(), "last": True})))
            print(f"fixture {node.get_name()}: published its last message", file=sys.stderr, flush=True)
            node.pub.wait_for_all_acked(Duration(seconds=2.0))
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
