"""``sagtwin launch``: start the twin's node graph from a ROS 2 XML launch file, without ``ros2``.

- :mod:`~sagtwin_ros.launcher.launch_file` reads the launch file (a strict, ROS-free subset of the
  ROS 2 XML format; the same file works with ``ros2 launch`` on a full install) into
  :class:`~sagtwin_ros.launcher.launch_file.NodeSpec` objects;
- :mod:`~sagtwin_ros.launcher.supervisor` runs each node as its own process and supervises it
  (output prefixing, crash reports, configuration errors, respawn with backoff, on_exit=shutdown,
  the stall watchdog, SIGINT/SIGTERM/SIGKILL shutdown, the exit status);
- :mod:`~sagtwin_ros.launcher.lifeline` ties every node process to its launcher (no orphan after
  a SIGKILL of the launcher) and carries the nodes' ``ready``/progress messages;
- :mod:`~sagtwin_ros.launcher.cleanup` keeps the record of a launch's processes and cleans up
  after a launch that was killed (leftover nodes, unfinished bags);
- :mod:`~sagtwin_ros.launcher.composed` runs all nodes in one process on one executor;
- :mod:`~sagtwin_ros.launcher.fleet` runs a fleet of mills (``--fleet FILE``), each under its
  namespace, their nodes composed in a few processes.

:func:`run_launch` ties them together. Launch arguments that the launcher itself reads when the
file declares them (:data:`SUPERVISION_ARGUMENTS`): ``respawn_max_delay``, ``respawn_reset_after``,
``respawn_max_tries``, ``stall_timeout``, and ``bag_dir`` (where the launch keeps its record and
looks for the unfinished bags of earlier runs). A ``ros2 launch`` of the same file ignores them.
"""

from __future__ import annotations

import math
import os
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any, TextIO

from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.launcher.launch_file import (
    LaunchArgument,
    NodeSpec,
    find_package_share,
    list_launch_arguments,
    parse_launch,
    parse_launch_arguments,
    parse_launch_file,
    render_param_value,
)

__all__ = [
    "DEFAULT_LAUNCH_FILE",
    "LaunchArgument",
    "NodeSpec",
    "SUPERVISION_ARGUMENTS",
    "default_launch_file",
    "list_launch_arguments",
    "parse_launch",
    "parse_launch_arguments",
    "parse_launch_file",
    "render_param_value",
    "run_launch",
]

#: The project's launch file, relative to the sagtwin_ros share directory (or the checkout).
DEFAULT_LAUNCH_FILE = "launch/sagtwin.launch.xml"


#: Launch arguments the launcher reads (when the file declares them): name -> meaning.
SUPERVISION_ARGUMENTS: dict[str, str] = {
    "respawn_max_delay": "s, the respawn delay doubles per consecutive crash up to this",
    "respawn_reset_after": "s, a node that ran this long before it exited starts its backoff again",
    "respawn_max_tries": "consecutive respawns before the launch gives up (0 = never)",
    "stall_timeout": "s, end the launch when the progress a node reports stops for this long (0 = off)",
}


def default_launch_file() -> Path:
    """``$(find-pkg-share sagtwin_ros)/launch/sagtwin.launch.xml``."""
    return find_package_share("sagtwin_ros") / DEFAULT_LAUNCH_FILE


def _number(values: Mapping[str, str], name: str, kind: type, default: float) -> float:
    text = values.get(name)
    if text is None or text.strip() == "":
        return default
    try:
        value = kind(float(text)) if kind is float else int(text)
    except ValueError:
        what = "an integer" if kind is int else "a number"
        raise SagtwinError(f"launch argument {name}:={text!r} is not {what}") from None
    if not (value >= 0 and math.isfinite(value)):
        raise SagtwinError(f"launch argument {name}:={text!r} must be a finite number >= 0")
    return value


def supervision_settings(values: Mapping[str, str]) -> dict[str, Any]:
    """``{"respawn": RespawnPolicy, "stall_timeout_s": float}`` from the launch configurations."""
    from sagtwin_ros.launcher.supervisor import RespawnPolicy

    default = RespawnPolicy()
    policy = RespawnPolicy(
        max_delay_s=_number(values, "respawn_max_delay", float, default.max_delay_s),
        reset_after_s=_number(values, "respawn_reset_after", float, default.reset_after_s),
        max_tries=int(_number(values, "respawn_max_tries", int, default.max_tries)),
    )
    return {"respawn": policy, "stall_timeout_s": _number(values, "stall_timeout", float, 0.0)}


