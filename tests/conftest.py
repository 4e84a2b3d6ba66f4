"""Session-wide test set-up: keep every ROS graph of the test run local and isolated.

This file is imported by pytest before any test module, so the environment below is in place
before any test imports rclpy:

- ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``: Fast DDS discovery stays on this host (loopback and
  shared memory) instead of multicasting on the machine's other interfaces.
- ``AMENT_PREFIX_PATH``: the PyPI wheels do not set it; without it interface lookup through the
  ament index fails. Defaults to ``sys.prefix`` (the venv, where ``make interfaces`` installs
  ``sagtwin_msgs``); an existing value is kept.

ROS domain per test module
--------------------------
Each test module runs in its own ``ROS_DOMAIN_ID``, derived deterministically from the module
name: ``100 + crc32(module_name) % 101``, i.e. a value in 100..200 that is the same on every run and
every machine (``hash()`` is salted per process, CRC-32 is not). The autouse, module-scoped
fixture :func:`ros_domain_id` writes it to ``os.environ`` before the module's first test runs;
rclpy reads ``ROS_DOMAIN_ID`` when a :class:`rclpy.context.Context` is initialised, so contexts
created in the module's tests or in module/function-scoped fixtures land in that domain. (A
session-scoped fixture that initialises rclpy would run before it: don't write one.) Two modules
may share a domain by chance; that is harmless since modules run one after the other, and tests
also use topic names that include the process id.
"""

from __future__ import annotations

import os
import sys
import zlib

import pytest

os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ.setdefault("AMENT_PREFIX_PATH", sys.prefix)

DOMAIN_ID_MIN = 100
DOMAIN_ID_MAX = 200


def domain_id_for(module_name: str) -> int:
    """Deterministic ROS domain id in ``DOMAIN_ID_MIN..DOMAIN_ID_MAX`` for a test module name."""
    span = DOMAIN_ID_MAX - DOMAIN_ID_MIN + 1
    return DOMAIN_ID_MIN + zlib.crc32(module_name.encode("utf-8")) % span


@pytest.fixture(scope="module", autouse=True)
def ros_domain_id(request: pytest.FixtureRequest):
    """Set ``ROS_DOMAIN_ID`` for the current test module (restored afterwards); yields the id."""
    domain = domain_id_for(request.module.__name__)
    previous = os.environ.get("ROS_DOMAIN_ID")
    os.environ["ROS_DOMAIN_ID"] = str(domain)
    try:
        yield domain
    finally:
        if previous is None:
            os.environ.pop("ROS_DOMAIN_ID", None)
        else:
            os.environ["ROS_DOMAIN_ID"] = previous
