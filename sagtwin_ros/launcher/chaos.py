"""``sagtwin chaos``: kill the graph's nodes during a tracking run and account for every instant.

A tracking run of the graph (``sagtwin launch``, one process per node, respawn on) at full speed,
during which this harness kills (SIGKILL) a node at instants drawn from a seeded generator: each of
``expert``, ``regulatory``, ``narx_plant`` (during a retrain: as soon as the detector asks for one
after the planned instant), ``detector``, ``process`` and ``recorder`` at least once per round.
After each kill it watches for the launcher to respawn the node and for the node to publish again
(the resume time) while the run and the next kills go on (several nodes may be down together; a
node is not killed again before it is back). An observer node in this process records every
message the nodes publish (a digest of its bytes, its stamp and when it was published).

The account, at the end (:func:`analyse`), from the recorded bag(s) and the observer's record:

- per kill, the instants the killed node has no output for (``lost``; the design target is none:
  a respawned node makes up what it missed from the history its peers keep) and the ones it
  published twice (``duplicates``), the wall time to its respawn and to its first output
  (``resume_s``), and for ``narx_plant`` whether the kill hit a retrain job and which model
  version it resumed with;
- the process (the source): every sample of the stream published once (``samples_lost``,
  ``samples_duplicated``);
- the recorder: every message of the streams the observer saw is in the bag (``bag_missing``
  per topic; those a node sent in its last :data:`IN_FLIGHT_S` before its SIGKILL and the recorder
  never got are ``bag_in_flight``; ``/clock`` and ``/diagnostics`` are VOLATILE: what they sent
  while the recorder was down is lost and counted apart), and the recovered part holds at least
  the messages the killed recorder had reported in its file (``messages_in_file``);
- the launch's exit status, the instant account of :func:`sagtwin_ros.graph_report.instant_account`.

What counts as an expected output: a prediction error and two detector statuses per measured
instant, the setpoints and MVs the in-process expert and regulatory trackers make of the same
stream (:class:`~sagtwin_ros.online.ExpertTracker`, :class:`~sagtwin_ros.online.RegulatoryTracker`).

The report is ``<out>/chaos.json`` (written atomically) with a text summary.

Why one module of this size: a chaos run is one experiment (the kill plan, the observer of the
graph's topics, the run, the analysis of what was lost and the report); its parts are used only by
the graph soak (:func:`expected_outputs`, :func:`~sagtwin_ros.bag.timing.stamp_ns`).
"""

from __future__ import annotations

import hashlib
import math
import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sagtwin_ros.bag.timing import stamp_ns
from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.launcher.lifeline import process_start_ticks, same_process

#: the nodes a chaos run kills, and the topic whose messages show that each publishes again
NODE_OUTPUT: dict[str, str] = {
    "expert": "setpoints",
    "regulatory": "mv",
    "narx_plant": "prediction_error",
    "detector": "detector/status",
    "process": "process/sample",
    "recorder": "",  # its own status on /diagnostics
}
#: which node publishes each stream (a message the node sent just before it was killed may be lost)
STREAM_PUBLISHER: dict[str, str] = {
    "process/sample": "process",
    "limits": "process",
    "setpoints": "expert",
    "mv": "regulatory",
    "forecast": "narx_plant",
    "prediction_error": "narx_plant",
    "retrain/events": "narx_plant",
    "model_info": "narx_plant",
    "detector/status": "detector",
}
#: A stream message its publisher sent at most this long (wall s) before it was SIGKILLed, and that
#: the recorder never got, was in flight: DDS re-sends a reliable sample only while its writer lives,
#: and the respawned node resumes after what it had published. Counted apart (``bag_in_flight``).
IN_FLIGHT_S = 2.0
#: the per-instant streams of the graph (TRANSIENT_LOCAL: nothing of them may be missing in the bag)
STREAMS = (
    "process/sample",
    "setpoints",
    "mv",
    "forecast",
    "prediction_error",
    "detector/status",
    "retrain/events",
    "limits",
    "model_info",
)


@dataclass
class Kill:
    """One planned kill and what happened."""

    node: str
    planned_instant: int  # the number of instants tracked when the kill is due
    during_retrain: bool = False  # wait for the detector's next retrain request (narx_plant)
    done: bool = False
    pid: int = 0
    wall_s: float = 0.0  # seconds after the run started
    instant_s: float = 0.0  # stamp of the last instant acknowledged when it was killed (epoch s)
    instants_before: int = 0
    retrain_hit: bool = False  # a retrain request was in flight
    retrain_request_s: float = 0.0  # stamp of that request's instant
    respawn_s: float | None = None  # wall s from the kill to the respawned process
    ready_s: float | None = None  # wall s from the kill to the respawned node's first status
    caught_up_s: float | None = None  # recorder: wall s from the kill to its "caught_up: yes"
    held_s: float = 0.0  # wall s the source was held for this kill (hold_source)
    resume_s: float | None = None  # wall s from the kill to its first output
    messages_in_file: int | None = None  # recorder: what it had reported as safe before the kill
    file: str = ""  # recorder: the file it was recording then
    topics_before: int = 0  # recorder: the topics it recorded then
    lost: list[float] = field(default_factory=list)
    duplicates: int = 0
    note: str = ""
    #: a kill the node did not come back from: what its new process (and the launcher about it) logged
    log_after: list[str] = field(default_factory=list)