def run_launch(
    launch_path: str | os.PathLike[str] | None = None,
    launch_args: Mapping[str, str] | None = None,
    composed: bool = False,
    *,
    log_dir: str | os.PathLike[str] | None = None,
    registry: Mapping[str, str] | None = None,
    env: Mapping[str, str] | None = None,
    out: TextIO | None = None,
    install_signal_handlers: bool = True,
    run_dir: str | os.PathLike[str] | None = None,
    clean_previous: bool = True,
    executor: str = "multi_threaded",
) -> int:
    """Parse a launch file and run its nodes; return the launch's exit status.

    The status is that of :meth:`~sagtwin_ros.launcher.supervisor.Supervisor.run`: 0 completed
    (or stopped by SIGTERM), 1 a node failed, 2 a node's configuration error, 3 no progress (stall
    watchdog), 130 stopped by SIGINT.

    Parameters
    ----------
    launch_path:
        The XML launch file (default :func:`default_launch_file`).
    launch_args:
        ``name -> value`` for the file's ``<arg>``s (like ``ros2 launch f.xml name:=value``).
    composed:
        All nodes in this process on one executor instead of one process per node.
    executor:
        ``composed``: its executor, ``multi_threaded`` or ``events``
        (:class:`~sagtwin_ros.launcher.composed.ComposedLaunch`).
    log_dir:
        Separate processes only: also write each node's output to ``<log_dir>/<name>.log``.
    registry:
        Extra ``exec -> "module:Class"`` entries over :data:`sagtwin_ros.nodes.NODES`.
    env:
        Environment for ``$(env ...)`` and for the child processes (default ``os.environ``).
    out:
        Where the launcher's lines go (default ``sys.stdout``).
    run_dir:
        Where the launch keeps the record of its node processes and where it looks for what an
        earlier, killed launch left (default: the ``bag_dir`` launch configuration, if the file
        has one; ``None`` there = neither).
    clean_previous:
        Before starting: stop the leftover nodes of dead launches recorded in ``run_dir`` and
        recover the unfinished bags there (:func:`~sagtwin_ros.launcher.cleanup.clean_previous_launches`).

    Raises
    ------
    SagtwinError
        For a bad launch file, unknown, missing or bad arguments, or a node that cannot be found.
    """
    from sagtwin_ros.launcher.bringup import managed_specs

    path = Path(launch_path) if launch_path is not None else default_launch_file()
    specs, values = parse_launch(path, launch_args, env=env)
    specs = managed_specs(specs)  # the launcher brings them up through their transitions
    settings = supervision_settings(values)
    if run_dir is None and values.get("bag_dir"):
        run_dir = Path(values["bag_dir"]).expanduser().resolve()
    stream = out if out is not None else sys.stdout
    mode = f"composed in one process ({executor} executor)" if composed else "one process per node"
    stream.write(f"[launch] {path}: {len(specs)} node(s), {mode}\n")
    stream.flush()
    if not specs:
        return 0

    def say(text: str) -> None:
        stream.write(f"[launch] {text}\n")
        stream.flush()

    if run_dir is not None and clean_previous:
        from sagtwin_ros.launcher.cleanup import clean_previous_launches

        clean_previous_launches(run_dir, say, env=env)
    if composed:
        from sagtwin_ros.launcher.composed import ComposedLaunch

        status = ComposedLaunch(
            specs, registry=registry, out=out, stall_timeout_s=settings["stall_timeout_s"], executor=executor
        ).run(install_signal_handlers=install_signal_handlers)
    else:
        from sagtwin_ros.launcher.bringup import LifecycleManager
        from sagtwin_ros.launcher.supervisor import Supervisor, unique_labels

        manager = LifecycleManager(
            specs,
            unique_labels(specs),
            env if env is not None else os.environ,
            say,
            remote_wait=values.get("role", "all") != "all",
        )
        supervisor = Supervisor(
            specs,
            env=env,
            log_dir=log_dir,
            registry=registry,
            out=out,
            run_dir=run_dir,
            launch_file=str(path),
            on_event=manager.on_event,
            on_status=manager.on_status,
            **settings,
        )
        manager.start()
        try:
            status = supervisor.run(install_signal_handlers=install_signal_handlers)
        finally:
            manager.stop()
    if run_dir is not None:  # a recorder that died at the end (not respawned) left its bag unfinished
        from sagtwin_ros.launcher.cleanup import recover_abandoned_bags

        recover_abandoned_bags(run_dir, say, origin="this run's recorder")
    return status
