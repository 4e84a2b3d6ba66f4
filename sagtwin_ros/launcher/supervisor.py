"""Run each node of a launch as its own process and supervise it, as ``ros2 launch`` does.

ROS-free: this module never imports rclpy (children do).

Processes
    Each child runs in its own session and process group (``start_new_session``), with stdin
    from ``/dev/null``. A Ctrl-C in the terminal therefore reaches only the launcher, which
    forwards exactly one SIGINT to each child; children are signalled by PID, through their
    :class:`subprocess.Popen`, never by name or group.
Commands
    ``<prefix>/lib/<pkg>/<exec>`` for the prefixes in ``AMENT_PREFIX_PATH`` (colcon layout), then
    ``<sys.prefix>/bin/<exec>`` (pip console scripts), then, for an exec in the node registry
    (``exec -> "module:Class"``), ``python -c "from module import main; ..."`` with this
    interpreter, and finally ``PATH``. ``PATH`` is last because names such as ``process`` or
    ``expert`` are too generic to trust there. The node's ``--ros-args`` follow.
Output
    Every line of a child is echoed to the launcher's stdout as ``[name] line`` when the node's
    ``output`` is ``screen`` or ``both``; with ``log`` (the ROS 2 default) only its stderr lines
    are echoed (rclpy logs go to stderr, so log messages still show). With ``log_dir``, every line
    also goes to ``<log_dir>/<name>.log``. Children get ``PYTHONUNBUFFERED=1`` so lines arrive as
    they are written. Launcher messages are prefixed ``[launch]``.
Exits
    A child that exits non-zero or by a signal is reported on one line with its exit code and its
    last stderr lines. Exit code 2 is a *configuration error* (a user mistake: a missing model, a
    bad parameter; :func:`sagtwin_ros.nodes.common.spin_node` gives it for an error raised while
    the node is built): it is never respawned (it would fail again); the launch waits until every
    other node is built or has failed too (at most ``config_grace_s``), then stops with status 2
    and one line naming each failed node and its error. Any other exit of a ``respawn`` node
    restarts it with a backoff (:class:`RespawnPolicy`: the node's ``respawn_delay``, doubled for
    every consecutive failure up to ``max_delay_s``, reset once a process ran ``reset_after_s``);
    after ``max_tries`` consecutive respawns the launcher gives up and stops the launch (status
    1). A ``shutdown_on_exit`` node that exits ends the launch; if it is also a ``respawn`` node,
    only a clean exit (status 0: its job is done) ends the launch, and a crash respawns it (the
    ``process`` node: a respawned source resumes from its checkpoint). The launch also ends when
    no child is left running or waiting to respawn.
Checkpoints
    The last checkpoint a node sent over its lifeline (:func:`~sagtwin_ros.launcher.lifeline.checkpoint`)
    is handed to its next process when it is respawned, so that the node resumes where it stopped.
Lifeline
    Every child is started with ``PR_SET_PDEATHSIG`` = SIGTERM and a lifeline pipe
    (:mod:`sagtwin_ros.launcher.lifeline`): if the launcher dies, even by SIGKILL, every node
    notices at once and stops cleanly (the recorder finishes its bag). Over the same pipe a node
    says when it is built (``ready``) and may report its progress. With ``run_dir``, the launch
    keeps a record of its node processes there (:mod:`sagtwin_ros.launcher.cleanup`), so that a
    later launch can stop what a killed launcher left behind.
Stall watchdog
    A node that reports progress (``{"progress": n, "running": true}``, e.g. the ``process`` node:
    samples published) and whose count does not change for ``stall_timeout_s`` (at least 4
    reported intervals) while it is running ends the launch with status 3: a graph that waits for
    a dead or silent peer never hangs the launch.
Shutdown
    On SIGINT/SIGTERM to the launcher (or :meth:`Supervisor.shutdown`): SIGINT to every child,
    wait up to ``sigint_timeout_s``, then SIGTERM, wait ``sigterm_timeout_s``, then SIGKILL. A
    second Ctrl-C skips to the next step at once. The recorders (exec in
    :data:`STOP_LAST_EXECUTABLES`) are stopped last, in a second wave once every other child has
    ended: what the other nodes publish up to their exit (a node a few instants behind the
    source, finishing its last instant when the launch stops) is in the bag.
Result
    :meth:`Supervisor.run` prints a summary line (per node: respawns and how it ended; the
    progress reported) and returns the launch's exit status, the first that applies of:
    2 (:data:`EXIT_CONFIG`) a node had a configuration error; 3 (:data:`EXIT_STALLED`) the stall
    watchdog ended the launch; 1 (:data:`EXIT_FAILED`) a non-respawning node crashed, a respawn
    loop was given up, a child could not start or exited with an error during shutdown; 130
    (:data:`EXIT_INTERRUPTED`) stopped by SIGINT (Ctrl-C); 0 (:data:`EXIT_OK`) the run completed,
    or was stopped by SIGTERM or :meth:`Supervisor.shutdown`, and every child ended cleanly.
"""