def plan_kills(
    seed: int,
    n_instants: int,
    rounds: int = 1,
    nodes: Sequence[str] = tuple(NODE_OUTPUT),
    span: tuple[float, float] = (0.05, 0.80),
) -> list[Kill]:
    """The kills of a run: every node once per round, in a seeded order, one per slot of the
    ``span`` of the run (fractions), at a seeded instant of its slot. ``narx_plant``'s kill waits
    in its slot for the detector's next retrain request (and is done at the slot's end without one).
    A kill whose instant has passed while the previous node was coming back is done at once."""
    if n_instants < 20:
        raise SagtwinError(f"chaos: the run is too short ({n_instants} instants) for kills")
    rng = np.random.default_rng(seed)
    names = [str(n) for _ in range(max(1, rounds)) for n in rng.permutation(list(nodes))]
    lo, hi = span
    width = (hi - lo) / len(names)
    at = [lo + (i + rng.uniform(0.0, 0.5)) * width for i in range(len(names))]
    return [
        Kill(n, int(a * n_instants), during_retrain=(n == "narx_plant"))
        for n, a in zip(names, at, strict=True)
    ]


# ------------------------------------------------------------------------------------ observer
class Observer:
    """An rclpy node in a thread that records every message of the graph's topics (``ns``)."""

    def __init__(self, namespace: str = "sag") -> None:
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor

        self.ns = "/" + namespace.strip("/")
        self.ctx = Context()
        rclpy.init(context=self.ctx)
        self.node = rclpy.create_node("chaos_observer", context=self.ctx)
        self.ex = SingleThreadedExecutor(context=self.ctx)
        self.ex.add_node(self.node)
        self.lock = threading.Lock()
        self.t0 = time.monotonic()
        #: topic -> (wall s when published, stamp ns, digest), in the order taken
        self.seen: dict[str, list[tuple[float, int, bytes]]] = {}
        self.acked: list[float] = []  # distinct prediction_error stamps (s) as they came
        self._acked_set: set[int] = set()
        self.requests: list[tuple[float, float]] = []  # (wall s, instant stamp s) of retrain requests
        """(filled by :class:`_Launch` from the detector's log line: cheaper than decoding statuses)"""
        self.recorder: list[tuple[float, str, dict[str, str]]] = []  # (wall s, file, values)
        self.statuses: list[tuple[float, str]] = []  # (wall s, node) of every status on /diagnostics
        self._subs: list[Any] = []
        self._subscribe()
        from rclpy.parameter_client import AsyncParameterClient

        self._params = AsyncParameterClient(self.node, f"{self.ns}/process")  # the source's hold
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._spin, name="chaos-observer", daemon=True)
        self._thread.start()

    def _subscribe(self) -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        from rosgraph_msgs.msg import Clock

        from sagtwin_msgs import msg as m
        from sagtwin_ros.nodes import common as c

        types = {
            "process/sample": m.ProcessSample,
            "setpoints": m.Setpoints,
            "mv": m.ManipulatedVariables,
            "forecast": m.Forecast,
            "prediction_error": m.PredictionError,
            "detector/status": m.DetectorStatus,
            "retrain/events": m.RetrainEvent,
            "limits": m.Limits,
            "model_info": m.ModelInfo,
        }
        # TRANSIENT_LOCAL with a deep queue: a respawned publisher's first messages (sent before the
        # match) come as its history, and a burst never overflows the queue
        deep = c.sample_qos(_OBSERVER_DEPTH)
        for rel, cls in types.items():
            qos = deep if rel not in ("limits", "model_info") else c.QOS_LATCHED
            topic = f"{self.ns}/{rel}"
            self._subs.append(self.node.create_subscription(cls, topic, self._cb(topic), qos, raw=True))
        self._subs.append(
            self.node.create_subscription(Clock, "/clock", self._cb("/clock"), c.QOS_CLOCK, raw=True)
        )
        self._subs.append(
            self.node.create_subscription(
                DiagnosticArray, "/diagnostics", self._diag, c.QOS_DIAGNOSTICS, raw=True
            )
        )

    def _cb(self, topic: str) -> Callable[[bytes], None]:
        acks = topic.endswith("/prediction_error")

        def record(data: bytes, info: Any) -> None:
            now = self._published_at(info)
            st = stamp_ns(data)
            with self.lock:
                self.seen.setdefault(topic, []).append((now, st, hashlib.sha1(data).digest()))
                if acks and st not in self._acked_set:
                    self._acked_set.add(st)
                    self.acked.append(st / 1e9)

        return record

    def _published_at(self, info: Any) -> float:
        """When a message was published (s after ``t0``): its source timestamp (the publisher's
        clock, this host's), not when this observer took it: under load the observer's queue lags,
        and a message a killed node sent before its death must not count as its successor's."""
        now = time.monotonic() - self.t0
        src = info.get("source_timestamp") if isinstance(info, dict) else None
        if not src:
            return now
        return now - max(0.0, (time.time_ns() - int(src)) / 1e9)

    def _diag(self, data: bytes, info: Any) -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.serialization import deserialize_message

        now = self._published_at(info)
        with self.lock:
            self.seen.setdefault("/diagnostics", []).append(
                (now, stamp_ns(data), hashlib.sha1(data).digest())
            )
        for st in deserialize_message(data, DiagnosticArray).status:
            with self.lock:
                self.statuses.append((now, st.name.split(":", 1)[0].strip()))
            if st.name == "recorder: bag":
                values = {kv.key: kv.value for kv in st.values}
                with self.lock:
                    self.recorder.append((now, values.get("file", ""), values))

    def _spin(self) -> None:
        while not self._stop.is_set():
            try:
                self.ex.spin_once(timeout_sec=0.05)
            except Exception:  # noqa: BLE001 - the context is shutting down
                if self._stop.is_set():
                    return
                raise

    def hold(self, on: bool, timeout: float = 30.0) -> bool:
        """Hold (pause) or release the source: the process node's ``hold`` parameter. True once the
        node has accepted it."""
        from rclpy.parameter import Parameter

        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if not self._params.wait_for_services(timeout_sec=min(2.0, max(0.1, end - time.monotonic()))):
                continue
            done = threading.Event()
            fut = self._params.set_parameters([Parameter("hold", value=bool(on))])
            fut.add_done_callback(lambda _f, d=done: d.set())
            if done.wait(max(0.1, min(5.0, end - time.monotonic()))):
                res = fut.result()
                if res is not None and all(r.successful for r in res.results):
                    return True
            time.sleep(0.2)
        return False

    def status_after(self, node: str, t: float) -> float | None:
        """Wall s of the first status of ``node`` on /diagnostics published after ``t``."""
        with self.lock:
            return next((w for w, n in self.statuses if n == node and w > t), None)

    def first_after(self, topic: str, t: float) -> float | None:
        """Wall s of the first message on ``topic`` (relative name) published after ``t``."""
        with self.lock:
            after = [w for w, _, _ in self.seen.get(f"{self.ns}/{topic}", []) if w > t]
        return min(after) if after else None

    def close(self) -> None:
        import rclpy

        self._stop.set()
        self._thread.join(timeout=5.0)
        self.node.destroy_node()
        self.ex.shutdown()
        rclpy.try_shutdown(context=self.ctx)


