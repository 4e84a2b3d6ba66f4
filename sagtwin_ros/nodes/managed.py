"""Managed (lifecycle) nodes: configure loads, activate starts, as in ros2/demos ``lifecycle_py``.

The graph's model nodes and its source are :class:`ManagedNode` s (``rclpy.lifecycle``): they
come up unconfigured, with their parameters declared and their ``/diagnostics`` publisher, and
the lifecycle services (``ros2 lifecycle get /sag/detector``) up.

- ``configure`` (:meth:`ManagedNode.configure`) loads what the node needs (the model directory,
  the detector's references, the data set of a simulation run) and creates its publishers. A user
  mistake found there (a missing model, a bad parameter: a
  :class:`~sagtwin_ros.errors.SagtwinError`) fails the transition, and the node's process then
  exits with status 2 (:func:`~sagtwin_ros.nodes.common.spin_node`), which ``sagtwin launch`` does
  not respawn;
- ``activate`` (:meth:`ManagedNode.activate`) creates the subscriptions, services and timers:
  only from now on does the node take input and publish;
- ``deactivate`` destroys what ``activate`` created, ``cleanup`` what ``configure`` created (so
  the node can be configured again, e.g. with another model directory); ``shutdown`` ends it.

Who drives the transitions: ``sagtwin launch`` (:mod:`sagtwin_ros.launcher.bringup`) sets every
managed node's ``autostart`` parameter to false and brings the graph up itself: it configures each
node as soon as its process is up and activates it once the nodes named in its ``wait_for``
parameter are active, so the source starts last, into a graph that listens. A node started by
anything else (``ros2 run``, ``ros2 launch``, a test) has ``autostart`` true and configures and
activates itself at once; :class:`~sagtwin_ros.nodes.common.GraphReady` then still waits for the
nodes it needs.
"""

from __future__ import annotations

import traceback
from typing import Any

from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from rclpy.lifecycle.publisher import LifecyclePublisher

from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.nodes import common as c

_KINDS = ("publishers", "subscriptions", "services", "clients", "timers")


class ManagedNode(LifecycleNode):
    """Base of the graph's lifecycle nodes (see the module docstring).

    Subclasses declare their parameters in ``__init__`` and implement :meth:`configure` and
    :meth:`activate`. ``config_error`` holds the one-line error of a failed configure, ``crash`` the
    exception of a transition that failed on a bug (the process then exits with its traceback).
    """

    def __init__(self, name: str, **kwargs: Any) -> None:
        super().__init__(name, **kwargs)
        self.autostart = c.declare(
            self,
            "autostart",
            True,
            "configure and activate at start (false: wait for a lifecycle manager; sagtwin launch sets it)",
            read_only=True,
        )
        self.diag = c.Diagnostics(self)
        self.finished = False
        self.config_error = ""
        self.crash: BaseException | None = None
        self._made: dict[str, dict[str, list[Any]]] = {}
        srv = getattr(self, "_service_change_state", None)
        if srv is not None:  # a transition not possible from this state is refused, never a crash
            srv.callback = self._refuse_invalid(srv.callback)

    def _refuse_invalid(self, handle: Any) -> Any:
        def change_state(req: Any, resp: Any) -> Any:
            try:
                return handle(req, resp)
            except RuntimeError as exc:  # rclpy's RCLError: "Transition is not registered"
                what = f"transition {req.transition.id} {req.transition.label!r}"
                text = f"{what} refused in state {self.state}"
                self.diag.report("lifecycle", c.WARN, f"{text}: {c.one_line(exc)}")
                resp.success = False
                return resp

        return change_state

    # ---- what a subclass implements ------------------------------------------------------------
    def configure(self) -> None:
        """Load models and references; create the publishers (``create_lifecycle_publisher``: they
        publish only while the node is active). Raise SagtwinError for a user mistake."""

    def activate(self) -> None:
        """Create the subscriptions, services and timers: start taking input and publishing."""

    # ---- the transitions -----------------------------------------------------------------------
    def _entities(self) -> dict[str, list[Any]]:
        return {k: list(getattr(self, k)) for k in _KINDS}

    def _created_by(self, step: str, fn: Any) -> TransitionCallbackReturn:
        """Run ``fn`` and remember the entities it created (destroyed again by the reverse step)."""
        before = self._entities()

        def made() -> dict[str, list[Any]]:
            return {k: [e for e in v if e not in before[k]] for k, v in self._entities().items()}

        try:
            fn()
        except SagtwinError as exc:
            self.config_error = " ".join(str(exc).split())
            self.get_logger().error(f"{step} failed: {self.config_error}")
            self._destroy(made())
            return TransitionCallbackReturn.FAILURE
        except Exception as exc:  # noqa: BLE001 - a bug: the process ends with the traceback
            self.crash = exc
            self.get_logger().error(f"{step} failed: {traceback.format_exc()}")
            return TransitionCallbackReturn.ERROR
        self._made[step] = made()
        return TransitionCallbackReturn.SUCCESS

    def _destroy(self, made: dict[str, list[Any]]) -> None:
        for timer in made.get("timers", []):
            timer.cancel()
            self.destroy_timer(timer)
        for sub in made.get("subscriptions", []):
            self.destroy_subscription(sub)
        for srv in made.get("services", []):
            self.destroy_service(srv)
        for cli in made.get("clients", []):
            self.destroy_client(cli)
        for pub in made.get("publishers", []):
            if isinstance(pub, LifecyclePublisher):
                self.destroy_lifecycle_publisher(pub)
            else:
                self.destroy_publisher(pub)

    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        return self._created_by("configure", self.configure)

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        ret = super().on_activate(state)  # enables the lifecycle publishers
        if ret != TransitionCallbackReturn.SUCCESS:
            return ret
        return self._created_by("activate", self.activate)

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._destroy(self._made.pop("activate", {}))
        return super().on_deactivate(state)

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._destroy(self._made.pop("configure", {}))
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        return TransitionCallbackReturn.SUCCESS

    @property
    def state(self) -> str:
        """The current lifecycle state's label (``unconfigured``, ``inactive``, ``active``, ...)."""
        return str(self._state_machine.current_state[1])


def transition(node: ManagedNode, step: str) -> None:
    """Run ``step`` (``configure`` or ``activate``) of ``node`` in this process. Raises the bug of a
    crashed transition, or SagtwinError with the node's error if it failed."""
    ret = node.trigger_configure() if step == "configure" else node.trigger_activate()
    if node.crash is not None:
        raise node.crash
    if ret != TransitionCallbackReturn.SUCCESS:
        raise SagtwinError(node.config_error or f"{node.get_name()}: {step} failed")


def bring_up(node: ManagedNode) -> None:
    """Configure and activate ``node`` in this process (what ``autostart`` does; the tests call it)."""
    transition(node, "configure")
    transition(node, "activate")
