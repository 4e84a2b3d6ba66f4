"""Console entry points of the nodes, light enough to install the signal handlers first.

A node's module imports numpy, scipy, torch and rclpy, which takes seconds; a launcher that stops
the graph meanwhile (SIGINT / SIGTERM) must not make a half-started node print a traceback. These
functions set quiet handlers and, under ``sagtwin launch``, start the watch that stops the process
if the launcher dies (:func:`sagtwin_ros.launcher.lifeline.watch_launcher`: the launcher may die
during these seconds too), then import the node module and run its ``main``; from ``rclpy.init``
on, the node's own handling (``common.spin_node``) takes over.
"""

from __future__ import annotations

import importlib
import signal
from functools import partial
from typing import Any


def _leave(*_: Any) -> None:
    raise SystemExit(0)


def _run(module: str) -> int:
    signal.signal(signal.SIGINT, _leave)
    signal.signal(signal.SIGTERM, _leave)
    from sagtwin_ros.launcher.lifeline import watch_launcher

    watch_launcher()
    return int(importlib.import_module(f"sagtwin_ros.nodes.{module}").main())


expert = partial(_run, "expert")
regulatory = partial(_run, "regulatory")
narx_plant = partial(_run, "narx_plant")
expert_simulation = partial(_run, "expert_simulation")
regulatory_simulation = partial(_run, "regulatory_simulation")
narx_plant_simulation = partial(_run, "narx_plant_simulation")
detector = partial(_run, "detector")
process = partial(_run, "process")
recorder = partial(_run, "recorder")
dcs_bridge = partial(_run, "dcs_bridge")
supervisor = partial(_run, "supervisor")
