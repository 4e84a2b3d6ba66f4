"""The live view: a Foxglove WebSocket client (the ``websockets`` package, the app's subprotocol)
against the recorder's server, on 127.0.0.1, with real messages and a real graph run."""

from __future__ import annotations

import asyncio
import json
import os
import re
import struct
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import pytest
from polling import wait_until as _wait

from sagtwin_ros import scenarios as sc

#: the subprotocol the SDK's server speaks (it refuses a client offering only the older
#: "foxglove.websocket.v1"); a client offers both, as the Foxglove app does
SUBPROTOCOL = "foxglove.sdk.v1"
OFFERED = [SUBPROTOCOL, "foxglove.websocket.v1"]
#: what the graph publishes per instant once the source runs (the client must get all of it)
STREAMS = (
    "/sag/process/sample",
    "/sag/setpoints",
    "/sag/mv",
    "/sag/forecast",
    "/sag/prediction_error",
    "/sag/detector/status",
    "/clock",
)
URL = re.compile(r"live view: (ws://127\.0\.0\.1:\d+)")
MESSAGE_DATA = 0x01  # binary opcode of a message frame: u8 op, u32 subscription, u64 log time, payload


class Client:
    """A Foxglove WebSocket client on its own thread: subscribes to ``topics`` (None: every one) as
    they are advertised and keeps every message frame (topic, log time ns, payload)."""

    def __init__(self, url: str, topics: set[str] | None) -> None:
        self.url, self.topics = url, topics
        self.channels: dict[str, dict] = {}
        self.frames: list[tuple[str, int, bytes]] = []
        self.error: BaseException | None = None
        self.closed_by_server = False  #: the server ended the connection (the run ended)
        self.subscribed: set[str] = set()  #: topics whose subscription was sent
        self._stop = threading.Event()
        self._thread = threading.Thread(target=lambda: asyncio.run(self._run()), daemon=True)
        self._thread.start()

    async def _run(self) -> None:
        import websockets

        try:
            async with websockets.connect(self.url, subprotocols=OFFERED, max_size=None) as ws:
                assert ws.subprotocol == SUBPROTOCOL
                subs: dict[int, str] = {}
                while not self._stop.is_set():
                    try:
                        msg = await asyncio.wait_for(ws.recv(), 0.2)
                    except TimeoutError:
                        continue
                    if isinstance(msg, bytes):
                        if msg[0] == MESSAGE_DATA:
                            sub, log_time = struct.unpack_from("<IQ", msg, 1)
                            self.frames.append((subs[sub], log_time, msg[13:]))
                        continue
                    op = json.loads(msg)
                    if op.get("op") != "advertise":
                        continue
                    new = []
                    for ch in op["channels"]:
                        self.channels[ch["topic"]] = ch
                        if self.topics is None or ch["topic"] in self.topics:
                            sid = len(subs) + 1
                            subs[sid] = ch["topic"]
                            new.append({"id": sid, "channelId": ch["id"]})
                    if new:
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
                        self.subscribed |= {subs[n["id"]] for n in new}
        except websockets.ConnectionClosed:
            self.closed_by_server = True
        except BaseException as exc:  # reported by the test
            self.error = exc

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=10)


def test_the_live_view_advertises_ros2msg_schemas_and_forwards_the_cdr_bytes() -> None:
    from rclpy.serialization import deserialize_message, serialize_message

    from sagtwin_msgs.msg import DetectorStatus
    from sagtwin_ros.bag.schema import message_definition
    from sagtwin_ros.errors import SagtwinError
    from sagtwin_ros.live_view import LiveView

    view = LiveView(port=0)
    try:
        topic = "/sag/detector/status"
        view.advertise(
            topic, "sagtwin_msgs/msg/DetectorStatus", message_definition("sagtwin_msgs/msg/DetectorStatus")
        )
        client = Client(view.url, {topic})
        try:
            assert _wait(lambda: topic in client.channels, 20), client.error
            ch = client.channels[topic]
            assert (ch["encoding"], ch["schemaEncoding"], ch["schemaName"]) == (
                "cdr",
                "ros2msg",
                "sagtwin_msgs/msg/DetectorStatus",
            )
            assert ch["schema"] == message_definition("sagtwin_msgs/msg/DetectorStatus")
            assert "MSG: std_msgs/Header" in ch["schema"]  # dependencies included, as in the bag
            time.sleep(0.5)  # the subscription reaches the server
            sent = []
            for i in range(5):
                msg = DetectorStatus(cv="motor_power_kw", m=i, m_d=87)
                data = serialize_message(msg)
                sent.append(data)
                view.log(topic, data, 1_000_000_000 + i)
            view.log("/not/advertised", b"x", 0)  # ignored
            assert _wait(lambda: len(client.frames) == 5, 20), (client.frames, client.error)
        finally:
            client.close()
        assert [f[2] for f in client.frames] == sent
        assert [f[1] for f in client.frames] == [1_000_000_000 + i for i in range(5)]
        assert [deserialize_message(f[2], DetectorStatus).m for f in client.frames] == list(range(5))
        assert view.forwarded == 5 and view.errors == 0
        with pytest.raises(SagtwinError, match=r"cannot serve on 127\.0\.0\.1:\d+: .*set foxglove_port"):
            LiveView(port=view.port)  # taken
        with pytest.raises(SagtwinError, match="foxglove_port must be an integer"):
            LiveView(port=70000)
    finally:
        view.close()
        view.close()  # idempotent


