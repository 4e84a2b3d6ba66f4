"""The lifeline between ``sagtwin launch`` and each node process it starts (ROS-free, Linux first).

A node of a launch must never outlive its launcher (a SIGKILLed launcher used to leave every node
running and the recorder's ``.active`` bag growing forever). Three mechanisms, each enough alone:

1. ``PR_SET_PDEATHSIG``: the launcher starts every child through :func:`parent_death_command`, so
   the kernel sends the child SIGTERM when the launcher's process (strictly: the launcher
   *thread* that started it, which is the one supervising it) dies. Works for any executable.
2. The lifeline pipe: the launcher creates one pipe per child and keeps its read end; the child
   gets the write end as file descriptor ``$SAGTWIN_LAUNCH_FD``. When the launcher dies, the
   kernel closes the read end and :func:`poll` on the write end reports ``POLLERR`` at once: no
   PID is involved, so nothing can be fooled by a recycled PID. :func:`watch_launcher` (called by
   every node entry point) watches it in a daemon thread.
3. A parent-PID watch in the same thread, as a fallback: if the process's parent is no longer
   ``$SAGTWIN_LAUNCHER_PID`` the launcher is gone. (The variables are removed from the node's
   environment once read: processes the node starts are not nodes of the launch.)

When the launcher is gone, the watch sends SIGTERM to its own process, which every node handles as
a clean stop (the recorder finishes its bag), and if the process is still alive ``grace_s`` later
it exits hard (:func:`os._exit`).

The same pipe carries the child's status lines to the launcher (:func:`notify`, one JSON object
per line, never blocking the node): ``{"ready": true}`` once the node is built (so a launch knows
which nodes are still starting) and ``{"progress": done, "total": n, "running": bool,
"interval_s": s}`` from a node whose work can be counted (the launcher's stall watchdog).

The launcher also tells the child which start of the node it is (``$SAGTWIN_LAUNCH_START``,
1 = first) and how the previous process ended (``$SAGTWIN_LAUNCH_LAST_EXIT``): see
:func:`start_info`.

Checkpoints: a node may tell the launcher where its work stands (:func:`checkpoint`, e.g. the stamp
of the last instant whose outputs it published). The launcher keeps the last checkpoint of each
node and hands it to the node's next process when it respawns it (``$SAGTWIN_LAUNCH_CHECKPOINT``,
JSON; :func:`start_info` ``["checkpoint"]``), so that a respawned node resumes where the dead one
stopped and publishes neither an instant twice nor a gap (it rebuilds its state from the history
its peers keep: :data:`sagtwin_ros.nodes.common.QOS_STREAM`). The launcher is the right keeper: it
outlives every node, and the checkpoint of a process killed by SIGKILL is the last one it sent.
"""

from __future__ import annotations

import errno
import json
import os
import select
import shutil
import signal
import stat
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

ENV_FD = "SAGTWIN_LAUNCH_FD"  #: file descriptor of the lifeline pipe's write end (child side)
ENV_PID = "SAGTWIN_LAUNCHER_PID"  #: PID of the launcher process
ENV_START = "SAGTWIN_LAUNCH_START"  #: which start of this node this process is (1 = first)
ENV_LAST_EXIT = "SAGTWIN_LAUNCH_LAST_EXIT"  #: how the previous process of this node ended
ENV_CHECKPOINT = "SAGTWIN_LAUNCH_CHECKPOINT"  #: the last checkpoint of the previous process (JSON)

#: A node still running this long (s) after the SIGTERM the watch sent itself exits hard.
DEFAULT_GRACE_S = 20.0
_PR_SET_PDEATHSIG = 1
_WATCH_PERIOD_S = 0.5


#: The wrapper script that sets the death signal and execs the node (see its docstring).
PARENT_DEATH_SCRIPT = Path(__file__).with_name("parent_death.py")


def parent_death_command(
    cmd: Sequence[str], parent_pid: int, sig: int = signal.SIGTERM, path: str | None = None
) -> list[str]:
    """``cmd`` wrapped so that the kernel sends ``sig`` to it when ``parent_pid`` dies (Linux).

    The wrapper (:mod:`sagtwin_ros.launcher.parent_death`, run by this interpreter with ``-I -S``)
    sets ``PR_SET_PDEATHSIG``, exits with status 1 if the parent is already gone, resets SIGINT to
    its default and execs the command, so the PID :class:`subprocess.Popen` returns is the
    node's. Where ``prctl`` is not available the lifeline pipe alone stops the children.

    The executable is resolved here, on ``path`` (the child's ``PATH``; ``None``: this process's):
    a command that does not exist raises :class:`FileNotFoundError` in the caller, as
    :class:`subprocess.Popen` would, instead of a wrapper exiting with status 127.
    """
    if not cmd:
        raise ValueError("empty command")
    executable = shutil.which(cmd[0], path=path) if os.sep not in cmd[0] else cmd[0]
    if executable is None or not os.access(executable, os.X_OK) or os.path.isdir(executable):
        raise FileNotFoundError(errno.ENOENT, os.strerror(errno.ENOENT), cmd[0])
    wrapper = [sys.executable, "-I", "-S", str(PARENT_DEATH_SCRIPT), str(parent_pid), str(int(sig))]
    return [*wrapper, executable, *cmd]


