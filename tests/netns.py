"""Two "hosts" on this machine for the split-graph tests: two network namespaces joined by a veth
pair, each with its loopback and one address of a private /24, created and deleted by the test.

The DDS of each side is made to use the link only: ``ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET``
(multicast discovery on the veth's subnet, nothing else exists in a namespace) and
``FASTDDS_BUILTIN_TRANSPORTS=UDPv4`` (Fast DDS would otherwise use shared memory between
processes of one machine, past the link, and a link fault would not be one).
"""

from __future__ import annotations

import os
import shutil
import subprocess
from collections.abc import Mapping
from dataclasses import dataclass


@dataclass
class Hosts:
    """The two namespaces (``edge``, ``compute``), their veth ends and addresses."""

    edge: str
    compute: str
    edge_if: str
    compute_if: str
    edge_ip: str
    compute_ip: str

    def env(self, base: Mapping[str, str]) -> dict[str, str]:
        """The environment of a process in either namespace."""
        env = dict(base)
        env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "SUBNET"
        env["FASTDDS_BUILTIN_TRANSPORTS"] = "UDPv4"
        env.pop("ROS_STATIC_PEERS", None)
        return env

    def command(self, side: str, cmd: list[str]) -> list[str]:
        """``cmd`` run inside the namespace of ``side`` (``edge`` or ``compute``)."""
        return ["ip", "netns", "exec", getattr(self, side), *cmd]

    def link(self, up: bool) -> None:
        """Take the link down (both ends) or up again."""
        state = "up" if up else "down"
        _ip("-n", self.edge, "link", "set", self.edge_if, state)
        _ip("-n", self.compute, "link", "set", self.compute_if, state)
        if up:  # a link set down loses its routes: the multicast one again
            for ns, dev in ((self.edge, self.edge_if), (self.compute, self.compute_if)):
                _ip("-n", ns, "route", "replace", "224.0.0.0/4", "dev", dev)


def _ip(*args: str) -> None:
    run = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30)
    if run.returncode != 0:
        raise OSError(f"ip {' '.join(args)}: {run.stderr.strip() or run.returncode}")


def cannot_make_hosts() -> str:
    """Why this process cannot make network namespaces ("" when it can)."""
    if shutil.which("ip") is None:
        return "the 'ip' command (iproute2) is not installed"
    if os.geteuid() != 0:
        return "creating network namespaces needs root (CI runs as root)"
    return ""


def make_hosts(tag: str) -> Hosts:
    """Create the pair (names from ``tag`` and this PID, a 10.x.y.0/24 of their own)."""
    pid = os.getpid()
    h = Hosts(
        edge=f"sagtwin_{tag}_edge_{pid}",
        compute=f"sagtwin_{tag}_compute_{pid}",
        edge_if=f"st{pid % 100000}e",
        compute_if=f"st{pid % 100000}c",
        edge_ip=f"10.{200 + pid % 50}.{pid // 50 % 250}.1",
        compute_ip=f"10.{200 + pid % 50}.{pid // 50 % 250}.2",
    )
    try:
        for ns in (h.edge, h.compute):
            _ip("netns", "add", ns)
            _ip("-n", ns, "link", "set", "lo", "up")
        _ip("link", "add", h.edge_if, "type", "veth", "peer", "name", h.compute_if)
        for ns, dev, ip in ((h.edge, h.edge_if, h.edge_ip), (h.compute, h.compute_if, h.compute_ip)):
            _ip("link", "set", dev, "netns", ns)
            _ip("-n", ns, "addr", "add", f"{ip}/24", "dev", dev)
            _ip("-n", ns, "link", "set", dev, "up")
            _ip("-n", ns, "route", "add", "224.0.0.0/4", "dev", dev)
    except OSError:
        delete_hosts(h)
        raise
    return h


def delete_hosts(h: Hosts) -> None:
    """Delete both namespaces (their veth ends go with them); never raises."""
    for ns in (h.edge, h.compute):
        subprocess.run(["ip", "netns", "del", ns], capture_output=True, timeout=30)
    subprocess.run(["ip", "link", "del", h.edge_if], capture_output=True, timeout=30)
