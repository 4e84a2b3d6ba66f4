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
