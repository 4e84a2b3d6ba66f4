"""The supervisory layer: y^LIM advised through the twin on a moving horizon (the paper's Eq. 1).

ROS-free modules, one concept each (data flow: config -> intervals -> optimiser (search, trust) ->
closed_loop -> evaluation):

- :mod:`.config`: ``config/supervisor.yaml`` (horizon, move blocking, bounds, objective, search,
  trust rules), checked with one-line errors;
- :mod:`.intervals`: prediction intervals per horizon step and CV (split conformal), streaming
  ``update`` and a coverage check;
- :mod:`.search`: grid and cross-entropy searches of a box, batched;
- :mod:`.trust`: the safety rules under which the supervisor holds the operator's y^LIM;
- :mod:`.optimiser`: :class:`LimitSupervisor`, the objective and the decision (its ``update``);
- :mod:`.closed_loop`: the supervisor in closed loop with the simulated plant, and the policies it
  is compared with;
- :mod:`.evaluation`: ``sagtwin supervise`` (the comparison, its report and plots).
"""

from sagtwin_ros.supervisor.config import SupervisorConfig, load_supervisor_config
from sagtwin_ros.supervisor.intervals import ForecastIntervals
from sagtwin_ros.supervisor.optimiser import Advice, LimitSupervisor
from sagtwin_ros.supervisor.trust import RULES, TrustInputs, hold_reasons

__all__ = [
    "RULES",
    "Advice",
    "ForecastIntervals",
    "LimitSupervisor",
    "SupervisorConfig",
    "TrustInputs",
    "hold_reasons",
    "load_supervisor_config",
]
