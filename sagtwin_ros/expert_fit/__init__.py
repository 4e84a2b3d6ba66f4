"""The expert model for another plant: scale a rule base, fit it, check its agreement.

The twin's expert model is a replica of the plant's expert system (paper section 2.1.1), run by the
one engine :class:`~sagtwin_ros.expert.ExpertSystem`. For a plant whose rule base is known, the user
writes its YAML (``docs/expert-rules.md``). Otherwise this module adapts a template
(``config/expert.yaml``) to the plant from its prepared data (:func:`rule_base_for_mill` runs the
whole path):

1. **Scale** (:func:`scale_rule_base`). The template records the operating point it was written for
   (``reference_scales``: per CV and MV a level = median and a spread = IQR / 1.349 of the 30-s
   instants); :func:`measure_scales` measures the same on the plant's data. Every variable ``v``
   gets one map ``x' = alpha_v + beta_v x`` from the template's units to the plant's, ``beta`` the
   ratio of the levels (the mill's size; ``scale_by="spread"``: of the spreads, which from one
   day of the reference mill to the next vary x2-5 where the levels vary by 2-6 %, the feed's
   by 30 %):

   * a CV: its margins ``y^LIM - y`` and slopes scale by ``beta`` (``alpha`` plays no part: both
     are differences); y^LIM itself (``default_limits``) is given by the caller;
   * an MV: the levels correspond (``alpha = level' - beta level``), unless the logged setpoints
     show where the plant's expert clips (:func:`setpoint_limits_from_data`,
     :func:`confirm_bounds`): the map is then anchored on that bound (both bounds seen: the map
     takes the template's ``[min, max]`` onto the plant's). The absolute inputs (``speed``,
     ``solids``, ``feed``, ``*_sp``) take the whole map, the differences (``feed_lag``, MV slopes)
     and the setpoint changes ``beta`` alone;
   * consequents: ``delta' = r beta_mv delta`` with ``r = cycle_s' / cycle_s`` (the same rate per
     minute); with ``x = (x' - alpha) / beta`` per input, ``c0' = r beta_mv (c0 - sum_j c1_j alpha_j /
     beta_j)`` and ``c1'_j = r beta_mv c1_j / beta_j``; ``slope_instants`` keeps its time span;
   * ``setpoint_limits``: a bound the logged setpoints show is taken as it is; one they do not show
     is the wider of the logged extreme widened by :data:`BOUND_MARGIN` of the logged range and the
     template's bound, mapped (a bound too narrow clamps the forecasts; one too wide rarely binds).
     Without logged setpoints the template's bounds, mapped, widened to cover the MV's own measured
     range; ``max_step`` likewise (the wider of the logged largest move and the template's, mapped);
   * an MV that does not move (a fixed-speed mill: spread below :data:`FIXED_REL_SPREAD` of its
     level, or named in ``fixed``) is *pinned*: its setpoint bounds become ``min = max`` (its logged
     setpoint, else its level), its labels are evaluated once at the template's bounds (a pinned MV
     has no room either way: ``at_max`` and ``at_min`` are true), terms that become always true are
     dropped, rules and states that become always false are removed, as are the actions on it (a
     rule left with no action is removed, or kept as a hold when it was its state's last).

   Scaling to the template's own scales returns the template (to 6 significant digits); scaling to
   a mill whose every variable is the reference's times a factor makes the same decisions in the
   new units.

2. **Calibrate** (:func:`calibrate_maps`), when setpoints are logged: the closed loop parks the
   process where two states meet, so the replay is sensitive to the maps at the % level; a
   coordinate search tunes each CV's ``beta`` and each MV's offset to the logged setpoints.

3. **Fit** (:func:`fit_consequents`), when setpoints are logged. With the memberships and the rule
   conditions fixed, the Sugeno output ``delta = sum_r w_r (c0_r + c1_r . x) / sum_r w_r`` (rules of
   the selected state only) is linear in the consequents: per setpoint, a least-squares fit of the
   template's terms (``first_order`` adds ``c1`` terms) on the normalised firing strengths, ridge-
   regularised towards the template (columns scaled to unit RMS, penalty ``ridge x N``) and, by
   default, robust (Huber loss, scale = 1.4826 x MAD of the first residuals). Terms whose rule fires
   with a total normalised strength below ``min_support`` instants keep the template's value.

4. **Agree** (:func:`agreement`): the one-step replay of the logged setpoints from the measured
   history, per setpoint, with a verdict ``ok`` / ``flag`` / ``refuse`` and its reason, for
   ``sagtwin evaluate``.

Timing of the replay (one home: :func:`replay_instants`), exactly as the plant's expert runs
(``plant/simulate.py``) and the twin's forecast (``twin/forecast.py``): the setpoints of instant
``k`` are decided from the medians of instant ``k-1``, the least-squares slopes over instants
``k-1-slope_instants .. k-1``, the setpoints of ``k-1`` and the limits y^LIM of ``k``. An instant
is replayable when that whole window lies inside one segment with a regular period (no time gap),
every value is finite and (when an ``online`` mask is given) the expert was online at ``k``.

Instants left out of the fit (counted in its report, per setpoint): not replayable; no state active
(the expert holds by its own rule: no consequent fires); zero firing strength in the selected state;
the logged setpoint at or beyond the rule base's bounds, or the previous one outside them (clipping
hides the action); a logged move at or beyond ``max_step`` (the step limit hides it). Not
detectable here, and so left to the robust loss: operator moves while the expert is flagged online,
instants the preparation bridged (interpolated) or Hampel-filtered, and setpoint changes that
straddle two instants when the plant's expert cycle is not aligned with the historian's windows.

Units: the rule base's (kPa, kW, t/h, %, rpm; slopes per minute; setpoint changes per cycle).

The parts, a module each: :mod:`~sagtwin_ros.expert_fit.scales` (what the data say),
:mod:`~sagtwin_ros.expert_fit.scaling` (step 1), :mod:`~sagtwin_ros.expert_fit.replay`,
:mod:`~sagtwin_ros.expert_fit.consequents` (step 2), :mod:`~sagtwin_ros.expert_fit.calibration`,
:mod:`~sagtwin_ros.expert_fit.agreement` (step 3) and :mod:`~sagtwin_ros.expert_fit.mill` (the whole
path, the YAML, the command); :mod:`~sagtwin_ros.expert_fit.base` holds their constants.
"""

