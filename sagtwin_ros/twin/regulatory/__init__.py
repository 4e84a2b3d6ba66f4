"""The regulatory control model (paper Eq. 2, 4, 6): MV setpoints -> MVs, a discrete state space.

The DCS loops of the three manipulated variables are one linear MIMO system sampled at the
instants of the prepared data (``dt_s``)::

    x[k+1] = A x[k] + B usp[k] + K e          (Eq. 2)
    u[k]   = C x[k] + D usp[k] + e

``usp`` the setpoints and ``u`` the MVs, both ``[feed t/h, solids %, speed rpm]``; ``e`` a constant
bias re-estimated online (Eq. 6). The parts, a module each:

- :mod:`~sagtwin_ros.twin.regulatory.model`: :class:`RegulatoryModel` and :class:`RegulatoryState`
  (prediction, the Eq. 6 estimate, saving and loading);
- :mod:`~sagtwin_ros.twin.regulatory.identification`: Eq. 4 (subspace initial guess, robust
  Levenberg-Marquardt refinement);
- :mod:`~sagtwin_ros.twin.regulatory.order`: :func:`nrmse` and :func:`select_order`;
- :mod:`~sagtwin_ros.twin.regulatory.base`: constants and checks they share.

Coordinates, the loss, constant MVs, ``K = 0``, stability and the order test, with why:
``docs/regulatory-model.md``.
"""

from __future__ import annotations

from sagtwin_ros.twin.regulatory.base import DT_S, FORMAT, FORMAT_VERSION, N_MV
from sagtwin_ros.twin.regulatory.model import RegulatoryModel, RegulatoryState, identify
from sagtwin_ros.twin.regulatory.order import nrmse, select_order

__all__ = [
    "DT_S",
    "FORMAT",
    "FORMAT_VERSION",
    "N_MV",
    "RegulatoryModel",
    "RegulatoryState",
    "identify",
    "nrmse",
    "select_order",
]
