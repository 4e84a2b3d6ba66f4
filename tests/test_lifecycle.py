"""Managed nodes (issue 12 item 7): configure loads, activate starts, the launcher drives them.

- The bring-up logic (ROS-free): the order of activation follows ``wait_for``; a node is
  configured as soon as its process is up, activated once the nodes it waits for are active; a
  respawned node goes through the same steps.
- A real node over real DDS, driven through its lifecycle services by a client node, as
  ``ros2 lifecycle set`` or the launcher would: nothing is subscribed before activate, deactivate
  removes the subscriptions, cleanup and a second configure work, a bad model directory fails
  configure with the one-line error.
"""

from __future__ import annotations

import time

import pytest
import rclpy
from lifecycle_msgs.msg import Transition
from lifecycle_msgs.srv import ChangeState, GetState
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter

from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.launcher.bringup import ACTIVATE, CONFIGURE, BringUp, activation_order, managed_specs
from sagtwin_ros.launcher.launch_file import NodeSpec
from sagtwin_ros.nodes import MANAGED
from sagtwin_ros.nodes import common as c
from sagtwin_ros.nodes.managed import bring_up
from sagtwin_ros.nodes.regulatory import RegulatoryNode


def _spec(exe: str, name: str, wait_for: list[str] | None = None) -> NodeSpec:
    params = {"wait_for": wait_for} if wait_for else {}
    return NodeSpec(package="sagtwin_ros", executable=exe, name=name, namespace="/sag", params=params)


GRAPH = [
    _spec("recorder", "recorder"),
    _spec("process", "process", ["narx_plant", "detector", "expert", "regulatory", "recorder"]),
    _spec("expert", "expert"),
    _spec("regulatory", "regulatory"),
    _spec("narx_plant", "narx_plant"),
    _spec("detector", "detector"),
]


def test_the_source_is_activated_after_every_node_it_waits_for():
    order = [GRAPH[i].label for i in activation_order(GRAPH)]
    assert order == ["recorder", "expert", "regulatory", "narx_plant", "detector", "process"]
    # a name no node has, or a cycle, does not block: file order
    odd = [_spec("expert", "a", ["b"]), _spec("regulatory", "b", ["a"]), _spec("detector", "c", ["zz"])]
    assert sorted(activation_order(odd)) == [0, 1, 2]


def test_only_the_managed_executables_get_autostart_false():
    specs = managed_specs([*GRAPH, _spec("dcs_bridge", "dcs_bridge")])
    got = {s.label: s.params.get("autostart") for s in specs}
    assert got == {
        "recorder": None,
        "process": False,
        "expert": False,
        "regulatory": False,
        "narx_plant": False,
        "detector": False,
        "dcs_bridge": None,
    }
    assert {"expert", "regulatory", "narx_plant", "detector", "process"} <= MANAGED
    assert "recorder" not in MANAGED and "dcs_bridge" not in MANAGED
    # a value the launch file sets itself wins (a node the user starts by hand)
    own = NodeSpec(package="p", executable="detector", name="d", params={"autostart": True})
    assert managed_specs([own])[0].params["autostart"] is True


def _up(b: BringUp, label: str) -> None:
    b.on_status(label, {"lifecycle": "unconfigured", "node": label, "namespace": "/sag"})


def test_bring_up_configures_at_once_and_activates_in_dependency_order():
    specs = managed_specs(GRAPH)
    labels = [s.label for s in specs]
    b = BringUp(specs, labels)
    for lab in labels:
        b.on_event("started", lab, pid=1)
    assert b.requests() == []  # nothing is up yet
    _up(b, "process")  # the source's process is up first: it is configured, not activated
    assert b.requests() == [("process", "/sag/process", CONFIGURE)]
    b.done("process", CONFIGURE, True)
    assert b.requests() == [] and b.state("process") == "inactive"
    for lab in ("expert", "regulatory", "narx_plant", "detector"):
        _up(b, lab)
    reqs = b.requests()
    assert sorted(r[0] for r in reqs) == ["detector", "expert", "narx_plant", "regulatory"]
    assert {r[2] for r in reqs} == {CONFIGURE}
    for lab, _, tr in reqs:
        b.done(lab, tr, True)
    reqs = b.requests()
    assert sorted(r[0] for r in reqs) == ["detector", "expert", "narx_plant", "regulatory"]
    assert {r[2] for r in reqs} == {ACTIVATE}
    for lab, _, tr in reqs:
        b.done(lab, tr, True)
    assert b.requests() == []  # the recorder (a plain node) is not built yet: the source waits
    b.on_status("recorder", {"ready": True, "node": "recorder"})
    assert b.requests() == [("process", "/sag/process", ACTIVATE)]
    b.done("process", ACTIVATE, True)
    assert all(b.state(lab) == "active" for lab in labels)
    # a respawned detector: configured and activated again; the others stay active
    b.on_event("exited", "detector")
    b.on_event("respawned", "detector", pid=2)
    assert b.requests() == [] and b.state("detector") == "starting"
    _up(b, "detector")
    assert b.requests() == [("detector", "/sag/detector", CONFIGURE)]
    b.done("detector", CONFIGURE, True)
    assert b.requests() == [("detector", "/sag/detector", ACTIVATE)]
    # a node whose process ended during its transition: the outcome is dropped
    b.on_event("exited", "expert")
    b.done("expert", ACTIVATE, True)
    assert b.state("expert") == "gone"