from __future__ import annotations

from sagtwin_ros.expert_fit.agreement import (
    agreement,
    agreement_text,
)
from sagtwin_ros.expert_fit.base import (
    AGREEMENT_THRESHOLDS,
    BOUND_MARGIN,
    BOUND_PERCENTILES,
    DIGITS,
    EVIDENT_ARRIVALS,
    FIXED_REL_SPREAD,
    IQR_TO_STD,
    MIN_MOVES_FOR_STEP,
    MIN_SCALE_INSTANTS,
    MOVE_TOL,
    OUTLIER_GAP,
    STEP_PERCENTILE,
)
from sagtwin_ros.expert_fit.calibration import (
    CALIBRATED,
    CALIBRATION_BLOCK,
    calibrate_maps,
    replay_misfit,
)
from sagtwin_ros.expert_fit.consequents import (
    ConsequentFit,
    fit_consequents,
)
from sagtwin_ros.expert_fit.mill import (
    MillRuleBase,
    rule_base_for_mill,
    rule_base_yaml,
    run_expert_command,
    write_rule_base,
)
from sagtwin_ros.expert_fit.replay import (
    Replay,
    confirm_bounds,
    move_metrics,
    replay_instants,
)
from sagtwin_ros.expert_fit.scales import (
    Scale,
    SetpointRange,
    measure_scales,
    scales_block,
    setpoint_limits_from_data,
    template_scales,
)
from sagtwin_ros.expert_fit.scaling import (
    ScaledRuleBase,
    VariableMap,
    scale_rule_base,
)

__all__ = [
    "AGREEMENT_THRESHOLDS",
    "BOUND_MARGIN",
    "BOUND_PERCENTILES",
    "CALIBRATED",
    "CALIBRATION_BLOCK",
    "ConsequentFit",
    "DIGITS",
    "EVIDENT_ARRIVALS",
    "FIXED_REL_SPREAD",
    "IQR_TO_STD",
    "MIN_MOVES_FOR_STEP",
    "MIN_SCALE_INSTANTS",
    "MOVE_TOL",
    "MillRuleBase",
    "OUTLIER_GAP",
    "Replay",
    "STEP_PERCENTILE",
    "Scale",
    "ScaledRuleBase",
    "SetpointRange",
    "VariableMap",
    "agreement",
    "agreement_text",
    "calibrate_maps",
    "confirm_bounds",
    "fit_consequents",
    "measure_scales",
    "move_metrics",
    "replay_instants",
    "replay_misfit",
    "rule_base_for_mill",
    "rule_base_yaml",
    "run_expert_command",
    "scale_rule_base",
    "scales_block",
    "setpoint_limits_from_data",
    "template_scales",
    "write_rule_base",
]
