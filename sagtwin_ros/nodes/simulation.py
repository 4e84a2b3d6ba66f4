"""What the three simulation node classes share (``expert_simulation``, ``regulatory_simulation``,
``narx_plant_simulation``): the twin alone, for what-if runs.

In a simulation run each of the three loads the same model directory and starts from the same
instant of the data set's test set, so that their hops (:mod:`sagtwin_ros.online.simulation`) stay
in step: expert -> ``setpoints`` -> regulatory -> ``mv`` -> narx_plant -> ``cv`` (and ``/clock``)
-> expert. The parameters that fix that start are declared here once, for all three, and so is the
1-s ``simulation`` status on ``/diagnostics``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from rclpy.node import Node

from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.nodes import common as c
from sagtwin_ros.nodes.managed import ManagedNode
from sagtwin_ros.nodes.messages import stamp_s


def declare_sim(node: Node) -> dict[str, Any]:
    """Parameters of a simulation run shared by the three twin nodes."""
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


def sim_setup(p: dict[str, Any], model_dir: str, steps: int = 0) -> tuple[Any, Any, Any, int]:
    """``(tm, twin, SimStart, n_steps)`` of a simulation run from the parameters ``p`` of
    :func:`declare_sim`.

    ``steps``: forecast horizon N, instants (0: the model's).
    """
    from sagtwin_ros.online import sim_start
    from sagtwin_ros.twin.dataset import load_dataset
    from sagtwin_ros.twin.model_dir import load_model

    tm = load_model(model_dir)
    twin = tm.twin(steps=int(steps) or None)
    if not twin.closed_loop:
        raise SagtwinError(
            f"a simulation runs the twin's closed loop, and this model has none: {tm.closed_loop_reason}"
        )
    _, test = load_dataset(p["dataset"], tm.default_limits)
    st = sim_start(twin, test, int(p["start_index"]))
    n = int(round(float(p["hours"]) * 3600.0 / st.dt_s))
    if n < 1:
        raise SagtwinError(f"hours {p['hours']} is shorter than one instant")
    return tm, twin, st, n


class SimulationNode(ManagedNode):
    """Base of the three simulation node classes: parameters ``model_dir``, ``dataset``,
    ``start_index``, ``hours`` (and ``steps`` with ``horizon_param``); configure loads the twin
    and its start (:func:`sim_setup`), activate starts the 1-s ``simulation`` status. Subclasses
    extend both (``super()`` first) and count the steps in ``i``."""

    def __init__(self, name: str, *, horizon_param: bool = False, **kwargs: Any) -> None:
        super().__init__(name, **kwargs)
        self.model_dir = c.declare(self, "model_dir", "runs/default/model", "model directory", read_only=True)
        self.steps = (
            c.declare(self, "steps", 0, "forecast horizon N, instants (0: the model's)", read_only=True)
            if horizon_param
            else 0
        )
        self.sim_params = declare_sim(self)
        self.i = 0

    def configure(self) -> None:
        self.tm, self.twin, self.start, self.n_steps = sim_setup(self.sim_params, self.model_dir, self.steps)
        self.i = 0

    def activate(self) -> None:
        c.wall_timer(self, 1.0, self._diag_tick)

    def t_of(self, i: int) -> float:
        """Stamp of simulation step ``i``, s since 1970."""
        return self.start.t0_s + i * self.start.dt_s

    def take(self, msg: Any, values: np.ndarray, what: str) -> bool:
        """Whether the message ``msg`` of ``values`` (its ``what``, e.g. "MVs") is the one of the
        current step: stamped with it and finite. Else it says why on ``/diagnostics``: a wrong
        stamp drops the message, a non-finite value holds the simulation."""
        t, ts = self.t_of(self.i), stamp_s(msg)
        if abs(ts - t) > 1e-3:
            self.diag.report("input", c.WARN, f"{what} stamped {ts:.1f} s while expecting {t:.1f} s: dropped")
            return False
        if not np.isfinite(values).all():
            self.diag.report("input", c.ERROR, f"non-finite {what} at {ts:.1f} s: simulation holds")
            return False
        return True

    def _diag_tick(self) -> None:
        self.diag.set("simulation", c.OK, "done" if self.finished else "running", {"steps": self.i})
        self.diag.publish()