# ------------------------------------------------------------------------------------ the run
LAUNCH_PID_LINE = re.compile(r"\[launch\] (started|respawned) (\S+) \(exec \w+, pid (\d+)\)")
_REQUEST = re.compile(r"\bdetector\]: retrain requested for \S+ at (\d+(?:\.\d+)?) s")
_OBSERVER_DEPTH = 100_000  #: the observer's queue per topic, messages


class _Launch:
    """``sagtwin launch`` in a subprocess: its output to a log, the nodes' PIDs as they start."""

    def __init__(self, cmd: list[str], log: Path, env: dict[str, str], t0: float, obs: Observer) -> None:
        self.obs = obs
        self.pids: dict[str, int] = {}
        self.started: list[tuple[str, int, int | None]] = []  # every node process: (node, pid, start ticks)
        self.respawned: list[tuple[float, str, int]] = []
        self.t0 = t0
        #: called in the reader thread with the instant stamp (s) of the next retrain request as soon
        #: as its log line comes (a kill "during a retrain" must land before the job's swap instant)
        self.on_request: Callable[[float], None] | None = None
        self._log = open(log, "w", encoding="utf-8")  # noqa: SIM115 - closed in wait()
        self.proc = subprocess.Popen(
            cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env
        )
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self._log.write(line)
            m = LAUNCH_PID_LINE.search(line)
            if m:
                node = m.group(2).rsplit("/", 1)[-1]
                self.pids[node] = int(m.group(3))
                self.started.append((node, int(m.group(3)), process_start_ticks(int(m.group(3)))))
                if m.group(1) == "respawned":
                    self.respawned.append((time.monotonic() - self.t0, node, int(m.group(3))))
            r = _REQUEST.search(line)
            if r:
                with self.obs.lock:
                    self.obs.requests.append((time.monotonic() - self.t0, float(r.group(1))))
                hook, self.on_request = self.on_request, None
                if hook is not None:
                    hook(float(r.group(1)))

    def orphans(self, grace_s: float = 15.0) -> list[str]:
        """The node processes of this launch still alive ``grace_s`` after it ended (SIGKILLed, then)."""
        end = time.monotonic() + grace_s
        left = [(n, p, t) for n, p, t in self.started if _alive(p, t)]
        while left and time.monotonic() < end:
            time.sleep(0.1)
            left = [(n, p, t) for n, p, t in left if _alive(p, t)]
        for _, pid, _ in left:
            try:
                os.kill(pid, signal.SIGKILL)  # a node process of the launch this harness started
            except ProcessLookupError:
                pass
        return [f"{n} (pid {p})" for n, p, _ in left]

    def note(self, text: str) -> None:
        self._log.write(f"#### chaos: {text}\n")
        self._log.flush()

    def wait(self, timeout: float) -> int:
        try:
            code = self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.note(f"the launch did not end within {timeout:.0f} s: SIGINT")
            self.proc.send_signal(signal.SIGINT)
            code = self.proc.wait(timeout=60)
        self._thread.join(timeout=10)
        self._log.close()
        return int(code)


def _alive(pid: int, ticks: int | None) -> bool:
    """``pid`` is still the process started at ``ticks`` and not a zombie."""
    if not same_process(pid, ticks):
        return False
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            data = f.read()
    except OSError:
        return False
    return data[data.rfind(b")") + 2 :][:1] != b"Z"


