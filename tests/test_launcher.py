"""The launcher: launch-file parsing, process supervision and composed mode (real processes, DDS).

The supervision tests start the small real node in ``tests/launch_fixture_node.py`` (registered
through the ``registry`` argument, found by the children through ``PYTHONPATH``) and watch its
counter topic from a listener node in this process.
"""

from __future__ import annotations

import io
import json
import os
import re
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import pytest

from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.launcher import parse_launch_arguments, parse_launch_file, render_param_value, run_launch
from sagtwin_ros.launcher.launch_file import find_package_share, list_launch_arguments, safe_eval
from sagtwin_ros.launcher.supervisor import RespawnPolicy, Supervisor

TESTS_DIR = Path(__file__).resolve().parent
REPO_ROOT = TESTS_DIR.parent
REGISTRY = {"launch_fixture_node": "launch_fixture_node:FixtureNode"}
CLEAN_CODES = {0, -signal.SIGINT, -signal.SIGTERM}


def write(tmp_path: Path, name: str, text: str) -> Path:
    path = tmp_path / name
    path.write_text(textwrap.dedent(text).lstrip(), encoding="utf-8")
    return path


def child_env() -> dict[str, str]:
    """This process's environment (ROS_DOMAIN_ID of the module included) + the fixture on the path."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(TESTS_DIR), env.get("PYTHONPATH", "")) if p)
    return env


class Lines:
    """A text stream that keeps what the launcher writes (its ``out=``)."""

    def __init__(self) -> None:
        self.parts: list[str] = []

    def write(self, text: str) -> None:
        self.parts.append(text)

    def flush(self) -> None:
        pass

    @property
    def text(self) -> str:
        return "".join(self.parts)


def pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


# ---------------------------------------------------------------------------------------------
# Parsing (no ROS)

PARAMS_YAML = """
/**:
  ros__parameters:
    label: from-file
    ints: [4, 5, 6]
"""

FULL_LAUNCH = """
<launch>
  <arg name="mode" default="simulation" description="simulation or tracking">
    <choice value="simulation"/>
    <choice value="tracking"/>
  </arg>
  <arg name="hours" default="2.0"/>
  <arg name="params" default="$(dirname)/p.yaml"/>
  <let name="topic" value="ticks_$(var mode)"/>
  <group>
    <push-ros-namespace namespace="mill1"/>
    <node pkg="sagtwin_ros" exec="process" name="process" output="screen" on_exit="shutdown">
      <param from="$(var params)"/>
      <param name="hours" value="$(var hours)"/>
      <param name="count" value="3"/>
      <param name="flag" value="true"/>
      <param name="text" value="'1'"/>
      <param name="word" value="it's"/>
      <param name="floats" value="[1.0, 2.5]"/>
      <param name="names" value="a;b" value-sep=";"/>
      <param name="mode" value="$(var mode)"/>
      <param name="group">
        <param name="inner" value="7"/>
      </param>
      <remap from="counter" to="$(var topic)"/>
    </node>
    <node pkg="sagtwin_ros" exec="narx_plant" name="twin" namespace="twin"
          if="$(eval &quot;'$(var mode)' == 'tracking'&quot;)"/>
    <node pkg="sagtwin_ros" exec="expert" name="sim_expert" namespace="/abs"
          unless="$(eval '\\'$(var mode)\\' == \\'tracking\\'')" respawn="true" respawn_delay="1.5"/>
  </group>
  <node pkg="sagtwin_ros" exec="detector" if="$(equals $(var mode) tracking)"/>
</launch>
"""


@pytest.fixture
def full_launch(tmp_path: Path) -> Path:
    write(tmp_path, "p.yaml", PARAMS_YAML)
    return write(tmp_path, "full.launch.xml", FULL_LAUNCH)


def test_parse_defaults_namespaces_params_and_ros_args(full_launch: Path) -> None:
    specs = parse_launch_file(full_launch)
    assert [(s.executable, s.name, s.namespace) for s in specs] == [
        ("process", "process", "/mill1"),
        ("expert", "sim_expert", "/abs"),
    ]
    proc, expert = specs
    params_file = str(full_launch.parent / "p.yaml")
    assert proc.params_files == [params_file]
    assert proc.params == {
        "hours": 2.0,
        "count": 3,
        "flag": True,
        "text": "1",
        "word": "it's",
        "floats": [1.0, 2.5],
        "names": ["a", "b"],
        "mode": "simulation",
        "group.inner": 7,
    }
    assert proc.remaps == [("counter", "ticks_simulation")]
    assert proc.shutdown_on_exit and not proc.respawn and proc.output == "screen"
    assert expert.respawn and expert.respawn_delay_s == 1.5 and not expert.shutdown_on_exit
    expert_line = 1 + full_launch.read_text().splitlines().index(
        '    <node pkg="sagtwin_ros" exec="expert" name="sim_expert" namespace="/abs"'
    )
    assert expert.output == "log" and expert.source == f"{full_launch}:{expert_line}"
    assert proc.ros_args() == [
        "--ros-args",
        "-r", "__node:=process",
        "-r", "__ns:=/mill1",
        "--params-file", params_file,
        "-p", "hours:=2.0",
        "-p", "count:=3",
        "-p", "flag:=true",
        "-p", "text:='1'",
        "-p", "word:='it''s'",
        "-p", "floats:=[1.0, 2.5]",
        "-p", "names:=['a', 'b']",
        "-p", "mode:='simulation'",
        "-p", "group.inner:=7",
        "-r", "counter:=ticks_simulation",
    ]  # fmt: skip


def test_parse_overrides_select_other_branch(full_launch: Path) -> None:
    specs = parse_launch_file(full_launch, {"mode": "tracking", "hours": "5"})
    assert [(s.executable, s.name, s.namespace) for s in specs] == [
        ("process", "process", "/mill1"),
        ("narx_plant", "twin", "/mill1/twin"),
        ("detector", None, "/"),
    ]
    assert specs[0].params["hours"] == 5 and specs[0].params["mode"] == "tracking"
    assert specs[0].remaps == [("counter", "ticks_tracking")]
    assert specs[2].ros_args() == ["--ros-args"] and specs[2].label == "detector"


def test_env_find_pkg_share_and_argument_listing(tmp_path: Path) -> None:
    path = write(
        tmp_path,
        "env.launch.xml",
        """
        <launch>
          <arg name="who" description="a name"/>
          <node pkg="sagtwin_ros" exec="recorder" name="$(var who)">
            <param name="home" value="$(env SAGTWIN_LAUNCH_TEST_HOME /nowhere)"/>
            <param name="set" value="$(env SAGTWIN_LAUNCH_TEST_SET)"/>
            <param name="opt" value="x$(optenv SAGTWIN_LAUNCH_TEST_UNSET)y"/>
            <param name="share" value="$(find-pkg-share sagtwin_ros)"/>
            <param name="here" value="$(dirname)"/>
          </node>
        </launch>
        """,
    )
    env = {"SAGTWIN_LAUNCH_TEST_SET": "42"}
    (spec,) = parse_launch_file(path, {"who": "rec"}, env=env)
    assert spec.name == "rec"
    assert spec.params == {
        "home": "/nowhere",
        "set": 42,
        "opt": "xy",
        "share": str(REPO_ROOT),
        "here": str(tmp_path),
    }
    assert find_package_share("sagtwin_ros") == REPO_ROOT  # the checkout, so config/ edits are used
    (arg,) = list_launch_arguments(path)
    assert (arg.name, arg.default, arg.description) == ("who", None, "a name")
    assert parse_launch_arguments(["a:=1", "b:=x:=y", "c:="]) == {"a": "1", "b": "x:=y", "c": ""}


def test_safe_eval() -> None:
    assert safe_eval("'tracking' == 'tracking'") == "True"
    assert safe_eval("'a' != 'a' or 2 >= 3") == "False"
    assert safe_eval("3600 * 2.5") == "9000.0"
    assert safe_eval("'x' in ('x', 'y') and not False") == "True"
    assert safe_eval("'on' if 1 < 2 else 'off'") == "on"
    assert safe_eval("float('2')") == "2.0" and safe_eval("max(3, int('4'))") == "4"
    bad_ones = ("__import__('os').system('true')", "open('/etc/passwd')", "'a' * 10**9", "x", "(1).real")
    for bad in (*bad_ones, "float(x=1)", "print('x')", "float('nope')"):
        with pytest.raises(SagtwinError):
            safe_eval(bad)


BAD_LAUNCH_FILES = {
    "unknown element": ('<launch><include file="x.xml"/></launch>', "<include> is an unsupported element"),
    "unknown attribute": (
        '<launch><node pkg="p" exec="e" machine="m"/></launch>',
        "unsupported attribute 'machine'",
    ),
    "group ns is ROS 1": ('<launch><group ns="a"/></launch>', "unsupported attribute 'ns'"),
    "missing required arg": (
        '<launch>\n<arg name="need"/>\n</launch>',
        "missing required launch argument 'need'",
    ),
    "unknown var": ('<launch><node pkg="p" exec="e" name="$(var nope)"/></launch>', "no launch argument"),
    "unclosed substitution": ('<launch><node pkg="p" exec="$(var x"/></launch>', "unclosed"),
    "unsupported substitution": ('<launch><node pkg="p" exec="$(command ls)"/></launch>', "$(command)"),
    "unsafe eval": (
        '<launch><node pkg="p" exec="e" if="$(eval \'__import__(&quot;os&quot;)\')"/></launch>',
        "$(eval) only supports",
    ),
    "bad condition": ('<launch><node pkg="p" exec="e" if="maybe"/></launch>', "expected true/false"),
    "bad choice": (
        '<launch><arg name="m" default="x"><choice value="a"/></arg></launch>',
        "is not one of a",
    ),
    "missing params file": (
        '<launch><node pkg="p" exec="e"><param from="/no/such/file.yaml"/></node></launch>',
        "parameters file not found",
    ),
    "bad on_exit": ('<launch><node pkg="p" exec="e" on_exit="restart"/></launch>', "only 'shutdown'"),
    "bad node name": ('<launch><node pkg="p" exec="e" name="a-b"/></launch>', "invalid ROS node name"),
    "mixed list": (
        '<launch><node pkg="p" exec="e"><param name="x" value="[1, true]"/></node></launch>',
        "mixes types",
    ),
    "invalid xml": ("<launch><node></launch>", "invalid XML"),
    "wrong root": ("<robot/>", "root element must be <launch>"),
}


@pytest.mark.parametrize("case", sorted(BAD_LAUNCH_FILES))
def test_bad_launch_files_give_one_line_errors(tmp_path: Path, case: str) -> None:
    text, expected = BAD_LAUNCH_FILES[case]
    path = write(tmp_path, "bad.launch.xml", text)
    with pytest.raises(SagtwinError) as info:
        parse_launch_file(path)
    message = str(info.value)
    assert "\n" not in message
    assert expected in message
    assert f"{path}:" in message


def test_unknown_launch_argument_is_rejected(full_launch: Path) -> None:
    with pytest.raises(
        SagtwinError, match=r"unknown launch argument\(s\) hourz .*declared: hours, mode, params"
    ):
        parse_launch_file(full_launch, {"hourz": "3"})


def test_rendered_params_reach_rcl_with_their_types(tmp_path: Path) -> None:
    """Every rendered value is parsed back by rcl with the intended type."""
    import rclpy
    from rclpy.context import Context
    from rclpy.node import Node
    from rclpy.parameter import Parameter

    values = {
        "i": 3,
        "f": 2.0,
        "big": 1e20,
        "b": False,
        "s_num": "1",
        "s_bool": "true",
        "s_quote": "it's a 'test' # not a comment",
        "s_empty": "",
        "li": [1, -2],
        "lf": [0.5, 1.0],
        "lb": [True, False],
        "ls": ["x", "2"],
    }
    expected_types = {
        "i": Parameter.Type.INTEGER,
        "f": Parameter.Type.DOUBLE,
        "big": Parameter.Type.DOUBLE,
        "b": Parameter.Type.BOOL,
        "li": Parameter.Type.INTEGER_ARRAY,
        "lf": Parameter.Type.DOUBLE_ARRAY,
        "lb": Parameter.Type.BOOL_ARRAY,
        "ls": Parameter.Type.STRING_ARRAY,
    }
    args = ["--ros-args"]
    for key, value in values.items():
        args += ["-p", f"{key}:={render_param_value(value)}"]
    ctx = Context()
    rclpy.init(context=ctx)
    try:
        node = Node(
            "render_check",
            context=ctx,
            cli_args=args,
            use_global_arguments=False,
            automatically_declare_parameters_from_overrides=True,
        )
        for key, value in values.items():
            param = node.get_parameter(key)
            assert param.type_ == expected_types.get(key, Parameter.Type.STRING), key
            assert list(param.value) == value if isinstance(value, list) else param.value == value, key
        node.destroy_node()
    finally:
        ctx.try_shutdown()


# ---------------------------------------------------------------------------------------------
# Real processes and DDS


class Listener:
    """A node in this process that collects the fixture's JSON counter messages by topic."""

    def __init__(self, topics: list[str]) -> None:
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.node import Node
        from std_msgs.msg import String

        self.ctx = Context()
        rclpy.init(context=self.ctx)
        self.node = Node("launcher_test_listener", context=self.ctx)
        self.messages: list[tuple[str, dict]] = []
        self._lock = threading.Lock()
        for topic in topics:
            self.node.create_subscription(String, topic, lambda m, t=topic: self._on(t, m.data), 10)
        self.executor = SingleThreadedExecutor(context=self.ctx)
        self.executor.add_node(self.node)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _on(self, topic: str, data: str) -> None:
        with self._lock:
            self.messages.append((topic, json.loads(data)))

    def _spin(self) -> None:
        while not self._stop.is_set() and self.ctx.ok():
            self.executor.spin_once(timeout_sec=0.05)

    def on(self, topic: str) -> list[dict]:
        with self._lock:
            return [m for t, m in self.messages if t == topic]

    def wait_for(self, predicate, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if predicate():
                return True
            time.sleep(0.05)
        return predicate()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        self.executor.shutdown()
        self.node.destroy_node()
        self.ctx.try_shutdown()


@pytest.fixture
def listener_factory():
    made: list[Listener] = []

    def make(topics: list[str]) -> Listener:
        made.append(Listener(topics))
        return made[-1]

    yield make
    for listener in made:
        listener.close()


TWO_TICKERS = """
<launch>
  <arg name="gain" default="1.5"/>
  <group>
    <push-ros-namespace namespace="plant"/>
    <node pkg="sagtwin_ros" exec="launch_fixture_node" name="ticker" output="screen">
      <param from="$(dirname)/p.yaml"/>
      <param name="gain" value="$(var gain)"/>
    </node>
  </group>
  <node pkg="sagtwin_ros" exec="launch_fixture_node" name="other">
    <remap from="counter" to="other_counter"/>
  </node>
</launch>
"""


def test_supervisor_runs_processes_params_reach_and_shutdown_is_clean(tmp_path, listener_factory) -> None:
    write(tmp_path, "p.yaml", PARAMS_YAML)
    specs = parse_launch_file(write(tmp_path, "two.launch.xml", TWO_TICKERS), {"gain": "0.25"})
    listener = listener_factory(["/plant/counter", "/other_counter"])
    log_dir = tmp_path / "logs"
    sup = Supervisor(specs, env=child_env(), registry=REGISTRY, log_dir=log_dir, sigint_timeout_s=8.0)
    result: list[int] = []
    thread = threading.Thread(target=lambda: result.append(sup.run()), daemon=True)
    thread.start()
    try:
        assert listener.wait_for(lambda: listener.on("/plant/counter") and listener.on("/other_counter"), 30)
        pids = sup.pids()
        assert set(pids) == {"plant/ticker", "other"}
    finally:
        sup.shutdown()
        thread.join(timeout=30)
    assert result == [0]
    ticker = listener.on("/plant/counter")[-1]
    assert ticker["node"] == "/plant/ticker" and ticker["pid"] == pids["plant/ticker"]
    assert ticker["label"] == "from-file" and ticker["ints"] == [4, 5, 6] and ticker["gain"] == 0.25
    assert listener.on("/other_counter")[-1]["node"] == "/other"
    kinds = [(e.kind, e.name) for e in sup.events]
    assert kinds[:2] == [("started", "plant/ticker"), ("started", "other")]
    exits = {e.name: e.code for e in sup.events if e.kind == "exited"}
    assert set(exits) == {"plant/ticker", "other"} and set(exits.values()) <= CLEAN_CODES
    assert not any(pid_alive(pid) for pid in pids.values())
    assert "=== " in (log_dir / "plant.ticker.log").read_text()


def test_shutdown_on_exit_node_finishing_ends_the_launch(tmp_path) -> None:
    path = write(
        tmp_path,
        "finish.launch.xml",
        """
        <launch>
          <node pkg="sagtwin_ros" exec="launch_fixture_node" name="runner"/>
          <node pkg="sagtwin_ros" exec="launch_fixture_node" name="finisher" on_exit="shutdown">
            <param name="finish_after_s" value="1.0"/>
          </node>
        </launch>
        """,
    )
    sup = Supervisor(parse_launch_file(path), env=child_env(), registry=REGISTRY)
    t0 = time.monotonic()
    assert sup.run() == 0
    assert time.monotonic() - t0 < 30
    exits = [(e.name, e.code) for e in sup.events if e.kind == "exited"]
    assert exits[0] == ("finisher", 0)
    assert exits[1][0] == "runner" and exits[1][1] in CLEAN_CODES
    order = [(e.kind, e.name) for e in sup.events if e.kind in ("exited", "shutdown")]
    assert order == [("exited", "finisher"), ("shutdown", "launch"), ("exited", "runner")]
    assert next(e for e in sup.events if e.kind == "shutdown").detail == "finisher exited"


def test_the_recorder_is_stopped_last_and_records_what_a_node_publishes_while_it_stops(tmp_path) -> None:
    """Issue 11's chaos defect: at the end of a run every node got SIGINT at once, the recorder too,
    which finished its bag 0.2 s later; a node still finishing its last instant (the detector, one
    instant behind the source, on a loaded machine) published after that, and its message was not
    in the bag although a subscriber outliving the launch had it. The talker here publishes its last
    message 1 s after its SIGINT: the recorder, stopped once the talker has exited, records it."""
    from mcap.reader import make_reader
    from rclpy.serialization import deserialize_message
    from std_msgs.msg import String

    bags = tmp_path / "bags"
    path = write(
        tmp_path,
        "last.launch.xml",
        f"""
        <launch>
          <node pkg="sagtwin_ros" exec="recorder" name="recorder">
            <param name="output_dir" value="{bags}"/>
            <param name="bag_name" value="last.mcap"/>
            <param name="include_regex" value="counter$"/>
          </node>
          <node pkg="sagtwin_ros" exec="launch_fixture_node" name="talker">
            <param name="period_s" value="0.2"/>
            <param name="last_message_delay_s" value="1.0"/>
          </node>
          <node pkg="sagtwin_ros" exec="launch_fixture_node" name="finisher" on_exit="shutdown">
            <remap from="counter" to="finisher_ticks"/>
            <param name="finish_after_s" value="6.0"/>
          </node>
        </launch>
        """,
    )
    out = io.StringIO()
    sup = Supervisor(parse_launch_file(path), env=child_env(), registry=REGISTRY, out=out)
    assert sup.run() == 0, out.getvalue()
    text = out.getvalue()
    with open(bags / "last.mcap", "rb") as f:
        got = [
            json.loads(deserialize_message(m.data, String).data)
            for _, ch, m in make_reader(f).iter_messages()
            if ch.topic == "/counter"
        ]
    assert len(got) >= 5, text  # the recorder had the talker's counter before the end
    assert got[-1].get("last") is True, (got[-3:], text)
    assert [g["count"] for g in got] == list(range(got[0]["count"], got[0]["count"] + len(got) - 1)) + [
        got[-1]["count"]
    ]
    assert "stopping 2 node(s), the recorder last" in text, text
    assert [e.name for e in sup.events if e.kind == "exited"] == ["finisher", "talker", "recorder"], text


def test_respawn_backoff_doubles_then_gives_up_and_ends_the_launch(tmp_path) -> None:
    path = write(
        tmp_path,
        "cap.launch.xml",
        """
        <launch>
          <node pkg="sagtwin_ros" exec="quick_crash" respawn="true" respawn_delay="0.2"/>
          <node pkg="sagtwin_ros" exec="steady" output="screen"/>
        </launch>
        """,
    )
    crash = [sys.executable, "-c", "import sys; print('boom', file=sys.stderr); sys.exit(3)"]
    steady = [sys.executable, "-c", "import time; time.sleep(120)"]
    out = Lines()
    policy = RespawnPolicy(max_delay_s=0.5, reset_after_s=30.0, max_tries=3)
    sup = Supervisor(
        parse_launch_file(path), commands={"quick_crash": crash, "steady": steady}, respawn=policy, out=out
    )
    t0 = time.monotonic()
    assert sup.run() == 1  # the steady node does not keep a launch alive whose respawns were given up
    assert time.monotonic() - t0 < 60
    events = [e for e in sup.events if e.name == "quick_crash"]
    kinds = [e.kind for e in events]
    assert kinds.count("respawned") == 3 and kinds[-1] == "gave_up"
    (shutdown,) = [e for e in sup.events if e.kind == "shutdown"]
    assert shutdown.detail == "respawn of quick_crash given up"
    assert all(e.code == 3 for e in events if e.kind == "exited")
    # backoff: 0.2, 0.4, then the cap 0.5 s between an exit and the respawn
    exits = [e.time for e in events if e.kind == "exited"]
    respawns = [e.time for e in events if e.kind == "respawned"]
    waits = [r - x for x, r in zip(exits, respawns)]
    for wait, delay in zip(waits, (0.2, 0.4, 0.5)):
        assert wait >= delay - 0.01, waits
    text = out.text
    assert "quick_crash (pid " in text and "crashed: exit code 3; last stderr: boom" in text
    assert "will respawn in 0.2 s (respawn 1 of at most 3 in a row)" in text
    assert "will respawn in 0.4 s" in text and "will respawn in 0.5 s" in text
    assert "giving up after 3 respawns: stopping the launch" in text
    assert "summary: 3 respawn(s); quick_crash given up (exit code 3) (3 respawns); steady stopped" in text
    assert sup.respawn_counts() == {"quick_crash": 3, "steady": 0}
    assert text.rstrip().endswith("exit status 1")


def test_respawn_policy_delays_and_checks() -> None:
    policy = RespawnPolicy(max_delay_s=30.0)
    assert [policy.delay(0.5, k) for k in range(1, 9)] == [0.5, 1.0, 2.0, 4.0, 8.0, 16.0, 30.0, 30.0]
    assert policy.delay(0.0, 5) == 0.0 and policy.delay(0.5, 10_000) == 30.0
    for bad in ({"max_delay_s": -1.0}, {"reset_after_s": float("nan")}, {"max_tries": -1}):
        with pytest.raises(SagtwinError):
            RespawnPolicy(**bad)


def test_a_stable_run_resets_the_backoff(tmp_path) -> None:
    """A node that ran longer than reset_after_s before it crashed starts its count again."""
    path = write(
        tmp_path,
        "stable.launch.xml",
        """
        <launch>
          <node pkg="sagtwin_ros" exec="launch_fixture_node" name="crasher" respawn="true"
                respawn_delay="0.1">
            <param name="crash_after_s" value="3.0"/>
          </node>
        </launch>
        """,
    )
    out = Lines()
    # each run lasts 3 s (> reset_after_s) once it spins, so the stop just after a respawn reaches a
    # process that is still starting or spinning, not one about to crash, even on a loaded machine
    policy = RespawnPolicy(max_delay_s=5.0, reset_after_s=2.0, max_tries=1)
    sup = Supervisor(parse_launch_file(path), env=child_env(), registry=REGISTRY, respawn=policy, out=out)
    result: list[int] = []
    thread = threading.Thread(target=lambda: result.append(sup.run()), daemon=True)
    thread.start()
    try:
        deadline = time.monotonic() + 90
        while sum(e.kind == "respawned" for e in sup.events) < 3 and time.monotonic() < deadline:
            time.sleep(0.02)
    finally:
        sup.shutdown()  # just after a respawn: the new process is still starting, it stops cleanly
        thread.join(timeout=30)
    kinds = [e.kind for e in sup.events]
    assert kinds.count("respawned") >= 3 and "gave_up" not in kinds, out.text
    assert out.text.count("will respawn in 0.1 s (respawn 1 of at most 1 in a row)") >= 3
    assert result == [0], out.text  # crashes of a respawned node, then a requested stop


def test_configuration_errors_end_the_launch_with_status_2_and_no_respawn(tmp_path) -> None:
    """Issue 11: `sagtwin launch --model /nonexistent` hung; a node's exit code 2 now ends the launch."""
    path = write(
        tmp_path,
        "config.launch.xml",
        """
        <launch>
          <node pkg="sagtwin_ros" exec="launch_fixture_node" name="runner"/>
          <node pkg="sagtwin_ros" exec="no_model" name="expert" respawn="true" respawn_delay="0.0"/>
          <node pkg="sagtwin_ros" exec="slow_no_model" name="detector" respawn="true"/>
          <node pkg="sagtwin_ros" exec="launch_fixture_node" name="process" on_exit="shutdown"/>
        </launch>
        """,
    )
    error = (
        "import sys, time; time.sleep({}); "
        "print('{}: error: /nope: no such model directory', file=sys.stderr); sys.exit(2)"
    )
    commands = {
        "no_model": [sys.executable, "-c", error.format(0.0, "expert")],
        "slow_no_model": [sys.executable, "-c", error.format(2.0, "detector")],
    }
    out = Lines()
    sup = Supervisor(
        parse_launch_file(path),
        env=child_env(),
        registry=REGISTRY,
        commands=commands,
        out=out,
        config_grace_s=60,
    )
    t0 = time.monotonic()
    assert sup.run() == 2, out.text
    assert time.monotonic() - t0 < 50
    # the launch stopped once every other node was built or failed, not at the end of the grace
    first = next(e.time for e in sup.events if e.kind == "config_error")
    stop = next(e.time for e in sup.events if e.kind == "shutdown")
    assert stop - first < 40
    kinds = [(e.kind, e.name) for e in sup.events]
    assert ("respawned", "expert") not in kinds and ("respawned", "detector") not in kinds
    assert ("config_error", "expert") in kinds and ("config_error", "detector") in kinds  # both waited for
    text = out.text
    assert (
        "expert (pid " in text and "exited with a configuration error (exit code 2): /nope: no such" in text
    )
    summary = [line for line in text.splitlines() if "configuration error in" in line]
    assert summary == [
        "[launch] configuration error in 2 node(s): expert, detector: /nope: no such model directory"
    ]
    assert text.rstrip().endswith("launch ended (configuration error); exit status 2")


def test_stall_watchdog_ends_a_run_that_makes_no_progress(tmp_path) -> None:
    """A node whose reported progress stops (a graph waiting for a dead peer) ends the launch: 3."""
    path = write(
        tmp_path,
        "stall.launch.xml",
        """
        <launch>
          <node pkg="sagtwin_ros" exec="launch_fixture_node" name="process" on_exit="shutdown">
            <param name="progress_for_s" value="2.0"/>
          </node>
          <node pkg="sagtwin_ros" exec="launch_fixture_node" name="narx_plant"/>
        </launch>
        """,
    )
    out = Lines()
    sup = Supervisor(
        parse_launch_file(path), env=child_env(), registry=REGISTRY, stall_timeout_s=2.0, out=out
    )
    t0 = time.monotonic()
    assert sup.run() == 3, out.text
    elapsed = time.monotonic() - t0
    assert 4.0 <= elapsed < 60, elapsed  # 2 s of progress, then 2 s without
    stalled = [e for e in sup.events if e.kind == "stalled"]
    assert [e.name for e in stalled] == ["process"]
    text = out.text
    assert re.search(r"no progress: process made no progress for \d+ s \(\d+ ticks\)", text), text
    assert "stall_timeout:=SECONDS" in text and text.rstrip().endswith("exit status 3")


def test_shutdown_escalates_to_sigterm_then_sigkill(tmp_path) -> None:
    path = write(
        tmp_path,
        "stubborn.launch.xml",
        """
        <launch>
          <node pkg="sagtwin_ros" exec="stubborn" output="screen"/>
          <node pkg="sagtwin_ros" exec="deaf" output="screen"/>
        </launch>
        """,
    )
    ignore = (
        "import signal, time; [signal.signal(s, signal.SIG_IGN) for s in ({})]; "
        "print('ready'); time.sleep(60)"
    )
    commands = {
        "stubborn": [sys.executable, "-c", ignore.format("signal.SIGINT,")],
        "deaf": [sys.executable, "-c", ignore.format("signal.SIGINT, signal.SIGTERM")],
    }
    out = Lines()
    sup = Supervisor(
        parse_launch_file(path), commands=commands, sigint_timeout_s=0.5, sigterm_timeout_s=0.5, out=out
    )
    result: list[int] = []
    thread = threading.Thread(target=lambda: result.append(sup.run()), daemon=True)
    thread.start()
    try:
        deadline = time.monotonic() + 20
        while out.text.count("] ready") < 2 and time.monotonic() < deadline:
            time.sleep(0.05)
        pids = sup.pids()
    finally:
        sup.shutdown()
        thread.join(timeout=20)
    assert result == [0], out.text  # escalation is reported, not a crash
    exits = {e.name: e.code for e in sup.events if e.kind == "exited"}
    assert exits == {"stubborn": -signal.SIGTERM, "deaf": -signal.SIGKILL}
    assert "stubborn still running; sending SIGTERM" in out.text
    assert "deaf still running; sending SIGKILL" in out.text
    assert not any(pid_alive(pid) for pid in pids.values())


RESPAWN_LAUNCH = """
<launch>
  <node pkg="sagtwin_ros" exec="launch_fixture_node" name="steady" output="screen"/>
  <node pkg="sagtwin_ros" exec="launch_fixture_node" name="crasher" respawn="true" respawn_delay="0.3">
    <param name="crash_after_s" value="1.5"/>
    <param name="crash_marker" value="CRASH_MARKER"/>
    <remap from="counter" to="crasher_counter"/>
  </node>
</launch>
"""


def test_crashed_node_respawns_and_sigint_to_launcher_group_stops_all(tmp_path, listener_factory) -> None:
    """``sagtwin launch`` as its own process group, as a terminal runs it; Ctrl-C = SIGINT to the group.

    The crasher crashes once (its marker file): a respawn that crashed again while the SIGINT
    arrives would end the launch with status 1, a race on a loaded machine, not what is tested.
    """
    launch_xml = RESPAWN_LAUNCH.replace("CRASH_MARKER", str(tmp_path / "crashed_once"))
    path = write(tmp_path, "respawn.launch.xml", launch_xml)
    listener = listener_factory(["/counter", "/crasher_counter"])
    code = (
        "import sys; from sagtwin_ros.launcher import run_launch; "
        f"sys.exit(run_launch({str(path)!r}, {{}}, registry={REGISTRY!r}))"
    )
    launcher = subprocess.Popen(
        [sys.executable, "-c", code],
        env=child_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(iter(launcher.stdout.readline, b"")), daemon=True)
    reader.start()

    def respawned_pids() -> set[int]:
        text = b"".join(list(lines)).decode(errors="replace")
        return {int(p) for p in re.findall(r"\[launch\] respawned crasher \(exec \w+, pid (\d+)\)", text)}

    def crasher_pids() -> set[int]:
        return {m["pid"] for m in listener.on("/crasher_counter")}

    try:
        # the first crasher lives 1.5 s, which a loaded machine's discovery may not cover: what is
        # tested is that a process the launcher says it respawned publishes on the topic
        assert listener.wait_for(lambda: crasher_pids() & respawned_pids(), 60), (
            "the crashed node did not come back",
            crasher_pids(),
            respawned_pids(),
        )
        # the steady node started with the first crasher, but its discovery by this listener may
        # come later on a loaded machine (one announcement lost: the next comes 3 s later)
        assert listener.wait_for(lambda: listener.on("/counter"), 20), "the steady node never published"
        heard_from = crasher_pids()
    finally:
        # Ctrl-C, as a terminal sends it to the foreground group: also the clean-up on a failure,
        # so that the launcher stops its children instead of leaving them behind
        os.killpg(launcher.pid, signal.SIGINT)
        try:
            launcher.wait(timeout=30)
        except subprocess.TimeoutExpired:
            launcher.kill()
            launcher.wait()
        reader.join(timeout=10)
    out = b"".join(lines)
    text = out.decode()
    assert launcher.returncode == 130, text  # Ctrl-C: interrupted, every node stopped cleanly
    assert "[launch] started steady (exec launch_fixture_node, pid " in text
    assert "crasher (pid " in text and "crashed: exit code 1; last stderr:" in text
    assert "RuntimeError: fixture crash on purpose" in text
    assert "SIGINT received: stopping" in text and "exit status 130" in text
    assert re.search(
        r"summary: [1-9]\d* respawn\(s\); steady stopped; crasher stopped \([1-9]\d* respawns?\)", text
    )
    started = {int(p) for p in re.findall(r"\[launch\] started crasher \(exec \w+, pid (\d+)\)", text)}
    respawned = {int(p) for p in re.findall(r"\[launch\] respawned crasher \(exec \w+, pid (\d+)\)", text)}
    assert len(started) == 1 and respawned
    # the topic resumed: messages came from a process the launcher respawned
    assert heard_from & respawned, (heard_from, started, respawned)
    children = {int(p) for p in re.findall(r"\(exec \w+, pid (\d+)\)", text)}
    assert not any(pid_alive(pid) for pid in children)


# ---------------------------------------------------------------------------------------------
# Composed


COMPOSED_LAUNCH = """
<launch>
  <arg name="finish" default="5.0"/>
  <node pkg="sagtwin_ros" exec="launch_fixture_node" name="alpha" namespace="mill">
    <param from="$(dirname)/p.yaml"/>
  </node>
  <node pkg="sagtwin_ros" exec="launch_fixture_node" name="omega" on_exit="shutdown">
    <param name="finish_after_s" value="$(var finish)"/>
    <param name="label" value="inline"/>
    <remap from="counter" to="omega_counter"/>
  </node>
</launch>
"""


def test_composed_one_process_until_shutdown_node_finishes(tmp_path, listener_factory) -> None:
    write(tmp_path, "p.yaml", PARAMS_YAML)
    path = write(tmp_path, "composed.launch.xml", COMPOSED_LAUNCH)
    listener = listener_factory(["/mill/counter", "/omega_counter"])
    out = Lines()
    t0 = time.monotonic()
    status = run_launch(path, {}, composed=True, registry=REGISTRY, out=out, install_signal_handlers=False)
    assert status == 0
    assert 4.0 < time.monotonic() - t0 < 30
    listener.wait_for(lambda: listener.on("/mill/counter") and listener.on("/omega_counter"), 2)
    alpha, omega = listener.on("/mill/counter"), listener.on("/omega_counter")
    assert alpha and omega, "composed nodes did not publish"
    assert alpha[-1]["node"] == "/mill/alpha" and omega[-1]["node"] == "/omega"
    assert alpha[-1]["pid"] == omega[-1]["pid"] == os.getpid()
    assert alpha[-1]["label"] == "from-file" and alpha[-1]["ints"] == [4, 5, 6]
    assert omega[-1]["label"] == "inline"
    assert "omega finished; on_exit=shutdown" in out.text


@pytest.mark.parametrize("node_services", ["full", "lean"])
def test_composed_on_the_events_executor_with_or_without_node_services(
    tmp_path, listener_factory, node_services
) -> None:
    """A fleet's processes: rclpy's C++ events executor; ``lean``: no parameter or type-description
    services on the nodes (the parameters still reach them from the launch)."""
    from sagtwin_ros.launcher.composed import ComposedLaunch

    write(tmp_path, "p.yaml", PARAMS_YAML)
    specs = parse_launch_file(write(tmp_path, "composed.launch.xml", COMPOSED_LAUNCH), {"finish": "0.0"})
    listener = listener_factory(["/mill/counter", "/omega_counter"])
    launch = ComposedLaunch(
        specs, registry=REGISTRY, out=Lines(), executor="events", node_services=node_services
    )
    services: list[str] = []

    def look_then_stop() -> None:
        if listener.wait_for(lambda: listener.on("/mill/counter") and listener.on("/omega_counter"), 20):
            listener.wait_for(lambda: False, 1.0)  # discovery of the services
            services.extend(n for n, _ in listener.node.get_service_names_and_types())
        launch.shutdown("test done")

    thread = threading.Thread(target=look_then_stop, daemon=True)
    thread.start()
    assert launch.run(install_signal_handlers=False) == 0
    thread.join(10)
    alpha = listener.on("/mill/counter")
    assert alpha and alpha[-1]["label"] == "from-file" and alpha[-1]["ints"] == [4, 5, 6]
    ours = {n for n in services if n.startswith(("/mill/alpha/", "/omega/"))}
    if node_services == "full":
        assert {"/mill/alpha/get_parameters", "/omega/get_type_description"} <= ours, services
    else:
        assert not ours, ours


def test_composed_stall_watchdog(tmp_path) -> None:
    path = write(
        tmp_path,
        "stall.launch.xml",
        """
        <launch>
          <node pkg="sagtwin_ros" exec="launch_fixture_node" name="process" on_exit="shutdown">
            <param name="progress_for_s" value="1.0"/>
          </node>
        </launch>
        """,
    )
    from sagtwin_ros.launcher.composed import ComposedLaunch

    out = Lines()
    launch = ComposedLaunch(parse_launch_file(path), registry=REGISTRY, out=out, stall_timeout_s=1.5)
    assert launch.run(install_signal_handlers=False) == 3, out.text
    assert [e.name for e in launch.events if e.kind == "stalled"] == ["process"]
    assert re.search(r"no progress: process made no progress for \d+ s \(\d+ ticks\)", out.text)


def test_composed_sigint_shuts_down_cleanly(tmp_path, listener_factory) -> None:
    write(tmp_path, "p.yaml", PARAMS_YAML)
    path = write(tmp_path, "composed.launch.xml", COMPOSED_LAUNCH)
    specs = parse_launch_file(path, {"finish": "0.0"})  # omega never finishes: only SIGINT ends it
    listener = listener_factory(["/omega_counter"])

    from sagtwin_ros.launcher.composed import ComposedLaunch

    launch = ComposedLaunch(specs, registry=REGISTRY)

    def interrupt() -> None:
        if listener.wait_for(lambda: listener.on("/omega_counter"), 20):
            os.kill(os.getpid(), signal.SIGINT)
        else:
            launch.shutdown("test timeout")

    killer = threading.Thread(target=interrupt, daemon=True)
    killer.start()
    previous = signal.getsignal(signal.SIGINT)
    assert launch.run() == 130  # interrupted by Ctrl-C, as with separate processes
    killer.join(timeout=5)
    assert signal.getsignal(signal.SIGINT) is previous
    shutdown = [e for e in launch.events if e.kind == "shutdown"]
    assert shutdown and shutdown[0].detail == "SIGINT received"
    assert sorted(e.name for e in launch.events if e.kind == "exited") == ["mill/alpha", "omega"]


# ---------------------------------------------------------------------------------------------
# No orphans: the lifeline, and the clean-up after a killed launch (issue 11)

INTERMEDIATE = """
import os, subprocess, sys, time
from sagtwin_ros.launcher import lifeline
mode, code = sys.argv[1], sys.argv[2]
r, w = os.pipe()
env = dict(os.environ)
if mode == "pipe":
    env = lifeline.child_env(env, w, 1, "")
    env.pop(lifeline.ENV_PID)  # the pipe alone
elif mode == "ppid":
    env[lifeline.ENV_PID] = str(os.getpid())  # the parent-PID watch alone
cmd = [sys.executable, "-c", code]
if mode == "pdeathsig":
    cmd = lifeline.parent_death_command(cmd, os.getpid())
proc = subprocess.Popen(cmd, env=env, pass_fds=(w,), start_new_session=True)
os.close(w)
print(proc.pid, flush=True)
time.sleep(120)
"""
WATCHED_CHILD = (
    "import time; from sagtwin_ros.launcher.lifeline import watch_launcher; "
    "assert watch_launcher(); print('watching', flush=True); time.sleep(120)"
)
PLAIN_CHILD = "import time; time.sleep(120)"


@pytest.mark.parametrize("mode", ["pdeathsig", "pipe", "ppid"])
def test_each_lifeline_mechanism_alone_stops_the_child_of_a_killed_parent(mode: str) -> None:
    from sagtwin_ros.launcher.lifeline import process_start_ticks, same_process

    code = PLAIN_CHILD if mode == "pdeathsig" else WATCHED_CHILD
    parent = subprocess.Popen(
        [sys.executable, "-c", INTERMEDIATE, mode, code], stdout=subprocess.PIPE, text=True, env=child_env()
    )
    try:
        assert parent.stdout is not None
        child = int(parent.stdout.readline())
        ticks = process_start_ticks(child)
        assert ticks is not None and same_process(child, ticks)
        time.sleep(1.5)  # the child's watch is set up (python start + import)
        assert same_process(child, ticks)
    finally:
        parent.kill()  # SIGKILL: no clean-up of any kind in the parent
        parent.wait(timeout=10)
    deadline = time.monotonic() + 10
    while same_process(child, ticks) and time.monotonic() < deadline:
        time.sleep(0.05)
    alive = same_process(child, ticks)
    if alive:
        os.kill(child, signal.SIGKILL)
    assert not alive, f"{mode}: the child of a SIGKILLed parent is still running"


def test_the_parent_death_wrapper_execs_in_place_with_sigint_default_and_refuses_missing_commands() -> None:
    """The wrapper replaces itself (same PID), undoes an inherited SIG_IGN of SIGINT, keeps the env."""
    from sagtwin_ros.launcher import lifeline

    probe = (
        "import os, signal; "
        "print(os.getpid(), signal.getsignal(signal.SIGINT) is signal.default_int_handler, "
        "os.environ['PROBE'])"
    )
    cmd = lifeline.parent_death_command([sys.executable, "-c", probe], os.getpid())
    proc = subprocess.Popen(
        cmd,
        stdout=subprocess.PIPE,
        text=True,
        env={**os.environ, "PROBE": "kept"},
        start_new_session=True,
    )
    out, _ = proc.communicate(timeout=60)
    assert out.split() == [str(proc.pid), "True", "kept"]
    ignored = subprocess.run(
        ["sh", "-c", 'trap "" INT; exec "$@"', "sh", *cmd], capture_output=True, text=True, timeout=60,
        env={**os.environ, "PROBE": "x"},
    )  # fmt: skip
    assert ignored.stdout.split()[1:] == ["True", "x"], ignored.stderr  # SIGINT ignored by the parent: reset
    with pytest.raises(FileNotFoundError):
        lifeline.parent_death_command(["no-such-node-executable"], os.getpid())
    gone = subprocess.run(
        cmd[:4] + ["999999999", "15", sys.executable, "python", "-c", "print(1)"], timeout=60
    )
    assert gone.returncode == 1  # the parent given is not this process's parent: it would never be signalled


def test_lifeline_without_a_launcher_is_inert() -> None:
    from sagtwin_ros.launcher import lifeline

    env = {k: v for k, v in os.environ.items() if not k.startswith("SAGTWIN_LAUNCH")}
    code = (
        "from sagtwin_ros.launcher import lifeline as l; "
        "print(l.watch_launcher(), l.notify(ready=True), l.start_info()['start'])"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=60)
    assert out.stdout.split() == ["False", "False", "1"], out.stderr
    assert lifeline.parse_status_line(b'{"ready": true}\n') == {"ready": True}
    assert lifeline.parse_status_line(b"garbage\n") is None and lifeline.parse_status_line(b"[1]") is None
    assert lifeline.process_start_ticks(os.getpid()) == lifeline.process_start_ticks(os.getpid()) is not None
    assert lifeline.process_start_ticks(2**22 + 12345) is None  # above the kernel's pid_max


def _sleeper() -> tuple[subprocess.Popen, int]:
    from sagtwin_ros.launcher.lifeline import process_start_ticks

    proc = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)"])
    ticks = None
    while ticks is None:
        ticks = process_start_ticks(proc.pid)
    return proc, ticks


def test_next_launch_stops_leftover_nodes_and_recovers_an_abandoned_bag(tmp_path) -> None:
    """What a killed launch left in its bag dir: a record of live nodes and an unfinished bag."""
    from sagtwin_ros.bag.writer import BagWriter, active_in_use
    from sagtwin_ros.launcher.cleanup import RECORD_DIR, clean_previous_launches
    from sagtwin_ros.launcher.lifeline import process_start_ticks, same_process

    bag_dir = tmp_path / "bags"
    # a dead launcher (a process that has ended) and one of its nodes still running
    launcher, launcher_ticks = _sleeper()
    launcher.kill()
    launcher.wait()
    leftover, leftover_ticks = _sleeper()
    # a live process whose PID the record names with another start time: a recycled PID
    recycled = {"pid": os.getpid(), "start_ticks": (process_start_ticks(os.getpid()) or 0) + 1, "exec": "x"}
    record = {
        "launcher": {
            "pid": launcher.pid,
            "start_ticks": launcher_ticks,
            "started_utc": "2026-01-01T00:00:00Z",
        },
        "ros_domain_id": "7",
        "children": {
            "sag/expert": {"pid": leftover.pid, "start_ticks": leftover_ticks, "exec": "expert"},
            "sag/detector": recycled,
        },
    }
    (bag_dir / RECORD_DIR).mkdir(parents=True)
    (bag_dir / RECORD_DIR / f"launch_{launcher.pid}.json").write_text(json.dumps(record))
    (bag_dir / RECORD_DIR / "launch_1.json").write_text('{"launcher": {"pid": "x"}}')  # damaged: left alone
    # an unfinished bag whose recorder died (unlocked), and one being written now (locked)
    from rclpy.serialization import serialize_message
    from std_msgs.msg import String

    dead = BagWriter(bag_dir / "sagtwin_a_test.mcap", chunk_size=64)
    dead.add_topic("/t", "std_msgs/msg/String", [], "")
    for i in range(20):
        dead.write("/t", 1_000_000_000 + i, serialize_message(String(data=str(i))))
    in_file = dead.messages_in_file  # what a crash now keeps: the chunks written (not the open one)
    assert in_file > 10
    dead.abort()  # as a SIGKILL leaves it: the file closed, the lock gone, no footer
    live = BagWriter(bag_dir / "sagtwin_b_test.mcap")
    try:
        assert active_in_use(live.active_path) and not active_in_use(dead.active_path)
        lines: list[str] = []
        result = clean_previous_launches(bag_dir, lines.append, stop_timeout_s=10.0)
        assert leftover.wait(timeout=15) == -signal.SIGTERM  # stopped cleanly, by SIGTERM
        assert not same_process(leftover.pid, leftover_ticks)
        assert result["stopped"] == ["sag/expert"]  # never the recycled PID (this test process)
        assert (
            lines.pop(0)
            == f"warning: {bag_dir / RECORD_DIR / 'launch_1.json'} is not a launch record; left alone"
        )
        assert lines[0] == (
            f"a previous launch (pid {launcher.pid}, started 2026-01-01T00:00:00Z) ended without "
            f"stopping its nodes: stopping 1 leftover node process(es): sag/expert (pid {leftover.pid})"
        )
        assert [p.name for p in (bag_dir / RECORD_DIR).glob("*.json")] == ["launch_1.json"]
        assert result["recovered"] == [str(bag_dir / "sagtwin_a_test.mcap")]
        assert lines[1].startswith(
            f"an earlier run left an unfinished bag: recovered {in_file} messages on 1 "
        )
        assert not (bag_dir / "sagtwin_b_test.mcap").exists()  # the live recording is left alone
        assert len(lines) == 2
        # done once: a second clean-up finds nothing more to do
        (bag_dir / RECORD_DIR / "launch_1.json").unlink()
        again: list[str] = []
        assert clean_previous_launches(bag_dir, again.append)["recovered"] == [] and again == []
    finally:
        live.close()
        if leftover.poll() is None:
            leftover.kill()


KILLED_LAUNCH = """
<launch>
  <arg name="bag_dir" default="bags"/>
  <arg name="topic" default="/ticks"/>
  <node pkg="sagtwin_ros" exec="recorder" name="recorder" output="screen">
    <param name="output_dir" value="$(var bag_dir)"/>
    <param name="mode" value="test"/>
    <param name="include_regex" value="^$(var topic)$"/>
    <param name="chunk_interval_s" value="0.5"/>
  </node>
  <node pkg="sagtwin_ros" exec="launch_fixture_node" name="ticker">
    <remap from="counter" to="$(var topic)"/>
  </node>
  <node pkg="sagtwin_ros" exec="launch_fixture_node" name="other"/>
</launch>
"""
NEXT_LAUNCH = """
<launch>
  <arg name="bag_dir" default="bags"/>
  <node pkg="sagtwin_ros" exec="launch_fixture_node" name="finisher" on_exit="shutdown">
    <param name="finish_after_s" value="0.5"/>
  </node>
</launch>
"""


def test_sigkill_of_the_launcher_leaves_no_node_running_and_finishes_the_bag(tmp_path) -> None:
    """Issue 11: a SIGKILLed launcher left its nodes running and the .active bag growing forever."""
    from sagtwin_ros.launcher.lifeline import process_start_ticks, same_process

    path = write(tmp_path, "killed.launch.xml", KILLED_LAUNCH)
    bag_dir = tmp_path / "bags"
    topic = f"/ticks_{os.getpid()}"
    code = (
        "import sys; from sagtwin_ros.launcher import run_launch; "
        f"sys.exit(run_launch({str(path)!r}, {{'bag_dir': {str(bag_dir)!r}, 'topic': {topic!r}}}, "
        f"registry={REGISTRY!r}))"
    )
    log = tmp_path / "launch.log"
    with open(log, "wb") as sink:
        launcher = subprocess.Popen(
            [sys.executable, "-c", code], stdout=sink, stderr=subprocess.STDOUT, env=child_env()
        )
    try:
        deadline = time.monotonic() + 60
        while f"recording {topic} " not in log.read_text() and time.monotonic() < deadline:
            time.sleep(0.1)
        time.sleep(1.5)  # a few chunks of ticks in the file
        text = log.read_text()
        pids = {int(p) for p in re.findall(r"\(exec \w+, pid (\d+)\)", text)}
        assert len(pids) == 3 and f"recording {topic} " in text, text
        ticks = {pid: process_start_ticks(pid) for pid in pids}
        assert all(same_process(pid, t) for pid, t in ticks.items())
        assert list(bag_dir.glob("*.mcap.active"))
    finally:
        launcher.kill()  # SIGKILL
        launcher.wait(timeout=10)
    deadline = time.monotonic() + 15
    while any(same_process(p, t) for p, t in ticks.items()) and time.monotonic() < deadline:
        time.sleep(0.1)
    left = [p for p, t in ticks.items() if same_process(p, t)]
    for pid in left:
        os.kill(pid, signal.SIGKILL)
    assert not left, "node processes outlived their SIGKILLed launcher"
    # the recorder got SIGTERM from the lifeline and finished its bag
    (bag,) = bag_dir.glob("*.mcap")
    assert not list(bag_dir.glob("*.mcap.active"))
    from rosbags.highlevel import AnyReader

    with AnyReader([bag]) as reader:
        counts = {c.topic: c.msgcount for c in reader.connections}
    assert counts.get(topic, 0) > 5, counts
    # the next launch in the same bag dir notices the killed one; nothing of it is left to stop
    out = Lines()
    status = run_launch(
        write(tmp_path, "next.launch.xml", NEXT_LAUNCH),
        {"bag_dir": str(bag_dir)},
        registry=REGISTRY,
        env=child_env(),
        out=out,
        install_signal_handlers=False,
    )
    assert status == 0, out.text
    assert f"[launch] a previous launch (pid {launcher.pid}, started " in out.text
    assert "did not end cleanly; no node of it is left" in out.text
    assert "unfinished bag" not in out.text
    assert not (bag_dir / ".sagtwin_launch").exists()  # both records gone


DYING_RECORDER_LAUNCH = """
<launch>
  <arg name="bag_dir" default="bags"/>
  <arg name="topic" default="/ticks"/>
  <arg name="finish_after_s" default="12.0"/>
  <node pkg="sagtwin_ros" exec="recorder" name="recorder" output="screen">
    <param name="output_dir" value="$(var bag_dir)"/>
    <param name="mode" value="test"/>
    <param name="include_regex" value="^$(var topic)$"/>
    <param name="chunk_interval_s" value="0.5"/>
  </node>
  <node pkg="sagtwin_ros" exec="launch_fixture_node" name="ticker" on_exit="shutdown">
    <remap from="counter" to="$(var topic)"/>
    <param name="finish_after_s" value="$(var finish_after_s)"/>
  </node>
</launch>
"""


def test_a_recorder_killed_at_the_end_of_a_run_leaves_a_finished_bag(tmp_path) -> None:
    """Issue 11: a recorder SIGKILLed near the end (respawn off) left its ``.active`` bag unfinished
    until some later launch in the same directory recovered it; the launch now recovers it when it
    ends and says so."""
    path = write(tmp_path, "dying.launch.xml", DYING_RECORDER_LAUNCH)
    bag_dir = tmp_path / "bags"
    topic = f"/ticks_{os.getpid()}"
    out = Lines()
    killed: list[int] = []

    def kill_recorder() -> None:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            pid = re.search(r"recorder \(exec recorder, pid (\d+)\)", out.text)
            if f"recording {topic} " in out.text and pid:
                time.sleep(2.0)  # a few complete chunks of ticks in the file
                os.kill(int(pid.group(1)), signal.SIGKILL)
                killed.append(int(pid.group(1)))
                return
            time.sleep(0.1)

    killer = threading.Thread(target=kill_recorder, daemon=True)
    killer.start()
    status = run_launch(
        path,
        {"bag_dir": str(bag_dir), "topic": topic},
        registry=REGISTRY,
        env=child_env(),
        out=out,
        install_signal_handlers=False,
    )
    killer.join(timeout=5)
    assert killed, out.text
    assert status == 1, out.text  # a node failed (the recorder), reported as such
    (bag,) = bag_dir.glob("*.mcap")
    assert (bag_dir / (bag.name + ".active")).exists()  # the input of a recovery is never deleted
    assert "[launch] this run's recorder left an unfinished bag: recovered " in out.text, out.text
    from rosbags.highlevel import AnyReader

    with AnyReader([bag]) as reader:
        counts = {c.topic: c.msgcount for c in reader.connections}
    assert counts.get(topic, 0) > 5, counts