from __future__ import annotations

import math
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, TextIO

from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.launcher import lifeline
from sagtwin_ros.launcher.launch_file import NodeSpec

#: How many stderr lines of a crashed child are quoted in its crash report.
STDERR_TAIL_LINES = 3
_POLL_S = 0.05
STOP_LAST_EXECUTABLES = frozenset({"recorder"})
"""Executables the shutdown stops after every other node has ended (they record the others)."""
_CLEAN_SHUTDOWN_CODES = {0, -signal.SIGINT, -signal.SIGTERM, 128 + signal.SIGINT, 128 + signal.SIGTERM}

EXIT_OK = 0  #: the run completed (or was stopped by SIGTERM) and every node ended cleanly
EXIT_FAILED = 1  #: a node crashed without respawn, a respawn loop was given up, a stop failed
EXIT_CONFIG = 2  #: a node exited with a configuration error (exit code 2: a user mistake)
EXIT_STALLED = 3  #: the stall watchdog ended a run that made no progress
EXIT_INTERRUPTED = 130  #: stopped by SIGINT (Ctrl-C) before the run completed
CONFIG_ERROR_CODE = 2  #: a node's exit code for a configuration error (as ``sagtwin``'s own)
_ERROR_PREFIX = re.compile(r"^[\w./-]+: error: ")


@dataclass(frozen=True)
class RespawnPolicy:
    """How a crashed ``respawn`` node is restarted (the node's ``respawn_delay`` is the base delay).

    The k-th consecutive respawn waits ``min(max_delay_s, respawn_delay * 2**(k-1))`` s; a process
    that ran at least ``reset_after_s`` before it exited starts the count again at 1. After
    ``max_tries`` consecutive respawns (0 = never) the launcher gives up and ends the launch.
    """

    max_delay_s: float = 30.0
    reset_after_s: float = 60.0
    max_tries: int = 10

    def __post_init__(self) -> None:
        for name in ("max_delay_s", "reset_after_s"):
            value = getattr(self, name)
            if not (value >= 0 and math.isfinite(value)):
                raise SagtwinError(f"respawn policy: {name} must be a finite number >= 0, got {value}")
        if self.max_tries < 0:
            raise SagtwinError(f"respawn policy: max_tries must be >= 0, got {self.max_tries}")

    def delay(self, base_s: float, attempt: int) -> float:
        """Seconds before consecutive respawn number ``attempt`` (1, 2, ...) of a node."""
        if base_s <= 0:
            return 0.0
        return min(self.max_delay_s, base_s * 2.0 ** min(max(attempt - 1, 0), 60))


@dataclass(frozen=True)
class SupervisorEvent:
    """Something that happened to a child (or to the launch, with ``name="launch"``).

    ``kind`` is one of ``started``, ``exited`` (``code`` is the return code: negative for a
    signal), ``respawned`` (new ``pid``), ``config_error`` (``detail``: the node's error),
    ``gave_up`` (respawn tries used up), ``stalled`` (``detail``: what did not progress) and
    ``shutdown`` (``detail`` gives the reason). ``time`` is :func:`time.monotonic`.
    """

    kind: str
    name: str
    pid: int | None = None
    code: int | None = None
    detail: str = ""
    time: float = field(default_factory=time.monotonic)


def describe_exit(code: int) -> str:
    """``"exit code 3"`` or ``"signal SIGSEGV"`` for a :attr:`subprocess.Popen.returncode`."""
    if code < 0:
        try:
            return f"signal {signal.Signals(-code).name}"
        except ValueError:
            return f"signal {-code}"
    return f"exit code {code}"


