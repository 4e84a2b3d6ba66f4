"""The supervisory optimiser of y^LIM on a moving horizon (the paper's Eq. 1).

At a decision instant k, from the twin's state exactly as in tracking (the measured history up to
k - 1), a candidate is one y^LIM per block of the horizon (move blocking, ``blocks`` instants each;
block b's y^LIM within ``max_move`` of block b - 1's, the first within it of the y^LIM in force,
all within the operator's bounds and under the ceiling of :mod:`~sagtwin_ros.supervisor.ceiling`).
The twin's closed loop (expert -> regulatory -> NARX) runs every candidate over the horizon N_S in
one batched call (:meth:`DigitalTwin.rollout`), and each is scored by, in tonnes::

    f = sum_i ((1 - w_g) F_i + w_g P_i / e) dt / 3600                  predicted throughput
        - w_c T_1 sum_i<=C sum_j 100 max(0, ub_ij / ((1 - margin) c_j) - 1)  upper bounds above critical
        - w_m T_1 sum_b sum_j 100 |lim_bj - lim_(b-1)j| / lim_op,j        y^LIM moves

with F_i the predicted feed (t/h), P_i the predicted motor power (kW), e the mill's specific energy
(kWh/t: median power over median feed of the start's history), w_g the grind weight, ub_ij the
upper bound of CV j's prediction interval at step i
(:class:`~sagtwin_ros.supervisor.intervals.ForecastIntervals`; the point forecast without
intervals), C the constraint steps, c_j the critical limits, lim_op the operator's y^LIM and T_1
the tonnes of one instant at the hold's predicted feed (so the weights are scale-free). The search
(:mod:`~sagtwin_ros.supervisor.search`) finds the best candidate; its first block is advised, and
the next decision starts again from the measured state (receding horizon).

:class:`LimitSupervisor` keeps the state (the y^LIM it advises, the time of the last decision):
:meth:`LimitSupervisor.update` is its one verb, called at every instant; between decisions it
keeps its advice, and any safety rule (:mod:`~sagtwin_ros.supervisor.trust`) makes it hold the
operator's y^LIM: at once, or with ``trust.hand_back: ramp`` (the shipped setting) a held limit
never rises by more than one largest move per instant (the expert refills a mill that the advice
left fuller or emptier from where it is, not with a step of its limit) and never stands above the
operator's. The advice is never NaN and never outside the bounds.

Units: y^LIM and CVs kPa / kW, feed t/h, tonnes t, times s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.supervisor.config import SupervisorConfig
from sagtwin_ros.supervisor.intervals import ForecastIntervals
from sagtwin_ros.supervisor.search import SearchResult, cross_entropy_search, grid_search
from sagtwin_ros.supervisor.trust import TrustInputs, hold_reasons
from sagtwin_ros.twin.forecast import DigitalTwin, ForecastRefused, TwinStart


@dataclass
class Advice:
    """The supervisor's output at one instant.

    ``limits`` (2,) kPa / kW: the y^LIM to put in force; ``advising``: False when it holds the
    operator's (``hold_rule``, ``reason`` say why); ``decided``: a new decision was made at this
    instant; ``gain_tph``: predicted mean feed over the horizon of the chosen candidate minus the
    hold's, t/h; ``upper_max`` (2,): the largest upper bound of the chosen candidate's CV forecast
    over the horizon, kPa / kW.
    """

    t_s: float
    limits: np.ndarray
    advising: bool
    reason: str
    hold_rule: str = ""
    decided: bool = False
    gain_tph: float = 0.0
    objective: float = math.nan
    hold_objective: float = math.nan
    evaluations: int = 0
    upper_max: np.ndarray = field(default_factory=lambda: np.full(2, np.nan))
    all_reasons: list[str] = field(default_factory=list)
    hold_rules: list[str] = field(default_factory=list)  # every rule that fired (hold_rule is the first)


class LimitObjective:
    """The batched objective of the candidates of one decision (see the module docstring).

    Args:
        twin: the digital twin (closed loop).
        start: its initial conditions at the decision instant (a batch of one).
        cfg: the supervisor's configuration (its critical limits set).
        in_force: y^LIM in force now (2,); operator: the operator's y^LIM (2,).
        intervals: prediction intervals (None: the point forecast is its own bound).
    """

    def __init__(
        self,
        twin: DigitalTwin,
        start: TwinStart,
        cfg: SupervisorConfig,
        in_force: np.ndarray,
        operator: np.ndarray,
        intervals: ForecastIntervals | None = None,
    ) -> None:
        self.twin, self.start, self.cfg = twin, start, cfg
        self.critical = cfg.require_critical()
        self.in_force = np.asarray(in_force, dtype=float)
        self.operator = np.asarray(operator, dtype=float)
        self.intervals = intervals
        self.blocks = np.asarray(cfg.blocks)
        self.n_b = len(cfg.blocks)
        self.steps = int(cfg.horizon_steps)
        self.dt_h = float(twin.dt_s or 30.0) / 3600.0
        self.move = cfg.max_move_fraction * self.operator
        self.lo = np.maximum(self.operator * (1.0 - cfg.below_fraction), 0.0)
        top = self.critical if cfg.ceiling is None else np.minimum(cfg.ceiling, self.critical)
        self.hi = np.minimum(self.operator * (1.0 + cfg.above_fraction), top)
        self.lo = np.minimum(self.lo, self.hi)
        self.specific_energy = specific_energy_of(start)
        self.unit_t = math.nan  # tonnes of one instant at the hold's feed (set by the first call)
        self.evaluations = 0
        self.last: dict[str, np.ndarray] = {}

    # a candidate's coordinates: the moves of each block, (B, 2 n_b), in [-move, +move]
    @property
    def box(self) -> tuple[np.ndarray, np.ndarray]:
        m = np.tile(self.move, self.n_b)
        return -m, m

    def limits_of(self, moves: np.ndarray) -> np.ndarray:
        """y^LIM per block ``(B, n_b, 2)`` from the moves ``(B, 2 n_b)``, clipped to the bounds in
        sequence (the in-force y^LIM is brought inside them first)."""
        d = np.asarray(moves, dtype=float).reshape(len(moves), self.n_b, 2)
        out = np.empty_like(d)
        prev = np.broadcast_to(np.clip(self.in_force, self.lo, self.hi), d[:, 0].shape)
        for b in range(self.n_b):
            prev = np.clip(prev + d[:, b], self.lo, self.hi)
            out[:, b] = prev
        return out

    def trajectories(self, lim_blocks: np.ndarray) -> np.ndarray:
        """``(B, N, 2)`` y^LIM over the horizon from the blocks ``(B, n_b, 2)``."""
        return np.repeat(lim_blocks, self.blocks, axis=1)

    def __call__(self, moves: np.ndarray) -> np.ndarray:
        lim_b = self.limits_of(moves)
        traj = self.trajectories(lim_b)
        b = len(moves)
        out = self.twin.rollout(self.start.repeat(b), traj, self.steps)
        self.evaluations += b
        feed = out.u[:, :, 0]
        tonnes = feed.sum(axis=1) * self.dt_h
        w = self.cfg.grind_weight
        if w > 0:  # the tonnes the predicted energy grinds at the mill's specific energy
            ground = out.y[:, :, 1].sum(axis=1) * self.dt_h / self.specific_energy
            tonnes = (1.0 - w) * tonnes + w * ground
        if not math.isfinite(self.unit_t):
            self.unit_t = max(float(np.nanmean(feed[0])) * self.dt_h, 1e-12)  # the first row is the hold
        ub = self.intervals.upper(out.y) if self.intervals is not None else out.y
        cap = (1.0 - self.cfg.margin_fraction) * self.critical
        excess = 100.0 * np.maximum(ub[:, : self.cfg.constraint_steps] / cap - 1.0, 0.0)
        prev = np.concatenate([np.broadcast_to(self.in_force, (b, 1, 2)), lim_b[:, :-1]], axis=1)
        moved = 100.0 * np.abs(lim_b - prev) / self.operator
        f = (
            tonnes
            - self.cfg.critical_weight * self.unit_t * excess.sum(axis=(1, 2))
            - self.cfg.move_weight * self.unit_t * moved.sum(axis=(1, 2))
        )
        finite = np.isfinite(out.y).all(axis=(1, 2)) & np.isfinite(out.u).all(axis=(1, 2))
        f = np.where(finite, f, -np.inf)
        self.last = {"tonnes": tonnes, "upper_max": ub.max(axis=1), "f": f}
        return f

    def score(self, moves: np.ndarray) -> dict[str, np.ndarray]:
        """Objective, tonnes and the largest upper bounds of ``moves`` (one batched call)."""
        f = self(moves)
        return {"f": f, "tonnes": self.last["tonnes"], "upper_max": self.last["upper_max"]}


def specific_energy_of(start: TwinStart) -> float:
    """kWh/t of the mill now: the median motor power over the median feed of the start's history
    window (the current ore; medians, so that one odd instant does not move it)."""
    p = float(np.median(start.y_hist[0, :, 1]))
    f = float(np.median(start.u_hist[0, :, 0]))
    if not (math.isfinite(p) and math.isfinite(f) and p > 0 and f > 0):
        raise SagtwinError(
            f"supervisor: no specific energy from the history (power {p:g} kW, feed {f:g} t/h)"
        )
    return p / f


def search(objective: LimitObjective, cfg: SupervisorConfig, rng: np.random.Generator) -> SearchResult:
    """The configured search over the moves' box (the hold, no move, always evaluated)."""
    lo, hi = objective.box
    x0 = np.zeros_like(lo)
    if cfg.method == "grid":
        return grid_search(objective, lo, hi, x0, cfg.candidates)
    return cross_entropy_search(
        objective, lo, hi, x0, cfg.candidates, cfg.iterations, cfg.elite_fraction, rng
    )


