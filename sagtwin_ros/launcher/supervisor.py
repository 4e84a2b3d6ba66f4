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
    last stderr lines. With ``respawn`` it is restarted after ``respawn_delay``, at most
    ``max_respawns_per_minute`` times in any 60 s; past that the launcher gives up on it (counted
    as a failure). A ``shutdown_on_exit`` node that exits ends the launch (it wins over
    ``respawn``); the launch also ends when no child is left running or waiting to respawn.
Shutdown
    On SIGINT/SIGTERM to the launcher (or :meth:`Supervisor.shutdown`): SIGINT to every child,
    wait up to ``sigint_timeout_s``, then SIGTERM, wait ``sigterm_timeout_s``, then SIGKILL. A
    second Ctrl-C skips to the next step at once.
Result
    :meth:`Supervisor.run` returns 0 when every child ended cleanly (exit 0, or by the SIGINT or
    SIGTERM the launcher sent), 1 when a non-respawning node crashed, a respawning one was given
    up on, or a child exited with an error during shutdown.
"""

from __future__ import annotations

import os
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
from sagtwin_ros.launcher.launch_file import NodeSpec

#: How many stderr lines of a crashed child are quoted in its crash report.
STDERR_TAIL_LINES = 3
_POLL_S = 0.05
_CLEAN_SHUTDOWN_CODES = {0, -signal.SIGINT, -signal.SIGTERM, 128 + signal.SIGINT, 128 + signal.SIGTERM}


@dataclass(frozen=True)
class SupervisorEvent:
    """Something that happened to a child (or to the launch, with ``name="launch"``).

    ``kind`` is one of ``started``, ``exited`` (``code`` is the return code: negative for a
    signal), ``respawned`` (new ``pid``), ``gave_up`` (respawn cap reached) and ``shutdown``
    (``detail`` gives the reason). ``time`` is :func:`time.monotonic`.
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
            code = f"import sys; from {module} import main; sys.exit(main())"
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
    """Book-keeping for one node: its process, output threads, stderr tail and respawns."""

    def __init__(self, spec: NodeSpec, label: str, cmd: list[str]) -> None:
        self.spec = spec
        self.label = label
        self.cmd = cmd
        self.proc: subprocess.Popen[bytes] | None = None
        self.threads: list[threading.Thread] = []
        self.tail: deque[str] = deque(maxlen=20)
        self.respawn_at: float | None = None
        self.respawns: deque[float] = deque()
        self.log: TextIO | None = None
        self.sent: int | None = None  # last signal the launcher sent

    @property
    def running(self) -> bool:
        return self.proc is not None and self.proc.returncode is None


