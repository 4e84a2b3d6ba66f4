"""The supervisor in closed loop with the simulated mill, and the policies it is compared with.

:func:`run_policy` simulates a plant (:mod:`sagtwin_ros.plant`) for some days under one y^LIM
policy and measures what the plant did (true values, running time only):

- ``operator``: the operators' own y^LIM schedule (``plant.yaml: limits``; today's default);
- ``fixed``: one constant y^LIM (kPa, kW) for the whole run (a point of the fixed-y^LIM frontier);
- ``supervisor``: :class:`~sagtwin_ros.supervisor.optimiser.LimitSupervisor` advising through the
  twin. The plant's 5-s samples go through the graph's own path (:class:`InstantBuilder` ->
  :func:`~sagtwin_ros.online.run.track_instant`: the tracker and the detectors, retraining as
  configured) and the advice is put in force at the plant's next expert cycle.

:func:`policy_metrics` gives the comparison's numbers: mean t/h, total tonnes, critical time %,
overload episodes, specific energy kWh/t, y^LIM moves and, for the supervisor, the time advising
and holding with the reasons. Units: t/h, t, %, kWh/t, kPa, kW, s.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.online.instants import InstantBuilder
from sagtwin_ros.online.run import track_instant
from sagtwin_ros.online.tracker import MillModelTracker
from sagtwin_ros.supervisor.config import SupervisorConfig
from sagtwin_ros.supervisor.intervals import ForecastIntervals
from sagtwin_ros.supervisor.optimiser import Advice, LimitSupervisor
from sagtwin_ros.supervisor.tracking import DetectorView, InstantSupervisor
from sagtwin_ros.supervisor.trust import hold_shares


@dataclass
class PolicyRun:
    """A simulated run under one policy: the simulation result and, for the supervisor, its log."""

    policy: str
    label: str
    sim: Any  # plant.simulate.SimulationResult
    advice_t_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    advising: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))
    hold_rules: Counter = field(default_factory=Counter)
    decisions: int = 0
    retrains: list[dict[str, Any]] = field(default_factory=list)
    gain_tph: np.ndarray = field(default_factory=lambda: np.zeros(0))
    wall_s: float = 0.0


class SupervisedPlant:
    """The plant's limits hook: samples -> instants -> tracker/detectors -> supervisor -> y^LIM.

    Args:
        tm: the model directory (closed loop).
        supervisor: the advising supervisor.
        bank: the detectors (None: no detector, its rules cannot fire).
        retrain: whether a detector request may retrain the mill model.
        sample_s: the plant's sample period, s.
    """

    def __init__(
        self,
        tm: Any,
        supervisor: LimitSupervisor,
        bank: Any = None,
        retrain: bool = False,
        sample_s: float = 5.0,
    ) -> None:
        self.tm = tm
        self.sup = supervisor
        self.bank = bank
        self.retrain = retrain
        self.tracker = MillModelTracker(tm, steps=1, swap_delay=0)  # its forecasts: only their verdicts
        self.builder = InstantBuilder(self.tracker.instant_s, sample_s)
        self.core = InstantSupervisor(tm, supervisor, self.tracker.instant_s)
        self.limits: tuple[float, float] | None = None  # the advice in force (None: the operators')
        self.log_t: list[float] = []
        self.log_adv: list[bool] = []
        self.log_rule: list[str] = []  # the hold rule of each instant ("" while advising)
        self.log_rules: list[tuple[str, ...]] = []  # every rule that fired at each instant
        self.log_validity: list[str] = []  # the validity note of each instant ("" = valid)
        self.log_gain: list[float] = []
        self.rules: Counter = Counter()
        self.retrains: list[dict[str, Any]] = []
        self.last: Advice | None = None

    def __call__(
        self, t_s: float, row: tuple[float, ...], online: bool, running: bool, operator: tuple[float, float]
    ) -> tuple[float, float] | None:
        verdict = self.builder.update(t_s, np.asarray(row, dtype=float), online, running)
        for inst in verdict.instants:
            self._instant(inst, np.asarray(operator, dtype=float))
        return self.limits

    def _instant(self, inst: Any, operator: np.ndarray) -> None:
        step, statuses, event = track_instant(self.tracker, self.bank, inst, retrain=self.retrain)
        t_next = inst.t_s + self.tracker.instant_s  # the decision is made when the instant has closed
        if event is not None:
            self.retrains.append(event)
            if event["accepted"]:
                self.core.follow(self.tracker.narx, self.tracker.version, t_next)
        view = DetectorView.of_bank(statuses, self.bank)
        adv = self.core.update(step, self.tracker.segment(), operator, view)
        self.last = adv
        in_force = adv.advising or not np.array_equal(adv.limits, operator)  # a hand-back ramp
        self.limits = (float(adv.limits[0]), float(adv.limits[1])) if in_force else None
        self.log_t.append(t_next)
        self.log_adv.append(adv.advising)
        self.log_rule.append("" if adv.advising else adv.hold_rule)
        self.log_rules.append(tuple(adv.hold_rules))
        self.log_validity.append(self.core.validity)
        self.log_gain.append(adv.gain_tph if adv.decided else math.nan)
        if not adv.advising:
            self.rules[adv.hold_rule] += 1


def run_policy(
    plant: Any,
    days: float,
    seed: int,
    policy: str,
    *,
    fixed: tuple[float, float] | None = None,
    tm: Any = None,
    cfg: SupervisorConfig | None = None,
    intervals: ForecastIntervals | None = None,
    bank: Any = None,
    retrain: bool = False,
    modify: Callable[..., None] | None = None,
    progress: bool = False,
) -> PolicyRun:
    """Simulate ``plant`` (a :class:`~sagtwin_ros.plant.spec.PlantSpec`) for ``days`` under ``policy``
    (``operator``, ``fixed`` with ``fixed=(kPa, kW)``, ``supervisor`` with ``tm``, ``cfg`` and
    optionally ``intervals`` and a detector ``bank``). ``modify`` edits the disturbances (e.g. a
    hardness change) before the run, as in :meth:`PlantSpec.simulate`."""
    import time

    t0 = time.perf_counter()
    if policy == "operator":
        sim = plant.simulate(days, seed, progress=progress, modify=modify)
        return PolicyRun(policy, "operator's y^LIM", sim, wall_s=time.perf_counter() - t0)
    if policy == "fixed":
        if fixed is None or len(fixed) != 2 or not all(math.isfinite(v) and v > 0 for v in fixed):
            raise SagtwinError(f"fixed policy: y^LIM must be two positive numbers (kPa, kW), got {fixed!r}")
        bp, pw = float(fixed[0]), float(fixed[1])

        def hold(d: Any, dt: float, n_warm: int) -> None:
            if modify is not None:
                modify(d, dt, n_warm)
            d.bp_limit_kpa[:] = bp
            d.power_limit_kw[:] = pw

        sim = plant.simulate(days, seed, progress=progress, modify=hold)
        return PolicyRun(policy, f"fixed {bp:.0f} kPa / {pw:.0f} kW", sim, wall_s=time.perf_counter() - t0)
    if policy != "supervisor":
        raise SagtwinError(f"unknown policy {policy!r} (operator, fixed, supervisor)")
    if tm is None or cfg is None:
        raise SagtwinError("supervisor policy: needs the model (tm) and the configuration (cfg)")
    sup = LimitSupervisor(tm.twin(steps=cfg.horizon_steps), cfg, intervals)
    hook = SupervisedPlant(tm, sup, bank, retrain, float(plant.cfg.get("sample_s", 5.0)))
    sim = plant.simulate(days, seed, progress=progress, modify=modify, limits_hook=hook)
    return PolicyRun(
        policy,
        "supervisor",
        sim,
        advice_t_s=np.array(hook.log_t),
        advising=np.array(hook.log_adv, dtype=bool),
        hold_rules=hook.rules,
        decisions=sup.decisions,
        retrains=hook.retrains,
        gain_tph=np.array(hook.log_gain),
        wall_s=time.perf_counter() - t0,
    )


def policy_metrics(run: PolicyRun) -> dict[str, Any]:
    """The comparison's numbers of a run (true values over running time)."""
    sim = run.sim
    c, t = sim.columns, sim.truth
    running = c["mill_running"] > 0.5
    dt_h = sim.dt_s / 3600.0
    feed = t["feed_tph"]
    tonnes = float(feed.sum() * dt_h)
    energy = float(t["motor_power_kw"][running].sum() * dt_h)
    acc = sim.critical_account()
    lim = np.column_stack([c["bp_limit_kpa"], c["power_limit_kw"]])
    moves = int((np.abs(np.diff(lim, axis=0)) > 1e-6).any(axis=1).sum())
    out: dict[str, Any] = {
        "policy": run.policy,
        "label": run.label,
        "days": float(len(feed) * sim.dt_s / 86400.0),
        "mean_tph": float(feed[running].mean()),
        "total_t": tonnes,
        "specific_energy_kwh_per_t": energy / float(feed[running].sum() * dt_h),
        "ylim_moves": moves,
        "mean_ylim_kpa": float(c["bp_limit_kpa"][running].mean()),
        "mean_ylim_kw": float(c["power_limit_kw"][running].mean()),
        **acc,
        "wall_s": run.wall_s,
    }
    if run.policy == "supervisor":
        out |= hold_shares(len(run.advising), int(run.advising.sum()), run.hold_rules)
        out["decisions"] = run.decisions
        out["retrains"] = len(run.retrains)
        g = run.gain_tph[np.isfinite(run.gain_tph)]
        out["predicted_gain_tph_median"] = float(np.median(g)) if g.size else math.nan
    return out
