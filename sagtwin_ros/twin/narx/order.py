"""Order selection of the NARX mill model: lags x neurons on a grid, in parallel, with its table.

:func:`select_order` trains every (lags, neurons) of the grid (worker processes, seeded), keeps
the smallest model within tolerance of the best validation loss, and :func:`save_table` writes the
table the README and ``sagtwin identify`` print.
"""

from __future__ import annotations

import csv
import json
import math
import os
import sys
import warnings
from collections.abc import Callable, Sequence
from concurrent.futures import Executor
from pathlib import Path
from typing import Any

import numpy as np

from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.statistics import diebold_mariano
from sagtwin_ros.twin import lags as lagmod
from sagtwin_ros.twin.jobs import JobResult, Note, completed, job_pool, run_job, summarise_notes
from sagtwin_ros.twin.narx.base import (
    CV_KEYS,
    DEFAULT_LAGS,
    DEFAULT_NEURONS,
    DEFAULT_THREADS,
    TABLE_COLUMNS,
    _one_line,
    check_refine_steps,
)
from sagtwin_ros.twin.narx.model import NarxModel
from sagtwin_ros.twin.narx.training import _prepare, _safe_std, check_validation, split_index, train_narx


def _progress_bar(total: int, enabled: bool) -> Any:
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc="NARX order", unit="fit", file=sys.stderr, leave=False)


def _run_grid(
    y: np.ndarray,
    u: np.ndarray,
    combos: Sequence[tuple[int, int]],
    kw: dict[str, Any],
    executor: Executor,
    done: Callable[[tuple[int, int], JobResult], None],
) -> dict[tuple[int, int], JobResult]:
    """Fit every grid point through ``executor`` (largest fits first: that balances the workers)."""
    order = sorted(combos, key=lambda k: (-k[0] * k[1], k))
    futures = {
        executor.submit(run_job, f"NARX lags {m} neurons {h}", train_narx, y, u, m, h, **kw): (m, h)
        for m, h in order
    }
    out: dict[tuple[int, int], JobResult] = {}
    for fut in completed(futures):
        key = futures[fut]
        out[key] = fut.result()
        done(key, out[key])
    return out


