"""The recorder node on real DDS: a subprocess recorder, publishers in this process, real files.

Topic names carry the process id so that concurrent runs in the same domain do not mix.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import rclpy
import yaml
from diagnostic_msgs.msg import DiagnosticArray
from mcap.reader import make_reader
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore
from rosgraph_msgs.msg import Clock

from sagtwin_msgs.msg import ControlledVariables, Forecast, Limits
from sagtwin_ros.bag import recover

PID = os.getpid()
NS = f"/rec{PID}"
CV_TOPIC, FC_TOPIC, LIM_TOPIC = f"{NS}/cv", f"{NS}/forecast", f"{NS}/limits"
N_CV, N_FC = 2000, 200
CLOCK_EVERY = 100  # one /clock message per 100 CVs (sec = PID marks ours)
STREAM = QoSProfile(
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
    history=HistoryPolicy.KEEP_LAST,
    depth=N_CV,
)
LATCHED = QoSProfile(
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
    history=HistoryPolicy.KEEP_LAST,
    depth=1,
)
CLOCK_QOS = QoSProfile(reliability=ReliabilityPolicy.BEST_EFFORT, history=HistoryPolicy.KEEP_LAST, depth=10)


class Graph:
    """Publishers of the test topics and a /diagnostics listener, in one private context."""

    def __init__(self) -> None:
        self.context = Context()
        rclpy.init(context=self.context)
        self.node = Node(f"recorder_test_{PID}", context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.cv = self.node.create_publisher(ControlledVariables, CV_TOPIC, STREAM)
        self.fc = self.node.create_publisher(Forecast, FC_TOPIC, STREAM)
        self.lim = self.node.create_publisher(Limits, LIM_TOPIC, LATCHED)
        self.clock = self.node.create_publisher(Clock, "/clock", CLOCK_QOS)
        self.diag: dict[str, str] = {}
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diag, 10)

    def _on_diag(self, msg: DiagnosticArray) -> None:
        for st in msg.status:
            values = {kv.key: kv.value for kv in st.values}
            if st.name == "recorder: bag" and values.get("file", "").startswith(self.out_dir):
                self.diag = values

    out_dir = ""

    def recorded(self) -> tuple[int, int, int]:
        """Messages of (CV, forecast, limits) the recorder reported on /diagnostics."""
        return tuple(int(self.diag.get(t, 0)) for t in (CV_TOPIC, FC_TOPIC, LIM_TOPIC))  # type: ignore[return-value]

    def spin_until(self, cond: Callable[[], bool], timeout_s: float, what: str) -> None:
        deadline = time.monotonic() + timeout_s
        while not cond():
            if time.monotonic() > deadline:
                raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
            self.executor.spin_once(timeout_sec=0.05)

    def publish_all(self) -> None:
        """2000 CVs, 200 forecasts and 20 /clock messages, as fast as possible, in a known order."""
        for i in range(N_CV):
            self.cv.publish(ControlledVariables(bearing_pressure_kpa=float(i), motor_power_kw=2.0 * i))
            if i % (N_CV // N_FC) == 0:
                k = i // (N_CV // N_FC)
                self.fc.publish(Forecast(steps=k, cv=[ControlledVariables(motor_power_kw=float(k))] * 3))
            if i % CLOCK_EVERY == 0:
                c = Clock()
                c.clock.sec, c.clock.nanosec = PID, i
                self.clock.publish(c)

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.shutdown(context=self.context)


@pytest.fixture
def graph(tmp_path: Path) -> Iterator[Graph]:
    g = Graph()
    g.out_dir = str(tmp_path)
    yield g
    g.close()


def start_recorder(out_dir: Path, *extra: str) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "sagtwin_ros.nodes.recorder", "--ros-args", "-p", f"output_dir:={out_dir}"]
    cmd += ["-p", "mode:=test", "-p", f"include_regex:=^({NS}/|/clock$|/diagnostics$)", *extra]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def stop(proc: subprocess.Popen, sig: int) -> str:
    if proc.poll() is None:
        proc.send_signal(sig)
    try:
        out, _ = proc.communicate(timeout=30)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
    return out


def wait_subscribed(graph: Graph) -> None:
    graph.spin_until(
        lambda: all(p.get_subscription_count() > 0 for p in (graph.cv, graph.fc, graph.lim, graph.clock)),
        20.0,
        "the recorder to subscribe",
    )


def read_bag(path: Path) -> dict[str, list]:
    out: dict[str, list] = {}
    with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        for conn, _t, raw in reader.messages():
            out.setdefault(conn.topic, []).append(reader.deserialize(raw, conn.msgtype))
    return out


def test_records_every_message_with_qos_and_finishes_on_sigint(graph: Graph, tmp_path: Path):
    graph.lim.publish(Limits(bearing_pressure_limit_kpa=6123.0, motor_power_limit_kw=17000.0))  # before start
    proc = start_recorder(tmp_path)
    try:
        wait_subscribed(graph)
        graph.publish_all()
        # the recorder reports what it wrote on /diagnostics every second
        graph.spin_until(
            lambda: graph.recorded() == (N_CV, N_FC, 1), 15.0, "the recorder to get all messages"
        )
        assert graph.diag["active_file"].endswith(".mcap.active")
    finally:
        log = stop(proc, signal.SIGINT)
    assert proc.returncode == 0, log
    bags = sorted(tmp_path.glob("*.mcap"))
    assert len(bags) == 1 and not list(tmp_path.glob("*.active")), log
    bag = bags[0]
    assert bag.name.startswith("sagtwin_") and bag.name.endswith("_test.mcap")
    assert f"recording to {bag}" in log and f"bag finished: {bag}" in log

    msgs = read_bag(bag)
    cvs = msgs[CV_TOPIC]
    assert [m.bearing_pressure_kpa for m in cvs] == [float(i) for i in range(N_CV)]
    assert [m.motor_power_kw for m in cvs] == [2.0 * i for i in range(N_CV)]
    assert [m.steps for m in msgs[FC_TOPIC]] == list(range(N_FC))
    assert [m.cv[2].motor_power_kw for m in msgs[FC_TOPIC]] == [float(k) for k in range(N_FC)]
    (lim,) = msgs[LIM_TOPIC]  # latched before the recorder started
    assert (lim.bearing_pressure_limit_kpa, lim.motor_power_limit_kw) == (6123.0, 17000.0)
    ours = [c.clock.nanosec for c in msgs["/clock"] if c.clock.sec == PID]
    assert ours and ours == sorted(ours)  # best effort: in order, none invented
    assert set(ours) <= set(range(0, N_CV, CLOCK_EVERY))
    assert any(s.name == "recorder: bag" for d in msgs["/diagnostics"] for s in d.status)

    # offered QoS and type hashes in the channel metadata
    hashes = {
        t: str(graph.node.get_publishers_info_by_topic(t)[0].topic_type_hash) for t in (CV_TOPIC, LIM_TOPIC)
    }
    with bag.open("rb") as f:
        channels = {c.topic: c for c in make_reader(f).get_summary().channels.values()}
    qos = {t: yaml.safe_load(c.metadata["offered_qos_profiles"]) for t, c in channels.items()}
    assert qos[CV_TOPIC][0]["reliability"] == "reliable" and qos[CV_TOPIC][0]["durability"] == "volatile"
    assert qos[LIM_TOPIC][0]["durability"] == "transient_local"
    ours_clock = [q for q in qos["/clock"] if q["reliability"] == "best_effort"]
    assert ours_clock
    for t, h in hashes.items():
        assert channels[t].metadata["topic_type_hash"] == h and h.startswith("RIHS01_")


def test_sigkill_then_recover_gives_a_prefix_with_every_complete_chunk(graph: Graph, tmp_path: Path):
    proc = start_recorder(tmp_path, "-p", "chunk_size_kib:=8", "-p", "chunk_interval_s:=30.0")
    try:
        wait_subscribed(graph)
        graph.publish_all()
        graph.spin_until(
            lambda: graph.recorded()[0] == N_CV and int(graph.diag.get("messages_in_file", 0)) > 0,
            15.0,
            "the recorder to get all messages",
        )
        in_file = int(graph.diag["messages_in_file"])  # what the recorder had written at that moment
    finally:
        log = stop(proc, signal.SIGKILL)
    assert proc.returncode == -signal.SIGKILL
    assert not list(tmp_path.glob("*.mcap")), log  # never looks finished
    (active,) = tmp_path.glob("*.mcap.active")

    result = recover(active)
    assert result["messages"] >= in_file > 0
    assert not result["input_finished"]
    bag = Path(result["output"])
    assert bag.name == active.name.removesuffix(".active")
    msgs = read_bag(bag)
    cvs = [m.bearing_pressure_kpa for m in msgs.get(CV_TOPIC, [])]
    assert cvs == [float(i) for i in range(len(cvs))]  # a prefix of what was published
    assert 0 < len(cvs) <= N_CV
    fcs = [m.steps for m in msgs.get(FC_TOPIC, [])]
    assert fcs == list(range(len(fcs)))
    assert sum(len(v) for v in msgs.values()) == result["messages"]


def test_composed_in_process_node_api(graph: Graph, tmp_path: Path):
    """RecorderNode composed like the launcher does: context=, cli_args=; destroy_node finishes the bag."""
    from sagtwin_ros.nodes.recorder import RecorderNode

    recorder = RecorderNode(
        context=graph.context,
        cli_args=[
            "--ros-args",
            "-p",
            f"output_dir:={tmp_path}",
            "-p",
            "bag_name:=composed",
            "-p",
            f"include_regex:=^{NS}/",
        ],
    )
    graph.executor.add_node(recorder)
    try:
        assert recorder.bag_path == tmp_path / "composed.mcap"
        assert (tmp_path / "composed.mcap.active").exists()
        graph.spin_until(lambda: graph.cv.get_subscription_count() > 0, 20.0, "the recorder to subscribe")
        for i in range(100):
            graph.cv.publish(ControlledVariables(bearing_pressure_kpa=float(i)))
        graph.spin_until(lambda: recorder.recorded_counts().get(CV_TOPIC) == 100, 15.0, "100 recorded CVs")
        assert "/diagnostics" not in recorder.recorded_counts()  # excluded by include_regex
        # a publisher that comes later with a QoS the (reliable) recording cannot match: warned once
        late = graph.node.create_publisher(ControlledVariables, CV_TOPIC, CLOCK_QOS)  # best effort
        graph.spin_until(
            lambda: any(k.startswith(f"qos:{CV_TOPIC}:") for k in recorder._warned), 10.0, "a warning"
        )
        assert [k for k in recorder._warned if k.startswith("qos:")] == [
            f"qos:{CV_TOPIC}://recorder_test_{PID}"
        ]
        graph.node.destroy_publisher(late)
    finally:
        graph.executor.remove_node(recorder)
        recorder.destroy_node()
    assert (tmp_path / "composed.mcap").exists() and not (tmp_path / "composed.mcap.active").exists()
    assert [m.bearing_pressure_kpa for m in read_bag(tmp_path / "composed.mcap")[CV_TOPIC]] == [
        float(i) for i in range(100)
    ]


def test_without_message_info_the_recorder_runs_on_the_events_executor(graph: Graph, tmp_path: Path):
    """``message_info:=false`` (a fleet on rclpy's EventsExecutor, which cannot pass a message's
    info): every message recorded in order, its publish time the time the recorder took it."""
    from rclpy.experimental import EventsExecutor

    from sagtwin_ros.nodes.recorder import RecorderNode

    ctx = Context()
    rclpy.init(context=ctx)
    args = [
        "--ros-args",
        "-p",
        f"output_dir:={tmp_path}",
        "-p",
        "bag_name:=events",
        "-p",
        "message_info:=false",
    ]
    recorder = RecorderNode(context=ctx, cli_args=[*args, "-p", f"include_regex:=^{NS}/"])
    events = EventsExecutor(context=ctx)
    events.add_node(recorder)

    def spin_until(cond: Callable[[], bool], what: str) -> None:
        deadline = time.monotonic() + 20.0
        while not cond():
            assert time.monotonic() < deadline, f"timed out waiting for {what}"
            graph.executor.spin_once(timeout_sec=0.01)
            events.spin_once(timeout_sec=0.01)

    try:
        spin_until(lambda: graph.cv.get_subscription_count() > 0, "the recorder to subscribe")
        t0 = time.time_ns()
        for i in range(300):
            graph.cv.publish(ControlledVariables(bearing_pressure_kpa=float(i)))
        spin_until(lambda: recorder.recorded_counts().get(CV_TOPIC) == 300, "300 recorded CVs")
    finally:
        events.remove_node(recorder)
        recorder.destroy_node()
        events.shutdown()
        rclpy.shutdown(context=ctx)
    assert [m.bearing_pressure_kpa for m in read_bag(tmp_path / "events.mcap")[CV_TOPIC]] == [
        float(i) for i in range(300)
    ]
    with open(tmp_path / "events.mcap", "rb") as f:
        times = [(m.log_time, m.publish_time) for _, _, m in make_reader(f).iter_messages(topics=[CV_TOPIC])]
    assert all(log == pub >= t0 for log, pub in times)


def test_a_respawned_recorder_is_caught_up_only_with_every_publishers_history(
    graph: Graph, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
):
    """Issue 11 (chaos, the double fault): a respawned recorder said "recording" before it had the
    publishers' TRANSIENT_LOCAL history, and a publisher killed then took that history with it.
    Now it reports ``caught_up`` ``yes`` only once every topic of its dead part has all its
    publishers matched and their history in."""
    import json

    from sagtwin_ros.launcher import lifeline
    from sagtwin_ros.nodes.recorder import CATCH_UP_EMPTY_S, RecorderNode

    gone = f"{NS}/gone"  # a topic of the dead part whose publisher is not (yet) back
    for i in range(3):  # the latched history the respawned recorder must get
        graph.lim.publish(Limits(bearing_pressure_limit_kpa=float(i)))
    checkpoint = {
        "active": str(tmp_path / "dead.mcap.active"),  # not there: nothing to recover
        "final": str(tmp_path / "dead.mcap"),
        "in_file": {LIM_TOPIC: 0, gone: 0},
    }
    monkeypatch.setenv(lifeline.ENV_START, "2")
    monkeypatch.setenv(lifeline.ENV_CHECKPOINT, json.dumps(checkpoint))
    recorder = RecorderNode(
        context=graph.context,
        cli_args=["--ros-args", "-p", f"output_dir:={tmp_path}", "-p", f"include_regex:=^{NS}/"],
    )
    graph.executor.add_node(recorder)
    try:
        assert recorder.bag_path == tmp_path / "dead_part2.mcap"
        graph.spin_until(lambda: recorder.recorded_counts().get(LIM_TOPIC) == 1, 20.0, "the latched limits")
        t_end = time.monotonic() + 2.0  # the limits' history is in, but the other topic has no publisher
        while time.monotonic() < t_end:
            graph.executor.spin_once(timeout_sec=0.05)
        state = recorder.caught_up()
        assert state.startswith("no: ") and f"{gone} (publishers)" in state and LIM_TOPIC not in state
        pub = graph.node.create_publisher(Forecast, gone, LATCHED)  # back, with an empty history
        graph.spin_until(lambda: pub.get_subscription_count() > 0, 20.0, "the recorder to match it")
        graph.spin_until(lambda: f"{gone} (history)" in recorder.caught_up(), 5.0, "the match")
        t_match = time.monotonic()
        graph.spin_until(lambda: recorder.caught_up() == "yes", 20.0, "caught up")
        assert time.monotonic() - t_match >= CATCH_UP_EMPTY_S - 1.0  # waited for a history to come
    finally:
        graph.executor.remove_node(recorder)
        recorder.destroy_node()
    bag = read_bag(tmp_path / "dead_part2.mcap")
    assert [m.bearing_pressure_limit_kpa for m in bag[LIM_TOPIC]] == [2.0]  # the latched one (depth 1)


def test_a_respawned_recorder_does_not_record_again_what_the_dead_part_holds_past_its_checkpoint(
    graph: Graph, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
):
    """CI run of d0e8d66 (chaos): a message recorded twice, once in the recovered part and once in
    the new one. The dead recorder had written a chunk the launcher's last checkpoint did not
    cover (killed between the chunk and its checkpoint line, or the line not read yet). The
    respawned recorder reads the dead part past the checkpoint's offset and skips those too."""
    import json

    from sagtwin_ros.launcher import lifeline
    from sagtwin_ros.nodes.recorder import RecorderNode

    graph.lim.publish(Limits(bearing_pressure_limit_kpa=7.0))  # latched: both recorders get it
    args = ["--ros-args", "-p", f"output_dir:={tmp_path}", "-p", f"include_regex:=^{NS}/"]
    dead = RecorderNode(context=graph.context, cli_args=[*args, "-p", "bag_name:=dead"])
    graph.executor.add_node(dead)
    try:
        start, channels = dead._writer.bytes_in_file, dead._writer.channel_topics()
        graph.spin_until(lambda: dead.recorded_counts().get(LIM_TOPIC) == 1, 20.0, "the latched limits")
        graph.spin_until(lambda: dead._writer.messages_in_file >= 1, 20.0, "a chunk in the file")
        dead._error = "killed"  # as a crash: the file stays .active, unfinished
    finally:
        graph.executor.remove_node(dead)
        dead.destroy_node()
    active = tmp_path / "dead.mcap.active"
    assert active.exists() and not (tmp_path / "dead.mcap").exists()
    # the last checkpoint the launcher got: from before that chunk (the limits not in it)
    checkpoint = {
        "active": str(active),
        "final": str(tmp_path / "dead.mcap"),
        "in_file": {},
        "file_bytes": start,
        "channels": {str(k): v for k, v in channels.items()},
    }
    monkeypatch.setenv(lifeline.ENV_START, "2")
    monkeypatch.setenv(lifeline.ENV_CHECKPOINT, json.dumps(checkpoint))
    recorder = RecorderNode(context=graph.context, cli_args=args)
    graph.executor.add_node(recorder)
    try:
        graph.spin_until(lambda: recorder.skipped == 1, 20.0, "the latched limits, skipped")
        graph.spin_until(lambda: recorder.caught_up() == "yes", 20.0, "caught up")
        graph.lim.publish(Limits(bearing_pressure_limit_kpa=8.0))  # a new one is recorded
        graph.spin_until(lambda: recorder.recorded_counts().get(LIM_TOPIC) == 1, 20.0, "the new limits")
    finally:
        graph.executor.remove_node(recorder)
        recorder.destroy_node()
    first = read_bag(tmp_path / "dead.mcap")[LIM_TOPIC]
    second = read_bag(tmp_path / "dead_part2.mcap")[LIM_TOPIC]
    assert [m.bearing_pressure_limit_kpa for m in first + second] == [7.0, 8.0]
