"""When the twin may advise: the supervisor's safety rules.

The supervisor advises y^LIM only while every rule below passes; otherwise it holds the operator's
y^LIM and says why (the first reason is the message's, all are listed). :class:`TrustInputs` is what
the caller knows at an instant (the in-process loop fills it from the tracker and the detectors,
the ``supervisor`` node from its topics); :func:`hold_reasons` applies the rules of
``supervisor.yaml: trust``. :data:`RULES` names each rule (the message's ``hold_rule`` field).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from sagtwin_ros.signals import CV_NAMES
from sagtwin_ros.supervisor.config import SupervisorConfig

#: rule -> what it means (the keys are the ``hold_rule`` values of the advice).
RULES: dict[str, str] = {
    "mill_stopped": "the mill is stopped or below its running minimums",
    "expert_offline": "the expert system is offline (the operator is in manual)",
    "bad_input": "no valid measurement of a CV or an MV at the newest instant (a dropout, a BAD value)",
    "stale_input": "the newest instant is older than trust.max_input_age_s",
    "warming_up": "too few valid instants in a row since a stop, an outage or a bad input",
    "forecast_refused": "the twin refused the forecast or produced a non-finite one",
    "outside_validity": "the forecast starts outside the model's validity (a feed deficit, an upset "
    "recovery, "
    "outside the training envelope)",
    "sensor_fault": "a sensor fault is suspected",
    "detector": "the detector's counter M is above trust.max_m_fraction of M_D",
    "retrain_pending": "a retrain of the mill model is pending",
    "model_swapped": "the mill model was swapped less than trust.hold_after_swap_s ago",
    "no_critical_limits": "the critical limits are not set",
}


@dataclass
class TrustInputs:
    """What is known at the decision instant ``t_s`` (epoch s).

    ``m``, ``m_d``: the detector's counter and threshold per CV (NaN: no detector);
    ``last_swap_s``: when the mill model was last swapped (NaN: never); ``validity``: the
    forecast's validity category ("" = valid); ``sensor_fault``: the suspected fault ("" = none);
    ``detector_note``, ``model_note``: why the detectors' statuses of the instant or the mill model
    in service are unknown ("" = known; the ``supervisor`` node's inputs).
    """

    t_s: float
    newest_instant_s: float
    running: bool = True
    expert_online: bool = True
    instant_valid: bool = True
    valid_run: int = 0
    forecast_ok: bool = True
    forecast_note: str = ""
    validity: str = ""
    sensor_fault: str = ""
    m: tuple[float, float] = (math.nan, math.nan)
    m_d: tuple[float, float] = (math.nan, math.nan)
    retrain_pending: bool = False
    last_swap_s: float = math.nan
    detector_note: str = ""  # why the detectors' word on the instant is missing ("" = it is not)
    model_note: str = ""  # why the mill model in service is not known ("" = it is)
    notes: list[str] = field(default_factory=list)


def hold_reasons(s: TrustInputs, cfg: SupervisorConfig) -> list[tuple[str, str]]:
    """``[(rule, reason)]`` of every rule that fires (empty: the twin may advise)."""
    out: list[tuple[str, str]] = []
    if cfg.critical is None:
        out.append(("no_critical_limits", "supervisor.critical is not set"))
    if not s.running:
        out.append(("mill_stopped", RULES["mill_stopped"]))
    if not s.expert_online:
        out.append(("expert_offline", RULES["expert_offline"]))
    if not s.instant_valid:
        out.append(("bad_input", RULES["bad_input"]))
    age = s.t_s - s.newest_instant_s
    if not math.isfinite(age) or age > cfg.max_input_age_s:
        out.append(
            (
                "stale_input",
                f"the newest instant is {age:.0f} s old (trust.max_input_age_s {cfg.max_input_age_s:g})",
            )
        )
    if s.valid_run < cfg.min_valid_instants:
        out.append(
            (
                "warming_up",
                f"{s.valid_run} valid instants in a row, {cfg.min_valid_instants} needed "
                "(trust.min_valid_instants)",
            )
        )
    if not s.forecast_ok:
        out.append(("forecast_refused", f"the twin refused the forecast: {s.forecast_note or 'no forecast'}"))
    if s.validity:
        out.append(("outside_validity", f"the forecast is outside the model's validity: {s.validity}"))
    if s.sensor_fault:
        out.append(("sensor_fault", f"suspected sensor fault: {s.sensor_fault}"))
    for name, m, m_d in zip(CV_NAMES, s.m, s.m_d, strict=True):
        if math.isfinite(m) and math.isfinite(m_d) and m > cfg.max_m_fraction * m_d:
            out.append(
                ("detector", f"detector M = {m:.0f} > {cfg.max_m_fraction:g} x M_D = {m_d:.0f} ({name})")
            )
    if s.detector_note:
        out.append(("detector", f"no word from the detector: {s.detector_note}"))
    if s.retrain_pending:
        out.append(("retrain_pending", RULES["retrain_pending"]))
    since = s.t_s - s.last_swap_s
    if math.isfinite(since) and since < cfg.hold_after_swap_s:
        out.append(
            (
                "model_swapped",
                f"the mill model was swapped {since:.0f} s ago (trust.hold_after_swap_s "
                f"{cfg.hold_after_swap_s:g})",
            )
        )
    if s.model_note:
        out.append(("model_swapped", s.model_note))
    return out


def hold_shares(n_instants: int, n_advising: int, first_rules: Mapping[str, int]) -> dict[str, Any]:
    """Shares of ``n_instants`` advice, in % of them: advising, holding, and holding per first rule
    (``first_rules``: rule -> instants it was the first to fire), the commonest rule first."""
    n = max(1, int(n_instants))
    advising = 100.0 * int(n_advising) / n
    return {
        "advising_pct": advising,
        "holding_pct": 100.0 - advising,
        "hold_reasons_pct": {
            k: 100.0 * v / n for k, v in sorted(first_rules.items(), key=lambda kv: (-kv[1], kv[0]))
        },
    }