@pytest.fixture(scope="module")
def model(small_model, small_dataset):
    sc.run_calibrate(small_model, small_dataset, progress=False)
    return small_model, small_dataset


def _bag_raw(path: Path, topics: set[str]) -> dict[str, list[bytes]]:
    from rosbags.highlevel import AnyReader

    out: dict[str, list[bytes]] = {t: [] for t in topics}
    with AnyReader([path]) as reader:
        conns = [c for c in reader.connections if c.topic in topics]
        for conn, _, raw in reader.messages(connections=conns):
            out[conn.topic].append(bytes(raw))
    return out


def _release(name: str, timeout: float = 60.0) -> None:
    """``ros2 param set <name> hold false``, from a node of this test (its module's domain)."""
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter
    from rclpy.parameter_client import AsyncParameterClient

    ctx = Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node("live_view_test", context=ctx)
    try:
        client = AsyncParameterClient(node, name)
        assert client.wait_for_services(timeout_sec=timeout), f"no parameter services of {name}"
        fut = client.set_parameters([Parameter("hold", value=False)])
        executor = SingleThreadedExecutor(context=ctx)
        executor.add_node(node)
        executor.spin_until_future_complete(fut, timeout_sec=timeout)
        executor.shutdown()
        assert fut.done() and all(r.successful for r in fut.result().results), fut.result()
    finally:
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)


def test_a_live_tracking_run_is_decoded_topic_by_topic_with_the_values_of_the_bag(model, tmp_path) -> None:
    """``sagtwin launch foxglove:=true hold:=true`` at full speed: the client connects while the
    source is held, the run goes on, and what the client decodes is, message for message, the bag."""
    from rclpy.serialization import deserialize_message

    from sagtwin_msgs.msg import DetectorStatus, Forecast, PredictionError

    model_dir, dataset = model
    bag_dir = tmp_path / "bags"
    cmd = [
        sys.executable, "-m", "sagtwin_ros", "launch", "--model", str(model_dir), "--dataset", str(dataset),
        "--bag-dir", str(bag_dir), "--mode", "tracking", "--hours", "4", "foxglove:=true", "foxglove_port:=0",
        "hold:=true",
    ]  # fmt: skip
    log = tmp_path / "launch.log"
    types = {
        "/sag/forecast": Forecast,
        "/sag/detector/status": DetectorStatus,
        "/sag/prediction_error": PredictionError,
    }
    client = None
    with open(log, "wb") as sink:
        launch = subprocess.Popen(cmd, stdout=sink, stderr=subprocess.STDOUT, env=os.environ.copy())
    try:
        found = _wait(lambda: URL.search(log.read_text()) and "graph is up" in log.read_text(), 180)
        assert found, log.read_text()[-3000:]
        client = Client(URL.search(log.read_text()).group(1), None)  # every topic
        assert _wait(lambda: client.subscribed >= set(STREAMS), 60), (client.subscribed, client.error)
        time.sleep(0.5)  # the subscriptions reach the server
        _release("/sag/process")
        assert launch.wait(timeout=300) == 0, log.read_text()[-3000:]
    finally:
        if launch.poll() is None:
            launch.terminate()
            launch.wait(timeout=60)
        if client is not None:
            client.close()
    assert client.error is None, repr(client.error)
    (bag,) = sorted(bag_dir.glob("*.mcap"))
    recorded = _bag_raw(bag, client.subscribed)
    # topic by topic: a stream (one publisher, published from the release on) exactly, byte for byte
    # and in order; a topic that also publishes before the client subscribed or while the graph stops
    # (diagnostics, transitions, latched limits): every message the client got is one of the bag's
    # (the bag is read back in log-time order, which several publishers of a topic need not follow)
    assert client.subscribed == set(recorded) and len(recorded) >= 12, sorted(recorded)
    for topic, want in sorted(recorded.items()):
        got = [payload for t, _, payload in client.frames if t == topic]
        if topic in STREAMS:
            assert got == want, (topic, len(got), len(want))
        else:
            assert not Counter(got) - Counter(want), (topic, len(got), len(want))
    for topic, cls in sorted(types.items()):
        got = [payload for t, _, payload in client.frames if t == topic]
        want = recorded[topic]
        assert len(want) >= 400, (topic, len(want))
        assert got == want, (topic, len(got), len(want))  # every message, in order, byte for byte
        # and decoded: the values are the bag's
        assert [deserialize_message(p, cls).header.stamp for p in got[-3:]] == [
            deserialize_message(p, cls).header.stamp for p in want[-3:]
        ]
    forecast = deserialize_message([p for t, _, p in client.frames if t == "/sag/forecast"][-1], Forecast)
    assert forecast.steps >= 1 and len(forecast.cv) == forecast.steps + 1
    assert all(c.bearing_pressure_kpa > 0 and c.motor_power_kw > 0 for c in forecast.cv)
    errors = [
        deserialize_message(p, PredictionError) for t, _, p in client.frames if t == "/sag/prediction_error"
    ]
    assert len(errors) == 480 and sum(abs(e.bearing_pressure_pct) < 5 for e in errors) > 300


