"""Simulation mode's shared set-up of the three twin nodes (expert, regulatory, narx_plant).

In simulation mode the twin runs alone (what-if runs): each of the three nodes loads the same
model directory and starts from the same instant of the data set's test set, so that their hops
(:mod:`sagtwin_ros.online.simulation`) stay in step. The parameters that fix that start are declared here
once, for all three.
"""

from __future__ import annotations

from typing import Any

from rclpy.node import Node

from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.nodes import common as c


def declare_sim(node: Node) -> dict[str, Any]:
    """Parameters of simulation mode shared by the three twin nodes."""
    return {
        "dataset": c.declare(
            node, "dataset", "runs/default/dataset", "data set giving the initial history", read_only=True
        ),
        "start_index": c.declare(
            node,
            "start_index",
            -1,
            "instant of the test set to start from (-1: first possible)",
            read_only=True,
        ),
        "hours": c.declare(node, "hours", 24.0, "simulated hours (30-s steps)", read_only=True),
    }


def sim_setup(node: Node, model_dir: str, steps: int = 0) -> tuple[Any, Any, Any, int]:
    """``(tm, twin, SimStart, n_steps)`` of simulation mode from the node's parameters.

    ``steps``: forecast horizon N, instants (0: the model's).
    """
    from sagtwin_ros.online import sim_start
    from sagtwin_ros.twin.dataset import load_dataset
    from sagtwin_ros.twin.model_dir import load_model

    p = declare_sim(node)
    tm = load_model(model_dir)
    twin = tm.twin(steps=int(steps) or None)
    if not twin.closed_loop:
        raise SagtwinError(
            f"simulation mode runs the twin's closed loop, and this model has none: {tm.closed_loop_reason}"
        )
    _, test = load_dataset(p["dataset"], tm.default_limits)
    st = sim_start(twin, test, int(p["start_index"]))
    n = int(round(float(p["hours"]) * 3600.0 / st.dt_s))
    if n < 1:
        raise SagtwinError(f"hours {p['hours']} is shorter than one instant")
    return tm, twin, st, n