class Supervisor:
    """Start, watch, respawn and stop one process per :class:`NodeSpec`.

    Parameters
    ----------
    specs:
        The nodes, e.g. from :func:`~sagtwin_ros.launcher.launch_file.parse_launch_file`.
    env:
        Environment of the children (default: ``os.environ`` when :meth:`run` starts). Pass the
        ``ROS_DOMAIN_ID`` etc. here; ``PYTHONUNBUFFERED=1`` is added unless set.
    log_dir:
        When given, each child's output is also appended to ``<log_dir>/<name>.log``.
    registry:
        Extra ``exec -> "module:Class"`` entries (over :data:`sagtwin_ros.nodes.NODES`) for the
        ``python -c`` fallback.
    commands:
        Explicit ``exec -> argv prefix`` overrides (the node's ``--ros-args`` are appended).
    sigint_timeout_s, sigterm_timeout_s:
        Shutdown escalation delays.
    max_respawns_per_minute:
        Respawn cap per node over any 60-s window.
    on_event:
        Called (from the :meth:`run` thread) with every :class:`SupervisorEvent`; they are also
        appended to :attr:`events`.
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
        max_respawns_per_minute: int = 5,
        on_event: Callable[[SupervisorEvent], None] | None = None,
        out: TextIO | None = None,
    ) -> None:
        self.specs = list(specs)
        self.env = dict(env) if env is not None else None
        self.log_dir = Path(log_dir) if log_dir is not None else None
        self.sigint_timeout_s = sigint_timeout_s
        self.sigterm_timeout_s = sigterm_timeout_s
        self.max_respawns_per_minute = max_respawns_per_minute
        self.on_event = on_event
        self.out = out
        self.events: list[SupervisorEvent] = []
        self._out_lock = threading.Lock()
        self._stop_requests = 0
        self._stop_reason = ""
        self._failed = False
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

    def run(self, *, install_signal_handlers: bool = True) -> int:
        """Start every child, supervise until the launch ends, stop the rest; return 0 or 1.

        Signal handlers for SIGINT and SIGTERM are installed (and restored afterwards) only when
        called from the main thread and ``install_signal_handlers`` is true.
        """
        handlers = {}
        if install_signal_handlers and threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                handlers[sig] = signal.signal(sig, self._on_signal)
        try:
            if self.log_dir is not None:
                self.log_dir.mkdir(parents=True, exist_ok=True)
            for child in self._children:
                if self._stop_requests:
                    break
                self._start(child, "started")
            self._supervise()
        finally:
            try:
                self._stop_all()  # also on an unexpected error: never leave children behind
            finally:
                for sig, handler in handlers.items():
                    signal.signal(sig, handler)
                for child in self._children:
                    self._close_log(child)
        status = 1 if self._failed else 0
        self._say(f"launch ended ({self._stop_reason or 'stopped'}); exit status {status}")
        return status

    # ----------------------------------------------------------------- internals

    def _on_signal(self, signum: int, frame: object) -> None:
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
        if self.log_dir is not None and child.log is None:
            child.log = open(self.log_dir / f"{child.label.replace('/', '.')}.log", "a", encoding="utf-8")
        try:
            proc = subprocess.Popen(
                child.cmd,
                stdin=subprocess.DEVNULL,
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                env=self._child_env(),
                start_new_session=True,
            )
        except OSError as exc:
            self._say(f"{child.label} could not start {child.cmd[0]}: {exc.strerror or exc}")
            self._failed = True
            child.proc = None
            self._emit(SupervisorEvent("exited", child.label, code=127, detail=str(exc)))
            return
        child.proc = proc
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
        self._emit(SupervisorEvent("exited", child.label, pid=child.proc.pid, code=code))
        return code

    def _crash_line(self, child: _Child, code: int) -> str:
        meaningful = [line.strip()[:200] for line in child.tail if line.strip(" \t^~")]
        tail = " | ".join(meaningful[-STDERR_TAIL_LINES:])
        pid = child.proc.pid if child.proc is not None else "?"
        text = f"{child.label} (pid {pid}) crashed: {describe_exit(code)}"
        return text + (f"; last stderr: {tail}" if tail else "; no stderr output")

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
                    child.respawns.append(now)
                    self._start(child, "respawned")
            if not any(c.running or c.respawn_at is not None for c in self._children):
                self.shutdown("all nodes have exited")
                return
            time.sleep(_POLL_S)

    def _exited(self, child: _Child, code: int, now: float) -> None:
        spec = child.spec
        if code != 0:
            self._say(self._crash_line(child, code))
        if spec.shutdown_on_exit:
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
        while child.respawns and now - child.respawns[0] > 60.0:
            child.respawns.popleft()
        if len(child.respawns) >= self.max_respawns_per_minute:
            self._failed = True
            self._say(
                f"{child.label} exited {len(child.respawns) + 1} times within a minute "
                f"(cap {self.max_respawns_per_minute} respawns/min); giving up on it"
            )
            self._emit(SupervisorEvent("gave_up", child.label, code=code))
            return
        child.respawn_at = now + spec.respawn_delay_s
        self._say(
            f"{child.label} will respawn in {spec.respawn_delay_s:g} s "
            f"(respawn {len(child.respawns) + 1} in the last minute)"
        )

    def _stop_all(self) -> None:
        """SIGINT, then SIGTERM, then SIGKILL to every child still running, by PID."""
        for child in self._children:
            child.respawn_at = None
        reason = self._stop_reason or "stopping"
        self._emit(SupervisorEvent("shutdown", "launch", detail=reason))
        stages = (
            (signal.SIGINT, self.sigint_timeout_s),
            (signal.SIGTERM, self.sigterm_timeout_s),
            (signal.SIGKILL, 5.0),
        )
        announced = False
        for sig, timeout in stages:
            running = [c for c in self._children if c.running]
            if not running:
                break
            if not announced:
                self._say(f"{reason}: stopping {len(running)} node(s)")
                announced = True
            for child in running:
                if sig != signal.SIGINT:
                    self._say(f"{child.label} still running; sending {sig.name}")
                self._signal(child, sig)
            deadline = time.monotonic() + timeout
            requests = self._stop_requests
            while time.monotonic() < deadline and any(c.running for c in self._children):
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

    def _reap_stopping(self, child: _Child) -> None:
        code = self._reap(child)
        if code is None:
            return
        if code in _CLEAN_SHUTDOWN_CODES:
            return
        if code == -signal.SIGKILL and child.sent == signal.SIGKILL:
            return  # already reported as an escalation
        self._failed = True
        self._say(self._crash_line(child, code) + " (during shutdown)")