LAYOUT = Path(__file__).resolve().parents[1] / "config" / "foxglove_layout.json"
#: a Foxglove message path: /topic, an optional {field=="value"} filter, then .field or .field[i] parts
_PATH = re.compile(
    r"^(?P<topic>/[\w/]+?)"
    r"(?:\{(?P<field>\w+)==\"(?P<value>[^\"]*)\"\})?"
    r"(?P<rest>(?:\.\w+(?:\[\d+\])?)+)$"
)


def _field_type(msg_class, name: str) -> str:
    fields = msg_class.get_fields_and_field_types()
    assert name in fields, f"{msg_class.__name__} has no field {name} (fields: {sorted(fields)})"
    return fields[name]


def test_the_foxglove_layout_names_topics_and_fields_the_graph_publishes() -> None:
    """Every message path of config/foxglove_layout.json resolves against the message definitions
    (a renamed field would leave an empty plot in the app, silently)."""
    import importlib

    from sagtwin_ros.nodes import common as c

    layout = json.loads(LAYOUT.read_text())
    topics = {
        f"/sag/{rel}": cls
        for rel, cls in {
            c.SAMPLE: "sagtwin_msgs/msg/ProcessSample",
            c.FORECAST: "sagtwin_msgs/msg/Forecast",
            c.PREDICTION_ERROR: "sagtwin_msgs/msg/PredictionError",
            c.DETECTOR_STATUS: "sagtwin_msgs/msg/DetectorStatus",
            c.RETRAIN_EVENTS: "sagtwin_msgs/msg/RetrainEvent",
            c.SUPERVISOR_ADVICE: "sagtwin_msgs/msg/SupervisorAdvice",
        }.items()
    } | {c.DIAGNOSTICS: "diagnostic_msgs/msg/DiagnosticArray"}

    def msg_class(type_name: str):
        pkg, _, name = type_name.partition("/msg/")
        return getattr(importlib.import_module(f"{pkg}.msg"), name)

    def walk(node) -> None:
        assert isinstance(node, str | dict), node
        if isinstance(node, dict):
            walk(node["first"])
            walk(node["second"])
        else:
            assert node in layout["configById"], f"the layout places {node}, which has no config"

    walk(layout["layout"])
    n_paths = 0
    for panel, cfg in layout["configById"].items():
        paths = [p["value"] for p in cfg.get("paths", [])]
        if "topicPath" in cfg:
            assert cfg["topicPath"] in topics, (panel, cfg["topicPath"])
        if "topicToRender" in cfg:
            assert cfg["topicToRender"] in topics, (panel, cfg["topicToRender"])
        for path in paths:
            m = _PATH.match(path)
            assert m, f"{panel}: cannot read the message path {path}"
            assert m["topic"] in topics, f"{panel}: {m['topic']} is not a topic of the graph"
            cls = msg_class(topics[m["topic"]])
            if m["field"]:
                assert _field_type(cls, m["field"]) == "string", path
            for part in m["rest"].strip(".").split("."):
                name = part.split("[")[0]
                ftype = _field_type(cls, name)
                if "[" in part:
                    assert ftype.startswith("sequence<"), (path, ftype)
                    ftype = ftype[len("sequence<") : -1]
                if "/" in ftype:
                    cls = msg_class(ftype.replace("/", "/msg/", 1) if "/msg/" not in ftype else ftype)
                else:
                    assert ftype in ("double", "uint32", "float", "int32", "boolean", "uint8", "string"), (
                        path,
                        ftype,
                    )
            n_paths += 1
    assert n_paths >= 19
    assert any(
        "/supervisor/advice" in p["value"]
        for cfg in layout["configById"].values()
        for p in cfg.get("paths", [])
    )
