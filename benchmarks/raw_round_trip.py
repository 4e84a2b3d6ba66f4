"""The raw rclpy round trip between two processes: the baseline of the graph's per-hop latency.

A ping process publishes a ``sagtwin_msgs/Setpoints`` (the graph's own message of one hop) with the
graph's stream QoS (``nodes.common.QOS_STREAM``); an echo process sends it straight back on another
topic. One way = half the round trip. Nothing else runs in the two processes: what is left of a
graph hop beyond this is the nodes' own work and their executors.

Run alone: ``.venv/bin/python benchmarks/raw_round_trip.py [--n 2000]``; ``bench_graph.py`` runs it
in the same run as the graph and prints the ratio.
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import time

import numpy as np

PING, PONG = "/bench_rtt/ping", "/bench_rtt/pong"


def _echo() -> int:
    import rclpy
    from rclpy.executors import ExternalShutdownException

    from sagtwin_msgs.msg import Setpoints
    from sagtwin_ros.nodes.common import QOS_STREAM

    rclpy.init()
    node = rclpy.create_node("bench_rtt_echo")
    pub = node.create_publisher(Setpoints, PONG, QOS_STREAM)
    node.create_subscription(Setpoints, PING, pub.publish, QOS_STREAM)
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception:  # noqa: BLE001 - the signal shut the context down mid-wait
        if rclpy.ok():
            raise
    return 0


def one_way_ms(n: int = 2000, env: dict[str, str] | None = None) -> np.ndarray:
    """``n`` one-way latencies (half round trips), ms, after a 100-ping warm-up."""
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor

    from sagtwin_msgs.msg import Setpoints
    from sagtwin_ros.nodes.common import QOS_STREAM

    env = dict(os.environ if env is None else env)
    echo = subprocess.Popen([sys.executable, __file__, "--echo"], env=env)
    ctx = Context()
    rclpy.init(context=ctx, domain_id=int(env.get("ROS_DOMAIN_ID", "0") or 0))
    try:
        node = rclpy.create_node("bench_rtt_ping", context=ctx)
        ex = SingleThreadedExecutor(context=ctx)
        ex.add_node(node)
        got: list[int] = []
        pub = node.create_publisher(Setpoints, PING, QOS_STREAM)
        node.create_subscription(Setpoints, PONG, lambda m: got.append(time.perf_counter_ns()), QOS_STREAM)
        t_end = time.monotonic() + 60.0
        while pub.get_subscription_count() == 0 or node.count_publishers(PONG) == 0:
            if time.monotonic() > t_end:
                raise SystemExit("the echo process did not come up within 60 s")
            ex.spin_once(timeout_sec=0.05)
        out = []
        for i in range(n + 100):
            got.clear()
            msg = Setpoints(feed_sp_tph=float(i))
            t0 = time.perf_counter_ns()
            pub.publish(msg)
            t_give_up = time.monotonic() + 10.0
            while not got:
                if time.monotonic() > t_give_up:
                    raise SystemExit(f"ping {i}: no answer from the echo process within 10 s")
                ex.spin_once(timeout_sec=1.0)
            if i >= 100:
                out.append((got[0] - t0) / 2e6)
        return np.array(out)
    finally:
        echo.send_signal(signal.SIGINT)
        echo.wait(timeout=10)
        ctx.try_shutdown()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=2000, help="pings measured")
    ap.add_argument("--echo", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.echo:
        return _echo()
    os.environ.setdefault("ROS_DOMAIN_ID", "92")
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    ms = one_way_ms(a.n)
    print(
        f"raw rclpy one way (half round trip, {len(ms)} pings): p50 {np.percentile(ms, 50):.3f} ms, p99 "
        f"{np.percentile(ms, 99):.3f} ms"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
