"""Fit measures and the order selection of the regulatory model.

:func:`nrmse` per MV and :func:`select_order`: every order identified on the first part of the
record, free-run over the held-out tail, and the smallest order no higher order beats
significantly (an F-test on the effective number of independent residuals).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Iterable
from concurrent.futures import Executor
from typing import Any

import numpy as np
from scipy import stats
from scipy.fft import irfft, next_fast_len, rfft

from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.signals import MV_NAMES
from sagtwin_ros.twin.jobs import InlineExecutor, Note, run_job, summarise_notes
from sagtwin_ros.twin.regulatory.base import DT_S, _mad_sigma, _n_params
from sagtwin_ros.twin.regulatory.identification import _Data, _Loss
from sagtwin_ros.twin.regulatory.model import RegulatoryModel


def nrmse(u: Any, u_hat: Any) -> np.ndarray:
    """Normalised RMSE per MV: ``RMSE_j / std(u_j)`` over the rows where both are finite.

    0 is a perfect fit, 1 is no better than the mean. Returns ``(3,)`` (NaN for a constant MV).
    """
    u = np.asarray(u, dtype=float)
    u_hat = np.asarray(u_hat, dtype=float)
    ok = np.isfinite(u).all(axis=-1) & np.isfinite(u_hat).all(axis=-1)
    err = (u_hat - u)[ok]
    sd = u[ok].std(axis=0)
    varies = sd > 1e-12 * np.maximum(np.abs(u[ok].mean(axis=0)), 1.0)  # not constant (to rounding)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.sqrt((err**2).mean(axis=0)) / np.where(varies, sd, np.nan)


def select_order(
    usp: Any,
    u: Any,
    orders: Iterable[int] = range(1, 9),
    *,
    holdout: float = 0.25,
    alpha: float = 0.05,
    min_gain: float = 0.02,
    feedthrough: bool = True,
    max_iter: int = 60,
    loss: str = "cauchy",
    progress: Callable[[str], None] | None = None,
    dt_s: float = DT_S,
    constant_mvs: tuple[int, ...] = (),
    executor: Executor | None = None,
    notes: list[Note] | None = None,
) -> tuple[RegulatoryModel, list[dict[str, Any]]]:
    """Identify every order and keep the smallest whose fit no higher order beats significantly.

    Parameters
    ----------
    usp, u : array_like
        ``(T, 3)`` training setpoints and MVs ``[t/h, %, rpm]`` (one contiguous record).
    orders : iterable of int
        Orders tried (default 1..8).
    holdout : float
        Fraction of the record at its end held out for the comparison (default 0.25).
    alpha : float
        Significance level of the F-test (default 0.05).
    min_gain : float
        Smallest relative drop of the held-out RSS that counts as an improvement (default 0.02,
        i.e. about 1 % of the RMS error).
    feedthrough, max_iter, loss
        As in :meth:`RegulatoryModel.identify`.
    progress : callable, optional
        Called with a one-line message after each order.
    dt_s : float
        The record's instant period, s.
    constant_mvs : tuple of int
        MVs constant over the record, dropped from the models and from the test (module docstring).
    executor : concurrent.futures.Executor, optional
        Run the fits (every order, then the two final fits) through this executor, e.g. a
        :func:`~sagtwin_ros.twin.jobs.job_pool` of worker processes (default: one at a time, in
        this process). The results do not depend on it.
    notes : list, optional
        Warnings raised in worker processes are appended here as
        :class:`~sagtwin_ros.twin.jobs.Note` (without it, re-issued here as ``RuntimeWarning``).

    Returns
    -------
    model : RegulatoryModel
        The selected order re-identified on the whole record.
    table : list of dict
        One row per order, JSON/CSV-friendly: ``order``, ``n_params``, ``nrmse_<mv>`` per MV and
        ``nrmse_total`` (RMS of the three) of the free run over the held-out tail (continuing
        from the fit, ``e = 0``), ``rss`` (the test's held-out sum of squares), ``aic`` and
        ``bic`` (Gaussian, on the fitted part, same scaling), ``p_value`` (smallest F-test
        p-value against a higher order), ``max_gain`` (largest relative RSS drop by a higher
        order), ``beaten_by`` (the first higher order that beats it, or None), ``rho``
        (spectral radius), ``fit_s``, ``status`` and ``selected``.

    Notes
    -----
    The test. Order ``n`` is beaten by a higher order ``m`` when the F statistic
    ``((V_n - V_m) / (p_m - p_n)) / (V_m / (N_eff - p_m))`` is significant at ``alpha`` **and**
    ``(V_n - V_m) / V_n >= min_gain``; the smallest order that no higher order beats is selected.
    ``V`` is the held-out residual sum of squares of the free run with every MV's residuals
    divided by its robust (MAD) residual scale under the reference model (the order with the best
    held-out NRMSE), so that the MVs weigh by their noise level as the test's equal-variance
    assumption wants, and without the instants where the reference is off by more than 4 scales
    in any MV (gross errors no linear model describes: starvation, saturations), the same
    instants for every order. ``p`` counts the identifiable parameters ``n (m + l) + l m``;
    ``N_eff = 3 T_tail / tau`` with ``tau = 1 + 2 sum rho_k`` the integrated autocorrelation
    time of the bigger model's residuals (lags up to the first autocorrelation below 0.05), so
    the test counts independent residuals rather than samples. Held-out residuals, not the
    training ones, keep over-fitted orders from looking better. Why ``min_gain``: with 17,000
    instants a 1 % drop of the RSS (5 to 8 states on the simulated plant, no visible change in
    test NRMSE) is already "significant"; the paper asks for the smallest order without a
    significant improvement, which we read as statistically and practically significant.
    """
    orders = sorted({int(o) for o in orders})
    if not orders or orders[0] < 1:
        raise SagtwinError(f"regulatory order selection: orders must be positive integers, got {orders}")
    if not 0.0 < holdout < 0.9:
        raise SagtwinError(f"regulatory order selection: holdout must be in (0, 0.9), got {holdout}")
    if not 0.0 < alpha < 1.0:
        raise SagtwinError(f"regulatory order selection: alpha must be in (0, 1), got {alpha}")
    if not 0.0 <= min_gain < 1.0:
        raise SagtwinError(f"regulatory order selection: min_gain must be in [0, 1), got {min_gain}")
    data = _Data.from_arrays(usp, u, "regulatory order selection", constant_mvs)
    m_act, l_act = data.n_active
    outs = data.out_active  # the MVs the test compares (not the constant ones)
    t_all = data.usp.shape[0]
    t_fit = int(round(t_all * (1.0 - holdout)))
    if t_all - t_fit < 20:
        raise SagtwinError(f"regulatory order selection: {t_all} instants leave too short a held-out tail")
    fit_usp, fit_u = data.raw_usp[:t_fit], data.raw_u[:t_fit]
    tail_ok = data.valid[t_fit:]
    u_tail = data.raw_u[t_fit:]
    sd_tail = u_tail[tail_ok].std(axis=0)
    sd_tail = np.where(sd_tail > 0, sd_tail, 1.0)
    fit_ok = data.valid[:t_fit]
    rows: list[dict[str, Any]] = []
    models: dict[int, RegulatoryModel] = {}
    resid: dict[int, np.ndarray] = {}
    fit_resid: dict[int, np.ndarray] = {}
    collected: list[Note] = []
    kw = {
        "feedthrough": feedthrough,
        "max_iter": max_iter,
        "loss": loss,
        "dt_s": dt_s,
        "constant_mvs": constant_mvs,
    }
    pool = executor if executor is not None else InlineExecutor()
    futures = {  # largest orders first: that balances the workers
        n: pool.submit(run_job, f"regulatory order {n}", _order_job, fit_usp, fit_u, data.raw_usp, n, kw)
        for n in sorted(orders, reverse=True)
    }
    for n in orders:
        row: dict[str, Any] = {"order": n, "n_params": _n_params(n, feedthrough, m_act, l_act)}
        try:
            res = futures[n].result()
        except SagtwinError as exc:
            row.update(status=f"failed: {exc}", selected=False, fit_s=None)
            rows.append(row)
            if progress:
                progress(f"order {n}: failed ({exc})")
            continue
        collected.extend(res.notes)
        mdl, u_hat = res.value
        nr = nrmse(u_tail, u_hat[t_fit:])
        total = float(np.sqrt(np.mean(nr**2))) if outs.all() else float(np.sqrt(np.mean(nr[outs] ** 2)))
        row.update(
            {f"nrmse_{name}": float(v) if np.isfinite(v) else None for name, v in zip(MV_NAMES, nr)},
            nrmse_total=total,
            rho=mdl.spectral_radius,
            fit_s=round(res.seconds, 3),
            status="ok",
        )
        rows.append(row)
        models[n] = mdl
        r_tail = (u_hat[t_fit:] - u_tail)[tail_ok] / sd_tail[None, :]
        r_fit = (u_hat[:t_fit] - fit_u)[fit_ok] / sd_tail[None, :]
        resid[n] = r_tail if outs.all() else r_tail[:, outs]
        fit_resid[n] = r_fit if outs.all() else r_fit[:, outs]
        if progress:
            progress(
                f"order {n}: held-out NRMSE "
                + " ".join("-" if not np.isfinite(v) else f"{v:.4f}" for v in nr)
                + f" (total {row['nrmse_total']:.4f}), {row['fit_s']:.1f} s"
            )
    if not models:
        raise SagtwinError(f"regulatory order selection: no order could be identified ({rows[0]['status']})")
    ok_orders = sorted(models)
    by_order = {r["order"]: r for r in rows}
    # The test's residuals: each MV divided by its robust residual scale under the reference
    # model (the order with the best held-out NRMSE), so that the MVs weigh by their noise level
    # (the F-test's equal-variance assumption), and without the instants where the reference is
    # off by more than 4 scales in any MV (what no linear model describes: starvation,
    # saturations), the same instants for every order so that the sums stay comparable.
    ref = min(ok_orders, key=lambda o: by_order[o]["nrmse_total"])
    sig_tail = _mad_sigma(resid[ref])
    keep_tail = (np.abs(resid[ref]) <= 4.0 * sig_tail).all(axis=1)
    sig_fit = _mad_sigma(fit_resid[ref])
    keep_fit = (np.abs(fit_resid[ref]) <= 4.0 * sig_fit).all(axis=1)
    for n in ok_orders:
        resid[n] = resid[n][keep_tail] / sig_tail
        e_fit = fit_resid[n][keep_fit] / sig_fit
        n_fit = e_fit.size
        v_fit = max(float((e_fit**2).sum()) / n_fit, 1e-300)
        p = by_order[n]["n_params"] + n  # + x0
        by_order[n].update(
            rss=float((resid[n] ** 2).sum()),
            aic=float(n_fit * math.log(v_fit) + 2 * p),
            bic=float(n_fit * math.log(v_fit) + p * math.log(n_fit)),
            p_value=None,
        )
    for n in ok_orders:
        higher = [m for m in ok_orders if m > n]
        tests = [
            _f_test(resid[n], resid[m], by_order[n]["n_params"], by_order[m]["n_params"]) for m in higher
        ]
        v_n = by_order[n]["rss"]
        gains = [(v_n - by_order[m]["rss"]) / v_n if v_n > 0 else 0.0 for m in higher]
        beaten = [m for m, pv, g in zip(higher, tests, gains) if pv < alpha and g >= min_gain]
        by_order[n].update(
            p_value=min(tests) if tests else None,
            max_gain=max(gains) if gains else None,
            beaten_by=beaten[0] if beaten else None,
        )
    chosen = next(n for n in ok_orders if by_order[n]["beaten_by"] is None)
    for r in rows:
        r["selected"] = r["order"] == chosen
    # Eq. 4 on the whole record: from the subspace guess and from the held-out fit (simulation
    # error surfaces have local minima); the lower cost under a common residual scale wins.
    cold_f = pool.submit(run_job, f"regulatory order {chosen} (all instants)", _identify_job, data.raw_usp,
                         data.raw_u, chosen, kw, None)  # fmt: skip
    warm_f = pool.submit(run_job, f"regulatory order {chosen} (all instants, warm start)", _identify_job,
                         data.raw_usp, data.raw_u, chosen, kw, models[chosen])  # fmt: skip
    res = cold_f.result()
    collected.extend(res.notes)
    final = res.value
    try:
        res = warm_f.result()
        collected.extend(res.notes)
        warm = res.value
    except SagtwinError:
        warm = None
    if warm is not None:
        sigma = np.asarray(final.info["sigma"]) * final.scale  # physical units
        if _record_cost(warm, data, loss, sigma) < _record_cost(final, data, loss, sigma):
            final = warm
    final.info["selection"] = {
        "orders": ok_orders,
        "holdout": holdout,
        "alpha": alpha,
        "min_gain": min_gain,
        "test": "F-test on held-out RSS (MVs scaled by noise, gross errors out) with effective sample size",
        "reference_order": ref,
    }
    if progress:
        progress(f"selected order {chosen}; re-identified on all {t_all} instants")
    if notes is not None:
        notes.extend(collected)
    else:
        for note in summarise_notes(collected):
            warnings.warn(note.text(), RuntimeWarning, stacklevel=2)
    return final, rows


def _order_job(
    usp_fit: np.ndarray, u_fit: np.ndarray, usp_all: np.ndarray, n: int, kw: dict[str, Any]
) -> tuple[RegulatoryModel, np.ndarray]:
    """One order of :func:`select_order`: identified on the fitted part, free run over the record."""
    mdl = RegulatoryModel.identify(usp_fit, u_fit, n, **kw)
    return mdl, mdl.simulate(usp_all)  # continues from the fit's x0 through the tail, e = 0


def _identify_job(
    usp: np.ndarray, u: np.ndarray, n: int, kw: dict[str, Any], init: RegulatoryModel | None
) -> RegulatoryModel:
    """:meth:`RegulatoryModel.identify` as a job (module level: a worker process can run it)."""
    return RegulatoryModel.identify(usp, u, n, init=init, **kw)


def _record_cost(model: RegulatoryModel, data: _Data, loss: str, sigma: np.ndarray) -> float:
    """The identification cost of ``model``'s free run over ``data`` with residual scales ``sigma``."""
    err = (model.simulate(data.raw_usp) - data.raw_u)[data.valid]
    return _Loss(loss).evaluate(err.reshape(-1), np.tile(sigma, len(err)))[0]


def _f_test(err_small: np.ndarray, err_big: np.ndarray, p_small: int, p_big: int) -> float:
    """p-value of "the bigger model fits the held-out data better" (see :func:`select_order`)."""
    v_s = float((err_small**2).sum())
    v_b = float((err_big**2).sum())
    if v_b >= v_s:
        return 1.0
    tau = float(np.mean([_autocorr_time(err_big[:, j]) for j in range(err_big.shape[1])]))
    n_eff = err_big.size / max(tau, 1.0)
    dof2 = n_eff - p_big
    dof1 = p_big - p_small
    if dof2 < 1 or dof1 < 1:
        return 1.0
    f = ((v_s - v_b) / dof1) / (v_b / dof2)
    return float(stats.f.sf(f, dof1, dof2))


def _autocorr_time(r: np.ndarray, max_lag: int = 200) -> float:
    """Integrated autocorrelation time ``1 + 2 sum_k rho_k`` up to the first ``rho_k < 0.05``."""
    r = r - r.mean()
    var = float(r @ r)
    if var <= 0:
        return 1.0
    n = len(r)
    nfft = next_fast_len(2 * n)
    f = rfft(r, nfft)
    ac = irfft(f * np.conj(f), nfft)[: min(max_lag, n - 1) + 1] / var
    tau = 1.0
    for k in range(1, len(ac)):
        if ac[k] < 0.05:
            break
        tau += 2.0 * ac[k]
    return tau
