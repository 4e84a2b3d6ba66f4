"""Benchmark the disturbance detector (``sagtwin_ros.detector``) and compare it with river's detectors.

Part 1, cost. For each CV (bearing pressure, motor power) a :class:`TrainingReference` of
``--n-train`` (default 16,000) training errors and 4 explanatory variables, then ``--updates``
(default 20,000) calls of ``DisturbanceDetector.update`` on a nominal AR(1) error stream, each timed
with ``perf_counter_ns``: median and p99 in microseconds per update per CV, with the default
settings (correlation test referenced to the training windows, serial correction of the mean and
KS tests) for both variance tests and with the classical iid tests (``correlation_reference="global"``,
``serial_correction=False``). In the same process a
naive baseline does what a straightforward implementation would do at each instant on the raw
arrays: ``scipy.stats.ttest_ind(equal_var=False)``, ``ks_2samp`` (which picks its asymptotic
method for |T| > 10,000), the F-test through ``scipy.stats.f``, ``levene(center="median")`` and
``pearsonr`` of P and of T for the Fisher z-tests (``--naive`` instants, default 300); the ratio of
the medians is the speed-up. The baseline's p-values are checked against those of the classical
detector (the same tests). Also timed: the one-off set-up of a default detector on a fresh
reference (the training windows' ``atanh r`` for every window size, the autocorrelation), the lazy
KS p-value (``DetectorVerdict.p_pdf``, cold and memoised) and the vectorised offline
``DisturbanceDetector.run``.

Part 2, detection (needs ``river``, a benchmark-only dependency: ``pip install river==0.26.1``).
A synthetic stream of ``--stream`` instants (default 12,000) with a known change at the middle,
for three disturbances (mean shift of 1 sigma, standard deviation x 2, and a new correlation 0.8 of
the error with the feed solids at an unchanged error distribution). ``M_D`` is calibrated with
Algorithm 1 on a separate nominal stream. Our detector (``auto_reset``: every retrain confirmed at
once) and :func:`run_river_peers` (ADWIN, KSWIN, PageHinkley, with their defaults and one tuned
setting each) report their false alarms before the change and their delay after it.

Prints markdown tables. Usage::

    .venv/bin/python benchmarks/bench_detector.py [--updates N] [--n-train N] [--naive N]
        [--stream N] [--seed S] [--no-river]
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path
from typing import Any

# One BLAS thread (set before numpy loads OpenBLAS): on this shared 2-core machine a multi-threaded
# BLAS oversubscribes the cores and makes the naive baseline's 16,000-sample pearsonr 5x slower and
# erratic; the detector's own 30 x 5 products are single-threaded either way.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402
from scipy import stats  # noqa: E402
from scipy.signal import lfilter  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from sagtwin_ros.detector import (  # noqa: E402
    DisturbanceDetector,
    TrainingReference,
    calibrate,
)
from sagtwin_ros.statistics import ks_pvalue  # noqa: E402

MV_MEANS = np.array([2500.0, 72.0, 9.5])  # t/h, %, rpm
MV_STDS = np.array([120.0, 1.5, 0.2])
CVS = {  # name: (mean of the CV in kPa or kW, its std, error std in %)
    "bearing_pressure_kpa": (6000.0, 60.0, 0.3),
    "motor_power_kw": (18000.0, 400.0, 1.5),
}
AR = 0.5  # lag-1 autocorrelation of the nominal errors
CLASSIC = {"correlation_reference": "global", "serial_correction": False}  # the iid tests
SETTINGS = {  # label: (variance test, settings)
    "default, f": ("f", {}),
    "default, brown_forsythe": ("brown_forsythe", {}),
    "classic (global r_T, iid), f": ("f", CLASSIC),
}


def make_stream(rng: np.random.Generator, n: int, cv: str, ar: float = AR) -> tuple[np.ndarray, np.ndarray]:
    """Nominal errors (%) and explanatory variables (CV, feed, solids, speed) for ``cv``."""
    mean, std, sigma = CVS[cv]
    xs = rng.standard_normal((n, 4))
    noise = lfilter([math.sqrt(1 - ar * ar)], [1.0, -ar], rng.standard_normal(n))
    errors = sigma * (0.3 * xs[:, 0] + math.sqrt(1 - 0.09) * noise)  # r_T ~ 0.3 with the CV
    explanatory = np.column_stack([mean + std * xs[:, 0], MV_MEANS + MV_STDS * xs[:, 1:]])
    return errors, explanatory


# --------------------------------------------------------------------------------------------------
# part 1: cost
# --------------------------------------------------------------------------------------------------


def naive_pvalues(p_err: np.ndarray, p_x: np.ndarray, t_err: np.ndarray, t_x: np.ndarray) -> dict:
    """All four tests from scratch with scipy.stats on the raw arrays (the baseline)."""
    n_p, n_t = len(p_err), len(t_err)
    welch = stats.ttest_ind(p_err, t_err, equal_var=False).pvalue
    ks = stats.ks_2samp(p_err, t_err).pvalue
    f = np.var(p_err, ddof=1) / np.var(t_err, ddof=1)
    f_p = min(1.0, 2 * min(stats.f.cdf(f, n_p - 1, n_t - 1), stats.f.sf(f, n_p - 1, n_t - 1)))
    bf = stats.levene(p_err, t_err, center="median").pvalue
    each = []
    for j in range(t_x.shape[1]):
        r_p = stats.pearsonr(p_err, p_x[:, j]).statistic
        r_t = stats.pearsonr(t_err, t_x[:, j]).statistic
        z = (np.arctanh(r_p) - np.arctanh(r_t)) / math.sqrt(1 / (n_p - 3) + 1 / (n_t - 3))
        each.append(2 * stats.norm.sf(abs(z)))
    corr = min(1.0, len(each) * min(each))
    return {"correlation": corr, "pdf": ks, "variance": f_p, "brown_forsythe": bf, "mean": welch}


def percentiles(us: np.ndarray) -> tuple[float, float]:
    return float(np.median(us)), float(np.percentile(us, 99))


def bench_cost(args: argparse.Namespace) -> None:
    print(f"## Cost per update (|T| = {args.n_train}, N_D = 30, 4 explanatory variables)\n")
    blas = os.environ.get("OPENBLAS_NUM_THREADS")
    print(
        f"load average before: {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores;"
        f" OPENBLAS_NUM_THREADS={blas}\n"
    )
    table = [
        "| CV | settings, variance test | updates | median us | p99 us | naive median us | naive p99 us"
        " | speed-up |",
        "|---|---|---|---|---|---|---|---|",
    ]
    extras = [
        "| CV | naive vs classic: max rel. p-value diff | default set-up ms | lazy KS p-value cold us"
        " | memoised us | run() us/instant | run() with KS p-values us/instant (cold) |",
        "|---|---|---|---|---|---|---|",
    ]
    worst = 0.0
    for c, cv in enumerate(CVS):
        rng = np.random.default_rng(args.seed + c)
        t_err, t_x = make_stream(rng, args.n_train, cv)
        t0 = time.perf_counter()
        ref = TrainingReference(t_err, t_x)
        DisturbanceDetector(ref)
        setup_ms = (time.perf_counter() - t0) * 1e3
        errors, explanatory = make_stream(rng, args.updates, cv)
        naive_us = []
        naive_det = DisturbanceDetector(ref, variance_test="f", **CLASSIC)
        worst_dp = 0.0
        for k in range(args.naive + 29):
            st = naive_det.update(errors[k], explanatory[k])
            if k < 29:
                continue
            p_err, p_x = errors[k - 29 : k + 1], explanatory[k - 29 : k + 1]
            t0 = time.perf_counter_ns()
            ref_p = naive_pvalues(p_err, p_x, t_err, t_x)
            naive_us.append((time.perf_counter_ns() - t0) / 1e3)
            ours = st.p_values
            for name in ("correlation", "pdf", "variance", "mean"):
                worst_dp = max(worst_dp, abs(ours[name] - ref_p[name]) / max(ref_p[name], 1e-300))
        n_med, n_p99 = percentiles(np.array(naive_us))
        for label, (variant, settings) in SETTINGS.items():
            det = DisturbanceDetector(ref, variance_test=variant, **settings)
            us = np.empty(args.updates)
            update = det.update
            clock = time.perf_counter_ns
            for k in range(args.updates):
                e, x = errors[k], explanatory[k]
                t0 = clock()
                update(e, x)
                us[k] = (clock() - t0) / 1e3
            med, p99 = percentiles(us[29:])  # the first 19 are insufficient, cheap
            worst = max(worst, med)
            table.append(
                f"| {cv} | {label} | {args.updates} | {med:.1f} | {p99:.1f} | {n_med:.0f} | {n_p99:.0f}"
                f" | {n_med / med:.0f}x |"
            )
        # the lazy KS p-value and the offline run
        statuses = [det.update(errors[k], explanatory[k]) for k in range(2000)]
        ks_pvalue.cache_clear()
        t0 = time.perf_counter()
        for st in statuses[-500:]:
            st.p_pdf  # noqa: B018 - timing the property
        cold = (time.perf_counter() - t0) / 500 * 1e6
        t0 = time.perf_counter()
        for st in statuses[-500:]:
            st.p_pdf  # noqa: B018
        warm = (time.perf_counter() - t0) / 500 * 1e6
        t0 = time.perf_counter()
        DisturbanceDetector(ref).run(errors, explanatory, ks_pvalues=False)
        run_us = (time.perf_counter() - t0) / args.updates * 1e6
        ks_pvalue.cache_clear()
        t0 = time.perf_counter()
        DisturbanceDetector(ref).run(errors, explanatory)
        run_ks_us = (time.perf_counter() - t0) / args.updates * 1e6
        extras.append(
            f"| {cv} | {worst_dp:.1e} | {setup_ms:.0f} | {cold:.0f} | {warm:.1f} | {run_us:.1f}"
            f" | {run_ks_us:.0f} |"
        )
    print("\n".join(table))
    print(f"\nnaive: {args.naive} instants per CV, every test from scratch on the raw arrays\n")
    print("\n".join(extras))
    print(f"\nload average after: {os.getloadavg()[0]:.2f}; worst median {worst:.1f} us (budget 100 us)\n")


# --------------------------------------------------------------------------------------------------
# part 2: detection delay and false alarms against river
# --------------------------------------------------------------------------------------------------


def _alarm_summary(alarms: list[int], onset_index: int) -> dict[str, Any]:
    before = [a for a in alarms if a < onset_index]
    after = [a for a in alarms if a >= onset_index]
    return {
        "false_alarms": len(before),
        "delay": (after[0] - onset_index) if after else None,
        "alarms_after": len(after),
    }


def run_river_peers(
    errors: np.ndarray, onset_index: int, *, scale: float | None = None, seed: int = 0
) -> list[dict[str, Any]]:
    """Run river's ADWIN, KSWIN and PageHinkley over an error stream with a known change point.

    Parameters
    ----------
    errors : numpy.ndarray, shape (n,)
        Prediction errors, percent; NaN/Inf instants are skipped (their indices are kept).
    onset_index : int
        Index of the first disturbed instant.
    scale : float, optional
        Scale of the nominal errors (percent) for the tuned PageHinkley; default the standard
        deviation of the finite errors before ``onset_index``.
    seed : int
        Seed of KSWIN's random sampling (river's default is unseeded).

    Returns
    -------
    list of dict
        One row per detector and setting: ``detector``, ``setting``, ``params``, ``false_alarms``
        (alarms before the onset), ``delay`` (instants from the onset to the first alarm at or
        after it; None if none), ``alarms_after``, ``us_per_update``.
    """
    from river import drift  # benchmark-only dependency, never imported by sagtwin_ros

    errors = np.asarray(errors, dtype=np.float64)
    finite = np.isfinite(errors)
    if scale is None:
        scale = float(np.std(errors[:onset_index][finite[:onset_index]]))
    peers = [
        ("ADWIN", "default", {}),
        ("ADWIN", "tuned", {"delta": 1e-5}),
        ("KSWIN", "default", {"seed": seed}),
        ("KSWIN", "tuned", {"alpha": 1e-5, "window_size": 300, "stat_size": 60, "seed": seed}),
        ("PageHinkley", "default", {}),
        (
            "PageHinkley",
            "tuned",
            {"delta": 0.25 * scale, "threshold": 25.0 * scale, "min_instances": 60, "alpha": 1.0},
        ),
    ]
    values = errors.tolist()
    rows = []
    for name, setting, params in peers:
        detector = getattr(drift, name)(**params)
        alarms = []
        t0 = time.perf_counter()
        for k, value in enumerate(values):
            if value != value or value in (math.inf, -math.inf):
                continue
            detector.update(value)
            if detector.drift_detected:
                alarms.append(k)
        elapsed = time.perf_counter() - t0
        shown = ", ".join(f"{k}={v:.3g}" if isinstance(v, float) else f"{k}={v}" for k, v in params.items())
        rows.append(
            {
                "detector": name,
                "setting": setting,
                "params": shown or "river defaults",
                **_alarm_summary(alarms, onset_index),
                "us_per_update": elapsed / max(1, int(finite.sum())) * 1e6,
            }
        )
    return rows


def disturb(kind: str, errors: np.ndarray, explanatory: np.ndarray, onset: int, sigma: float, rng) -> None:
    """Apply a disturbance in place from ``onset`` on."""
    post = slice(onset, len(errors))
    if kind == "mean shift +1 sigma":
        errors[post] += sigma
    elif kind == "std x 2":
        errors[post] *= 2.0
    elif kind == "correlation 0.8 with solids":
        xz = (explanatory[post, 2] - MV_MEANS[1]) / MV_STDS[1]
        noise = lfilter([math.sqrt(1 - AR * AR)], [1.0, -AR], rng.standard_normal(len(errors) - onset))
        errors[post] = sigma * (0.8 * xz + 0.6 * noise)


def bench_detection(args: argparse.Namespace) -> None:
    try:
        import river
    except ImportError:
        print("## Detection vs river: skipped (river not installed; pip install river==0.26.1)")
        return
    cv = "bearing_pressure_kpa"
    sigma = CVS[cv][2]
    rng = np.random.default_rng(args.seed + 100)
    t_err, t_x = make_stream(rng, args.n_train, cv)
    ref = TrainingReference(t_err, t_x)
    nominal_err, nominal_x = make_stream(rng, 20000, cv)
    cal = calibrate(nominal_err, nominal_x, 30, reference=ref, n_e_plus=60)
    print(f"## Detection vs river {river.__version__} ({cv}, AR(1) errors phi={AR}, sigma={sigma} %)\n")
    print(f"Calibration (Algorithm 1) on 20,000 nominal instants:\n\n```\n{cal.trace}\n```\n")
    onset = args.stream // 2
    print(f"Stream of {args.stream} instants, change at instant {onset}.\n")
    print("| disturbance | detector | setting | params | false alarms | delay | alarms after | us/update |")
    print("|---|---|---|---|---|---|---|---|")
    for kind in ("mean shift +1 sigma", "std x 2", "correlation 0.8 with solids"):
        errors, explanatory = make_stream(np.random.default_rng(args.seed + 200), args.stream, cv)
        disturb(kind, errors, explanatory, onset, sigma, np.random.default_rng(args.seed + 300))
        t0 = time.perf_counter()
        run = DisturbanceDetector(ref, m_d=cal.m_d).run(
            errors, explanatory, auto_reset=True, ks_pvalues=False
        )
        us = (time.perf_counter() - t0) / args.stream * 1e6
        ours = {
            "detector": "sagtwin (4 tests + M)",
            "setting": "calibrated",
            "params": f"N_D=30, alpha=0.01, M_D={cal.m_d}",
            **_alarm_summary(np.flatnonzero(run.retrain).tolist(), onset),
            "us_per_update": us,
        }
        for row in [ours, *run_river_peers(errors, onset)]:
            delay = "-" if row["delay"] is None else str(row["delay"])
            print(
                f"| {kind} | {row['detector']} | {row['setting']} | {row['params']} | {row['false_alarms']}"
                f" | {delay} | {row['alarms_after']} | {row['us_per_update']:.1f} |"
            )
    print(
        "\nfalse alarms: alarms before the change; delay: instants from the change to the first alarm"
        " after it; alarms after: all alarms after the change (each detector resets itself after an"
        " alarm; ours is reset at once, auto_reset=True). sagtwin's us/update is the offline run()."
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--updates", type=int, default=20000, help="timed updates per CV (default 20000)")
    parser.add_argument("--n-train", type=int, default=16000, help="training errors |T| (default 16000)")
    parser.add_argument("--naive", type=int, default=300, help="instants of the naive baseline (default 300)")
    parser.add_argument("--stream", type=int, default=12000, help="instants of the river comparison")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-river", action="store_true", help="skip the comparison with river")
    args = parser.parse_args(argv)
    bench_cost(args)
    if not args.no_river:
        bench_detection(args)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
