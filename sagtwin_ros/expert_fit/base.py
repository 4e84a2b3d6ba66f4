"""Constants and small helpers shared by the expert-model adaptation (all relative: no mill's scale)."""

from __future__ import annotations

import math
from collections.abc import Sequence

from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.signals import CV_NAMES, MV_NAMES, SP_NAMES
from sagtwin_ros.twin.dataset import Segment

#: The robust spread: IQR / 1.349 (the standard deviation of normal data).
IQR_TO_STD = 1.349
#: Fewest finite instants of a variable to measure its scale.
MIN_SCALE_INSTANTS = 30
#: An MV whose spread is below this fraction of its level does not move (a fixed-speed mill).
FIXED_REL_SPREAD = 1e-3
#: A setpoint bound is "seen" when the logged setpoint arrives at its extreme this many times.
EVIDENT_ARRIVALS = 3
#: Percentiles (%) bracketing the logged setpoint values; extremes beyond them by more than
#: ``OUTLIER_GAP`` of their spread are outliers, not bounds.
BOUND_PERCENTILES = (0.1, 99.9)
OUTLIER_GAP = 0.5
#: Fraction of the logged range added beyond a bound that the data do not show as a bound, and
#: beyond the largest logged move for ``max_step``.
BOUND_MARGIN = 0.1
#: Percentile (%) of the logged per-cycle moves taken as the largest regular move.
STEP_PERCENTILE = 99.9
#: Fewest logged moves to estimate ``max_step`` (else the template's, mapped).
MIN_MOVES_FOR_STEP = 10
#: A move or distance smaller than this fraction of ``max_step`` counts as zero ("hold", "at the bound").
MOVE_TOL = 0.01
#: Significant digits of the numbers written into a scaled or fitted rule base.
DIGITS = 6

#: Thresholds of the agreement verdict (all relative: no mill's scale is assumed).
AGREEMENT_THRESHOLDS: dict[str, float] = {
    # refuse when fewer instants can be replayed
    "min_instants": 30,
    # refuse when a setpoint's logged values fall inside the rule base's [min, max] less often
    "min_coverage": 0.95,
    # per setpoint with at least this many logged moves: flag below these
    "min_moves": 10,
    "min_r2": 0.5,
    "min_sign_agreement": 0.8,
    # per setpoint the plant (almost) never moved: flag when the replay moves it more often than this
    "max_false_moves": 0.1,
}

_MV_OF_SP = dict(zip(SP_NAMES, MV_NAMES))
_SP_OF_MV = dict(zip(MV_NAMES, SP_NAMES))
_CV_SHORT = {"bp": CV_NAMES[0], "pw": CV_NAMES[1]}
_MV_SHORT = {"feed": MV_NAMES[0], "solids": MV_NAMES[1], "speed": MV_NAMES[2]}


def _round(x: float, digits: int = DIGITS) -> float:
    """``x`` to ``digits`` significant digits (infinities kept)."""
    x = float(x)
    if not math.isfinite(x) or x == 0.0:
        return x
    return float(f"{x:.{digits}g}")


def _segments(segments: Segment | Sequence[Segment]) -> list[Segment]:
    segs = [segments] if isinstance(segments, Segment) else list(segments)
    if not segs:
        raise SagtwinError("no data segments given")
    return segs
