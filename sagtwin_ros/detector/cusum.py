"""A CUSUM of the standardised prediction errors beside Algorithm 1: small lasting biases, located.

The paper's detector (:mod:`~sagtwin_ros.detector.disturbance`) asks for a retrain only after
``M_D`` consecutive windows reject, so a change costs at least ``M_D`` instants (73 x 30 s on the
default mill) whatever its size, and it does not say when the change began: the retraining window
of the last ``N_E`` instants then straddles the onset, the refitted bias is a compromise, and the
residual mismatch asks again (several retrains per change). Page's two-sided CUSUM of the errors'
mean answers both:

* ``z = clip((e - c) / s, -clip, +clip)`` with ``c`` the median and ``s`` the robust scale
  (:func:`~sagtwin_ros.statistics.robust_scale`) of the training errors T, so a shift is measured in
  the reference's own sigmas whatever the mill's scale (clipping bounds what one spike adds);
* ``S+ = max(0, S+ + z - k)`` and ``S- = max(0, S- - z - k)``, ``k`` the allowance (the half of the
  smallest shift worth detecting, in sigmas); a change is *located* when ``max(S+, S-) > h``, and its
  change point is the first instant of the excursion (the instant after the statistic was last 0,
  the classical CUSUM estimate of the onset);
* ``h`` is calibrated on nominal errors as ``M_D`` is (:func:`calibrate_cusum`): the upper tail of
  the nominal excursion maxima is fitted as exponential (peaks over threshold, shape 0) and ``h``
  is the smallest level whose expected false alarms per deployment horizon meet the target.

The online hand-shake (:class:`~sagtwin_ros.online.detection.DetectorBank`) retrains on the ``N_E``
instants *after* the change point, never across it. Nothing here imports ROS.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from sagtwin_ros.detector.calibration import tail_start
from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.statistics import robust_scale


@dataclass(frozen=True)
class CusumReference:
    """Centre ``c`` and scale ``s`` (percent, the errors' unit) that standardise the errors."""

    center: float
    scale: float

    @classmethod
    def fit(cls, errors: Any) -> CusumReference:
        """From the training errors T (percent; NaN skipped): their median and robust scale."""
        e = np.asarray(errors, dtype=float)
        e = e[np.isfinite(e)]
        if e.size < 2:
            raise SagtwinError(f"CUSUM reference: {e.size} finite training errors; need at least 2")
        s = robust_scale(e)
        if not s > 0.0:
            s = float(np.std(e))
        if not s > 0.0:
            raise SagtwinError("CUSUM reference: the training errors are constant; their scale must be > 0")
        return cls(float(np.median(e)), float(s))

    def standardise(self, errors: Any, clip: float) -> np.ndarray:
        """``clip((e - c) / s, -clip, clip)`` (sigmas; NaN stays NaN)."""
        z = (np.asarray(errors, dtype=float) - self.center) / self.scale
        return np.clip(z, -clip, clip)


def cusum_path(z: Any, k: float) -> np.ndarray:
    """``(n, 2)`` statistics ``S+, S-`` after each standardised error of ``z`` (NaN: unchanged)."""
    z = np.asarray(z, dtype=float)
    out = np.zeros((len(z), 2))
    sp = sm = 0.0
    for i, v in enumerate(z.tolist()):
        if v == v:  # finite (the values are clipped, so not infinite)
            sp = max(0.0, sp + v - k)
            sm = max(0.0, sm - v - k)
        out[i, 0] = sp
        out[i, 1] = sm
    return out


def excursion_maxima(path: Any) -> np.ndarray:
    """The maximum of each excursion of each one-sided statistic above 0 (an excursion still open
    at the end counts with its value so far)."""
    s = np.asarray(path, dtype=float)
    s = s.reshape(len(s), -1)
    out: list[float] = []
    for col in s.T:
        pos = col > 0.0
        edges = np.diff(np.concatenate(([0], pos.view(np.int8), [0])))
        for a, b in zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1), strict=True):
            out.append(float(col[a:b].max()))
    return np.asarray(out)


@dataclass(frozen=True)
class CusumCalibration:
    """The threshold ``h`` (sigmas) and how it was found (:func:`calibrate_cusum`).

    ``n_excursions`` excursions in ``n_instants`` nominal instants, their largest ``max_nominal``;
    the tail above ``u`` (``n_exceed`` maxima) has mean excess ``beta``; ``expected`` false alarms
    per ``horizon`` instants at ``h`` (the target is ``target``).
    """

    h: float
    k: float
    clip: float
    n_instants: int
    n_excursions: int
    max_nominal: float
    u: float
    n_exceed: int
    beta: float
    target: float
    horizon: int
    expected: float
    expected_lo: float = math.nan  #: 90 % interval of ``expected`` (parametric bootstrap)
    expected_hi: float = math.nan

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def calibrate_cusum(
    streams: list[Any],
    reference: CusumReference,
    *,
    k: float,
    clip: float,
    target: float,
    horizon: int,
    fraction: float = 0.1,
    min_exceed: int = 10,
) -> CusumCalibration:
    """``h`` from nominal error streams (percent; each starts afresh): the largest of the nominal
    maximum (as Algorithm 1 puts ``M_D`` above the longest run) and the level whose expected false
    alarms per ``horizon`` instants are ``target`` under an exponential tail of the excursion maxima
    fitted on their upper ``fraction`` (at least ``min_exceed``)."""
    maxima: list[np.ndarray] = []
    n = 0
    for e in streams:
        z = reference.standardise(e, clip)
        n += int(np.isfinite(z).sum())
        maxima.append(excursion_maxima(cusum_path(z, k)))
    m = np.sort(np.concatenate(maxima) if maxima else np.empty(0))[::-1]
    if len(m) < min_exceed + 1 or n == 0:
        raise SagtwinError(
            f"CUSUM calibration: {len(m)} excursions in {n} nominal instants are too few to fit the tail "
            f"(need > {min_exceed}); use more nominal data or set cusum_h in detector.yaml"
        )
    top = tail_start(len(m), fraction, min_exceed)
    u = float(m[top])
    exceed = m[m > u]
    beta = float((exceed - u).mean()) if len(exceed) else 0.0
    rate = len(exceed) / n * horizon  # exceedances of u per horizon
    if rate <= target or beta <= 0.0:
        h_tail = u
    else:
        h_tail = u + beta * math.log(rate / target)
    h = max(h_tail, float(m[0]))
    expected = rate * math.exp(-(h - u) / beta) if beta > 0 else 0.0
    lo, hi = _expected_interval(len(exceed), beta, h - u, horizon / n)
    return CusumCalibration(
        h=float(h),
        k=float(k),
        clip=float(clip),
        n_instants=n,
        n_excursions=len(m),
        max_nominal=float(m[0]),
        u=u,
        n_exceed=len(exceed),
        beta=beta,
        target=float(target),
        horizon=int(horizon),
        expected=float(expected),
        expected_lo=lo,
        expected_hi=hi,
    )


