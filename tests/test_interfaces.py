"""The sagtwin_msgs interfaces over real DDS (Fast DDS from the PyPI wheels), no mocks.

Each test gets a fresh :class:`rclpy.context.Context` with two nodes (publisher side and
subscriber side) spun by one :class:`~rclpy.executors.SingleThreadedExecutor`; messages travel
through the RMW and are compared field by field after decoding.
"""

from __future__ import annotations

import os
import re
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pytest
import rclpy
from builtin_interfaces.msg import Time
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import Header

from sagtwin_msgs.msg import (
    ControlledVariables,
    DetectorStatus,
    Forecast,
    Limits,
    ManipulatedVariables,
    ModelInfo,
    PredictionError,
    ProcessSample,
    RetrainEvent,
    Setpoints,
)
from sagtwin_msgs.srv import Retrain

MSG_DIR = Path(__file__).resolve().parents[1] / "msg_defs" / "sagtwin_msgs"
TIMEOUT_S = 10.0
QOS = QoSProfile(
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
    history=HistoryPolicy.KEEP_LAST,
    depth=10,
)


@dataclass
class Graph:
    context: Context
    pub_node: Node
    sub_node: Node
    executor: SingleThreadedExecutor

    def spin_until(self, done: Callable[[], bool], timeout_s: float = TIMEOUT_S) -> bool:
        deadline = time.monotonic() + timeout_s
        while not done():
            if time.monotonic() > deadline:
                return False
            self.executor.spin_once(timeout_sec=0.05)
        return True