def load_registry() -> dict[str, str]:
    """The project's node registry ``exec -> "module:Class"`` (empty when it cannot be imported)."""
    try:
        from sagtwin_ros.nodes import NODES
    except Exception:  # noqa: BLE001 - the registry is optional for exec lookup
        return {}
    return dict(NODES)


def registry_entry(executable: str, registry: Mapping[str, str] | None) -> str | None:
    """``"module:Class"`` for an exec: from ``registry`` first, then the project's registry."""
    if registry and executable in registry:
        return registry[executable]
    return load_registry().get(executable)


def find_executable(package: str, executable: str, env: Mapping[str, str] | None = None) -> str | None:
    """Path of a node executable in the ament prefixes or the venv's ``bin``; ``None`` if absent."""
    env = os.environ if env is None else env
    candidates = [
        Path(prefix) / "lib" / package / executable
        for prefix in env.get("AMENT_PREFIX_PATH", "").split(os.pathsep)
        if prefix
    ]
    candidates.append(Path(sys.prefix) / "bin" / executable)
    for path in candidates:
        if path.is_file() and os.access(path, os.X_OK):
            return str(path)
    return None


def resolve_command(
    spec: NodeSpec,
    *,
    registry: Mapping[str, str] | None = None,
    commands: Mapping[str, Sequence[str]] | None = None,
    env: Mapping[str, str] | None = None,
) -> list[str]:
    """The full argv that starts ``spec`` as a process (see the module docstring for the order).

    ``commands`` maps an exec name to an explicit argv prefix and wins over every lookup.
    """
    if commands and spec.executable in commands:
        return [*commands[spec.executable], *spec.ros_args()]
    path = find_executable(spec.package, spec.executable, env)
    if path is None:
        entry = registry_entry(spec.executable, registry)
        if entry is not None:
            module = entry.partition(":")[0]
            code = (
                "import sys; from sagtwin_ros.launcher.lifeline import watch_launcher; watch_launcher(); "
                f"from {module} import main; sys.exit(main())"
            )
            return [sys.executable, "-c", code, *spec.ros_args()]
        path = shutil.which(spec.executable, path=(env or os.environ).get("PATH"))
    if path is None:
        where = f"{spec.source}: " if spec.source else ""
        raise SagtwinError(
            f"{where}executable '{spec.executable}' of package '{spec.package}' not found "
            f"(looked in <prefix>/lib/{spec.package}, {Path(sys.prefix) / 'bin'}, the node registry and PATH)"
        )
    return [path, *spec.ros_args()]


def unique_labels(specs: Sequence[NodeSpec]) -> list[str]:
    """Display names of the specs, with ``-2``, ``-3`` ... appended to repeats."""
    seen: dict[str, int] = {}
    out = []
    for spec in specs:
        base = spec.label if spec.namespace in ("", "/") else f"{spec.namespace.strip('/')}/{spec.label}"
        seen[base] = seen.get(base, 0) + 1
        out.append(base if seen[base] == 1 else f"{base}-{seen[base]}")
    return out


class _Child:
    """Book-keeping for one node: its process, output threads, stderr tail, status and respawns."""

    def __init__(self, spec: NodeSpec, label: str, cmd: list[str]) -> None:
        self.spec = spec
        self.label = label
        self.cmd = cmd
        self.proc: subprocess.Popen[bytes] | None = None
        self.threads: list[threading.Thread] = []
        self.tail: deque[str] = deque(maxlen=20)
        self.respawn_at: float | None = None
        self.log: TextIO | None = None
        self.sent: int | None = None  # last signal the launcher sent
        self.starts = 0  # processes started for this node
        self.attempt = 0  # consecutive respawns without a stable run
        self.started_at = 0.0
        self.last_exit = ""  # describe_exit() of the previous process
        self.last_code: int | None = None
        self.ready = False  # the node said it is built (lifeline "ready")
        self.progress: dict | None = None  # last lifeline progress message
        self.progress_at = 0.0  # monotonic time the progress count last changed
        self.checkpoint: dict | None = None  # last lifeline checkpoint (handed to the next process)
        self.config_error: str | None = None
        self.gave_up = False

    @property
    def running(self) -> bool:
        return self.proc is not None and self.proc.returncode is None

    @property
    def respawns(self) -> int:
        return max(self.starts - 1, 0)