def process_start_ticks(pid: int) -> int | None:
    """Start time of process ``pid`` in clock ticks after boot (``/proc/<pid>/stat`` field 22).

    ``None`` if there is no such process (or no ``/proc``). Together with the PID it identifies a
    process for good: a recycled PID has a later start time.
    """
    try:
        with open(f"/proc/{int(pid)}/stat", "rb") as f:
            data = f.read()
    except OSError:
        return None
    # "pid (comm) state ppid ...": comm may hold spaces and parentheses; fields follow the last ')'
    fields = data[data.rfind(b")") + 2 :].split()
    try:
        if fields[0] == b"Z":  # a zombie has ended; only its exit status is left
            return None
        return int(fields[19])
    except (IndexError, ValueError):
        return None


def same_process(pid: int, start_ticks: int | None) -> bool:
    """True if ``pid`` is alive and is the process that started at ``start_ticks``."""
    if start_ticks is None:
        return False
    return process_start_ticks(pid) == start_ticks


def child_env(
    base: Mapping[str, str], fd: int, start: int, last_exit: str, checkpoint: Mapping[str, Any] | None = None
) -> dict[str, str]:
    """The environment of a launched child: ``base`` plus the lifeline variables (and the last
    checkpoint of the node's previous process, if it sent one)."""
    env = dict(base)
    env[ENV_FD] = str(fd)
    env[ENV_PID] = str(os.getpid())
    env[ENV_START] = str(int(start))
    env[ENV_LAST_EXIT] = last_exit
    env.pop(ENV_CHECKPOINT, None)
    if checkpoint:
        env[ENV_CHECKPOINT] = json.dumps(dict(checkpoint), separators=(",", ":"), default=str)
    return env


# ---------------------------------------------------------------------------------------------
# Child side

_lock = threading.Lock()
_watch: threading.Thread | None = None
_fd: int | None = None
_fd_checked = False
_gone = threading.Event()
_local_sink: Callable[[dict[str, Any]], None] | None = None


_launcher_pid: int | None = None


def _lifeline_fd() -> int | None:
    """The lifeline write end given by the launcher (non-blocking), or ``None``.

    Read once; the variables are then removed from ``os.environ`` and the descriptor made
    non-inheritable, so that a process the node starts in turn is not taken for a node of the
    launch (it would otherwise write status lines into whatever file has that number).
    """
    global _fd, _fd_checked, _launcher_pid
    if _fd_checked:
        return _fd
    with _lock:
        if not _fd_checked:
            _fd_checked = True
            text = os.environ.pop(ENV_FD, "")
            try:
                _launcher_pid = int(os.environ.pop(ENV_PID, ""))
            except ValueError:
                _launcher_pid = None
            try:
                fd = int(text)
                if not stat.S_ISFIFO(os.fstat(fd).st_mode):
                    raise ValueError(f"fd {fd} is not a pipe")
                os.set_blocking(fd, False)
                os.set_inheritable(fd, False)
            except (ValueError, OSError):
                fd = None
            _fd = fd
    return _fd


def launcher_gone() -> bool:
    """True once the watch has seen the launcher die (this process is then stopping)."""
    return _gone.is_set()


def _stop_self(why: str, grace_s: float) -> None:
    if _gone.is_set():
        return
    _gone.set()
    name = os.path.basename(sys.argv[0]) if sys.argv and sys.argv[0] not in ("", "-c") else "node"
    print(f"{name}: {why}: stopping (pid {os.getpid()})", file=sys.stderr, flush=True)
    try:
        os.kill(os.getpid(), signal.SIGTERM)  # the node's own clean stop (the recorder finishes its bag)
    except OSError:
        pass
    deadline = time.monotonic() + grace_s
    while time.monotonic() < deadline:
        time.sleep(0.1)
    print(
        f"{name}: still running {grace_s:g} s after the launcher died: exiting", file=sys.stderr, flush=True
    )
    os._exit(1)


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # EPERM: it exists
        return True
    return True