def _wait(cond: Callable[[], bool], timeout: float, proc: subprocess.Popen[str]) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        if proc.poll() is not None:
            return cond()
        time.sleep(0.005)
    return False


def run_chaos(
    model: str | os.PathLike[str],
    dataset: str | os.PathLike[str],
    out: str | os.PathLike[str],
    *,
    hours: float = 24.0,
    source: str = "simulation",
    scenario: str = "nominal",
    plant_seed: int = 11,
    seed: int = 0,
    rounds: int = 1,
    rate: float = 0.0,
    span: tuple[float, float] = (0.05, 0.80),
    instants: int | None = None,
    recover_timeout_s: float = 120.0,
    run_timeout_s: float = 3600.0,
    hold_source: bool = False,
    extra_args: dict[str, str] | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Run the graph with kills (see the module docstring) and return the account.

    Parameters
    ----------
    model, dataset
        A calibrated model directory and its data set.
    out
        Work directory (created): ``bags/``, ``launch.log``, ``chaos.json``.
    hours, source, scenario, plant_seed
        The tracking run: ``hours`` of plant time from ``source`` (``simulation``: a fresh plant
        run with seed ``plant_seed``, 5-s samples; ``dataset``: the test set with ``scenario``).
    seed
        The kills' seed (order and instants).
    rounds
        Each node is killed once per round.
    rate
        x real time of the source (0: as fast as the graph takes it). A short run needs a rate for
        the last killed node to be back (a few s of wall time, more on a loaded machine) before
        the run ends.
    span
        The part of the run (fractions) the kills are planned in (:func:`plan_kills`).
    instants
        The run's length in instants, for the kill plan (default ``hours`` of the model's period).
    recover_timeout_s
        Wall s a killed node has to be respawned, ready and publishing again.
    run_timeout_s
        Wall s the launch has to end after the last kill (then SIGINT).
    hold_source
        Hold (pause) the source from each kill (but the process's own) until the killed node is
        back and ready (the recorder: caught up): what the run measures is then the same whatever
        the machine's load (the short test). Without it the plant goes on while a node is down
        and the node makes up from its peers' history what it missed (the long run).

    Whatever ``hold_source``, one node is down at a time: each kill waits for the node killed
    before it to be back (ready, publishing again; the recorder caught up).
    """
    from sagtwin_ros.online import model_instant_s
    from sagtwin_ros.twin.model_dir import load_model

    if not (math.isfinite(rate) and rate >= 0.0):
        raise SagtwinError(f"chaos: --rate must be >= 0 (0 = full speed), not {rate}")
    if rounds < 1:
        raise SagtwinError(f"chaos: --rounds must be >= 1, not {rounds}")
    out_p = Path(out)
    out_p.mkdir(parents=True, exist_ok=True)
    bag_dir = out_p / "bags"
    if bag_dir.exists() and any(bag_dir.iterdir()):
        raise SagtwinError(f"{bag_dir} is not empty: give a new --out directory")
    tm = load_model(model)
    dt = model_instant_s(tm)
    n = int(instants or round(hours * 3600.0 / dt))
    kills = plan_kills(seed, n, rounds, span=span)
    args = {
        "mode": "tracking",
        "source": source,
        "scenario": scenario,
        "hours": repr(float(hours)),
        "rate": repr(float(rate)),
        "seed": str(int(plant_seed)),
        "model_dir": str(Path(model).resolve()),
        "dataset": str(Path(dataset).resolve()),
        "bag_dir": str(bag_dir.resolve()),
        **(extra_args or {}),
    }
    cmd = [sys.executable, "-m", "sagtwin_ros", "launch", *(f"{k}:={v}" for k, v in args.items())]
    say = print if progress else (lambda *a, **k: None)
    say(f"chaos: {n:,} instants ({hours:g} h, source {source}), {len(kills)} kills (seed {seed})", flush=True)
    obs = Observer(args.get("namespace", "sag"))
    t0 = obs.t0
    launch = _Launch(cmd, out_p / "launch.log", dict(os.environ), t0, obs)
    try:
        previous: threading.Thread | None = None
        for i, kill in enumerate(kills):
            # a kill waits at most until the next one is due; narx_plant's, waiting for a retrain
            # request, until the one after (requests are rare on a quiet plant)
            j = i + (2 if kill.during_retrain else 1)
            deadline = kills[j].planned_instant if j < len(kills) else int(0.95 * n)
            # one node down at a time: the next kill only once the last killed node is back, ready
            # and (the recorder) caught up with the publishers' history; a publisher's history (what
            # a respawned node rebuilds from) dies with it, so a double fault can lose data
            if previous is not None:
                previous.join(timeout=recover_timeout_s * 3)
            if not _trigger(kill, obs, launch, deadline):
                continue
            held = hold_source and kill.node != "process" and obs.hold(True)
            say(f"chaos: killed {kill.node} (pid {kill.pid}) at instant {kill.instants_before:,}", flush=True)
            previous = threading.Thread(
                target=_watch_resume, args=(kill, obs, launch, recover_timeout_s, held), daemon=True
            )
            previous.start()
            if launch.proc.poll() is not None:
                break
        if previous is not None:
            previous.join(timeout=recover_timeout_s * 3)
        code = launch.wait(run_timeout_s)
        time.sleep(0.5)
    finally:
        if launch.proc.poll() is None:
            launch.proc.send_signal(signal.SIGINT)
            launch.proc.wait(timeout=60)
        obs.close()
    wall = time.monotonic() - t0
    orphans = launch.orphans()
    for k in kills:
        if k.done and (k.ready_s is None or k.resume_s is None):
            k.log_after = log_after_respawn(out_p / "launch.log", k.node, k.pid)
    report = analyse(kills, obs, bag_dir, tm, args, code, wall)
    report["orphans"] = orphans
    report["text"] += (
        f"\n  node processes left after the launch: {', '.join(orphans)}"
        if orphans
        else "\n  node processes left after the launch: none"
    )
    from sagtwin_ros.files import write_json_atomic

    write_json_atomic(out_p / "chaos.json", {k: v for k, v in report.items() if k != "text"})
    return report


def log_after_respawn(log: Path, node: str, pid: int, max_lines: int = 25) -> list[str]:
    """The lines of ``log`` (a chaos run's ``launch.log``) from the kill of ``node``'s process
    ``pid`` on that are about ``node``: its new process's output and the launcher's words on it."""
    try:
        lines = log.read_text(encoding="utf-8", errors="replace").splitlines()
    except OSError:
        return []
    start = next((i for i, ln in enumerate(lines) if f"{node} pid {pid} " in ln and "SIGKILL" in ln), None)
    if start is None:
        return []
    own, launcher = f"/{node}]", f"/{node} "
    about = [ln for ln in lines[start + 1 :] if own in ln or (ln.startswith("[launch]") and launcher in ln)]
    return [ln[:300] for ln in about[-max_lines:]]


def _sigkill(kill: Kill, obs: Observer, launch: _Launch) -> None:
    """SIGKILL the node's current process and note when and at which instant."""
    pid = launch.pids.get(kill.node)
    if not pid:
        kill.note = f"no running {kill.node} to kill"
        return
    try:
        os.kill(pid, signal.SIGKILL)  # a node of the launch this harness started
    except ProcessLookupError:
        kill.note = f"{kill.node} (pid {pid}) had already exited"
        return
    kill.done = True
    kill.pid = pid
    kill.wall_s = time.monotonic() - obs.t0
    with obs.lock:
        kill.instants_before = len(obs.acked)
        kill.instant_s = max(obs.acked) if obs.acked else 0.0


def _trigger(kill: Kill, obs: Observer, launch: _Launch, deadline: int) -> bool:
    """Wait for the kill's instant (and, for narx_plant, the next retrain request) and kill."""
    proc = launch.proc
    if not _wait(lambda: len(obs.acked) >= kill.planned_instant, 3600.0, proc):
        kill.note = "the run ended before the planned instant"
        return False
    topics_before = 0
    if kill.node == "recorder":
        with obs.lock:
            last = obs.recorder[-1] if obs.recorder else None
        kill.messages_in_file = int(last[2].get("messages_in_file", "0")) if last else None
        kill.file = last[1] if last else ""
        topics_before = int(last[2].get("topics", "0")) if last else 0
    fired = threading.Event()
    if kill.during_retrain:
        # armed: the kill happens in the launch's reader thread the moment the detector logs its
        # next request, i.e. while narx_plant trains the candidate or holds it for its swap instant
        def on_request(t_req: float) -> None:
            kill.retrain_request_s = t_req
            _sigkill(kill, obs, launch)
            fired.set()

        launch.on_request = on_request
        _wait(lambda: fired.is_set() or len(obs.acked) >= deadline, 3600.0, proc)
        launch.on_request = None
        time.sleep(0.05)  # a hook that was just taken finishes
        if fired.is_set():
            # in flight: no outcome of the job (retrain/events, sent at its swap instant) came
            # between the request and the kill
            req_w = obs.requests[-1][0] if obs.requests else kill.wall_s
            with obs.lock:
                events = obs.seen.get(f"{obs.ns}/retrain/events", [])
                kill.retrain_hit = not any(req_w <= w <= kill.wall_s for w, _, _ in events)
            if not kill.retrain_hit:
                kill.note = "the job's outcome came before the kill"
        else:
            kill.note = "no retrain request came in its slot: killed without one in flight"
    if not kill.done and not kill.note.startswith("no running") and not fired.is_set():
        if proc.poll() is not None:
            kill.note = f"no running {kill.node} to kill"
            return False
        _sigkill(kill, obs, launch)
    kill.topics_before = topics_before
    if kill.done:
        launch.note(f"SIGKILL {kill.node} pid {kill.pid} at instant {kill.instants_before}")
    return kill.done


def _watch_resume(kill: Kill, obs: Observer, launch: _Launch, timeout: float, held: bool = False) -> None:
    """Wait for the killed node's respawn (``respawn_s``), its first status on /diagnostics
    (``ready_s``; the recorder: ``caught_up`` ``yes``, ``caught_up_s``), then release the source
    if it was held, and wait for its first output (``resume_s``); all in wall s after the kill."""
    proc = launch.proc
    pid = kill.pid
    topics_before = kill.topics_before
    try:
        if not _wait(lambda: launch.pids.get(kill.node, pid) != pid, timeout, proc):
            kill.note = f"{kill.node} was not respawned within {timeout:g} s"
            return
        kill.respawn_s = (
            next(
                (w for w, node, p in launch.respawned if node == kill.node and p != pid),
                time.monotonic() - obs.t0,
            )
            - kill.wall_s
        )
        born = kill.wall_s + kill.respawn_s
        if not _wait(lambda: obs.status_after(kill.node, born) is not None, timeout, proc):
            kill.note = f"{kill.node} sent no status within {timeout:g} s of its respawn"
            return
        kill.ready_s = float(obs.status_after(kill.node, born) or 0.0) - kill.wall_s
        topic = NODE_OUTPUT[kill.node]

        def caught_up() -> float | None:
            with obs.lock:  # recording again, every topic it had, with the publishers' history
                return next(
                    (
                        w
                        for w, f, v in obs.recorder
                        if w > born
                        and "_part" in f
                        and int(v.get("topics", "0")) >= topics_before
                        and v.get("caught_up") == "yes"
                    ),
                    None,
                )

        if not topic:
            if not _wait(lambda: caught_up() is not None, timeout, proc):
                kill.note = f"the recorder did not catch up within {timeout:g} s of its respawn"
                return
            kill.caught_up_s = float(caught_up() or 0.0) - kill.wall_s
        if held:
            kill.held_s = time.monotonic() - obs.t0 - kill.wall_s
            held = not obs.hold(False)
        if not topic:
            kill.resume_s = kill.caught_up_s
            return
        if _wait(lambda: obs.first_after(topic, born) is not None, timeout, proc):
            kill.resume_s = float(obs.first_after(topic, born) or 0.0) - kill.wall_s
        elif proc.poll() is None:
            kill.note = f"{kill.node} did not publish within {timeout:g} s of its respawn"
    finally:
        if held and not obs.hold(False):  # never leave the source held
            kill.note += "; the source could not be released"


# ------------------------------------------------------------------------------------ the account
def _part_number(p: Path) -> tuple[str, int]:
    """Sort key of a recorder's parts: ``x.mcap`` first, then ``x_part2.mcap``, ``x_part3.mcap`` ..."""
    m = re.match(r"^(.*?)(?:_part(\d+))?\.mcap$", p.name)
    return (m.group(1), int(m.group(2) or 1)) if m else (p.name, 0)


def _bag_digests(parts: list[Path]) -> tuple[dict[str, Counter[bytes]], dict[str, int]]:
    from mcap.reader import make_reader

    out: dict[str, Counter[bytes]] = {}
    per_file: dict[str, int] = {}
    for p in parts:
        n = 0
        with open(p, "rb") as f:
            for _, channel, message in make_reader(f).iter_messages():
                out.setdefault(channel.topic, Counter())[hashlib.sha1(message.data).digest()] += 1
                n += 1
        per_file[str(p)] = n
    return out, per_file


def expected_outputs(stream: Any, tm: Any, instant_s: float) -> dict[str, set[float]]:
    """The stamps of the setpoints and MVs the expert and regulatory nodes make of ``stream``."""
    from sagtwin_ros.online import ExpertTracker, RegulatoryTracker, instants_from_stream

    out: dict[str, set[float]] = {"setpoints": set(), "mv": set()}
    if tm.closed_loop_reason:
        return out
    ex = ExpertTracker(tm.expert, instant_s)
    reg = RegulatoryTracker(tm.regulatory, int(tm.metadata["twin"]["n_e"]), instant_s)
    for inst in instants_from_stream(stream, 0.0, instant_s):
        sp = ex.update(inst)
        if sp is not None:
            out["setpoints"].add(round(sp[0], 3))
        if reg.update(inst) is not None:
            out["mv"].add(round(inst.t_s, 3))
    return out


def analyse(
    kills: list[Kill], obs: Observer, bag_dir: Path, tm: Any, args: dict[str, str], code: int, wall: float
) -> dict[str, Any]:
    """The account of a chaos run (see the module docstring)."""
    from sagtwin_ros.graph_report import instant_account, read_bag
    from sagtwin_ros.measurements import load_stream
    from sagtwin_ros.online import model_instant_s

    ns = obs.ns
    parts = sorted(bag_dir.glob("*.mcap"), key=_part_number)
    if not parts:
        raise SagtwinError(f"chaos: no bag in {bag_dir} (launch exit status {code})")
    d = read_bag(parts)
    acc = instant_account(d)
    dt = model_instant_s(tm)
    stream = load_stream(
        args["source"], args["dataset"], args["scenario"], 0.25, float(args["hours"]), int(args["seed"])
    )
    # outputs per node: stamps published (from the observer: what the nodes sent)
    with obs.lock:
        seen = {t: list(v) for t, v in obs.seen.items()}

    def stamps(rel: str) -> list[float]:
        return [round(st / 1e9, 3) for _, st, _ in seen.get(f"{ns}/{rel}", [])]

    expected = expected_outputs(stream, tm, dt)
    measured = {round(float(t), 3) for t in np.floor(stream.t_s / dt + 1e-9) * dt}
    want: dict[str, set[float]] = {
        "narx_plant": measured,
        "detector": measured,
        "expert": expected["setpoints"],
        "regulatory": expected["mv"],
        "process": {round(float(t), 3) for t in stream.t_s},
    }
    got: dict[str, Counter[float]] = {
        "narx_plant": Counter(stamps("prediction_error")),
        "detector": Counter(
            {k: v // 2 for k, v in Counter(stamps("detector/status")).items()}  # two CVs per instant
        ),
        "expert": Counter(stamps("setpoints")),
        "regulatory": Counter(stamps("mv")),
        "process": Counter(stamps("process/sample")),
    }
    lost = {node: sorted(w - set(got[node])) for node, w in want.items()}
    dups = {node: sum(v - 1 for v in got[node].values() if v > 1) for node in got}
    # the recorder: every stream message the observer saw is in the bag
    bag, per_file = _bag_digests(parts)
    missing: dict[str, int] = {}
    volatile_missing: dict[str, int] = {}
    missing_at: dict[str, list[dict[str, float]]] = {}  # the missing stream messages, by stamp
    in_flight: dict[str, list[dict[str, float]]] = {}  # missing, sent just before a kill of the sender
    extra: dict[str, int] = {}
    down = [
        (k.wall_s, k.wall_s + (k.resume_s if k.resume_s is not None else np.inf))
        for k in kills
        if k.done and k.node == "recorder"
    ]
    first_w = min((w for recs in seen.values() for w, _, _ in recs), default=0.0)
    last_w = max((w for recs in seen.values() for w, _, _ in recs), default=0.0)
    down_lost: dict[str, int] = {}
    for topic, recs in seen.items():
        rel = topic[len(ns) + 1 :] if topic.startswith(ns + "/") else topic
        stream = rel in STREAMS
        if not stream:
            # a VOLATILE topic is only judged while the recorder runs: not while it was down (it
            # cannot have those), nor in its first seconds (discovery) and the last (it stops first)
            n_down = sum(1 for r in recs if any(a <= r[0] <= b for a, b in down))
            if n_down:
                down_lost[topic] = n_down
            recs = [
                r
                for r in recs
                if first_w + 10 < r[0] < last_w - 5 and not any(a <= r[0] <= b for a, b in down)
            ]
        c_seen = Counter(dig for _, _, dig in recs)
        c_bag = bag.get(topic, Counter())
        plus = sum((c_bag - c_seen).values())
        if stream and c_seen - c_bag:
            # the messages its publisher sent in its last IN_FLIGHT_S before a SIGKILL: in flight
            gone = c_seen - c_bag
            killed_at = [k.wall_s for k in kills if k.done and k.node == STREAM_PUBLISHER.get(rel)]
            flight = [
                (w, st, dig)
                for w, st, dig in recs
                if gone.get(dig, 0) > 0 and any(0.0 <= kw - w <= IN_FLIGHT_S for kw in killed_at)
            ]
            if flight:
                in_flight[topic] = [
                    {
                        "stamp_s": round(st / 1e9, 3),
                        "before_kill_s": round(min(kw - w for kw in killed_at if kw >= w), 3),
                    }
                    for w, st, _ in flight
                ]
                c_seen = c_seen - Counter(dig for _, _, dig in flight)
        miss = sum((c_seen - c_bag).values())
        if miss:
            (missing if stream else volatile_missing)[topic] = miss
            if stream:  # which ones: their stamps (s) and when the observer saw them (wall s)
                gone = c_seen - c_bag
                missing_at[topic] = [
                    {"stamp_s": round(st / 1e9, 3), "seen_wall_s": round(w - first_w, 3)}
                    for w, st, dig in recs
                    if gone.get(dig, 0) > 0
                ][:10]
        if plus and stream:
            extra[topic] = plus
    # per kill: the node's losses from its kill to the next kill of anything (by plant time)
    done = [k for k in kills if k.done]
    for i, k in enumerate(done):
        lo = k.instant_s - 2 * dt
        # to the node's next kill (kills of other nodes may overlap its outage)
        hi = next((o.instant_s for o in done[i + 1 :] if o.node == k.node), np.inf)
        if k.node in lost:
            k.lost = [t for t in lost[k.node] if lo <= t < hi + dt]
            k.duplicates = sum(v - 1 for t, v in got[k.node].items() if v > 1 and lo <= t < hi + dt)
    unattributed = {
        node: [t for t in ts if not any(k.node == node and t in k.lost for k in done)]
        for node, ts in lost.items()
    }
    rec_kills = [k for k in done if k.node == "recorder"]
    recovered_ok = []
    for i, k in enumerate(rec_kills):
        # the part it was recording (by its name; else the i-th part of the run)
        name = Path(k.file).name.removesuffix(".active")
        match = [p for p in parts if p.name == name] or parts[i : i + 1]
        n_part = per_file.get(str(match[0]), 0) if match else 0
        recovered_ok.append(k.messages_in_file is None or n_part >= k.messages_in_file)
    versions = _versions_after_kill(d, done, dt)
    rep = {
        "launch_status": code,
        "wall_s": round(wall, 1),
        "instants": acc["measured"],
        "kills": [asdict(k) for k in kills],
        "lost": {n: len(v) for n, v in lost.items()},
        "unattributed_lost": {n: len(v) for n, v in unattributed.items() if v},
        "duplicates": dups,
        "bag_missing": missing,
        "bag_missing_at": missing_at,
        "bag_in_flight": in_flight,
        "bag_missing_volatile": volatile_missing,
        "volatile_while_recorder_down": down_lost,
        "bag_extra": extra,
        "recorder_parts": [str(p) for p in parts],
        "recorder_recovered_all_it_had_in_file": all(recovered_ok),
        "model_versions_after_narx_plant_kills": versions,
        "account": acc,
    }
    rep["text"] = chaos_text(rep)
    return rep


def _versions_after_kill(d: dict[str, Any], kills: list[Kill], dt: float) -> list[dict[str, Any]]:
    """For each narx_plant kill: the model version of the last error before and the first after,
    and for a kill during a retrain the outcome of that job (``instants_after_request``: its swap
    instant, in instants after the request; the same as without a kill when the job was redone)."""
    e = d["errors"]
    out = []
    for k in kills:
        if k.node != "narx_plant" or not len(e):
            continue
        before = e[e[:, 0] <= k.instant_s + 1e-6]
        after = e[e[:, 0] > k.instant_s + 1e-6]
        # the outcome of the job in flight (sent again by the detector to the respawned node)
        ev = next((ev for ev in d["events"] if k.retrain_hit and ev["t_s"] > k.retrain_request_s), None)
        out.append(
            {
                "instant_s": k.instant_s,
                "version_before": int(before[-1, 3]) if len(before) else None,
                "version_after": int(after[0, 3]) if len(after) else None,
                "retrain_hit": k.retrain_hit,
                "retrain_outcome": None
                if ev is None
                else {
                    "instants_after_request": int(round((ev["t_s"] - k.retrain_request_s) / dt)),
                    "job_id": ev["job_id"],
                    "accepted": ev["accepted"],
                    "model_version": ev["model_version"],
                },
            }
        )
    return out


def chaos_text(rep: dict[str, Any]) -> str:
    """The console summary of a chaos run."""
    lines = [
        f"chaos run: launch exit status {rep['launch_status']}, {rep['instants']:,} instants, "
        f"{rep['wall_s']:.0f} s wall, {sum(1 for k in rep['kills'] if k['done'])} of "
        f"{len(rep['kills'])} kills"
    ]
    for k in rep["kills"]:
        if not k["done"]:
            lines.append(f"  {k['node']}: not killed ({k['note']})")
            continue
        extra = ""
        if k["node"] == "narx_plant":
            extra = " during a retrain" if k["retrain_hit"] else " (no retrain in flight)"
        resume = f"{k['resume_s']:.1f} s" if k["resume_s"] is not None else "never"
        respawn = f"{k['respawn_s']:.1f} s" if k["respawn_s"] is not None else "never"
        ready = f"{k['ready_s']:.1f} s" if k.get("ready_s") is not None else "never"
        if k["node"] == "recorder":
            cu = k.get("caught_up_s")
            ready += f", caught up after {cu:.1f} s" if cu is not None else ", never caught up"
        held = f"; source held {k['held_s']:.1f} s" if k.get("held_s") else ""
        lines.append(
            f"  {k['node']} killed at instant {k['instants_before']:,}{extra}: respawned after {respawn}, "
            f"ready after {ready}, output again after {resume}{held}; {len(k['lost'])} instant(s) lost, "
            f"{k['duplicates']} published twice" + (f" ({k['note']})" if k["note"] else "")
        )
        if k.get("log_after"):
            lines.append(f"    what {k['node']} logged after the kill (launch.log):")
            lines.extend(f"      {ln}" for ln in k["log_after"])
    for v in rep["model_versions_after_narx_plant_kills"]:
        o = v["retrain_outcome"]
        job = (
            ""
            if o is None
            else f"; the next retrain outcome: {'accepted' if o['accepted'] else 'refused'} "
            f"(job {o['job_id']}), {o['instants_after_request']} instants after the request in flight "
            "(its swap delay when it was asked again; more when the job died with it and was dropped)"
        )
        lines.append(
            f"  narx_plant resumed with model version {v['version_after']} (version {v['version_before']} "
            f"before the kill){job}"
        )
    miss = rep["bag_missing"]
    lines.append(
        "  bag: every stream message published is recorded"
        if not miss
        else f"  bag: MISSING stream messages {miss} (stamp s, seen at wall s after the first: "
        f"{rep.get('bag_missing_at', {})})"
    )
    if rep.get("bag_in_flight"):
        lines.append(
            f"  bag: stream messages sent in the last {IN_FLIGHT_S:g} s before their publisher was "
            f"SIGKILLed and never delivered to the recorder (in flight): {rep['bag_in_flight']}"
        )
    if rep["volatile_while_recorder_down"]:
        lines.append(
            "  bag: VOLATILE messages sent while the recorder was down (not recorded, by design): "
            f"{rep['volatile_while_recorder_down']}"
        )
    if rep["bag_missing_volatile"]:
        lines.append(
            f"  bag: VOLATILE messages missing while the recorder ran: {rep['bag_missing_volatile']}"
        )
    if rep["bag_extra"]:
        lines.append(f"  bag: recorded twice {rep['bag_extra']}")
    ok = rep["recorder_recovered_all_it_had_in_file"]
    lines.append(f"  the recorder's recovered part holds all it had in its file: {'yes' if ok else 'NO'}")
    if rep["unattributed_lost"]:
        lines.append(f"  lost outside any kill: {rep['unattributed_lost']}")
    from sagtwin_ros.graph_report import account_text

    lines += account_text(rep["account"])
    return "\n".join(lines)