class Supervisor:
    """Start, watch, respawn and stop one process per :class:`NodeSpec`.

    Parameters
    ----------
    specs:
        The nodes, e.g. from :func:`~sagtwin_ros.launcher.launch_file.parse_launch_file`.
    env:
        Environment of the children (default: ``os.environ`` when :meth:`run` starts). Pass the
        ``ROS_DOMAIN_ID`` etc. here; ``PYTHONUNBUFFERED=1`` is added unless set, and the lifeline
        variables (:mod:`~sagtwin_ros.launcher.lifeline`) always.
    log_dir:
        When given, each child's output is also appended to ``<log_dir>/<name>.log``.
    registry:
        Extra ``exec -> "module:Class"`` entries (over :data:`sagtwin_ros.nodes.NODES`) for the
        ``python -c`` fallback.
    commands:
        Explicit ``exec -> argv prefix`` overrides (the node's ``--ros-args`` are appended).
    sigint_timeout_s, sigterm_timeout_s:
        Shutdown escalation delays.
    respawn:
        Backoff and give-up policy of ``respawn`` nodes (default :class:`RespawnPolicy`).
    stall_timeout_s:
        End the launch (status 3) when a node reports progress that stops changing for this long
        (s, wall; 0 = no stall watchdog).
    config_grace_s:
        After a first configuration error, how long (s) the nodes still being built get to finish
        or fail, so that the summary names every misconfigured node.
    run_dir:
        Where the launch keeps the record of its node processes (the bag directory; ``None`` = no
        record, see :mod:`~sagtwin_ros.launcher.cleanup`).
    launch_file:
        Stored in the record, for the messages of a later launch.
    on_event:
        Called (from the :meth:`run` thread) with every :class:`SupervisorEvent`; they are also
        appended to :attr:`events`.
    on_status:
        Called (from a reader thread) with ``(label, message)`` for every lifeline message of a
        child (:mod:`~sagtwin_ros.launcher.lifeline`): the lifecycle manager's input
        (:mod:`~sagtwin_ros.launcher.bringup`).
    out:
        Where ``[name]`` and ``[launch]`` lines go (default ``sys.stdout``).
    """

    def __init__(
        self,
        specs: Sequence[NodeSpec],
        *,
        env: Mapping[str, str] | None = None,
        log_dir: str | os.PathLike[str] | None = None,
        registry: Mapping[str, str] | None = None,
        commands: Mapping[str, Sequence[str]] | None = None,
        sigint_timeout_s: float = 10.0,
        sigterm_timeout_s: float = 5.0,
        respawn: RespawnPolicy | None = None,
        stall_timeout_s: float = 0.0,
        config_grace_s: float = 10.0,
        run_dir: str | os.PathLike[str] | None = None,
        launch_file: str = "",
        on_event: Callable[[SupervisorEvent], None] | None = None,
        on_status: Callable[[str, dict], None] | None = None,
        out: TextIO | None = None,
    ) -> None:
        if not (stall_timeout_s >= 0 and math.isfinite(stall_timeout_s)):
            raise SagtwinError(
                f"stall timeout must be a finite number of seconds >= 0, got {stall_timeout_s}"
            )
        self.specs = list(specs)
        self.env = dict(env) if env is not None else None
        self.log_dir = Path(log_dir) if log_dir is not None else None
        self.sigint_timeout_s = sigint_timeout_s
        self.sigterm_timeout_s = sigterm_timeout_s
        self.policy = respawn if respawn is not None else RespawnPolicy()
        self.stall_timeout_s = float(stall_timeout_s)
        self.config_grace_s = float(config_grace_s)
        self.run_dir = Path(run_dir) if run_dir is not None else None
        self.launch_file = launch_file
        self.on_event = on_event
        self.on_status = on_status
        self.out = out
        self.events: list[SupervisorEvent] = []
        self.status: int | None = None
        """The exit status of the last :meth:`run`."""
        self._out_lock = threading.Lock()
        self._stop_requests = 0
        self._stop_reason = ""
        self._failed = False
        self._interrupted = False
        self._stalled = ""
        self._config_deadline: float | None = None
        self._record = None
        labels = unique_labels(self.specs)
        lookup_env = self.env if self.env is not None else os.environ
        self._children = [
            _Child(spec, label, resolve_command(spec, registry=registry, commands=commands, env=lookup_env))
            for spec, label in zip(self.specs, labels)
        ]

    # ----------------------------------------------------------------- public

    def shutdown(self, reason: str = "shutdown requested") -> None:
        """Ask :meth:`run` to stop all children (thread-safe; a second call escalates)."""
        if not self._stop_reason:
            self._stop_reason = reason
        self._stop_requests += 1

    def pids(self) -> dict[str, int]:
        """PIDs of the children currently running, by name."""
        return {c.label: c.proc.pid for c in self._children if c.running and c.proc is not None}

    def respawn_counts(self) -> dict[str, int]:
        """How many times each node was respawned in the last :meth:`run`."""
        return {c.label: c.respawns for c in self._children}

    def run(self, *, install_signal_handlers: bool = True) -> int:
        """Start every child, supervise until the launch ends, stop the rest; return the exit status.

        Signal handlers for SIGINT and SIGTERM are installed (and restored afterwards) only when
        called from the main thread and ``install_signal_handlers`` is true.
        """
        handlers = {}
        if install_signal_handlers and threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                handlers[sig] = signal.signal(sig, self._on_signal)
        stopped = False
        try:
            if self.log_dir is not None:
                self.log_dir.mkdir(parents=True, exist_ok=True)
            if self.run_dir is not None:
                from sagtwin_ros.launcher.cleanup import LaunchRecord

                self._record = LaunchRecord(self.run_dir, self.launch_file, self.env)
            for child in self._children:
                if self._stop_requests:
                    break
                self._start(child, "started")
            self._supervise()
        finally:
            try:
                self._stop_all()  # also on an unexpected error: never leave children behind
                stopped = not any(c.running for c in self._children)
            finally:
                for sig, handler in handlers.items():
                    signal.signal(sig, handler)
                for child in self._children:
                    self._close_log(child)
                if self._record is not None and stopped:
                    self._record.remove()
        status = self._status()
        self.status = status
        self._summary()
        self._say(f"launch ended ({self._stop_reason or 'stopped'}); exit status {status}")
        return status

    # ----------------------------------------------------------------- internals

    def _status(self) -> int:
        if any(c.config_error is not None for c in self._children):
            return EXIT_CONFIG
        if self._stalled:
            return EXIT_STALLED
        if self._failed:
            return EXIT_FAILED
        if self._interrupted:
            return EXIT_INTERRUPTED
        return EXIT_OK

    def _on_signal(self, signum: int, frame: object) -> None:
        if signum == signal.SIGINT:
            self._interrupted = True
        self.shutdown(f"{signal.Signals(signum).name} received")

    def _say(self, text: str) -> None:
        self._write(f"[launch] {text}")

    def _write(self, line: str) -> None:
        stream = self.out if self.out is not None else sys.stdout
        with self._out_lock:
            try:
                stream.write(line + "\n")
                stream.flush()
            except (OSError, ValueError):
                pass

    def _emit(self, event: SupervisorEvent) -> None:
        self.events.append(event)
        if self.on_event is not None:
            self.on_event(event)

    def _child_env(self) -> dict[str, str]:
        env = dict(self.env) if self.env is not None else dict(os.environ)
        env.setdefault("PYTHONUNBUFFERED", "1")
        return env

    def _start(self, child: _Child, kind: str) -> None:
        child.respawn_at = None
        child.sent = None
        child.tail.clear()
        child.ready = False
        child.progress = None
        if self.log_dir is not None and child.log is None:
            child.log = open(self.log_dir / f"{child.label.replace('/', '.')}.log", "a", encoding="utf-8")
        read_fd, write_fd = os.pipe()  # the lifeline: the child gets the write end
        env = lifeline.child_env(
            self._child_env(), write_fd, child.starts + 1, child.last_exit, child.checkpoint
        )
        try:
            proc = subprocess.Popen(
                lifeline.parent_death_command(child.cmd, os.getpid(), path=env.get("PATH")),
                stdin=subprocess.DEVNULL,
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                env=env,
                start_new_session=True,
                pass_fds=(write_fd,),
            )  # no preexec_fn: Python between fork and exec of this multi-threaded process is unsafe
        except OSError as exc:
            os.close(read_fd)
            self._say(f"{child.label} could not start {child.cmd[0]}: {exc.strerror or exc}")
            self._failed = True
            child.proc = None
            self._emit(SupervisorEvent("exited", child.label, code=127, detail=str(exc)))
            return
        finally:
            os.close(write_fd)
        child.proc = proc
        child.starts += 1
        child.started_at = time.monotonic()
        child.progress_at = child.started_at
        if self._record is not None:
            self._record.child_started(child.label, proc.pid, child.spec.executable)
        if child.log is not None:
            child.log.write(
                f"=== {time.strftime('%Y-%m-%d %H:%M:%S')} pid {proc.pid}: {' '.join(child.cmd)}\n"
            )
            child.log.flush()
        echo_stdout = child.spec.output in ("screen", "both")
        assert proc.stdout is not None and proc.stderr is not None
        child.threads = [
            threading.Thread(target=self._pump, args=(child, proc.stdout, echo_stdout, False), daemon=True),
            threading.Thread(target=self._pump, args=(child, proc.stderr, True, True), daemon=True),
        ]
        # joined with the output pumps when the child exits: its last checkpoint goes to the next one
        child.threads.append(
            threading.Thread(target=self._status_pump, args=(child, proc, read_fd), daemon=True)
        )
        for t in child.threads:
            t.start()
        verb = "started" if kind == "started" else "respawned"
        self._say(f"{verb} {child.label} (exec {child.spec.executable}, pid {proc.pid})")
        self._emit(SupervisorEvent(kind, child.label, pid=proc.pid))

    def _pump(self, child: _Child, pipe: IO[bytes], echo: bool, is_stderr: bool) -> None:
        """Copy one pipe of a child, line by line, to the screen, the log file and the tail."""
        with pipe:
            for raw in iter(pipe.readline, b""):
                line = raw.decode("utf-8", errors="replace").rstrip("\r\n")
                if is_stderr:
                    child.tail.append(line)
                if echo:
                    self._write(f"[{child.label}] {line}")
                log = child.log
                if log is not None:
                    with self._out_lock:
                        try:
                            log.write(line + "\n")
                            log.flush()
                        except (OSError, ValueError):
                            pass

    def _status_pump(self, child: _Child, proc: subprocess.Popen[bytes], read_fd: int) -> None:
        """Read the lifeline of one child process until it closes (the process has ended).

        The read end stays open as long as the child lives: closing it would tell the child that
        the launcher is gone.
        """
        with open(read_fd, "rb") as pipe:
            for raw in pipe:
                msg = lifeline.parse_status_line(raw)
                if msg is None or child.proc is not proc:
                    continue
                if self.on_status is not None:
                    self.on_status(child.label, msg)
                if msg.get("ready"):
                    child.ready = True
                if isinstance(msg.get("checkpoint"), dict):
                    child.checkpoint = msg["checkpoint"]
                if "progress" in msg:
                    old = child.progress
                    changed = (
                        old is None
                        or old.get("progress") != msg.get("progress")
                        or bool(old.get("running")) != bool(msg.get("running"))
                        or not msg.get("running")
                    )
                    child.progress = msg
                    if changed:
                        child.progress_at = time.monotonic()

    def _close_log(self, child: _Child) -> None:
        if child.log is not None:
            with self._out_lock:
                child.log.close()
            child.log = None

    def _reap(self, child: _Child) -> int | None:
        """Return the child's exit code if it has just exited (after draining its output)."""
        if child.proc is None or child.proc.returncode is not None:
            return None
        code = child.proc.poll()
        if code is None:
            return None
        for t in child.threads:
            t.join(timeout=2.0)
        child.last_code = code
        child.last_exit = describe_exit(code)
        self._emit(SupervisorEvent("exited", child.label, pid=child.proc.pid, code=code))
        return code

    def _meaningful_tail(self, child: _Child) -> list[str]:
        return [line.strip()[:200] for line in child.tail if line.strip(" \t^~")]

    def _crash_line(self, child: _Child, code: int) -> str:
        tail = " | ".join(self._meaningful_tail(child)[-STDERR_TAIL_LINES:])
        pid = child.proc.pid if child.proc is not None else "?"
        text = f"{child.label} (pid {pid}) crashed: {describe_exit(code)}"
        return text + (f"; last stderr: {tail}" if tail else "; no stderr output")

    def _error_text(self, child: _Child) -> str:
        """The one-line error of a node that exited with a configuration error."""
        lines = self._meaningful_tail(child)
        errors = [line for line in lines if _ERROR_PREFIX.match(line)]
        text = (errors or lines or ["(no error message)"])[-1]
        return _ERROR_PREFIX.sub("", text, count=1)

    def _supervise(self) -> None:
        """Watch the children until a stop is requested or nothing is left to run."""
        while not self._stop_requests:
            now = time.monotonic()
            for child in self._children:
                code = self._reap(child)
                if code is not None:
                    self._exited(child, code, now)
                    if self._stop_requests:
                        return
                if child.respawn_at is not None and now >= child.respawn_at and not self._stop_requests:
                    self._start(child, "respawned")
            if self._config_deadline is not None:
                building = [c for c in self._children if c.running and not c.ready]
                if not building or now >= self._config_deadline:
                    self.shutdown("configuration error")
                    return
            if self._check_stall(now):
                return
            if not any(c.running or c.respawn_at is not None for c in self._children):
                self.shutdown("all nodes have exited")
                return
            time.sleep(_POLL_S)

    def _check_stall(self, now: float) -> bool:
        """End the launch if a running node's reported progress has not changed for too long."""
        if self.stall_timeout_s <= 0:
            return False
        for child in self._children:
            p = child.progress
            if not child.running or p is None or not p.get("running"):
                continue
            try:
                interval = max(float(p.get("interval_s") or 0.0), 0.0)
            except (TypeError, ValueError):
                interval = 0.0
            limit = max(self.stall_timeout_s, 4.0 * interval)
            idle = now - child.progress_at
            if idle <= limit:
                continue
            self._stalled = f"{child.label} made no progress for {idle:.0f} s ({_progress_text(p)})"
            self._say(
                f"no progress: {self._stalled}; a node it waits for is dead or silent; stopping the "
                f"launch (stall timeout {limit:g} s: launch argument stall_timeout:=SECONDS, 0 = off)"
            )
            self._emit(SupervisorEvent("stalled", child.label, detail=self._stalled))
            self.shutdown("no progress")
            return True
        return False

    def _exited(self, child: _Child, code: int, now: float) -> None:
        spec = child.spec
        uptime = now - child.started_at
        pid = child.proc.pid if child.proc is not None else "?"
        if code == CONFIG_ERROR_CODE:
            child.config_error = self._error_text(child)
            self._say(
                f"{child.label} (pid {pid}) exited with a configuration error (exit code 2): "
                f"{child.config_error}; not respawned (it would fail again)"
            )
            self._emit(SupervisorEvent("config_error", child.label, code=code, detail=child.config_error))
            if self._config_deadline is None:
                self._config_deadline = now + self.config_grace_s
            return
        if code != 0:
            self._say(self._crash_line(child, code))
        if spec.shutdown_on_exit and not (spec.respawn and code != 0):
            if code != 0:
                self._failed = True
            self._say(f"{child.label} exited ({describe_exit(code)}); on_exit=shutdown: stopping the launch")
            self.shutdown(f"{child.label} exited")
            return
        if not spec.respawn:
            if code != 0:
                self._failed = True
            else:
                self._say(f"{child.label} finished (exit code 0)")
            return
        if uptime >= self.policy.reset_after_s:
            child.attempt = 0
        child.attempt += 1
        tries = self.policy.max_tries
        if tries and child.attempt > tries:
            self._failed = True
            child.gave_up = True
            self._say(
                f"{child.label} exited {child.attempt} times in a row, each within "
                f"{self.policy.reset_after_s:g} s of its start (last: {describe_exit(code)}); "
                f"giving up after {tries} respawns: stopping the launch"
            )
            self._emit(SupervisorEvent("gave_up", child.label, code=code))
            self.shutdown(f"respawn of {child.label} given up")
            return
        delay = self.policy.delay(spec.respawn_delay_s, child.attempt)
        child.respawn_at = now + delay
        limit = f" of at most {tries}" if tries else ""
        self._say(f"{child.label} will respawn in {delay:g} s (respawn {child.attempt}{limit} in a row)")

    def _stop_all(self) -> None:
        """SIGINT, then SIGTERM, then SIGKILL to every child still running, by PID: first every
        node but the recorders, then the recorders (:data:`STOP_LAST_EXECUTABLES`), which record
        until the others have ended."""
        for child in self._children:
            child.respawn_at = None
        reason = self._stop_reason or "stopping"
        self._emit(SupervisorEvent("shutdown", "launch", detail=reason))
        last = [c for c in self._children if c.spec.executable in STOP_LAST_EXECUTABLES]
        first = [c for c in self._children if c not in last]
        n = sum(1 for c in self._children if c.running)
        if n:
            self._say(f"{reason}: stopping {n} node(s)" + (", the recorder last" if last and first else ""))
        for wave in (first, last):
            self._stop_wave(wave)

    def _stop_wave(self, children: list[_Child]) -> None:
        """The SIGINT -> SIGTERM -> SIGKILL escalation for ``children``."""
        stages = (
            (signal.SIGINT, self.sigint_timeout_s),
            (signal.SIGTERM, self.sigterm_timeout_s),
            (signal.SIGKILL, 5.0),
        )
        for sig, timeout in stages:
            running = [c for c in children if c.running]
            if not running:
                break
            for child in running:
                if sig != signal.SIGINT:
                    self._say(f"{child.label} still running; sending {sig.name}")
                self._signal(child, sig)
            deadline = time.monotonic() + timeout
            requests = self._stop_requests
            while time.monotonic() < deadline and any(c.running for c in children):
                for child in self._children:
                    self._reap_stopping(child)
                if self._stop_requests > requests:
                    break  # a second Ctrl-C: escalate now
                time.sleep(_POLL_S)
            for child in self._children:
                self._reap_stopping(child)

    def _signal(self, child: _Child, sig: signal.Signals) -> None:
        if child.proc is None:
            return
        child.sent = sig
        try:
            child.proc.send_signal(sig)  # by PID, and only while Popen has not reaped it
        except ProcessLookupError:
            pass

    def _stopped_cleanly(self, child: _Child, code: int) -> bool:
        """The child ended as asked: by the signal the launcher sent, or by itself with exit 0."""
        if code in _CLEAN_SHUTDOWN_CODES:
            return True
        tail = self._meaningful_tail(child)
        # our SIGINT reached a Python process still starting, before it had its handlers
        return code == 1 and child.sent == signal.SIGINT and bool(tail) and tail[-1] == "KeyboardInterrupt"

    def _reap_stopping(self, child: _Child) -> None:
        code = self._reap(child)
        if code is None:
            return
        if self._stopped_cleanly(child, code):
            return
        if code == -signal.SIGKILL and child.sent == signal.SIGKILL:
            return  # already reported as an escalation
        if code == CONFIG_ERROR_CODE:
            child.config_error = self._error_text(child)
            self._say(f"{child.label} exited with a configuration error (exit code 2): {child.config_error}")
            return
        self._failed = True
        self._say(self._crash_line(child, code) + " (during shutdown)")

    def _summary(self) -> None:
        """The launch's summary lines: configuration errors, then one line over every node."""
        failed = [c for c in self._children if c.config_error is not None]
        if failed:
            by_error: dict[str, list[str]] = {}
            for c in failed:
                by_error.setdefault(c.config_error or "", []).append(c.label)
            parts = "; ".join(f"{', '.join(labels)}: {error}" for error, labels in by_error.items())
            self._say(f"configuration error in {len(failed)} node(s): {parts}")
        nodes = []
        for c in self._children:
            bits = []
            if c.respawns:
                bits.append(f"{c.respawns} respawn{'s' if c.respawns != 1 else ''}")
            if c.progress is not None:
                bits.append(_progress_text(c.progress))
            if c.config_error is not None:
                end = "configuration error"
            elif c.gave_up:
                end = f"given up ({c.last_exit})"
            elif c.last_code is None:
                end = "not started" if c.starts == 0 else "running"
            elif c.sent is not None and (self._stopped_cleanly(c, c.last_code) or c.last_code == -c.sent):
                end = "stopped"
            else:
                end = c.last_exit
            nodes.append(f"{c.label} {end}" + (f" ({', '.join(bits)})" if bits else ""))
        total = sum(c.respawns for c in self._children)
        self._say(f"summary: {total} respawn(s); " + "; ".join(nodes))


def _progress_text(p: Mapping[str, object]) -> str:
    done, total, unit = p.get("progress"), p.get("total"), p.get("unit") or "done"
    return f"{done} of {total} {unit}" if total is not None else f"{done} {unit}"
