"""Helpers every node uses (nodes/common): the peer watchdog, the start status, spin_node's exit codes.

Real DDS: the watchdog test has two nodes in one private context, a peer that publishes its
diagnostics like every node of the graph (here at 10 Hz, to keep the test short) and a watcher;
the peer falls silent and comes back. The spin_node tests run a small node in a real process.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time

import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node

from sagtwin_ros.nodes import common as c

PID = os.getpid()


class Peer(Node):
    def __init__(self, **kwargs) -> None:
        super().__init__(f"wd_peer_{PID}", **kwargs)
        self.diag = c.Diagnostics(self)
        self.diag.set("job", c.OK, "working")
        self.timer = c.wall_timer(self, 0.1, self.diag.publish)


@pytest.fixture
def graph():
    ctx = Context()
    rclpy.init(context=ctx)
    ex = SingleThreadedExecutor(context=ctx)
    nodes: list[Node] = []

    def add(node: Node) -> Node:
        nodes.append(node)
        ex.add_node(node)
        return node

    yield ctx, ex, add
    for node in nodes:
        node.destroy_node()
    ex.shutdown()
    ctx.try_shutdown()


def spin(ex: SingleThreadedExecutor, seconds: float, until=None) -> None:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        ex.spin_once(timeout_sec=0.02)
        if until is not None and until():
            return


def test_peer_watchdog_reports_a_silent_peer_and_its_return(graph):
    ctx, ex, add = graph
    peer = add(Peer(context=ctx))
    watcher = add(Node(f"wd_watcher_{PID}", context=ctx))
    watcher.diag = c.Diagnostics(watcher)
    changes: list[tuple[str, bool]] = []
    ghost = f"wd_ghost_{PID}"
    wd = c.PeerWatchdog(
        watcher,
        [peer.get_name(), ghost],
        timeout_s=0.8,
        diag=watcher.diag,
        on_change=lambda p, silent, s: changes.append((p, silent)),
        period_s=0.1,
    )
    heard: list[tuple[str, str]] = []  # (level, message) of the watcher's "peers" reports

    def on_diag(msg: DiagnosticArray) -> None:
        for st in msg.status:
            if st.name == f"{watcher.get_name()}: peers":
                heard.append((int.from_bytes(st.level, "little"), st.message))

    listener = add(Node(f"wd_listener_{PID}", context=ctx))
    listener.create_subscription(DiagnosticArray, c.DIAGNOSTICS, on_diag, c.QOS_DIAGNOSTICS)

    spin(ex, 1.5)
    assert wd.alive(peer.get_name()) and not wd.alive(ghost)
    assert changes == [(ghost, True)]  # never heard within the timeout
    assert wd.silent_for(peer.get_name()) < 0.5
    assert (c.WARN, f"{ghost} never heard in 1 s") in heard

    peer.destroy_timer(peer.timer)  # the peer falls silent (as a dead or hung node does)
    spin(ex, 3.0, until=lambda: (peer.get_name(), True) in changes)
    assert (peer.get_name(), True) in changes
    assert not wd.alive(peer.get_name()) and set(wd.silent()) == {peer.get_name(), ghost}
    spin(ex, 0.5)  # the listener gets the report
    assert any(level == c.WARN and msg.startswith(f"{peer.get_name()} silent for ") for level, msg in heard)

    peer.timer = c.wall_timer(peer, 0.1, peer.diag.publish)  # it comes back
    spin(ex, 3.0, until=lambda: changes[-1] == (peer.get_name(), False))
    assert changes[-1] == (peer.get_name(), False)
    spin(ex, 0.5)
    assert (c.OK, f"{peer.get_name()} heard again") in heard
    watcher.diag.publish()
    # heard() from a topic callback counts as well
    wd.heard(ghost)
    assert wd.alive(ghost)
    wd.check()
    assert changes[-1] == (ghost, False) and wd.silent() == {}


def test_start_status_of_a_node(graph, monkeypatch):
    """announce_start: OK "started" for a first start; WARN with the respawn for a respawned process."""
    from sagtwin_ros.launcher import lifeline

    ctx, ex, add = graph
    peer = add(Peer(context=ctx))
    monkeypatch.delenv(lifeline.ENV_START, raising=False)
    info = c.announce_start(peer)
    assert info["start"] == 1 and info["respawns"] == 0 and info["pid"] == os.getpid()
    st = peer.diag._periodic["process"]
    assert (int.from_bytes(st.level, "little"), st.message) == (c.OK, "started")
    monkeypatch.setenv(lifeline.ENV_START, "3")
    monkeypatch.setenv(lifeline.ENV_LAST_EXIT, "signal SIGKILL")
    info = c.announce_start(peer)
    st = peer.diag._periodic["process"]
    assert info["respawns"] == 2
    assert int.from_bytes(st.level, "little") == c.WARN
    assert st.message == "respawned by the launcher: start 3 (the previous process ended with signal SIGKILL)"
    assert {kv.key: kv.value for kv in st.values}["respawns"] == "2"


SPIN = """
import sys
from rclpy.node import Node
from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.nodes.common import spin_node

class Bad(Node):
    def __init__(self, **kwargs):
        super().__init__("bad", **kwargs)
        if sys.argv[1] == "build":
            raise SagtwinError("model_dir /nope: no such model directory")
        self.create_timer(0.2, self.tick)

    def tick(self):
        raise SagtwinError("regulatory estimate: 16 of 120 rows without NaN; need 60")

sys.exit(spin_node(Bad, ["--ros-args", "-r", "__node:=regulatory"]))
"""


@pytest.mark.parametrize(
    ("when", "code", "line"),
    [
        ("build", 2, "regulatory: error: model_dir /nope: no such model directory"),
        ("run", 1, "regulatory: error: regulatory estimate: 16 of 120 rows without NaN; need 60"),
    ],
)
def test_spin_node_exit_code_tells_a_configuration_error_from_a_runtime_failure(when, code, line):
    """2 (a user mistake, never respawned) only for an error while the node is built; 1 later on."""
    out = subprocess.run(
        [sys.executable, "-c", SPIN, when], capture_output=True, text=True, timeout=60, env=dict(os.environ)
    )
    assert out.returncode == code, out.stderr
    assert out.stderr.strip().splitlines()[-1] == line
    assert "Traceback" not in out.stderr


def test_a_parameter_of_the_wrong_type_is_a_configuration_error(graph):
    """`sagtwin launch rate:=180` (an integer for a float parameter) crashed the process node with a
    traceback and a respawn loop; it is a configuration error (one line, exit 2, no respawn)."""
    from rclpy.parameter import Parameter

    from sagtwin_ros.errors import SagtwinError

    ctx, _, add = graph
    node = add(Node(f"typed_{PID}", context=ctx, parameter_overrides=[Parameter("rate", value=180)]))
    with pytest.raises(SagtwinError) as err:
        c.declare(node, "rate", 0.0, "x real time")
    msg = str(err.value)
    assert msg.startswith("parameter rate: ") and "INTEGER" in msg and "DOUBLE" in msg, msg
    assert msg.endswith("(write e.g. 0.0)"), msg
    assert c.declare(node, "other", 1.5, "a float") == 1.5