def _watch_loop(fd: int | None, launcher_pid: int | None, direct: bool, grace_s: float) -> None:
    poller = None
    if fd is not None:
        poller = select.poll()
        poller.register(fd, 0)  # POLLERR / POLLHUP / POLLNVAL are always reported
    while True:
        if launcher_pid is not None:
            if direct and os.getppid() != launcher_pid:
                _stop_self(
                    f"the launcher (pid {launcher_pid}) is gone (this process has a new parent)", grace_s
                )
                return
            if not direct and not _pid_alive(launcher_pid):
                _stop_self(f"the launcher (pid {launcher_pid}) is gone", grace_s)
                return
        if poller is not None:
            try:
                events = poller.poll(_WATCH_PERIOD_S * 1000)
            except InterruptedError:
                events = []
            if events:
                _stop_self("the launcher is gone (its end of the lifeline pipe closed)", grace_s)
                return
        else:
            time.sleep(_WATCH_PERIOD_S)


def watch_launcher(grace_s: float = DEFAULT_GRACE_S) -> bool:
    """Stop this process when the launcher that started it dies (idempotent; returns True if on).

    Does nothing (returns False) when the process was not started by ``sagtwin launch`` (no
    ``$SAGTWIN_LAUNCH_FD`` / ``$SAGTWIN_LAUNCHER_PID``), e.g. under ``ros2 launch`` or by hand.
    The parent-PID check applies when the launcher is this process's parent; otherwise (a
    wrapper in between) the launcher's PID is checked for life. If the launcher is already gone
    when this is called, the stop starts at once.
    """
    global _watch
    fd = _lifeline_fd()
    launcher_pid = _launcher_pid
    if fd is None and launcher_pid is None:
        return False
    direct = launcher_pid is not None and os.getppid() == launcher_pid
    with _lock:
        if _watch is None:
            _watch = threading.Thread(
                target=_watch_loop,
                args=(fd, launcher_pid, direct, grace_s),
                name="launcher-watch",
                daemon=True,
            )
            _watch.start()
    return True


def set_local_sink(sink: Callable[[dict[str, Any]], None] | None) -> None:
    """Deliver :func:`notify` messages to ``sink`` in this process (composed launches)."""
    global _local_sink
    _local_sink = sink


def notify(**fields: Any) -> bool:
    """Send one status message to the launcher; never blocks, never raises.

    Returns False when there is no launcher to tell or the message could not be written (the
    launcher is not reading: the message is dropped, a later one replaces it).
    """
    sink = _local_sink
    if sink is not None:
        try:
            sink(dict(fields))
        except Exception:  # noqa: BLE001 - a status message must never break a node
            return False
        return True
    fd = _lifeline_fd()
    if fd is None:
        return False
    data = (json.dumps(fields, separators=(",", ":"), default=str) + "\n").encode("utf-8")
    if len(data) > select.PIPE_BUF:  # a longer write would not be atomic
        return False
    try:
        return os.write(fd, data) == len(data)
    except OSError:  # EAGAIN: the launcher is behind; EPIPE: it is gone (the watch handles that)
        return False


def checkpoint(**fields: Any) -> bool:
    """Tell the launcher where this node's work stands (see the module docstring); never blocks.

    The fields (JSON-able; the whole line must stay under ``PIPE_BUF``, 4 KiB) replace the node's
    previous checkpoint. Returns False when no launcher listens or the line could not be written
    (a later checkpoint replaces it).
    """
    return notify(checkpoint=fields)


def start_info() -> dict[str, Any]:
    """``{"start": n, "respawns": n - 1, "last_exit": text, "checkpoint": dict}`` of this process.

    ``start`` is 1 when the process was not started by ``sagtwin launch``; ``checkpoint`` is the
    last :func:`checkpoint` the node's previous process sent (``{}`` for none: a first start, or a
    process that died before it had anything to tell).
    """
    try:
        start = max(1, int(os.environ.get(ENV_START, "1")))
    except ValueError:
        start = 1
    try:
        cp = json.loads(os.environ.get(ENV_CHECKPOINT, "") or "{}")
    except ValueError:
        cp = {}
    return {
        "start": start,
        "respawns": start - 1,
        "last_exit": os.environ.get(ENV_LAST_EXIT, ""),
        "checkpoint": cp if isinstance(cp, dict) and start > 1 else {},
    }


def parse_status_line(line: bytes) -> dict[str, Any] | None:
    """One status message read by the launcher (``None`` for anything that is not a JSON object)."""
    try:
        value = json.loads(line.decode("utf-8", errors="replace"))
    except ValueError:
        return None
    return value if isinstance(value, dict) else None