def _expected_interval(
    n_exceed: int, beta: float, over: float, per: float, level: float = 0.9, draws: int = 4000
) -> tuple[float, float]:
    """``level`` interval of the expected false alarms ``n per exp(-over / beta)`` by parametric
    bootstrap (the exceedances Poisson, their excesses exponential; each draw refits ``beta``)."""
    if n_exceed == 0 or beta <= 0.0:
        return 0.0, 0.0
    rng = np.random.default_rng(0)
    out = np.empty(draws)
    for i in range(draws):
        n = int(rng.poisson(n_exceed))
        b = float(rng.exponential(beta, n).mean()) if n else 0.0
        out[i] = n * per * math.exp(-over / b) if b > 0 else 0.0
    lo, hi = np.quantile(out, [(1.0 - level) / 2.0, (1.0 + level) / 2.0])
    return float(lo), float(hi)


@dataclass(frozen=True)
class CusumVerdict:
    """The CUSUM after one instant: ``s_pos``, ``s_neg`` (sigmas), ``h``; ``alarm`` while the
    statistic is above ``h`` (a change located); ``since`` instants since the change point (0 when
    no excursion is open); ``direction`` +1 the model over-predicts (errors above the reference),
    -1 under-predicts, 0 none."""

    s_pos: float
    s_neg: float
    h: float
    alarm: bool
    since: int
    direction: int

    @property
    def statistic(self) -> float:
        return max(self.s_pos, self.s_neg)


class CusumDetector:
    """The streaming two-sided CUSUM of one CV's errors (one ``update`` per instant, state inside).

    ``since`` counts every instant since the change point, valid or not (the retraining window is
    a number of instants, NaN rows included); a NaN error leaves the statistics unchanged.
    """

    def __init__(self, reference: CusumReference, *, k: float, clip: float, h: float) -> None:
        if not (k >= 0.0 and clip > k and h > 0.0):
            raise SagtwinError(
                f"CUSUM: need cusum_k >= 0, cusum_clip > cusum_k and h > 0; got k={k}, clip={clip}, h={h}"
            )
        self.reference = reference
        self.k = float(k)
        self.clip = float(clip)
        self.h = float(h)
        self.reset()

    def reset(self) -> None:
        """Start again: both statistics 0, no change point."""
        self._sp = 0.0
        self._sm = 0.0
        self._open_p = 0  # instants since the excursion of S+ began (0: none open)
        self._open_m = 0

    def state(self) -> list[float]:
        """``[S+, S-, open+, open-]``: what :meth:`restore` needs to go on exactly (JSON-able)."""
        return [self._sp, self._sm, float(self._open_p), float(self._open_m)]

    def restore(self, state: Any) -> None:
        """Go on from a :meth:`state` (a respawned detector whose history is shorter than the
        excursion); a malformed state raises :class:`SagtwinError`."""
        try:
            sp, sm, op, om = (float(v) for v in state)
        except (TypeError, ValueError):
            raise SagtwinError(f"CUSUM state: expected [S+, S-, open+, open-], got {state!r}") from None
        if not all(math.isfinite(v) and v >= 0.0 for v in (sp, sm, op, om)):
            raise SagtwinError(f"CUSUM state: values must be finite and >= 0, got {state!r}")
        self._sp, self._sm, self._open_p, self._open_m = sp, sm, int(op), int(om)

    def update(self, error: float) -> CusumVerdict:
        """Feed one error (percent; NaN = skipped) and return the state after it."""
        z = (float(error) - self.reference.center) / self.reference.scale
        if z == z and abs(z) != math.inf:
            z = min(self.clip, max(-self.clip, z))
            self._sp = max(0.0, self._sp + z - self.k)
            self._sm = max(0.0, self._sm - z - self.k)
            self._open_p = self._open_p + 1 if self._sp > 0.0 else 0
            self._open_m = self._open_m + 1 if self._sm > 0.0 else 0
        else:
            self._open_p += 1 if self._open_p else 0
            self._open_m += 1 if self._open_m else 0
        up = self._sp >= self._sm
        stat = self._sp if up else self._sm
        alarm = stat > self.h
        return CusumVerdict(
            self._sp,
            self._sm,
            self.h,
            alarm,
            (self._open_p if up else self._open_m) if stat > 0.0 else 0,
            (1 if up else -1) if alarm else 0,
        )
