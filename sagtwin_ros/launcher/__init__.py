"""``sagtwin launch``: start the twin's node graph from a ROS 2 XML launch file, without ``ros2``.

- :mod:`~sagtwin_ros.launcher.launch_file` reads the launch file (a strict, ROS-free subset of the
  ROS 2 XML format; the same file works with ``ros2 launch`` on a full install) into
  :class:`~sagtwin_ros.launcher.launch_file.NodeSpec` objects;
- :mod:`~sagtwin_ros.launcher.supervisor` runs each node as its own process and supervises it
  (output prefixing, crash reports, respawn, on_exit=shutdown, SIGINT/SIGTERM/SIGKILL shutdown);
- :mod:`~sagtwin_ros.launcher.composed` runs all nodes in one process on one executor.

:func:`run_launch` ties them together.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import TextIO

from sagtwin_ros.launcher.launch_file import (
    LaunchArgument,
    NodeSpec,
    find_package_share,
    list_launch_arguments,
    parse_launch_arguments,
    parse_launch_file,
    render_param_value,
)

__all__ = [
    "DEFAULT_LAUNCH_FILE",
    "LaunchArgument",
    "NodeSpec",
    "default_launch_file",
    "list_launch_arguments",
    "parse_launch_arguments",
    "parse_launch_file",
    "render_param_value",
    "run_launch",
]

#: The project's launch file, relative to the sagtwin_ros share directory (or the checkout).
DEFAULT_LAUNCH_FILE = "launch/sagtwin.launch.xml"


def default_launch_file() -> Path:
    """``$(find-pkg-share sagtwin_ros)/launch/sagtwin.launch.xml``."""
    return find_package_share("sagtwin_ros") / DEFAULT_LAUNCH_FILE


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
) -> int:
    """Parse a launch file and run its nodes; return the launch's exit status (0 or 1).

    Parameters
    ----------
    launch_path:
        The XML launch file (default :func:`default_launch_file`).
    launch_args:
        ``name -> value`` for the file's ``<arg>``s (like ``ros2 launch f.xml name:=value``).
    composed:
        All nodes in this process on one executor instead of one process per node.
    log_dir:
        Separate processes only: also write each node's output to ``<log_dir>/<name>.log``.
    registry:
        Extra ``exec -> "module:Class"`` entries over :data:`sagtwin_ros.nodes.NODES`.
    env:
        Environment for ``$(env ...)`` and for the child processes (default ``os.environ``).
    out:
        Where the launcher's lines go (default ``sys.stdout``).

    Raises
    ------
    SagtwinError
        For a bad launch file, unknown or missing arguments, or a node that cannot be found.
    """
    path = Path(launch_path) if launch_path is not None else default_launch_file()
    specs = parse_launch_file(path, launch_args, env=env)
    stream = out if out is not None else sys.stdout
    mode = "composed in one process" if composed else "one process per node"
    stream.write(f"[launch] {path}: {len(specs)} node(s), {mode}\n")
    stream.flush()
    if not specs:
        return 0
    if composed:
        from sagtwin_ros.launcher.composed import ComposedLaunch

        return ComposedLaunch(specs, registry=registry, out=out).run(
            install_signal_handlers=install_signal_handlers
        )
    from sagtwin_ros.launcher.supervisor import Supervisor

    supervisor = Supervisor(specs, env=env, log_dir=log_dir, registry=registry, out=out)
    return supervisor.run(install_signal_handlers=install_signal_handlers)
