"""Run all nodes of a launch in ONE process, on one executor (``sagtwin launch --composed``).

Each node class is looked up in the node registry (``exec -> "module:Class"``, i.e.
:data:`sagtwin_ros.nodes.NODES` plus any extra entries) and created as
``Class(context=ctx, cli_args=spec.ros_args(), use_global_arguments=False)``, so every node gets
its own name, namespace, parameters and remappings exactly as it would as a separate process,
and the process's own command line reaches none of them.

Executor (``executor``): ``multi_threaded`` (the default) is a
:class:`rclpy.executors.MultiThreadedExecutor` with one thread per node (at least 2). Every node
keeps its default mutually exclusive callback group, so a node's callbacks run one at a time,
exactly as in its own single-threaded process, while a long callback of one node (a forecast, a
retraining step) does not stall the others' timers and subscriptions as it would on a
single-threaded executor. Numerical code (numpy, torch) releases the GIL, so the threads do
overlap on a multi-core machine. Its cost per wake-up grows with the entities of the process
(rclpy rebuilds the wait set from every node's subscriptions, timers and services in Python each
time). ``events`` is rclpy's C++ ``EventsExecutor`` (``rclpy.experimental``): one thread, woken
per event with no wait set to rebuild, so its cost per message does not grow with the process's
entities; that suits a process of many small nodes (a fleet: every callback is short, and a
retraining runs on its own thread either way).

Node services (``node_services``): ``full`` (the default) gives every node the services it has
alone: parameters (``ros2 param``), lifecycle (``ros2 lifecycle``) and type description, six to
twelve services a node, two DDS endpoints each. ``lean`` creates none of them: the managed nodes
are configured and activated in this process (as always here), their parameters come from the
launch, and ``ros2 param`` / ``ros2 lifecycle`` do not reach them. Creating a service costs in
proportion to the endpoints the process already has, so a process of many nodes (a fleet) starts
in a fraction of the time with ``lean``.

Ending: SIGINT/SIGTERM (or :meth:`ComposedLaunch.shutdown`) stops the launch cleanly: the
executor is shut down, every node closed (its ``close()`` method, if it has one, as its own
``main()`` calls it) and destroyed, and the context shut down. A node that sets
``finished = True`` leaves the executor (like a process that exits 0; it is destroyed at teardown,
when none of its callbacks can still be running); if it is a ``shutdown_on_exit`` node the whole
launch ends. The launch also ends when no node is left. An exception raised by a
callback ends the launch with status 1. ``respawn`` does not apply (there is one process).

Stall watchdog: as with separate processes, a node that reports progress
(:func:`sagtwin_ros.nodes.common.report_progress`, delivered in this process through
:func:`sagtwin_ros.launcher.lifeline.set_local_sink`) and stops making any for
``stall_timeout_s`` while running ends the launch with status 3. Stopped by SIGINT: status 130.
The managed nodes (:mod:`sagtwin_ros.nodes.managed`) are configured once all are built, then
activated in the order of their ``wait_for`` (the source last). A node that fails while it is
built or configured raises :class:`~sagtwin_ros.errors.SagtwinError` (one line, ``sagtwin``
exits 2). A SIGKILL of the process kills every node with it; the recorder's unfinished
bag is recovered by the next launch (:mod:`sagtwin_ros.launcher.cleanup`).
"""

from __future__ import annotations

import importlib
import os
import signal
import sys
import threading
import time
import traceback
from collections.abc import Callable, Mapping, Sequence
from dataclasses import replace
from typing import Any, TextIO

from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.launcher.launch_file import NodeSpec
from sagtwin_ros.launcher.supervisor import SupervisorEvent, registry_entry, unique_labels

#: the executors a composed process can spin on (see the module docstring)
EXECUTORS = ("multi_threaded", "events")
#: the ROS services of each composed node: ``full`` (as alone: parameter, lifecycle and
#: type-description services) or ``lean`` (none; see the module docstring)
NODE_SERVICES = ("full", "lean")
#: rclpy's parameter that starts a node's type-description service
TYPE_DESCRIPTION_PARAM = "start_type_description_service"


def load_node_class(spec: NodeSpec, registry: Mapping[str, str] | None = None) -> type:
    """Import the node class registered for ``spec.executable`` (one-line error if impossible)."""
    where = f"{spec.source}: " if spec.source else ""
    entry = registry_entry(spec.executable, registry)
    if entry is None:
        raise SagtwinError(
            f"{where}exec '{spec.executable}' has no node class in the registry; cannot compose it"
        )
    module_name, _, class_name = entry.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise SagtwinError(
            f"{where}cannot import {module_name} for exec '{spec.executable}': {exc}"
        ) from None
    cls = getattr(module, class_name, None)
    if not isinstance(cls, type):
        raise SagtwinError(f"{where}{module_name} has no class {class_name!r} (exec '{spec.executable}')")
    return cls