def test_an_edge_launch_activates_its_source_once_the_other_launchs_nodes_are_active():
    """role:=edge: the source's wait_for names nodes of the compute host's launch. With
    ``remote_wait`` they are awaited by their own lifecycle state (the manager asks their
    get_state over DDS); without it (one launch) a name no node of the launch has is ignored."""
    edge = managed_specs([GRAPH[0], GRAPH[1]])  # recorder and process
    labels = [s.label for s in edge]
    for remote_wait, want in (
        (False, []),
        (True, ["/sag/detector", "/sag/expert", "/sag/narx_plant", "/sag/regulatory"]),
    ):
        b = BringUp(edge, labels, remote_wait=remote_wait)
        assert b.remote_waited() == want
        for lab in labels:
            b.on_event("started", lab, pid=1)
        _up(b, "process")
        assert b.requests() == [("process", "/sag/process", CONFIGURE)]
        b.done("process", CONFIGURE, True)
        b.on_status("recorder", {"ready": True, "node": "recorder"})
        if not remote_wait:
            assert b.requests() == [("process", "/sag/process", ACTIVATE)]
            continue
        for name in want[:-1]:
            b.remote_state(name, True)
            assert b.requests() == []  # one of them still not active
        b.remote_state(want[-1], False)  # answered: inactive (still configuring)
        assert b.requests() == [] and b.remote_waited() == want[-1:]
        b.remote_state(want[-1], True)
        assert b.remote_waited() == []
        assert b.requests() == [("process", "/sag/process", ACTIVATE)]


class _Peer:
    """A client node calling a node's lifecycle services, as ``ros2 lifecycle`` does."""

    def __init__(self, ctx: Context, ex: SingleThreadedExecutor, target: str) -> None:
        self.node = rclpy.create_node("lifecycle_test_peer", context=ctx)
        ex.add_node(self.node)
        self.ex = ex
        self.change = self.node.create_client(ChangeState, f"{target}/change_state")
        self.get = self.node.create_client(GetState, f"{target}/get_state")
        assert self.change.wait_for_service(timeout_sec=30) and self.get.wait_for_service(timeout_sec=30)

    def _call(self, client, req):
        fut = client.call_async(req)
        end = time.monotonic() + 60
        while not fut.done() and time.monotonic() < end:
            self.ex.spin_once(timeout_sec=0.05)
        assert fut.done()
        return fut.result()

    def set(self, transition: int) -> bool:
        req = ChangeState.Request()
        req.transition.id = transition
        return bool(self._call(self.change, req).success)

    def state(self) -> str:
        return self._call(self.get, GetState.Request()).current_state.label


@pytest.fixture
def ros():
    ctx = Context()
    rclpy.init(context=ctx)
    ex = SingleThreadedExecutor(context=ctx)
    yield ctx, ex
    ex.shutdown()
    rclpy.try_shutdown(context=ctx)


def _waiting_node(ctx: Context, ex: SingleThreadedExecutor, ns: str, model_dir: str):
    """A regulatory node with autostart false (as the launcher starts it) and a peer driving it."""
    node = RegulatoryNode(
        context=ctx,
        namespace=ns,
        parameter_overrides=[Parameter("model_dir", value=model_dir), Parameter("autostart", value=False)],
    )
    ex.add_node(node)
    return node, _Peer(ctx, ex, f"{ns}/regulatory")


def _subscribed(node, topic: str) -> bool:
    return any(s.topic_name == topic for s in node.subscriptions)


def test_a_managed_node_through_its_lifecycle_services(ros, small_model):
    node, peer = _waiting_node(*ros, "/lc", str(small_model))
    try:
        assert peer.state() == "unconfigured"
        assert not _subscribed(node, "/lc/" + c.SAMPLE) and not hasattr(node, "tracker")
        assert peer.set(Transition.TRANSITION_CONFIGURE) and peer.state() == "inactive"
        assert node.tracker is not None  # the model is loaded ...
        assert not _subscribed(node, "/lc/" + c.SAMPLE)  # ... and nothing is taken yet
        assert peer.set(Transition.TRANSITION_ACTIVATE) and peer.state() == "active"
        assert _subscribed(node, "/lc/" + c.SAMPLE) and node.timers
        # a transition not possible from here (configure an active node) is refused, never a crash
        assert not peer.set(Transition.TRANSITION_CONFIGURE) and peer.state() == "active"
        assert peer.set(Transition.TRANSITION_DEACTIVATE) and peer.state() == "inactive"
        assert not _subscribed(node, "/lc/" + c.SAMPLE)
        assert peer.set(Transition.TRANSITION_CLEANUP) and peer.state() == "unconfigured"
        assert not any(p.topic_name == "/lc/mv" for p in node.publishers)
        # configured and activated again (the parameters stay declared)
        assert peer.set(Transition.TRANSITION_CONFIGURE) and peer.set(Transition.TRANSITION_ACTIVATE)
        assert peer.state() == "active" and _subscribed(node, "/lc/" + c.SAMPLE)
        assert node.config_error == "" and node.crash is None
    finally:
        node.destroy_node()
        peer.node.destroy_node()


def test_a_bad_model_directory_fails_configure_with_its_error(ros, tmp_path):
    ctx, _ = ros
    node, peer = _waiting_node(*ros, "/lc_bad", str(tmp_path / "nope"))
    try:
        assert not peer.set(Transition.TRANSITION_CONFIGURE)
        assert peer.state() == "unconfigured"
        assert "nope" in node.config_error and "no such model directory" in node.config_error
        assert not any(p.topic_name == "/lc_bad/mv" for p in node.publishers)  # nothing left behind
    finally:
        node.destroy_node()
        peer.node.destroy_node()
    # in-process bring-up (the composed launch, the tests) raises the same one-line error
    other = RegulatoryNode(context=ctx, parameter_overrides=[Parameter("model_dir", value=str(tmp_path))])
    try:
        with pytest.raises(SagtwinError, match=str(tmp_path)):
            bring_up(other)
    finally:
        other.destroy_node()
