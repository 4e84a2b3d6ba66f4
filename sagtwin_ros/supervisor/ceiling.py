"""The highest y^LIM the supervisor may advise: below critical by the expert's overshoot, inside the data.

Two facts of the data bound the advice from above, per CV (bearing pressure kPa, motor power kW):

- **The expert's overshoot.** The expert system holds a CV near its limit, not under it: when the
  load turns, the CV rises past y^LIM before the feed cut takes hold. The advised y^LIM stays below
  the critical limit by the ``headroom_quantile`` of ``CV - y^LIM`` over the training data (the
  limits the expert ran under: logged, or the model's defaults where the export logs none), so a
  y^LIM at the ceiling crosses critical no more often than the expert crossed its own limits that far.
- **The twin's data.** Where ``within_envelope`` says so (per CV), the advised y^LIM stays within
  the p99.5 of the CV in the training data (the envelope of
  :class:`~sagtwin_ros.twin.model_dir.Envelope`): a limit the mill never ran at is a question the
  twin has no data to answer. The shipped setting keeps the pressure there (the pressure at which
  the mill overloads falls as the liners wear, which the twin does not see) and not the power (the
  motor rating is a fixed number of the drive, and the overshoot headroom alone keeps it).

:func:`advice_ceiling` gives the ceiling and what it came from (the report's ``ceiling``).
Units: kPa, kW.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.signals import CV_NAMES


def expert_overshoot(y: np.ndarray, lim: np.ndarray, quantile: float) -> np.ndarray:
    """``(2,)``: the ``quantile`` of ``y - lim`` per CV over the rows where both are finite, not
    below 0 (kPa, kW). ``y`` and ``lim`` are ``(n, 2)`` (CVs and the y^LIM in force)."""
    y, lim = np.asarray(y, dtype=float), np.asarray(lim, dtype=float)
    if y.shape != lim.shape or y.ndim != 2 or y.shape[1] != len(CV_NAMES):
        raise SagtwinError(f"expert overshoot: CVs {y.shape} and y^LIM {lim.shape} must both be (n, 2)")
    out = np.zeros(len(CV_NAMES))
    for j, name in enumerate(CV_NAMES):
        d = y[:, j] - lim[:, j]
        d = d[np.isfinite(d)]
        if d.size < 100:
            raise SagtwinError(
                f"expert overshoot: {d.size} instants with {name} and its y^LIM both finite (>= 100 "
                "needed); set supervisor.bounds.headroom_quantile: 0 to leave the headroom out"
            )
        out[j] = max(float(np.quantile(d, quantile)), 0.0) if quantile > 0 else 0.0
    return out


def advice_ceiling(
    critical: np.ndarray, quantile: float, within_envelope: Any, train: Any, envelope: Any = None
) -> tuple[np.ndarray, dict[str, Any]]:
    """The ceiling ``(2,)`` (kPa, kW) and its report: ``min(critical - overshoot, envelope p99.5)``
    (the envelope for the CVs where ``within_envelope``, a bool or one per CV, is true; ``train`` a
    :class:`~sagtwin_ros.twin.dataset.Segment`, ``envelope`` the model's)."""
    crit = np.asarray(critical, dtype=float)
    within = np.broadcast_to(np.asarray(within_envelope, dtype=bool), crit.shape)
    head = expert_overshoot(train.y, train.lim, quantile)
    ceiling = crit - head
    report: dict[str, Any] = {
        "critical": crit.tolist(),
        "headroom_quantile": quantile,
        "headroom": head.tolist(),
        "within_envelope": within.tolist(),
        "envelope_p995": None,
    }
    if within.any():
        if envelope is None:
            raise SagtwinError(
                "supervisor.bounds.within_envelope: the model has no training envelope (metadata.json: "
                "envelope); identify it again or set within_envelope: [false, false]"
            )
        p995 = envelope.limits(CV_NAMES)[1]
        report["envelope_p995"] = p995.tolist()
        ceiling = np.where(within, np.minimum(ceiling, p995), ceiling)
    report["ceiling"] = ceiling.tolist()
    report["binding"] = [
        "envelope" if within[j] and report["envelope_p995"][j] < crit[j] - head[j] else "headroom"
        for j in range(len(CV_NAMES))
    ]
    return ceiling, report
