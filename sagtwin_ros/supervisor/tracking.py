"""The supervisor beside the measured process: one instant in, one advice out.

:class:`InstantSupervisor` is what the in-process closed loop
(:class:`~sagtwin_ros.supervisor.closed_loop.SupervisedPlant`) and the ``supervisor`` node both run
at every instant: from the tracker's step of the instant (its history, why it has no forecast, its
validity), what the detectors say about it (:class:`DetectorView`: from a
:class:`~sagtwin_ros.online.DetectorBank` in process, from the ``detector/status`` messages in the
graph) and the operator's y^LIM, it fills the trust inputs
(:class:`~sagtwin_ros.supervisor.trust.TrustInputs`) and asks the
:class:`~sagtwin_ros.supervisor.optimiser.LimitSupervisor`. It follows the mill model's versions:
when the tracker's model version changes, the supervisor's twin is rebuilt on the new mill model
and the ``model_swapped`` rule holds for ``trust.hold_after_swap_s``.

Units: times s since 1970, y^LIM kPa / kW.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from sagtwin_ros.signals import CV_NAMES, MV_NAMES
from sagtwin_ros.supervisor.optimiser import Advice, LimitSupervisor
from sagtwin_ros.supervisor.trust import TrustInputs

#: Reasons the tracker gives for no forecast (NO_FORECAST categories) -> the trust rule that holds.
RULE_OF_CAUSE = {
    "mill_stopped": "mill_stopped",
    "restart_transient": "mill_stopped",
    "expert_offline": "expert_offline",
    "no_data": "bad_input",
}


@dataclass(frozen=True)
class DetectorView:
    """What the detectors say about one instant: counter M and threshold M_D per CV (NaN: no
    detector), a retrain pending, and the suspected sensor faults ("" = none)."""

    m: tuple[float, float] = (math.nan, math.nan)
    m_d: tuple[float, float] = (math.nan, math.nan)
    retrain_pending: bool = False
    sensor_fault: str = ""
    note: str = ""  # why the statuses are missing ("" = they are not): the detector rule holds

    @classmethod
    def of_bank(cls, statuses: list[Any], bank: Any) -> DetectorView:
        """From the statuses a :class:`~sagtwin_ros.online.DetectorBank` gave for the instant."""
        if not statuses:
            return cls()
        faults = ", ".join(f"{f.signal} {f.kind}" for f in bank.sensor_faults) if bank is not None else ""
        return cls(
            tuple(float(s.m) for s in statuses),  # type: ignore[arg-type]
            tuple(float(s.m_d) for s in statuses),  # type: ignore[arg-type]
            any(getattr(s, "retrain_pending", False) for s in statuses),
            faults,
        )


class InstantSupervisor:
    """The supervisor at every instant (see the module docstring).

    Args:
        tm: the model directory (its envelope flags instants outside the training data).
        supervisor: the advising supervisor (its twin is rebuilt on a new mill model).
        instant_s: the instant period, s (the decision is made when the instant has closed).
    """

    def __init__(self, tm: Any, supervisor: LimitSupervisor, instant_s: float) -> None:
        self.tm = tm
        self.sup = supervisor
        self.instant_s = float(instant_s)
        self.valid_run = 0
        self.last_swap_s = math.nan
        self.version = 1
        self.validity = ""  # the validity note of the last instant ("" = valid)
        self.model_note = ""  # why the mill model in service is unknown (the model_swapped rule holds)
        self._env_names = [*CV_NAMES, *MV_NAMES]

    def follow(self, narx: Any, version: int, t_s: float) -> None:
        """The mill model in service changed at ``t_s`` (its swap instant): rebuild the twin."""
        if int(version) == self.version:
            return
        self.version = int(version)
        self.sup.twin = self.tm.twin(plant=narx, steps=self.sup.cfg.horizon_steps)
        self.last_swap_s = float(t_s)

    def update(
        self, step: Any, segment: Any, operator: np.ndarray, detector: DetectorView | None = None
    ) -> Advice:
        """The advice after the instant of ``step`` (a :class:`~sagtwin_ros.online.tracker.TrackStep`)
        from the tracker's history ``segment`` (rows up to and with the instant)."""
        inst = step.instant
        det = detector if detector is not None else DetectorView()
        t_next = inst.t_s + self.instant_s
        ok = step.forecast is not None or step.forecast_reason == "warming_up"  # its own rule holds
        self.valid_run = self.valid_run + 1 if ok else 0
        validity = step.validity
        env = self.tm.envelope
        if not validity and env is not None and np.isfinite(inst.values[:5]).all():
            out = env.outside(inst.values[:5], self._env_names, self.sup.cfg.envelope_margin)
            if out.any():
                names = [n for n, o in zip(self._env_names, out, strict=True) if o]
                validity = f"outside the training envelope ({', '.join(names)})"
        self.validity = validity
        rule = RULE_OF_CAUSE.get(step.forecast_reason, "")
        if not np.isfinite(inst.values[:5]).all():  # a dropout is bad input, whatever else it looks like
            rule = "bad_input"
        trust = TrustInputs(
            t_s=t_next,
            newest_instant_s=inst.t_s,
            running=rule != "mill_stopped",
            expert_online=rule != "expert_offline",
            instant_valid=rule != "bad_input",
            valid_run=self.valid_run,
            forecast_ok=ok or bool(rule),
            forecast_note=step.forecast_note,
            validity=validity,
            sensor_fault=det.sensor_fault,
            m=det.m,
            m_d=det.m_d,
            retrain_pending=det.retrain_pending,
            last_swap_s=self.last_swap_s,
            detector_note=det.note,
            model_note=self.model_note,
        )
        k = len(segment)
        return self.sup.update(t_next, segment.y, segment.u, segment.usp, k, operator, trust)