def select_order(
    y: np.ndarray,
    u: np.ndarray,
    lags_grid: Sequence[int] = DEFAULT_LAGS,
    neurons_grid: Sequence[int] = DEFAULT_NEURONS,
    *,
    alpha: float = 0.05,
    tolerance: float = 0.02,
    grid_restarts: int = 2,
    restarts: int = 3,
    seed: int = 0,
    val_fraction: float = 0.2,
    threads: int = DEFAULT_THREADS,
    workers: int | None = None,
    progress: bool | Callable[[str], None] = False,
    refine_steps: int = 0,
    refit: bool = True,
    constant_inputs: tuple[int, ...] = (),
    executor: Executor | None = None,
    notes: list[Note] | None = None,
    validation: np.ndarray | None = None,
    **train_kw: Any,
) -> tuple[NarxModel, list[dict[str, Any]]]:
    """Select (lags, neurons) jointly for both CVs and train the chosen order (module docstring).

    Args:
        lags_grid, neurons_grid: candidate orders.
        alpha: significance level of the Diebold-Mariano test against the best combination
            (also used by the pruning of every fit).
        tolerance: relative validation-loss margin within which a combination is always accepted
            (also the margin the tanh units must beat the ARX by to be kept).
        grid_restarts: restarts per grid point; ``max(restarts, grid_restarts)`` for the retrained
            chosen order.
        threads: torch threads per fit; workers: processes fitting grid points in parallel
            (default ``min(2, cpu_count)``; results do not depend on it).
        progress: tqdm bar on stderr (True), or a callable given one line per finished fit.
        refine_steps: parallel-mode refinement horizon of the chosen order (default 0: off; the
            grid is always compared on the one-step fits of Eq. 5). ``refine_steps=5`` matches
            the twin's horizon.
        refit: re-solve the chosen order's bypass on all rows (default on, as the ARX peer is
            fitted on the whole segment).
        constant_inputs: MVs dropped from the regressors (see :func:`train_narx`).
        executor: run the fits (the grid and the chosen order) through this executor (e.g. the
            identification's :func:`~sagtwin_ros.twin.jobs.job_pool`, shared with the regulatory
            order selection) instead of a pool of ``workers`` made here.
        validation: bool per instant, True where held out (see :func:`train_narx`): the grid is
            compared, early-stopped and pruned on those instants instead of the last
            ``val_fraction`` of the series.
        notes: the warnings raised by the fits are appended here as
            :class:`~sagtwin_ros.twin.jobs.Note`; without it, those raised in worker processes
            are re-issued here as ``RuntimeWarning`` (one per kind, counted).
        train_kw: further :func:`train_narx` arguments (e.g. ``prune``, ``weight_decay``,
            ``linear_init``), for the grid and the chosen order.

    Returns the chosen model (trained with ``restarts``) and the grid table (:data:`TABLE_COLUMNS`;
    ``val_loss`` is the joint normalised validation MSE, ``p_value`` the DM p-value against the
    best, ``selected`` marks the choice).
    """
    if validation is None and not 0.0 < float(val_fraction) < 1.0:
        raise SagtwinError(f"order selection needs a validation fraction in (0, 1), got {val_fraction}")
    refine_steps = check_refine_steps(refine_steps)
    lags_list = sorted({lagmod.check_lags(v) for v in lags_grid})
    neurons_list = sorted({int(v) for v in neurons_grid})
    if not lags_list or not neurons_list or neurons_list[0] < 1:
        raise SagtwinError("order selection needs non-empty grids of lags >= 1 and neurons >= 1")
    constant_inputs = lagmod.check_mvs(constant_inputs)
    y_arr, u_arr = lagmod.check_series(y, u)
    u_held = lagmod.hold_constant(u_arr, constant_inputs)
    t = len(y_arr)
    max_lag = lags_list[-1]
    reg_max = lagmod.regression_matrix(y_arr, u_held, max_lag)
    if validation is not None:
        held = check_validation(validation, t)
    else:
        held = np.arange(t) >= split_index(t, val_fraction)
    k_val = reg_max.k[reg_max.valid & held[reg_max.k]]
    if k_val.size < 2:
        raise SagtwinError(
            f"lags={max_lag} leave {k_val.size} NaN-free validation instants in data of {t} instants"
        )
    # Common scale of the joint loss: the CVs' spread over the training instants.
    y_fit = y_arr[~held]
    y_fit = y_fit[~np.isnan(y_fit).any(axis=1)]
    scale = _safe_std(y_fit)
    mean = y_fit.mean(axis=0)

    combos = [(m, h) for m in lags_list for h in neurons_list]
    kw = dict(
        train_kw,
        restarts=grid_restarts,
        seed=seed,
        val_fraction=val_fraction,
        threads=threads,
        alpha=alpha,
        tolerance=tolerance,
        constant_inputs=constant_inputs,
    )
    if validation is not None:
        kw["validation"] = held
    for m, _ in combos:  # fail early (with the lags and length) rather than in a worker
        _prepare(y_arr, u_arr, m, val_fraction, constant_inputs, kw.get("validation"))
    if executor is None:
        with job_pool(workers) as pool:
            return select_order(
                y_arr, u_arr, lags_list, neurons_list, alpha=alpha, tolerance=tolerance,
                grid_restarts=grid_restarts, restarts=restarts, seed=seed, val_fraction=val_fraction,
                threads=threads, progress=progress, refine_steps=refine_steps, refit=refit,
                constant_inputs=constant_inputs, executor=pool, notes=notes, validation=validation,
                **train_kw,
            )  # fmt: skip
    collected: list[Note] = []
    bar = _progress_bar(len(combos), progress is True)

    def done(key: tuple[int, int], res: JobResult) -> None:
        collected.extend(res.notes)
        if bar is not None:
            bar.set_postfix_str(f"lags={key[0]} neurons={key[1]}")
            bar.update(1)
        elif callable(progress):
            progress(f"NARX lags {key[0]} neurons {key[1]}: {res.seconds:.1f} s")

    try:
        fitted = _run_grid(y_arr, u_arr, combos, kw, executor, done)
    finally:
        if bar is not None:
            bar.close()

    rows: list[dict[str, Any]] = []
    losses: dict[tuple[int, int], np.ndarray] = {}
    for m, h in combos:
        model, fit_s = fitted[(m, h)].value, fitted[(m, h)].seconds
        err = (model.simulate_one_step(y_arr, u_held) - y_arr) / scale
        k_tr = np.flatnonzero(~held)
        k_tr = k_tr[k_tr >= m]
        k_tr = k_tr[~np.isnan(err[k_tr]).any(axis=1)]
        mse_tr = (err[k_tr] ** 2).mean(axis=0)
        mse_va = (err[k_val] ** 2).mean(axis=0)
        losses[(m, h)] = (err[k_val] ** 2).sum(axis=1)
        row: dict[str, Any] = {"lags": m, "neurons": h, "n_params": model.n_params}
        for prefix, values in (("train_mse_norm", mse_tr), ("val_mse_norm", mse_va)):
            for j, key in enumerate(CV_KEYS):
                row[f"{prefix}_{key}"] = float(values[j])
        for prefix, values in (("train_rmse_pct", mse_tr), ("val_rmse_pct", mse_va)):
            for j, key in enumerate(CV_KEYS):
                row[f"{prefix}_{key}"] = float(100.0 * math.sqrt(values[j]) * scale[j] / mean[j])
        for j, key in enumerate(CV_KEYS):
            row[f"tanh_rms_{key}"] = float(model.metrics["tanh_rms_norm"][j])
        row["val_loss"] = float(losses[(m, h)].mean())
        row["fit_s"] = fit_s
        rows.append(row)

    best = min(combos, key=lambda c: (losses[c].mean(), c))
    best_loss = float(losses[best].mean())
    chosen = None
    for row, c in zip(rows, combos):
        p = 1.0 if c == best else diebold_mariano(losses[c] - losses[best]).p_value
        within = float(row["val_loss"]) <= (1.0 + tolerance) * best_loss
        row["p_value"] = p
        row["within_tolerance"] = bool(within)
        row["acceptable"] = bool(p >= alpha or within)
        row["selected"] = False
        if chosen is None and row["acceptable"]:
            chosen = c
            row["selected"] = True
    assert chosen is not None  # the best is always acceptable
    rows = [{k: r[k] for k in TABLE_COLUMNS} for r in rows]

    m, h = chosen
    final_restarts = max(int(restarts), int(grid_restarts))
    if final_restarts > grid_restarts or refine_steps or refit:
        final_kw = dict(kw, restarts=final_restarts, refine_steps=refine_steps, refit=bool(refit))
        res = executor.submit(
            run_job, "NARX chosen order", train_narx, y_arr, u_arr, m, h, **final_kw
        ).result()
        collected.extend(res.notes)
        model = res.value
        if callable(progress):
            progress(f"NARX chosen order retrained: {res.seconds:.1f} s")
    else:
        model = fitted[chosen].value
    if notes is not None:
        notes.extend(collected)
    else:
        for note in summarise_notes(collected):
            warnings.warn(note.text(), RuntimeWarning, stacklevel=2)
    model.metrics["order_selection"] = {
        "lags_grid": lags_list,
        "neurons_grid": neurons_list,
        "alpha": float(alpha),
        "tolerance": float(tolerance),
        "grid_restarts": int(grid_restarts),
        "best": {"lags": best[0], "neurons": best[1], "val_loss": best_loss},
        "selected": {"lags": m, "neurons": h},
        "n_val_instants": int(k_val.size),
        "validation": "tail" if validation is None else "mask",
        "test": "one-sided Diebold-Mariano, Newey-West HAC variance, HLN correction, t(N-1)",
        "final": {"restarts": final_restarts, "refit": bool(refit), "refine_steps": refine_steps},
    }
    return model, rows


def save_table(table: Sequence[dict[str, Any]], path: str | os.PathLike[str]) -> Path:
    """Write the order-selection table as JSON (``.json``) or CSV (any other suffix)."""
    p = Path(path)
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
        if p.suffix.lower() == ".json":
            p.write_text(json.dumps(list(table), indent=2) + "\n", encoding="utf-8")
        else:
            with p.open("w", newline="", encoding="utf-8") as fh:
                w = csv.DictWriter(fh, fieldnames=list(TABLE_COLUMNS), extrasaction="ignore")
                w.writeheader()
                w.writerows(table)
    except OSError as exc:
        raise SagtwinError(f"cannot write the order-selection table {p}: {_one_line(exc)}") from None
    return p
