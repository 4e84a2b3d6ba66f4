"""The launcher's lifecycle manager: it brings the managed nodes of a launch up through their
transitions (configure, then activate), in the order their ``wait_for`` parameters give.

The managed executables (:data:`sagtwin_ros.nodes.MANAGED`) get ``autostart:=false``
(:func:`managed_specs`), so they come up unconfigured and wait. Then, for each of them:

1. its process says over its lifeline that it is up and unconfigured (its lifecycle services
   exist): the manager calls ``configure`` (the node loads its models and references);
2. once configured it is activated as soon as every node named in its ``wait_for`` is active (a
   plain node counts as active once its process said it is built). The source (``process``, the
   ``expert`` of a simulation run) names the others, so it is activated last, into a graph that
   already listens: no diagnostics handshake is needed;
3. a respawned node goes through the same steps; the nodes around it stay active.

A launch split across hosts (the launch file's ``role`` argument: ``edge`` or ``compute``) has
nodes whose ``wait_for`` names nodes of the other host's launch. With ``remote_wait`` those count
as active once their own lifecycle service (``<namespace>/<name>/get_state``, over DDS) says
``active``, so the edge's source still starts last, into a graph that listens on the other host.
Without it (one launch, the whole graph) a name no node of the launch has is ignored.

A configure that fails on a user mistake makes the node's process exit with status 2 (its
:func:`~sagtwin_ros.nodes.common.spin_node`), which the supervisor reports as a configuration
error and does not respawn.

:class:`BringUp` is the decision logic (ROS-free, driven by the supervisor's events);
:class:`LifecycleManager` runs it with an rclpy node of its own (its own context, in a thread of
the launcher) that calls the nodes' ``change_state`` services. The composed launch uses
:func:`activation_order` and :func:`sagtwin_ros.nodes.managed.bring_up` in its one process.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

from sagtwin_ros.launcher.launch_file import NodeSpec

AUTOSTART = "autostart"  #: the managed nodes' parameter the launcher sets to false
CONFIGURE, ACTIVATE = "configure", "activate"


def managed_executables() -> frozenset[str]:
    """The executables whose nodes are managed (lifecycle) nodes."""
    from sagtwin_ros.nodes import MANAGED

    return MANAGED


def managed_specs(specs: Sequence[NodeSpec], managed: frozenset[str] | None = None) -> list[NodeSpec]:
    """``specs`` with ``autostart:=false`` for the managed executables (a copy; a value the launch
    file gives itself wins)."""
    managed = managed_executables() if managed is None else managed
    return [
        replace(s, params={AUTOSTART: False, **s.params}) if s.executable in managed else s for s in specs
    ]


def is_managed(spec: NodeSpec, managed: frozenset[str] | None = None) -> bool:
    """The node of ``spec`` waits for a lifecycle manager."""
    managed = managed_executables() if managed is None else managed
    return spec.executable in managed and spec.params.get(AUTOSTART) is False


def _names(value: Any) -> list[str]:
    if isinstance(value, str):
        value = [value]
    return [str(v).strip() for v in (value or []) if str(v).strip()]


def _qualified(namespace: str, name: str) -> str:
    return namespace.rstrip("/") + "/" + name


def activation_order(specs: Sequence[NodeSpec]) -> list[int]:
    """Indices of ``specs`` in an order where every node comes after the nodes its ``wait_for``
    names (in its namespace); nodes without one keep their file order. A cycle or a name no node
    has does not block: the rest follows in file order."""
    names = {(s.namespace, s.label): i for i, s in enumerate(specs)}
    done: list[int] = []
    left = list(range(len(specs)))
    while left:
        for i in left:
            deps = {names.get((specs[i].namespace, n)) for n in _names(specs[i].params.get("wait_for"))}
            if all(d is None or d in done or d == i for d in deps):
                break
        else:
            i = left[0]  # a cycle: take the first
        done.append(i)
        left.remove(i)
    return done


@dataclass
class _Node:
    label: str
    spec: NodeSpec
    managed: bool
    wait_for: list[str]
    state: str = "starting"  # starting, unconfigured, configuring, inactive, activating, active
    node_name: str = ""  # fully qualified, from the lifeline (e.g. /sag/expert)
    pid: int | None = None
    history: list[str] = field(default_factory=list)


class BringUp:
    """Which transition to request of which node next (ROS-free; see the module docstring).

    Feed it the supervisor's events (:meth:`on_event`: ``started``, ``respawned``, ``exited``) and
    the nodes' lifeline messages (:meth:`on_status`); take the requests with :meth:`requests`
    (``(label, fully qualified node name, transition)``) and report each outcome with
    :meth:`done`.
    """

    def __init__(self, specs: Sequence[NodeSpec], labels: Sequence[str], remote_wait: bool = False) -> None:
        self.nodes = {
            label: _Node(label, s, is_managed(s), _names(s.params.get("wait_for")))
            for s, label in zip(specs, labels, strict=True)
        }
        self._by_name = {(n.spec.namespace, n.spec.label): n for n in self.nodes.values()}
        self._lock = threading.Lock()
        self.remote: dict[str, bool] = {}
        """Fully qualified name -> active, of the awaited nodes of another launch (``remote_wait``)."""
        if remote_wait:
            for n in self.nodes.values():
                for name in n.wait_for:
                    if (n.spec.namespace, name) not in self._by_name:
                        self.remote[_qualified(n.spec.namespace, name)] = False

    def remote_state(self, name: str, active: bool) -> None:
        """The lifecycle state of an awaited node of another launch, as its service answered."""
        with self._lock:
            if name in self.remote:
                self.remote[name] = active

    def on_event(self, kind: str, label: str, pid: int | None = None) -> None:
        with self._lock:
            n = self.nodes.get(label)
            if n is None:
                return
            if kind in ("started", "respawned"):
                n.state, n.pid, n.node_name = "starting", pid, ""
            elif kind == "exited":
                n.state = "gone"

    def on_status(self, label: str, msg: Mapping[str, Any]) -> None:
        with self._lock:
            n = self.nodes.get(label)
            if n is None or n.state == "gone":
                return
            if n.managed and msg.get("lifecycle") == "unconfigured" and n.state == "starting":
                ns, name = str(msg.get("namespace") or "/"), str(msg.get("node") or n.spec.label)
                n.node_name = (ns.rstrip("/") + "/" + name) if name else ""
                n.state = "unconfigured"
            elif not n.managed and msg.get("ready"):
                n.state = "active"

    def _deps_active(self, n: _Node) -> bool:
        for name in n.wait_for:
            dep = self._by_name.get((n.spec.namespace, name))
            if dep is None:
                if not self.remote.get(_qualified(n.spec.namespace, name), True):
                    return False
            elif dep is not n and dep.state != "active":
                return False
        return True

    def remote_waited(self) -> list[str]:
        """The awaited nodes of another launch not active yet (fully qualified names)."""
        with self._lock:
            return sorted(name for name, active in self.remote.items() if not active)

    def requests(self) -> list[tuple[str, str, str]]:
        """The transitions to request now (each node is marked as in transition)."""
        out = []
        with self._lock:
            for n in self.nodes.values():
                if not n.managed:
                    continue
                if n.state == "unconfigured":
                    n.state = "configuring"
                    out.append((n.label, n.node_name, CONFIGURE))
                elif n.state == "inactive" and self._deps_active(n):
                    n.state = "activating"
                    out.append((n.label, n.node_name, ACTIVATE))
        return out

    def done(self, label: str, transition: str, ok: bool) -> None:
        """The outcome of a requested transition (a failed configure: the node exits by itself)."""
        with self._lock:
            n = self.nodes.get(label)
            if n is None or n.state == "gone":
                return
            n.history.append(f"{transition}:{'ok' if ok else 'failed'}")
            if transition == CONFIGURE:
                n.state = "inactive" if ok else "failed"
            elif transition == ACTIVATE:
                n.state = "active" if ok else "failed"

    def state(self, label: str) -> str:
        with self._lock:
            return self.nodes[label].state


class LifecycleManager:
    """Runs :class:`BringUp` against the nodes' lifecycle services, in a thread of the launcher
    with an rclpy context of its own (``domain_id`` of the children's environment)."""

    def __init__(
        self,
        specs: Sequence[NodeSpec],
        labels: Sequence[str],
        env: Mapping[str, str],
        say: Callable[[str], None],
        remote_wait: bool = False,
    ) -> None:
        self.bringup = BringUp(specs, labels, remote_wait)
        self.env = dict(env)
        self.say = say
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._thread: threading.Thread | None = None

    # the supervisor's hooks (called from its threads)
    def on_event(self, event: Any) -> None:
        self.bringup.on_event(event.kind, event.name, event.pid)
        self._wake.set()

    def on_status(self, label: str, msg: Mapping[str, Any]) -> None:
        self.bringup.on_status(label, msg)
        self._wake.set()

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="lifecycle-manager", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)

    def _run(self) -> None:
        import rclpy
        from lifecycle_msgs.msg import Transition
        from lifecycle_msgs.srv import ChangeState, GetState
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.signals import SignalHandlerOptions

        ids = {CONFIGURE: Transition.TRANSITION_CONFIGURE, ACTIVATE: Transition.TRANSITION_ACTIVATE}
        ctx = Context()
        domain = int(self.env.get("ROS_DOMAIN_ID", "0") or 0)
        rclpy.init(
            args=["sagtwin-launch"],
            context=ctx,
            domain_id=domain,
            signal_handler_options=SignalHandlerOptions.NO,
        )
        node = rclpy.create_node("sagtwin_launch_lifecycle", context=ctx, start_parameter_services=False)
        ex = SingleThreadedExecutor(context=ctx)
        ex.add_node(node)
        clients: dict[tuple[str, str], Any] = {}

        def client(kind: Any, name: str, service: str) -> Any:
            if (name, service) not in clients:
                clients[(name, service)] = node.create_client(kind, f"{name}/{service}")
            return clients[(name, service)]

        pending: list[_Request] = []
        # awaited node of another launch -> its get_state calls in flight and when the last was sent
        # (a first answer over a link may take seconds: the calls are kept, not replaced)
        asked: dict[str, tuple[list[Any], float]] = {}
        said_waiting = 0.0
        try:
            while not self._stop.is_set():
                for name in self.bringup.remote_waited():
                    futs, at = asked.get(name, ([], 0.0))
                    answers = [f.result() for f in futs if f.done() and f.exception() is None]
                    if answers:
                        futs = []
                        ok = any(a.current_state.label == "active" for a in answers)
                        self.bringup.remote_state(name, ok)
                        if ok:
                            self.say(f"lifecycle: {name} (another launch) is active")
                            self._wake.set()
                    if time.monotonic() - at > REMOTE_POLL_S:
                        get = client(GetState, name, "get_state")
                        if get.service_is_ready():
                            futs = [*futs[-REMOTE_CALLS_KEPT + 1 :], get.call_async(GetState.Request())]
                            at = time.monotonic()
                    asked[name] = (futs, at)
                waited = self.bringup.remote_waited()
                if waited and time.monotonic() - said_waiting > REMOTE_SAY_S:
                    said_waiting = time.monotonic()
                    self.say(f"lifecycle: waiting for {', '.join(waited)} (another launch)")
                pending += [_Request(lab, name, tr) for lab, name, tr in self.bringup.requests()]
                still = []
                for r in pending:
                    if self.bringup.state(r.label) == "gone":
                        continue  # the process ended: its request with it
                    outcome = r.step(
                        client(ChangeState, r.name, "change_state"),
                        client(GetState, r.name, "get_state"),
                        ChangeState.Request(transition=Transition(id=ids[r.transition])),
                        GetState.Request(),
                        self.say,
                    )
                    if outcome is None:
                        still.append(r)
                        continue
                    self.bringup.done(r.label, r.transition, outcome)
                    if not outcome:
                        self.say(f"lifecycle: {r.transition} of {r.name} failed")
                    self._wake.set()
                pending = still
                ex.spin_once(timeout_sec=0.02)
                if not pending and not self._wake.is_set():
                    self._wake.wait(0.1)
                self._wake.clear()
        finally:
            ex.shutdown(timeout_sec=0.0)
            node.destroy_node()
            ctx.try_shutdown()