class ComposedLaunch:
    """All :class:`NodeSpec` nodes in this process, on one multi-threaded executor.

    Parameters
    ----------
    specs:
        The nodes to compose.
    registry:
        Extra ``exec -> "module:Class"`` entries (over :data:`sagtwin_ros.nodes.NODES`).
    poll_s:
        How often (seconds) ``finished`` flags and stop requests are checked.
    on_event:
        Called with every :class:`~sagtwin_ros.launcher.supervisor.SupervisorEvent` (``started``,
        ``exited`` with code 0 for a finished or destroyed node, ``shutdown``); also kept in
        :attr:`events`. ``pid`` is this process's PID.
    out:
        Where ``[launch]`` lines go (default ``sys.stdout``).
    threads:
        ``multi_threaded``: executor threads (default: one per node; at least 2); a node's
        callbacks never overlap whatever the count (its default callback group is mutually
        exclusive).
    executor:
        ``multi_threaded`` or ``events`` (see the module docstring; under ``events`` a recorder
        takes its messages without their info: ``message_info`` false).
    node_services:
        ``full`` or ``lean`` (see the module docstring).
    end_when_all_sources:
        A ``shutdown_on_exit`` node that finishes ends the launch only once every such node has
        finished (a fleet: one source per mill), not at the first.
    """

    def __init__(
        self,
        specs: Sequence[NodeSpec],
        *,
        registry: Mapping[str, str] | None = None,
        poll_s: float = 0.1,
        on_event: Callable[[SupervisorEvent], None] | None = None,
        out: TextIO | None = None,
        linger_s: float = 1.0,
        stall_timeout_s: float = 0.0,
        threads: int | None = None,
        end_when_all_sources: bool = False,
        executor: str = "multi_threaded",
        node_services: str = "full",
    ) -> None:
        for key, value, known in (
            ("executor", executor, EXECUTORS),
            ("node_services", node_services, NODE_SERVICES),
        ):
            if value not in known:
                raise SagtwinError(f"{key} must be one of {', '.join(known)}, got {value!r}")

        def overrides(sp: NodeSpec) -> dict[str, bool]:
            out = {TYPE_DESCRIPTION_PARAM: False} if node_services == "lean" else {}
            if executor == "events" and sp.executable == "recorder":
                out["message_info"] = False  # rclpy's EventsExecutor cannot hand a message's info over
            return out

        self.specs = [replace(sp, params={**sp.params, **o}) if (o := overrides(sp)) else sp for sp in specs]
        self.threads = threads
        self.executor = executor
        self.node_services = node_services
        self.end_when_all_sources = bool(end_when_all_sources)
        self.poll_s = poll_s
        self.linger_s = float(linger_s)
        self.on_event = on_event
        self.out = out
        self.events: list[SupervisorEvent] = []
        self._classes = [load_node_class(spec, registry) for spec in self.specs]
        self._labels = unique_labels(self.specs)
        self._stop_reason = ""
        self._stop = threading.Event()
        self._signalled = False
        self._interrupted = False
        self._retired: set[int] = set()
        self.stall_timeout_s = float(stall_timeout_s)
        self._progress: dict[str, tuple[dict[str, Any], float]] = {}  # node name -> (message, changed at)
        self._stalled = ""

    def shutdown(self, reason: str = "shutdown requested") -> None:
        """Ask :meth:`run` to stop (thread-safe)."""
        if not self._stop_reason:
            self._stop_reason = reason
        self._stop.set()

    def _say(self, text: str) -> None:
        stream = self.out if self.out is not None else sys.stdout
        stream.write(f"[launch] {text}\n")
        stream.flush()

    def _emit(self, event: SupervisorEvent) -> None:
        self.events.append(event)
        if self.on_event is not None:
            self.on_event(event)

    def _on_signal(self, signum: int, frame: object) -> None:
        # Only flags: no locks here (an Event.set() could deadlock against the main thread).
        if not self._stop_reason:
            self._stop_reason = f"{signal.Signals(signum).name} received"
        if signum == signal.SIGINT:
            self._interrupted = True
        self._signalled = True

    def _on_status(self, msg: dict[str, Any]) -> None:
        """A node's lifeline message (from its own callback, in this process)."""
        name = str(msg.get("node", ""))
        if "progress" not in msg or not name:
            return
        old = self._progress.get(name)
        changed = old is None or old[0].get("progress") != msg.get("progress") or not msg.get("running")
        self._progress[name] = (msg, time.monotonic() if changed or old is None else old[1])

    def _check_stall(self) -> bool:
        from sagtwin_ros.launcher.supervisor import _progress_text

        if self.stall_timeout_s <= 0:
            return False
        now = time.monotonic()
        for name, (msg, since) in list(self._progress.items()):
            interval = float(msg.get("interval_s") or 0.0)
            limit = max(self.stall_timeout_s, 4.0 * interval)
            if msg.get("running") and now - since > limit:
                self._stalled = f"{name} made no progress for {now - since:.0f} s ({_progress_text(msg)})"
                self._say(
                    f"no progress: {self._stalled}; stopping the launch (stall timeout {limit:g} s: "
                    "launch argument stall_timeout:=SECONDS, 0 = off)"
                )
                self._emit(SupervisorEvent("stalled", name, pid=os.getpid(), detail=self._stalled))
                self.shutdown("no progress")
                return True
        return False

    def run(self, *, install_signal_handlers: bool = True) -> int:
        """Create the nodes, spin until the launch ends, tear everything down; return the status.

        0 (finished or stopped by SIGTERM), 1 (a callback raised, a teardown failed), 3 (no
        progress), 130 (stopped by SIGINT).
        """
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import MultiThreadedExecutor
        from rclpy.lifecycle import LifecycleNode
        from rclpy.signals import SignalHandlerOptions

        from sagtwin_ros.launcher import lifeline

        self._signalled = False
        self._interrupted = False
        self._stalled = ""
        self._progress = {}
        self._retired = set()
        lifeline.set_local_sink(self._on_status)
        handlers: dict[int, Any] = {}
        pid = os.getpid()
        ctx = Context()
        rclpy.init(args=["sagtwin-launch"], context=ctx, signal_handler_options=SignalHandlerOptions.NO)
        nodes: dict[int, Any] = {}  # index -> node
        executor: Any = None
        status = 0
        try:
            if install_signal_handlers and threading.current_thread() is threading.main_thread():
                for sig in (signal.SIGINT, signal.SIGTERM):
                    handlers[sig] = signal.signal(sig, self._on_signal)
            if any(spec.respawn for spec in self.specs):
                self._say("composed: respawn is ignored (all nodes share one process)")
            for i, (spec, cls) in enumerate(zip(self.specs, self._classes)):
                lean: dict[str, bool] = {}
                if self.node_services == "lean":
                    lean["start_parameter_services"] = False
                    if issubclass(cls, LifecycleNode):
                        lean["enable_communication_interface"] = False
                try:
                    nodes[i] = cls(context=ctx, cli_args=spec.ros_args(), use_global_arguments=False, **lean)
                except SagtwinError as exc:
                    raise SagtwinError(f"node {self._labels[i]}: {exc}") from None
                except Exception as exc:  # noqa: BLE001 - report which node failed, on one line
                    first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
                    raise SagtwinError(
                        f"{spec.source or self._labels[i]}: creating node {self._labels[i]} failed: "
                        f"{type(exc).__name__}: {first}"
                    ) from None
                self._say(f"started {self._labels[i]} (exec {spec.executable}, composed in pid {pid})")
                self._emit(SupervisorEvent("started", self._labels[i], pid=pid))
            self._bring_up(nodes)
            if self.executor == "events":
                from rclpy.experimental import EventsExecutor

                executor = EventsExecutor(context=ctx)
            else:
                n_threads = self.threads if self.threads is not None else max(2, len(nodes))
                executor = MultiThreadedExecutor(num_threads=max(2, min(n_threads, len(nodes))), context=ctx)
            for node in nodes.values():
                executor.add_node(node)
            status = self._spin(executor, nodes, pid)
        finally:
            reason = self._stop_reason or "stopping"
            self._emit(SupervisorEvent("shutdown", "launch", pid=pid, detail=reason))
            if len(nodes) > len(self._retired):
                self._say(f"{reason}: stopping {len(nodes) - len(self._retired)} composed node(s)")
            if executor is not None:
                # Spinning has stopped; let the callbacks in flight finish before the executor and
                # the nodes are torn down under them.
                if not _drain(executor, timeout_s=10.0):
                    self._say("composed: a callback was still running 10 s after the stop")
                executor.shutdown(timeout_sec=0.0)
            for i, node in list(nodes.items()):
                try:
                    close = getattr(node, "close", None)
                    if callable(close):
                        close()  # as the node's own main() does before destroy_node()
                    node.destroy_node()
                except Exception as exc:  # noqa: BLE001 - keep tearing down the others
                    self._say(f"{self._labels[i]}: close/destroy failed: {type(exc).__name__}: {exc}")
                    status = 1
                if i not in self._retired:
                    self._emit(SupervisorEvent("exited", self._labels[i], pid=pid, code=0))
            ctx.try_shutdown()
            lifeline.set_local_sink(None)
            for sig, handler in handlers.items():
                signal.signal(sig, handler)
        if status == 0 and self._stalled:
            status = 3
        elif status == 0 and self._interrupted:
            status = 130
        self._say(f"launch ended ({self._stop_reason or 'stopped'}); exit status {status}")
        return status

    def _bring_up(self, nodes: dict[int, Any]) -> None:
        """Configure every managed node (file order), then activate them in the order of their
        ``wait_for`` (:func:`~sagtwin_ros.launcher.bringup.activation_order`): the source last."""
        from sagtwin_ros.launcher.bringup import activation_order
        from sagtwin_ros.nodes.managed import ManagedNode, transition

        managed = {i: n for i, n in nodes.items() if isinstance(n, ManagedNode)}
        for step, order in (("configure", sorted(managed)), ("activate", activation_order(self.specs))):
            for i in order:
                if i not in managed:
                    continue
                try:
                    transition(managed[i], step)
                except SagtwinError as exc:
                    raise SagtwinError(f"node {self._labels[i]}: {exc}") from None
                except Exception as exc:  # noqa: BLE001 - a bug in a transition: one line, which node
                    raise SagtwinError(
                        f"node {self._labels[i]}: {step} failed: {type(exc).__name__}: {exc}"
                    ) from None

    def _spin(self, executor: Any, nodes: dict[int, Any], pid: int) -> int:
        next_check = 0.0  # monotonic s: the nodes' finished flags and the stall are checked every poll_s
        sources = {j for j, sp in enumerate(self.specs) if sp.shutdown_on_exit and j in nodes}
        while not (self._stop.is_set() or self._signalled):
            try:
                executor.spin_once(timeout_sec=self.poll_s)
            except Exception as exc:  # noqa: BLE001 - a node's callback raised
                traceback.print_exc(file=sys.stderr)
                self._say(
                    f"a composed node's callback raised {type(exc).__name__}: {exc}; stopping the launch"
                )
                self.shutdown("callback exception")
                return 1
            now = time.monotonic()
            if now < next_check:
                continue
            next_check = now + self.poll_s
            for i, node in list(nodes.items()):
                if i in self._retired or not getattr(node, "finished", False):
                    continue
                spec, label = self.specs[i], self._labels[i]
                # Out of the executor now; destroyed at teardown, once no callback can be in flight.
                executor.remove_node(node)
                self._retired.add(i)
                self._emit(SupervisorEvent("exited", label, pid=pid, code=0))
                if (
                    spec.shutdown_on_exit
                    and self.end_when_all_sources
                    and not self._retired.issuperset(sources)
                ):
                    left = len(sources - self._retired)
                    self._say(f"{label} finished; on_exit=shutdown: {left} source(s) still running")
                elif spec.shutdown_on_exit:
                    self._say(f"{label} finished; on_exit=shutdown: stopping the launch")
                    # linger as a separate process does (common.spin_node): the other nodes handle
                    # and the recorder gets the last messages before the teardown
                    end = time.monotonic() + self.linger_s
                    while time.monotonic() < end and not self._signalled:
                        executor.spin_once(timeout_sec=0.05)
                    self.shutdown(f"{label} finished")
                    return 0
                self._say(f"{label} finished")
            if len(self._retired) == len(nodes):
                self.shutdown("all nodes have finished")
            if self._check_stall():
                return 0
        return 0


