"""The retrain threshold M_D from nominal errors: Algorithm 1 and its extrapolation to a deployment.

:func:`calibrate` runs the detector without retraining over nominal errors (one or several
segments) and raises ``M_D`` until the counter no longer reaches it (Algorithm 1, literally or in
one pass); with a false-alarm target the upper tail of the run lengths (:func:`run_lengths`,
:func:`run_length_tail`, geometric) sets the threshold for a deployment longer than the nominal set.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from sagtwin_ros.detector.base import MIN_WINDOW, check_int
from sagtwin_ros.detector.disturbance import DetectorRun, DisturbanceDetector
from sagtwin_ros.detector.reference import TrainingReference
from sagtwin_ros.errors import SagtwinError


@dataclass(frozen=True)
class CalibrationResult:
    """Result of :func:`calibrate` (Algorithm 1).

    Attributes
    ----------
    m_d : int
        Detected threshold ``M_D`` (instants): the first of ``N_D + 1, N_D + 2, ...`` that the
        counter never reaches over the nominal run.
    n_d : int
        Window size ``N_D`` used (instants).
    n_e_plus : int
        Extra instants ``N_E^+ >= 0``.
    n_e : int
        Retraining horizon ``N_E = M_D + N_E^+`` (instants).
    iterations : int
        Algorithm 1's iteration counter ``k`` at exit: the number of threshold increments
        (``m_d - n_d - 1``; the twin is simulated ``iterations + 1`` times by the literal loop).
    max_m : int
        Largest ``M`` over the nominal run.
    max_m_instant : int
        First instant (index into the nominal stream) where ``M = max_m``; -1 if ``M`` stayed 0.
    n_instants, n_evaluated, n_skipped : int
        Instants in the nominal stream, evaluated by the tests, and skipped for NaN/Inf input.
    rejection_rates : dict of str to float
        Fraction of evaluated instants at which each test (and ``any``) rejected.
    trace : str
        Human-readable summary of the iterations (a few lines).
    method : str
        ``"efficient"`` (one run) or ``"literal"`` (one run per threshold).
    m_d_algorithm1 : int
        Algorithm 1's threshold alone (``max(N_D + 1, max M + 1)``); ``m_d`` is larger only when the
        run-length tail (``false_alarm_target``) asks for more.
    tail : RunLengthTail or None
        The fitted run-length tail (None: no ``false_alarm_target``, or too few runs).
    """

    m_d: int
    n_d: int
    n_e_plus: int
    n_e: int
    iterations: int
    max_m: int
    max_m_instant: int
    n_instants: int
    n_evaluated: int
    n_skipped: int
    rejection_rates: dict[str, float] = field(default_factory=dict)
    trace: str = ""
    method: str = "efficient"
    m_d_algorithm1: int = 0
    tail: RunLengthTail | None = None


@dataclass(frozen=True)
class RunLengthTail:
    """Geometric tail of the nominal run lengths of rejections (:func:`run_length_tail`).

    Attributes
    ----------
    n_runs : int
        Runs of consecutive rejecting instants (``M`` from 1 up to its value before the next
        ``M = 0``) in the nominal stream.
    n_instants : int
        Instants of the nominal stream (the exposure of the rate).
    threshold : int
        ``u``: the fitted tail is that of the runs longer than ``u`` (``L > u``).
    n_exceed : int
        Runs longer than ``u``.
    q : float
        Continuation probability of the geometric tail, ``P(L >= m + 1 | L >= m)`` for ``m > u``
        (maximum likelihood: ``mean excess / (1 + mean excess)``, excess ``L - u - 1``).
    target : float
        Expected false retrain requests allowed per ``horizon`` instants.
    horizon : int
        Deployment horizon, instants (86,400 = 30 days of 30-s instants).
    m_d : int
        Smallest ``M_D >= u`` whose expected requests over ``horizon`` are ``<= target``.
    expected : float
        Expected requests over ``horizon`` at the final (calibrated) ``M_D``.
    expected_algorithm1 : float
        The same at Algorithm 1's ``M_D``.
    expected_lo, expected_hi : float
        90 % interval of ``expected`` (:meth:`expected_interval`: the sampling uncertainty of the
        tail's rate and of ``q``).
    """

    n_runs: int
    n_instants: int
    threshold: int
    n_exceed: int
    q: float
    target: float
    horizon: int
    m_d: int
    expected: float = math.nan
    expected_algorithm1: float = math.nan
    expected_lo: float = math.nan
    expected_hi: float = math.nan

    def expected_interval(
        self, m_d: int, level: float = 0.9, draws: int = 4000, seed: int = 0
    ) -> tuple[float, float]:
        """``level`` interval of :meth:`expected_requests` at ``m_d`` by parametric bootstrap: the
        number of runs longer than ``u`` is Poisson, their excesses geometric with the fitted ``q``;
        each draw refits ``q`` and the rate as the calibration does (seeded: deterministic)."""
        if m_d < self.threshold or self.n_exceed == 0:
            return math.nan, math.nan
        rng = np.random.default_rng(seed)
        out = np.empty(draws)
        per = self.horizon / max(self.n_instants, 1)
        for i in range(draws):
            n = int(rng.poisson(self.n_exceed))
            if n == 0:
                out[i] = 0.0
                continue
            excess = rng.geometric(1.0 - self.q, n) - 1.0 if self.q > 0 else np.zeros(n)
            q = float(excess.mean() / (1.0 + excess.mean()))
            out[i] = n * per * q ** (m_d - self.threshold)
        lo, hi = np.quantile(out, [(1.0 - level) / 2.0, (1.0 + level) / 2.0])
        return float(lo), float(hi)

    def expected_requests(self, m_d: int) -> float:
        """Expected requests (runs with ``L >= m_d + 1``) over ``horizon`` instants at ``m_d``."""
        rate = self.n_exceed / max(self.n_instants, 1) * self.horizon
        if m_d < self.threshold:
            return math.nan  # below the fitted tail
        return float(rate * self.q ** (m_d - self.threshold))


def run_lengths(m: Any) -> np.ndarray:
    """Lengths of the runs of rejections of a counter trajectory ``m`` (no retrain): the value of
    ``M`` just before each return to 0, and the last value if the stream ends inside a run."""
    m = np.asarray(m, dtype=np.int64)
    if len(m) == 0:
        return np.empty(0, dtype=np.int64)
    ends = np.flatnonzero((m[:-1] > 0) & (m[1:] == 0))
    out = m[ends]
    return np.append(out, m[-1]) if m[-1] > 0 else out


def tail_start(n: int, fraction: float, min_exceed: int) -> int:
    """Index, in ``n`` values sorted from the largest, of the threshold ``u`` of a peaks-over-threshold
    fit: the values above it are the upper ``fraction`` of the sample, at least ``min_exceed``."""
    return min(n - 1, max(int(min_exceed), int(math.ceil(fraction * n))))


def run_length_tail(
    lengths: Any,
    n_instants: int,
    *,
    target: float,
    horizon: int,
    fraction: float = 0.1,
    min_exceed: int = 10,
) -> RunLengthTail | None:
    """Extrapolate the nominal run-length maximum to a deployment horizon (peaks over threshold).

    A request is raised when a run of rejections reaches ``M_D + 1``. Over the finite nominal set
    Algorithm 1 sets ``M_D`` just above the longest run, so a longer stream (the maximum of more
    runs) exceeds it. Here the upper tail of the run lengths ``L`` is modelled as **geometric**
    beyond a threshold ``u``: ``P(L >= u + 1 + j) = P(L > u) q^j``, i.e. a run that is already
    long continues one more instant with a constant probability ``q`` (the discrete exponential,
    the generalised Pareto law with shape 0, the usual tail of run lengths of a stationary,
    mixing indicator). ``u`` is the value below the longest ``max(min_exceed, ceil(fraction n))``
    runs (the upper 10 % of the sample by default, DuMouchel's 1983 rule for tail estimation);
    ``q`` is the maximum-likelihood estimate on their excesses. The expected number of requests in
    ``horizon`` instants at threshold ``M_D`` is then ``horizon (n_exceed / n_instants)
    q^(M_D - u)``, and the returned ``m_d`` is the smallest ``M_D >= u`` for which it is at most
    ``target``. None if fewer than ``min_exceed`` runs are available (nothing to extrapolate).
    """
    L = np.sort(np.asarray(lengths, dtype=np.int64))[::-1]
    if len(L) < min_exceed + 1 or not (target > 0 and horizon > 0 and 0 < fraction <= 1):
        return None
    k = tail_start(len(L), fraction, min_exceed)
    u = int(L[k])
    exceed = L[L > u]
    if len(exceed) < min_exceed:  # ties at u: lower u until enough runs exceed it
        below = L[L <= u]
        u = int(below[min(len(below) - 1, min_exceed - len(exceed))]) if len(below) else 0
        exceed = L[L > u]
    excess = float((exceed - u - 1).mean())
    q = excess / (1.0 + excess)
    rate = len(exceed) / max(int(n_instants), 1) * horizon
    if rate <= target:
        m_d = u
    elif q <= 0.0:
        m_d = u + 1  # no run exceeded u + 1: the fitted tail ends there
    else:
        m_d = u + max(0, int(math.ceil(math.log(target / rate) / math.log(q) - 1e-9)))
    return RunLengthTail(len(L), int(n_instants), u, len(exceed), q, float(target), int(horizon), m_d)


def _trace_text(
    n_d: int, steps: list[tuple[int, int]], m_d: int, max_m: int, max_at: int, n_e_plus: int
) -> str:
    """Summarise Algorithm 1's loop: ``steps`` = (threshold, first instant where M >= threshold)."""
    lines = [f"M_D={thr}: reached (first M>={thr} at instant {at}) -> {thr + 1}" for thr, at in steps]
    if len(lines) > 6:
        lines = [*lines[:3], f"... {len(lines) - 5} more thresholds reached ...", *lines[-2:]]
    where = f" at instant {max_at}" if max_at >= 0 else ""
    lines.append(f"M_D={m_d}: not reached (max M={max_m}{where})")
    lines.append(
        f"=> M_D={m_d} (N_D={n_d}, {len(steps)} iterations); N_E = M_D + N_E^+ = {m_d} + {n_e_plus}"
        f" = {m_d + n_e_plus}"
    )
    return "\n".join(lines)


def calibrate(
    errors_nominal: Any,
    explanatory_nominal: Any,
    n_d: int = 30,
    *,
    reference: TrainingReference,
    alpha: float = 0.01,
    min_valid: int | None = None,
    n_e_plus: int = 0,
    variance_test: str = "f",
    correlation_reference: str = "windows",
    serial_correction: bool = True,
    method: str = "efficient",
    false_alarm_target: float | None = None,
    false_alarm_horizon: int = 86_400,
    tail_fraction: float = 0.1,
) -> CalibrationResult:
    """Find the retrain threshold ``M_D`` on nominal (disturbance-free) test errors: Algorithm 1.

    Starting at ``M_D = N_D + 1``, the detector (without retraining) is run over the nominal
    errors; while the counter reaches ``M >= M_D`` somewhere, ``M_D`` is increased by one.

    With ``false_alarm_target`` (expected false requests per ``false_alarm_horizon`` instants),
    Algorithm 1's threshold is then extrapolated to the deployment horizon: ``M_D = max(M_D of
    Algorithm 1, M_D of the geometric run-length tail)`` (:func:`run_length_tail`, fitted on the
    same nominal run, upper ``tail_fraction`` of its runs). Algorithm 1's value is the longest run
    of one finite nominal set plus one; a deployment many times longer sees longer runs (what that
    did in a 30-day soak: ``docs/detector.md``). The trace shows both steps.

    Parameters
    ----------
    errors_nominal : array_like, shape (n,), or a list of them
        Prediction errors of the twin on the nominal test set, percent (NaN/Inf skipped). A list
        holds several nominal segments: the detector starts afresh on each (as online after a
        stop), and Algorithm 1 and the tail see the runs of all of them.
    explanatory_nominal : array_like, shape (n, J), or a list of them (one per segment)
        Their explanatory variables.
    n_d : int
        Window size ``N_D``, instants.
    reference : TrainingReference
        The training errors T.
    alpha, min_valid, variance_test, correlation_reference, serial_correction
        As for :class:`DisturbanceDetector`.
    n_e_plus : int
        ``N_E^+ >= 0``, extra instants of the retraining horizon ``N_E = M_D + N_E^+``.
    method : {"efficient", "literal"}
        ``"efficient"``: one run; the ``M`` trajectory does not depend on ``M_D`` when no retrain
        happens, so ``M_D = max(N_D + 1, max M + 1)``. ``"literal"``: one run per threshold, as
        Algorithm 1 is written (for checking; ``max M - N_D`` runs).

    Returns
    -------
    CalibrationResult
    """
    n_e_plus = check_int(n_e_plus, "n_e_plus", 0)
    if method not in ("efficient", "literal"):
        raise SagtwinError(f"calibrate: method must be 'efficient' or 'literal', got {method!r}")

    if isinstance(errors_nominal, (list, tuple)):
        parts = list(zip(errors_nominal, explanatory_nominal, strict=True))
        if not parts:
            raise SagtwinError("calibrate: no nominal segment")
    else:
        parts = [(errors_nominal, explanatory_nominal)]

    def simulate(threshold: int) -> DetectorRun:
        runs = []
        for err, expl in parts:  # a fresh detector per segment: its instants are not one run
            detector = DisturbanceDetector(
                reference,
                n_d=n_d,
                alpha=alpha,
                min_valid=min_valid,
                m_d=threshold,
                variance_test=variance_test,
                correlation_reference=correlation_reference,
                serial_correction=serial_correction,
            )
            runs.append(detector.run(err, expl, ks_pvalues=False))
        return runs[0] if len(runs) == 1 else DetectorRun.concat(runs)

    n_d = check_int(n_d, "n_d", MIN_WINDOW)
    m_d = n_d + 1
    run = simulate(m_d)  # checks the other arguments too
    steps: list[tuple[int, int]] = []
    if method == "literal":
        while True:
            reached = run.m >= m_d  # Step 2: the counter over the moving window of the test errors
            if reached.any():  # Step 3: increment the threshold and the iteration counter
                steps.append((m_d, int(np.argmax(reached))))
                m_d += 1
                run = simulate(m_d)  # Step 1: simulate the twin on the test set with the new M_D
            else:  # Step 4: detected threshold
                break
    else:
        max_so_far = np.maximum.accumulate(run.m) if len(run.m) else run.m
        top = int(max_so_far[-1]) if len(run.m) else 0
        for threshold in range(m_d, top + 1):
            steps.append((threshold, int(np.searchsorted(max_so_far, threshold, side="left"))))
        m_d = max(m_d, top + 1)
    max_m = int(run.m.max()) if len(run.m) else 0
    max_at = int(np.argmax(run.m)) if max_m > 0 else -1
    trace = _trace_text(n_d, steps, m_d, max_m, max_at, n_e_plus)
    m_d_alg1 = m_d
    tail: RunLengthTail | None = None
    if false_alarm_target is not None:
        if not (isinstance(false_alarm_target, (int, float)) and false_alarm_target > 0):
            raise SagtwinError(f"calibrate: false_alarm_target must be > 0, got {false_alarm_target!r}")
        horizon = check_int(false_alarm_horizon, "false_alarm_horizon", 1)
        if not 0.0 < tail_fraction <= 1.0:
            raise SagtwinError(f"calibrate: tail_fraction must be in (0, 1], got {tail_fraction!r}")
        lengths = run_lengths(run.m)
        tail = run_length_tail(
            lengths, len(run.m), target=float(false_alarm_target), horizon=horizon, fraction=tail_fraction
        )
        if tail is None:
            trace = trace.rsplit("\n", 1)[0] + (
                f"\ntail: {len(lengths)} runs of rejections, too few to fit a tail: M_D stays {m_d}"
                f"\n=> M_D={m_d}; N_E = M_D + N_E^+ = {m_d} + {n_e_plus} = {m_d + n_e_plus}"
            )
        else:
            m_d = max(m_d_alg1, tail.m_d)
            expected_alg1 = tail.expected_requests(m_d_alg1)
            lo, hi = tail.expected_interval(m_d)
            tail = replace(
                tail,
                expected=tail.expected_requests(m_d),
                expected_algorithm1=expected_alg1,
                expected_lo=lo,
                expected_hi=hi,
            )
            trace = trace.rsplit("\n", 1)[0] + (
                f"\ntail: {tail.n_runs} runs of rejections in {tail.n_instants:,} instants; the "
                f"{tail.n_exceed} longer than u={tail.threshold} (upper {tail_fraction:.0%}) fit a geometric "
                f"tail, continuation q={tail.q:.4f}"
                f"\n  expected requests per {horizon:,} instants: {tail.expected_algorithm1:.3g} at "
                f"M_D={m_d_alg1} (Algorithm 1); <= {tail.target:g} from M_D={tail.m_d}"
                f"\n=> M_D = max({m_d_alg1}, {tail.m_d}) = {m_d} ({tail.expected:.3g} expected per "
                f"{horizon:,} instants, 90 % interval {tail.expected_lo:.2g}..{tail.expected_hi:.2g}); "
                f"N_E = M_D + N_E^+ = {m_d} + {n_e_plus} = {m_d + n_e_plus}"
            )
    return CalibrationResult(
        m_d=m_d,
        n_d=n_d,
        n_e_plus=n_e_plus,
        n_e=m_d + n_e_plus,
        iterations=len(steps),
        max_m=max_m,
        max_m_instant=max_at,
        n_instants=len(run.m),
        n_evaluated=int(run.evaluated.sum()),
        n_skipped=int(run.skipped.sum()),
        rejection_rates=run.rejection_rates(),
        trace=trace,
        method=method,
        m_d_algorithm1=m_d_alg1,
        tail=tail,
    )
