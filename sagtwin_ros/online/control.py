"""The expert and regulatory models beside the measured process (the tracking mode of their nodes).

:class:`ExpertTracker` proposes, after every instant, the setpoints the plant's expert would apply
next and measures its agreement with those the plant applied; :class:`RegulatoryTracker`
re-estimates the MV loops' state and bias (Eq. 6) and predicts each instant's MVs from its measured
setpoints. Agreement and errors are percent of the measured value.
"""

from __future__ import annotations

from collections import deque
from typing import TYPE_CHECKING, Any

import numpy as np

from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.online.instants import Instant, RecentInstants
from sagtwin_ros.signals import CV_COLS, MEASURED_COLS, MV_COLS, SP_COLS

if TYPE_CHECKING:
    pass


def _append_pct(out: Any, diff: np.ndarray, ref: np.ndarray) -> None:
    """Append ``100 diff / ref`` (percent) to ``out`` when it is finite: a reference of zero, NaN
    or so close to zero that the ratio overflows (a bad reading) adds nothing to the statistics."""
    with np.errstate(all="ignore"):
        pct = 100.0 * np.asarray(diff, dtype=float) / np.asarray(ref, dtype=float)
    if np.isfinite(pct).all():
        out.append(pct)


class ExpertTracker:
    """The expert model beside the measured instants (the ``expert`` node in tracking mode): at
    every instant it proposes the setpoints of the next instant, as the plant's expert would, and
    measures its agreement with the setpoints the plant then applied.

    Args:
        expert: the expert model (:class:`sagtwin_ros.expert.ExpertSystem`).
        instant_s: the instant period, s.
        keep: instants of agreement kept for the statistics.
    """

    def __init__(self, expert: Any, instant_s: float = 30.0, keep: int = 2880) -> None:
        from collections import deque

        self.expert = expert
        self.instant_s = float(instant_s)
        self.recent = RecentInstants(expert.slope_instants + 1, self.instant_s)  # the slopes' window
        self.proposed: dict[float, np.ndarray] = {}
        self.agree: deque[np.ndarray] = deque(maxlen=int(keep))
        """Percent differences ``|proposed - applied| / |applied|`` [feed, solids, speed]."""
        self._lim: np.ndarray | None = None

    def update(self, inst: Instant, lim: np.ndarray | None = None) -> tuple[float, np.ndarray] | None:
        """``(t_next, setpoints (3,))`` proposed after ``inst``, or None (an incomplete window, no
        limits yet, a non-finite result). ``lim`` [kPa, kW] overrides the instant's y^LIM; a missing
        y^LIM keeps the last one in force."""
        w = self.recent.update(inst)
        t = round(inst.t_s, 3)
        prev = self.proposed.pop(t, None)
        for old in [key for key in self.proposed if key < t]:  # a gap: never answered
            del self.proposed[old]
        if prev is not None:
            _append_pct(self.agree, np.abs(prev - inst.sp), inst.sp)
        cand = np.asarray(inst.lim if lim is None else lim, dtype=float)
        if np.isfinite(cand).all():
            self._lim = cand
        if self._lim is None or not (np.isfinite(w[:, MEASURED_COLS]).all() and np.isfinite(inst.sp).all()):
            return None
        ex = self.expert
        Y, U = w[None, :, CV_COLS], w[None, :, MV_COLS]
        z = ex.raw_vector(Y[:, -1], ex.slopes(Y), U[:, -1], ex.slopes(U), inst.sp[None], self._lim[None])
        sp = np.asarray(ex.decide_raw(z).setpoints[0], dtype=float)
        if not np.isfinite(sp).all():
            return None
        t_next = inst.t_s + self.instant_s
        self.proposed[round(t_next, 3)] = sp
        return t_next, sp


class RegulatoryTracker:
    """The regulatory model beside the measured instants (the ``regulatory`` node in tracking
    mode): at every instant it re-estimates state and bias over the ``n_e`` instants before it (Eq.
    6, the twin's own rule for a window with NaN rows) and predicts the instant's MVs from its
    measured setpoints.

    Args:
        model: the regulatory model (:class:`sagtwin_ros.twin.regulatory.RegulatoryModel`).
        n_e: the Eq. 6 window, instants.
        instant_s: the instant period, s.
        keep: instants of prediction error kept for the statistics.
    """

    def __init__(self, model: Any, n_e: int, instant_s: float = 30.0, keep: int = 2880) -> None:
        from collections import deque

        self.model = model
        self.recent = RecentInstants(int(n_e) + 1, instant_s)
        self.err: deque[np.ndarray] = deque(maxlen=int(keep))
        """Percent errors of the predicted MVs against the measured ones [feed, solids, speed]."""
        self.note = ""
        """Why the last :meth:`update` gave no MVs ("" when it did)."""

    def update(self, inst: Instant) -> np.ndarray | None:
        """The MVs (3,) [t/h, %, rpm] predicted for ``inst``, or None (see :attr:`note`)."""
        w = self.recent.update(inst)
        past_sp, past_u = w[:-1, SP_COLS], w[:-1, MV_COLS]
        self.note = ""
        if not np.isfinite(inst.sp).all():
            self.note = "no measured setpoints at this instant"
            return None
        try:
            st = self.model.estimate(past_sp, past_u)
        except SagtwinError as exc:  # a thin window after a stop or an outage: warming up
            self.note = f"warming up: {exc}"
            return None
        _, u = self.model.step(
            np.asarray(st.x, dtype=float)[None, :], np.asarray(st.e, dtype=float)[None, :], inst.sp[None, :]
        )
        u = np.asarray(u, dtype=float)[0]
        if not np.isfinite(u).all():
            self.note = "the model produced non-finite MVs"
            return None
        _append_pct(self.err, u - inst.u, inst.u)
        return u