def _drain(executor: Any, timeout_s: float) -> bool:
    """Wait (bounded) until no callback of a MultiThreadedExecutor is queued or running.

    rclpy Jazzy's ``MultiThreadedExecutor.shutdown`` returns without waiting for the callbacks
    already handed to its thread pool (including the wake-up task of its own guard condition,
    which it destroys); destroying entities under them makes those callbacks fail with "cannot
    use Destroyable because destruction was requested". So its pool (the ``_executor``
    attribute, a :class:`concurrent.futures.ThreadPoolExecutor`) is shut down first, while
    the nodes still exist: callbacks already queued run to completion (cancelling them would leave
    never-awaited coroutines), and no new ones are accepted.
    """
    pool = getattr(executor, "_executor", None)
    if pool is None or not hasattr(pool, "shutdown"):
        return True
    waiter = threading.Thread(target=lambda: pool.shutdown(wait=True), daemon=True)
    waiter.start()
    waiter.join(timeout_s)
    return not waiter.is_alive()


def run_composed(
    specs: Sequence[NodeSpec],
    *,
    registry: Mapping[str, str] | None = None,
    install_signal_handlers: bool = True,
    **kwargs: Any,
) -> int:
    """Run ``specs`` composed in this process (see :class:`ComposedLaunch`); return its status."""
    return ComposedLaunch(specs, registry=registry, **kwargs).run(
        install_signal_handlers=install_signal_handlers
    )
