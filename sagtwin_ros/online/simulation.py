"""Simulation mode: the twin's closed loop (Eq. 1) split into its three hops.

The graph's simulation mode runs these hops in three nodes that exchange topics::

    ExpertHop (expert node)        CVs, MVs of t_{i-1} --> setpoints of t_i
    RegulatoryHop (regulatory)     setpoints of t_i    --> MVs of t_i
    MillModelHop (narx_plant)      MVs of t_i          --> CVs of t_i  (and /clock = t_i)

Each hop keeps its state in arrays laid out exactly as :meth:`DigitalTwin.rollout` lays them out
for a batch of one and does the same operations, so a graph run gives the numbers of the
in-process free run :func:`free_run` bit for bit (a test checks >= 500 steps).

Units: t in s since 1970; CVs kPa / kW; MVs and setpoints t/h / % / rpm; limits kPa / kW.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.twin.dataset import Segment
from sagtwin_ros.twin.forecast import DigitalTwin, TwinForecast, TwinStart

if TYPE_CHECKING:
    pass


@dataclass
class SimStart:
    """Where a simulation starts: instant ``k0`` of a measured segment (its history before k0).

    ``t0_s``: time of the first simulated instant; ``dt_s``: the instant period; ``start``: the
    twin's initial conditions (batch of one); ``lim``: y^LIM held unless changed (kPa, kW).
    """

    t0_s: float
    dt_s: float
    start: TwinStart
    lim: np.ndarray


def sim_start(twin: DigitalTwin, seg: Segment, k0: int | None = None) -> SimStart:
    """Initial conditions at instant ``k0`` of ``seg`` (default: the first instant with enough
    history). Raises SagtwinError when the segment is too short."""
    k = twin.warmup if k0 is None or k0 < 0 else int(k0)
    if k < twin.warmup or k >= len(seg):
        raise SagtwinError(
            f"simulation start instant {k}: needs {twin.warmup} instants of history and a segment of"
            f" more than {k} instants (has {len(seg)})"
        )
    st = twin.start(seg.y, seg.u, seg.usp, k)
    return SimStart(float(seg.epoch_s[k]), seg.dt_s, st, np.array(seg.lim[k - 1], dtype=float))


class _History:
    """CV/MV history laid out as in DigitalTwin.rollout (B = 1): ``Y`` (1, H + N, 2), ``U``."""

    def __init__(self, start: TwinStart, steps: int) -> None:
        h = start.y_hist.shape[1]
        self.h = h
        self.steps = int(steps)
        self.Y = np.empty((1, h + steps, 2))
        self.U = np.empty((1, h + steps, 3))
        self.Y[:, :h] = start.y_hist
        self.U[:, :h] = start.u_hist
        self.i = 0  # instants simulated so far

    def check(self) -> int:
        if self.i >= self.steps:
            raise SagtwinError(f"simulation is over: all {self.steps} steps done")
        return self.h + self.i


class ExpertHop:
    """The expert model: setpoints of instant ``i`` from the CVs/MVs of ``i - 1`` and y^LIM."""

    def __init__(self, twin: DigitalTwin, start: TwinStart, steps: int) -> None:
        self.twin = twin
        self.hist = _History(start, steps)
        self.sp = start.sp_prev
        self.state = -1

    def propose(self, lim: np.ndarray) -> np.ndarray:
        """Setpoints (3,) of the next instant under limits ``lim`` (2,)."""
        j = self.hist.check()
        ex = self.twin.expert
        s = self.twin._s
        Y, U = self.hist.Y, self.hist.U
        lim_i = np.broadcast_to(np.asarray(lim, dtype=float)[None, None, :], (1, 1, 2))[:, 0]
        z = ex.raw_vector(
            Y[:, j - 1],
            ex.slopes(Y[:, j - 1 - s : j]),
            U[:, j - 1],
            ex.slopes(U[:, j - 1 - s : j]),
            self.sp,
            lim_i,
        )
        dec = ex.decide_raw(z)
        self.sp = dec.setpoints
        self.state = int(dec.state[0])
        return self.sp[0].copy()

    def observe(self, y: np.ndarray, u: np.ndarray) -> None:
        """The CVs (2,) and MVs (3,) of the instant just simulated."""
        j = self.hist.check()
        self.hist.Y[0, j] = y
        self.hist.U[0, j] = u
        self.hist.i += 1


class RegulatoryHop:
    """The regulatory model: MVs of instant ``i`` from its setpoints (state and bias of Eq. 6)."""

    def __init__(self, twin: DigitalTwin, start: TwinStart) -> None:
        self.twin = twin
        self.x = start.x
        self.e = start.e

    def step(self, sp: np.ndarray) -> np.ndarray:
        """MVs (3,) for setpoints ``sp`` (3,)."""
        self.x, u = self.twin.regulatory.step(self.x, self.e, np.asarray(sp, dtype=float)[None, :])
        return np.asarray(u)[0].copy()


class MillModelHop:
    """The mill model (NARX): CVs of instant ``i`` from the CVs before it and the MVs up to it."""

    def __init__(self, twin: DigitalTwin, start: TwinStart, steps: int) -> None:
        self.twin = twin
        self.hist = _History(start, steps)

    def step(self, u: np.ndarray) -> np.ndarray:
        """CVs (2,) of the instant whose MVs are ``u`` (3,)."""
        j = self.hist.check()
        m = self.twin.plant.lags
        Y, U = self.hist.Y, self.hist.U
        U[:, j] = u
        Y[:, j] = self.twin.plant.predict_next(Y[:, j - m : j][:, ::-1], U[:, j - m + 1 : j + 1][:, ::-1])
        self.hist.i += 1
        return Y[0, j].copy()


def free_run(twin: DigitalTwin, start: SimStart, steps: int, lim: np.ndarray | None = None) -> TwinForecast:
    """The in-process reference of a simulation: :meth:`DigitalTwin.rollout` for ``steps``."""
    out = twin.rollout(start.start, start.lim if lim is None else np.asarray(lim, dtype=float), steps)
    return TwinForecast(y=out.y[0], u=out.u[0], sp=out.sp[0], state=out.state[0])


def run_hops(twin: DigitalTwin, start: SimStart, steps: int, lim: np.ndarray | None = None) -> np.ndarray:
    """The three hops in sequence in one process: CVs (steps, 2) (checks the hop split)."""
    ex = ExpertHop(twin, start.start, steps)
    reg = RegulatoryHop(twin, start.start)
    pl = MillModelHop(twin, start.start, steps)
    lim_v = start.lim if lim is None else np.asarray(lim, dtype=float)
    out = np.empty((steps, 2))
    for i in range(steps):
        u = reg.step(ex.propose(lim_v))
        out[i] = pl.step(u)
        ex.observe(out[i], u)
    return out