@pytest.fixture
def graph(ros_domain_id: int):
    context = Context()
    rclpy.init(context=context)
    pub_node = Node("sagtwin_test_pub", context=context)
    sub_node = Node("sagtwin_test_sub", context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(pub_node)
    executor.add_node(sub_node)
    try:
        yield Graph(context, pub_node, sub_node, executor)
    finally:
        executor.shutdown()
        pub_node.destroy_node()
        sub_node.destroy_node()
        context.try_shutdown()


def _topic(name: str) -> str:
    # The process id keeps concurrent test runs that share a domain id apart.
    return f"/sagtwin_test_{os.getpid()}/{name}"


def _stamp(sec: int, nanosec: int) -> Header:
    return Header(stamp=Time(sec=sec, nanosec=nanosec), frame_id="mill1")


def _assert_same_fields(got, want, path: str = "msg") -> None:
    """Compare two ROS messages leaf by leaf, naming the first differing field."""
    assert type(got) is type(want), f"{path}: {type(got).__name__} != {type(want).__name__}"
    if hasattr(want, "get_fields_and_field_types"):
        for field in want.get_fields_and_field_types():
            _assert_same_fields(getattr(got, field), getattr(want, field), f"{path}.{field}")
    elif isinstance(want, list | tuple):
        assert len(got) == len(want), f"{path}: length {len(got)} != {len(want)}"
        for i, (g, w) in enumerate(zip(got, want)):
            _assert_same_fields(g, w, f"{path}[{i}]")
    else:
        assert got == want, f"{path}: {got!r} != {want!r}"


def _round_trip(graph: Graph, msg_type, msg, topic: str):
    received = []
    graph.sub_node.create_subscription(msg_type, topic, received.append, QOS)
    pub = graph.pub_node.create_publisher(msg_type, topic, QOS)
    assert graph.spin_until(lambda: pub.get_subscription_count() > 0), "subscriber never matched"
    pub.publish(msg)
    assert graph.spin_until(lambda: len(received) > 0), f"no {msg_type.__name__} received"
    assert len(received) == 1
    return received[0]


def _process_sample() -> ProcessSample:
    return ProcessSample(
        header=_stamp(1_734_000_000, 123_456_789),
        cv=ControlledVariables(
            header=_stamp(1_734_000_000, 100), bearing_pressure_kpa=5123.25, motor_power_kw=10987.5
        ),
        mv=ManipulatedVariables(
            header=_stamp(1_734_000_000, 200), feed_tph=1432.125, solids_pct=71.5, speed_rpm=9.75
        ),
        sp=Setpoints(
            header=_stamp(1_734_000_000, 300), feed_sp_tph=1450.0, solids_sp_pct=72.25, speed_sp_rpm=9.875
        ),
        limits=Limits(
            header=_stamp(1_734_000_000, 400), bearing_pressure_limit_kpa=5600.5, motor_power_limit_kw=11800.0
        ),
        expert_online=True,
        mill_running=True,
        quality=ProcessSample.QUALITY_UNCERTAIN,
    )


def _forecast(n_points: int = 6) -> Forecast:
    sec = 1_734_000_030
    return Forecast(
        header=_stamp(sec, 5),
        step_s=30.0,
        steps=n_points - 1,
        cv=[
            ControlledVariables(
                header=_stamp(sec + 30 * i, 0), bearing_pressure_kpa=5000.0 + i, motor_power_kw=11000.5 - i
            )
            for i in range(n_points)
        ],
        mv=[
            ManipulatedVariables(
                header=_stamp(sec + 30 * i, 1),
                feed_tph=1400.0 + 2 * i,
                solids_pct=70.0 + 0.25 * i,
                speed_rpm=9.5,
            )
            for i in range(n_points)
        ],
        sp=[
            Setpoints(
                header=_stamp(sec + 30 * i, 2),
                feed_sp_tph=1410.0 + 3 * i,
                solids_sp_pct=71.0 - 0.5 * i,
                speed_sp_rpm=9.625 + 0.125 * i,
            )
            for i in range(n_points)
        ],
        limits=Limits(
            header=_stamp(sec, 3), bearing_pressure_limit_kpa=5600.0, motor_power_limit_kw=11900.25
        ),
        model_version=17,
    )


def test_context_uses_the_module_domain(graph: Graph, ros_domain_id: int):
    from conftest import DOMAIN_ID_MAX, DOMAIN_ID_MIN

    assert DOMAIN_ID_MIN <= ros_domain_id <= DOMAIN_ID_MAX
    assert graph.context.get_domain_id() == ros_domain_id


def test_process_sample_round_trip(graph: Graph):
    sent = _process_sample()
    got = _round_trip(graph, ProcessSample, sent, _topic("process_sample"))
    _assert_same_fields(got, sent)
    assert got == sent
    assert got.header.stamp.sec == 1_734_000_000
    assert got.header.stamp.nanosec == 123_456_789
    assert got.quality == ProcessSample.QUALITY_UNCERTAIN


def test_forecast_round_trip(graph: Graph):
    sent = _forecast(6)
    got = _round_trip(graph, Forecast, sent, _topic("forecast"))
    _assert_same_fields(got, sent)
    assert got == sent
    assert got.steps == 5
    assert len(got.cv) == len(got.mv) == len(got.sp) == 6
    assert [c.bearing_pressure_kpa for c in got.cv] == [5000.0 + i for i in range(6)]


@pytest.mark.parametrize(
    "msg",
    [
        PredictionError(
            header=_stamp(7, 8), horizon_step=12, bearing_pressure_pct=-1.25, motor_power_pct=3.5
        ),
        DetectorStatus(
            header=_stamp(9, 10),
            cv="motor_power_kw",
            m=57,
            m_d=170,
            error_pct=-0.25,
            p_correlation=0.5,
            p_pdf=0.0625,
            p_variance=0.001,
            p_mean=0.75,
            tests_rejected=["variance", "pdf"],
            retrain_requested=False,
            retrain_pending=True,
            insufficient_data=False,
            skipped=False,
            valid_samples=30,
            nan_count=4,
        ),
        RetrainEvent(
            header=_stamp(13, 14),
            job_id=2,
            cv="bearing_pressure_kpa",
            reason="M 41 > M_D 40: mean, pdf",
            instants=100,
            accepted=True,
            message="candidate better on the held-out tail",
            live_rmse_pct=[0.21, 0.4],
            candidate_rmse_pct=[0.05, 0.3],
            train_s=1.5,
            model_version=2,
        ),
        ModelInfo(
            header=_stamp(11, 12),
            version=3,
            model_dir="runs/default/models/v3",
            data_hash="sha256:0123abcd",
            lags=4,
            neurons=12,
            trained_at="2024-12-12T10:00:00Z",
            reason="drift detected on bearing_pressure",
        ),
    ],
    ids=lambda m: type(m).__name__,
)
def test_other_messages_round_trip(graph: Graph, msg):
    got = _round_trip(graph, type(msg), msg, _topic(type(msg).__name__.lower()))
    _assert_same_fields(got, msg)


def test_retrain_service_round_trip(graph: Graph):
    requests = []

    def handle(request: Retrain.Request, response: Retrain.Response) -> Retrain.Response:
        requests.append(request)
        response.accepted = True
        response.message = f"queued {request.cv}: {request.reason}"
        response.job_id = 1000 + request.m
        return response

    service = _topic("retrain")
    graph.pub_node.create_service(Retrain, service, handle)
    client = graph.sub_node.create_client(Retrain, service)
    assert graph.spin_until(client.service_is_ready), "Retrain service never became ready"
    future = client.call_async(Retrain.Request(cv="bearing_pressure", reason="drift", m=2880))
    graph.executor.spin_until_future_complete(future, timeout_sec=TIMEOUT_S)
    assert future.done(), "no Retrain response"
    response = future.result()
    assert response.accepted is True
    assert response.message == "queued bearing_pressure: drift"
    assert response.job_id == 3880
    assert len(requests) == 1
    assert (requests[0].cv, requests[0].reason, requests[0].m) == ("bearing_pressure", "drift", 2880)


def test_topic_type_hash_is_published(graph: Graph):
    topic = _topic("hashed")
    graph.pub_node.create_publisher(ProcessSample, topic, QOS)
    infos = []

    def found() -> bool:
        infos[:] = graph.pub_node.get_publishers_info_by_topic(topic)
        return bool(infos)

    assert graph.spin_until(found), "own publisher not in the graph"
    assert infos[0].topic_type == "sagtwin_msgs/msg/ProcessSample"
    type_hash = str(infos[0].topic_type_hash)
    assert type_hash.startswith("RIHS01_"), type_hash


def test_quality_constants():
    assert (
        ProcessSample.QUALITY_GOOD,
        ProcessSample.QUALITY_UNCERTAIN,
        ProcessSample.QUALITY_BAD,
        ProcessSample.QUALITY_STALE,
    ) == (0, 1, 2, 3)


@pytest.mark.parametrize("path", sorted(MSG_DIR.glob("*/*.msg")) + sorted(MSG_DIR.glob("*/*.srv")), ids=str)
def test_interface_files_follow_conventions(path: Path):
    """Every message starts with a Header; every float64 field has a comment stating its unit."""
    lines = [ln.strip() for ln in path.read_text().splitlines()]
    fields = [ln for ln in lines if ln and not ln.startswith("#") and ln != "---"]
    if path.suffix == ".msg":
        assert fields[0] == "std_msgs/Header header", f"{path.name} must start with std_msgs/Header header"
    for ln in fields:
        if re.match(r"float64(\[\d*\])?\s", ln):
            assert "#" in ln and ln.split("#", 1)[1].strip(), f"{path.name}: no unit comment on {ln!r}"
