"""Waiting in tests for something another thread or process does (no fixed sleeps)."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any


def wait_until(cond: Callable[[], Any], timeout: float, step: float = 0.05) -> bool:
    """Poll ``cond`` every ``step`` s until it is truthy or ``timeout`` s have passed; its last
    value as a bool (so a test asserts on it with its own message)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(step)
    return bool(cond())


def launch_and_kill(cmd: list[str], node: str, delay_s: float, limit_s: float = 300.0) -> tuple[str, bool]:
    """Run ``cmd`` (a ``sagtwin launch``), SIGKILL the process of ``node`` (by the PID the launcher
    printed: a process this test started) ``delay_s`` after the graph is up, and wait for the
    launch to end. Returns its whole output and whether the kill happened."""
    import os
    import re
    import signal
    import subprocess

    proc = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=os.environ.copy()
    )
    lines: list[str] = []
    pid = None
    killed = False
    try:
        assert proc.stdout is not None
        t0 = time.monotonic()
        for line in proc.stdout:
            lines.append(line)
            m = re.search(rf"started sag/{node} \(exec {node}, pid (\d+)\)", line)
            if m and pid is None:
                pid = int(m.group(1))
            if pid and not killed and "graph is up: publishing" in line:
                time.sleep(delay_s)
                os.kill(pid, signal.SIGKILL)
                killed = True
            if time.monotonic() - t0 > limit_s:
                break
        proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            proc.wait(timeout=30)
    return "".join(lines), killed