class LimitSupervisor:
    """Advises y^LIM through the twin while it is trustworthy (see the module docstring).

    Args:
        twin: the digital twin (a closed-loop one: a plant-only twin holds with the reason).
        cfg: the configuration, its critical limits set (``SupervisorConfig.with_critical``).
        intervals: the prediction intervals of the horizon (None: point forecasts).
    """

    def __init__(
        self, twin: DigitalTwin, cfg: SupervisorConfig, intervals: ForecastIntervals | None = None
    ) -> None:
        if intervals is not None and intervals.steps < cfg.horizon_steps:
            raise SagtwinError(
                f"supervisor: the prediction intervals cover {intervals.steps} steps, the horizon is "
                f"{cfg.horizon_steps}"
            )
        dt = twin.dt_s or 30.0
        ratio = cfg.period_s / dt
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise SagtwinError(
                f"supervisor.period_s = {cfg.period_s:g} must be a multiple of the model's instant ({dt:g} s)"
            )
        self.twin, self.cfg, self.intervals = twin, cfg, intervals
        self.rng = np.random.default_rng(cfg.seed)
        self.advice: Advice | None = None
        self._last_decision_s = -math.inf
        self.decisions = 0

    def _hold(self, t_s: float, operator: np.ndarray, reasons: list[tuple[str, str]]) -> Advice:
        rule, why = reasons[0]
        op = np.asarray(operator, dtype=float)
        lim = op.copy()
        if self.cfg.hand_back == "ramp" and self.advice is not None:  # never raised at once
            lim = np.minimum(op, self.advice.limits + self.cfg.max_move_fraction * op)
        adv = Advice(
            t_s,
            lim,
            False,
            why,
            rule,
            all_reasons=[r for _, r in reasons],
            hold_rules=[r for r, _ in reasons],
        )
        self.advice = adv
        self._last_decision_s = -math.inf  # decide afresh once the rules pass again
        return adv

    def update(
        self,
        t_s: float,
        y: np.ndarray,
        u: np.ndarray,
        usp: np.ndarray | None,
        k: int,
        operator: np.ndarray,
        trust: TrustInputs,
    ) -> Advice:
        """The advice at instant ``k`` (epoch ``t_s``) from the measured history (rows < k of the
        arrays ``y``, ``u``, ``usp``), the operator's y^LIM (2,) and what is known (``trust``)."""
        op = np.asarray(operator, dtype=float)
        if op.shape != (2,) or not np.isfinite(op).all() or (op <= 0).any():
            raise SagtwinError(
                f"supervisor: the operator's y^LIM must be two positive numbers, got {operator!r}"
            )
        reasons = hold_reasons(trust, self.cfg)
        if not self.twin.closed_loop:
            reasons.insert(
                0, ("forecast_refused", f"the twin has no closed loop: {self.twin.closed_loop_reason}")
            )
        if reasons:
            return self._hold(t_s, op, reasons)
        prev = self.advice
        in_force = prev.limits if prev is not None and (prev.advising or self.cfg.hand_back == "ramp") else op
        if prev is not None and prev.advising and t_s - self._last_decision_s < self.cfg.period_s - 1e-6:
            kept = Advice(
                t_s, prev.limits.copy(), True, prev.reason, gain_tph=prev.gain_tph, upper_max=prev.upper_max
            )
            self.advice = kept
            return kept
        try:
            start = self.twin.start(y, u, usp, k)
        except ForecastRefused as exc:
            rule = "warming_up" if exc.kind == "history" and exc.progress is not None else "forecast_refused"
            return self._hold(t_s, op, [(rule, f"the twin refused the forecast: {exc}")])
        obj = LimitObjective(self.twin, start, self.cfg, in_force, op, self.intervals)
        res = search(obj, self.cfg, self.rng)
        if not math.isfinite(res.f):
            return self._hold(t_s, op, [("forecast_refused", "every candidate's forecast was non-finite")])
        best = obj.score(np.vstack([np.zeros_like(res.x)[None], res.x[None]]))
        lim = obj.limits_of(res.x[None])[0, 0]
        if not (np.isfinite(lim).all() and (lim >= obj.lo - 1e-9).all() and (lim <= obj.hi + 1e-9).all()):
            return self._hold(
                t_s, op, [("forecast_refused", f"the search gave an invalid y^LIM {lim.tolist()}")]
            )
        horizon_h = self.cfg.horizon_steps * obj.dt_h
        gain = float(best["tonnes"][1] - best["tonnes"][0]) / horizon_h
        self._last_decision_s = t_s
        self.decisions += 1
        reason = (
            f"predicted +{gain:.1f} t/h over {self.cfg.horizon_steps} instants"
            if gain >= 0
            else f"predicted {gain:.1f} t/h: backing off to keep the upper bounds below critical"
        )
        self.advice = Advice(
            t_s, lim, True, reason, decided=True, gain_tph=gain, objective=res.f, hold_objective=res.f0,
            evaluations=res.evaluations, upper_max=best["upper_max"][1],
        )  # fmt: skip
        return self.advice