REMOTE_POLL_S = 0.5  #: s between two questions to an awaited node of another launch
REMOTE_CALLS_KEPT = 20  #: its unanswered questions kept (the older ones are dropped)
REMOTE_SAY_S = 10.0  #: s between two "waiting for" lines

#: the state a node reaches by each transition, and where it starts from
_GOAL = {CONFIGURE: "inactive", ACTIVATE: "active"}
_FROM = {CONFIGURE: "unconfigured", ACTIVATE: "inactive"}


@dataclass
class _Request:
    """One transition requested of one node process, until the node is in its goal state.

    The ``change_state`` answer is the outcome. But a respawned node's services have the dead
    process's name, and DDS may still count the dead server for a moment: a request sent then can
    reach nobody. So every ``check_s`` without an answer the node's state is asked
    (``get_state``): the goal state is success; the start state means the request was lost and it
    is sent again; a question without an answer is asked again (a node busy configuring answers
    neither until it is done). A request sent again may reach a node the first one reached too: its
    refusal then only counts once the node's state is known not to be the goal.
    """

    label: str
    name: str
    transition: str
    check_s: float = 1.0
    fut: Any = None
    state_fut: Any = None
    sent_at: float = 0.0
    resent: bool = False  #: sent again: a refusal may be the answer to a duplicate (ask the state)

    def step(
        self, change: Any, get: Any, req: Any, state_req: Any, say: Callable[[str], None]
    ) -> bool | None:
        """Advance; the outcome (True/False) once known, else None."""
        now = time.monotonic()
        if self.fut is None:
            if not change.service_is_ready():
                return None
            self.fut, self.sent_at = change.call_async(req), now
            say(f"lifecycle: {self.transition} {self.name}")
            return None
        if self.fut.done() and not self.resent:
            return self.fut.exception() is None and bool(self.fut.result().success)
        if self.fut.done() and self.fut.exception() is None and self.fut.result().success:
            return True
        if self.state_fut is not None and self.state_fut.done():
            label = self.state_fut.result().current_state.label if self.state_fut.exception() is None else ""
            self.state_fut = None
            if label == _GOAL[self.transition]:
                return True
            if self.fut.done():  # a request sent again was refused, the first one still unanswered
                return False
            if label == _FROM[self.transition] and get.service_is_ready():
                self.fut, self.sent_at = change.call_async(req), now  # the request was lost: again
                self.resent = True
            return None
        if now - self.sent_at > self.check_s and get.service_is_ready():
            self.state_fut, self.sent_at = get.call_async(state_req), now  # (a lost question: again)
        return None
