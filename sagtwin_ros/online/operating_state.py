"""Operating states recognised online from the data: when a forecast is outside the twin's validity.

``sagtwin prepare`` keeps feed deficits (the feeder cannot follow its setpoint: ore starvation, a
blocked chute, a feeder at its limit) and the recovery after upsets out of the training data, so
the mill model has never seen them, and its forecasts there are extrapolations (on two fresh
simulated days, seed 11, the 2.5-min errors reached 2-3 % for pressure and 9-14 % for power in
the starvation hours, against 0.2 % / 1-3 % elsewhere). Online the same rules, with the thresholds
the model's data were prepared with (``metadata["qualification"]``), mark such instants:

``feed_deficit``
    the measured feed is more than ``feed_deficit_fraction`` below its setpoint;
``upset_recovery``
    the ``upset_margin_after_s`` after an upset (a feed deficit or a manual period lasting at least
    ``upset_min_s``): the charge refills, the expert takes the mill back.

A marked instant stays in the history (the forecasts go on, flagged), but its prediction error is
kept out of the detectors' tests and its row out of retraining windows. Stops, restarts and manual
periods themselves are the :class:`~sagtwin_ros.online.instants.Qualifier`'s (no forecast at all).
A model without these criteria (a data set without setpoints, older models) marks nothing.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from sagtwin_ros.online.instants import Instant, optional_float

#: validity category -> (short name, what it means); "" is a forecast within the model's validity
VALIDITY: dict[str, tuple[str, str]] = {
    "": ("valid", "within the data the model was trained on"),
    "feed_deficit": (
        "feed deficit",
        "the feeder cannot follow its setpoint (ore starvation, a blocked chute); the mill model was "
        "not trained on such data",
    ),
    "upset_recovery": (
        "upset recovery",
        "the recovery after a feed deficit or a manual period (the charge refills, the expert takes "
        "the mill back); kept out of the training data",
    ),
}


@dataclass(frozen=True)
class StateVerdict:
    """The validity of an instant: ``validity`` a :data:`VALIDITY` key, ``note`` one line."""

    validity: str = ""
    note: str = ""


class OperatingState:
    """Marks feed deficits and upset recoveries, instant by instant, in time order (``update``)."""

    def __init__(self, criteria: dict[str, Any] | None, instant_s: float = 30.0) -> None:
        c = dict(criteria or {})
        self.fraction = optional_float(c.get("feed_deficit_fraction"))
        upset_min = optional_float(c.get("upset_min_s"))
        margin = optional_float(c.get("upset_margin_after_s"))
        self.instant_s = float(instant_s)
        self.upset_min = None if upset_min is None else max(1, math.ceil(upset_min / instant_s))
        self.margin = 0 if margin is None else int(math.ceil(margin / instant_s))
        self._run = 0  # consecutive upset instants (feed deficit, expert offline)
        self._short = 0  # consecutive instants short of feed
        self._recovery_left = 0

    @classmethod
    def of_model(cls, tm: Any, instant_s: float = 30.0) -> OperatingState:
        return cls(tm.metadata.get("qualification"), instant_s)

    def update(self, inst: Instant, qualifies: bool, cause: str) -> StateVerdict:
        """The validity of ``inst``, given the :class:`Qualifier`'s verdict on it."""
        if not qualifies and cause in ("mill_stopped", "restart_transient"):
            # a stop: the restart margin of the qualifier takes over
            self._run = self._short = self._recovery_left = 0
            return StateVerdict()
        feed, sp = float(inst.u[0]), float(inst.sp[0])
        short = (
            self.fraction is not None
            and math.isfinite(feed)
            and math.isfinite(sp)
            and sp > 0.0
            and feed < (1.0 - self.fraction) * sp
        )
        self._short = self._short + 1 if short and qualifies else 0
        upset = (qualifies and short) or (not qualifies and cause == "expert_offline")
        if upset:
            self._run += 1
        else:
            if self.upset_min is not None and self._run >= self.upset_min:
                self._recovery_left = self.margin
            self._run = 0
        if not qualifies:
            return StateVerdict()
        if short:
            return StateVerdict(
                "feed_deficit",
                f"feed {feed:.0f} t/h is {100.0 * (1.0 - feed / sp):.0f} % below its setpoint {sp:.0f} t/h "
                f"for {self._short * self.instant_s:.0f} s (more than feed_deficit_fraction "
                f"{self.fraction:g}): outside the model's validity",
            )
        if self._recovery_left > 0:
            self._recovery_left -= 1
            done = self.margin - self._recovery_left
            return StateVerdict(
                "upset_recovery",
                f"recovery after an upset ({done} of {self.margin} instants): outside the model's validity",
            )
        return StateVerdict()
