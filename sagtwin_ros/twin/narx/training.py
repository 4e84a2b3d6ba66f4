"""Training of the NARX mill model (paper Eq. 5): torch fits, multi-step refinement and unit pruning.

:func:`train_narx` fits one network per CV on the training rows (seeded restarts from the ARX
solution, weight decay), refines it on the multi-step free run, and prunes the tanh units that
do not beat the linear part significantly on validation (Diebold-Mariano,
:mod:`sagtwin_ros.statistics`).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import numpy as np

from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.statistics import diebold_mariano
from sagtwin_ros.twin import lags as lagmod
from sagtwin_ros.twin.narx.base import (
    _TINY_GAIN,
    DEFAULT_THREADS,
    DEFAULT_WEIGHT_DECAY,
    check_neurons,
    check_refine_steps,
    forward,
)
from sagtwin_ros.twin.narx.model import _WEIGHTS, NarxModel, _x_scaling


@contextmanager
def torch_settings(threads: int) -> Iterator[None]:
    """Deterministic algorithms and ``threads`` intra-op threads for the block; restored afterwards."""
    import torch

    prev_threads = torch.get_num_threads()
    prev_det = torch.are_deterministic_algorithms_enabled()
    torch.set_num_threads(max(1, int(threads)))
    torch.use_deterministic_algorithms(True)
    try:
        yield
    finally:
        torch.set_num_threads(prev_threads)
        torch.use_deterministic_algorithms(prev_det)


@dataclass
class _Prepared:
    """A segment turned into normalised regression rows, split into training and validation."""

    lags: int
    x: np.ndarray  # (R, d) every regression row, normalised (NaN where the row is invalid)
    y: np.ndarray  # (R, 2) targets, normalised
    k: np.ndarray  # (R,) target instants
    valid: np.ndarray  # (R,) NaN-free rows
    train: np.ndarray  # (R,) valid rows before the split
    val: np.ndarray  # (R,) valid rows from the split on
    y_mean: np.ndarray
    y_std: np.ndarray
    u_mean: np.ndarray
    u_std: np.ndarray
    k_split: int  # first validation instant of a tail split; -1 for a validation mask
    n_instants: int
    constant_inputs: tuple[int, ...] = ()

    @property
    def x_train(self) -> np.ndarray:
        return self.x[self.train]

    @property
    def y_train(self) -> np.ndarray:
        return self.y[self.train]

    @property
    def x_val(self) -> np.ndarray:
        return self.x[self.val]

    @property
    def y_val(self) -> np.ndarray:
        return self.y[self.val]


def split_index(n_instants: int, val_fraction: float) -> int:
    """First validation instant: the last ``val_fraction`` of the segment is held out."""
    return int(round((1.0 - float(val_fraction)) * n_instants))


def _safe_std(a: np.ndarray) -> np.ndarray:
    s = a.std(axis=0)
    return np.where(s > 1e-12 * np.maximum(1.0, np.abs(a.mean(axis=0))), s, 1.0)


def check_validation(validation: Any, n_instants: int) -> np.ndarray:
    """A validation mask as a bool array ``(n_instants,)`` (True: a held-out instant), or SagtwinError."""
    v = np.asarray(validation)
    if v.shape != (n_instants,) or v.dtype != bool:
        raise SagtwinError(
            f"the validation mask must be a bool array of one value per instant ({n_instants}), "
            f"got {v.dtype} {v.shape}"
        )
    return v


def split_rows(reg: lagmod.Regression, validation: np.ndarray, lags: int) -> tuple[np.ndarray, np.ndarray]:
    """``(train, val)`` row masks of a regression for a validation mask over its instants.

    A valid row is a validation row when its target instant is held out, a training row when none
    of the instants it touches (``k - lags .. k``) is: the rows whose history reaches into a
    held-out block are in neither part, so no held-out value enters a training row.
    """
    held = np.concatenate(([0], np.cumsum(validation, dtype=np.int64)))
    touched = held[reg.k + 1] - held[reg.k - lags]  # held-out instants among k - lags .. k
    return reg.valid & (touched == 0), reg.valid & validation[reg.k]


def _prepare(
    y: np.ndarray,
    u: np.ndarray,
    lags: int,
    val_fraction: float,
    constant_inputs: tuple[int, ...] = (),
    validation: np.ndarray | None = None,
) -> _Prepared:
    """The regression rows of a segment, normalised; constant inputs held at one value (their median).

    ``validation`` (bool per instant) holds those instants out (:func:`split_rows`); without it the
    last ``val_fraction`` of the instants is held out. A held input's normalised columns are
    exactly 0 (mean = the value, std 1), so its weights have no effect on the fit;
    :func:`train_narx` sets them to 0.
    """
    if not 0.0 <= float(val_fraction) < 1.0:
        raise SagtwinError(f"val_fraction must be in [0, 1), got {val_fraction}")
    y_arr, u_arr = lagmod.check_series(y, u)
    u_arr = lagmod.hold_constant(u_arr, constant_inputs)
    reg = lagmod.regression_matrix(y_arr, u_arr, lags)
    t = len(y_arr)
    if validation is not None:
        k_split = -1
        tr, va = split_rows(reg, check_validation(validation, t), lags)
        held_out = bool(validation.any())
    else:
        k_split = split_index(t, val_fraction)
        tr = reg.valid & (reg.k < k_split)
        va = reg.valid & (reg.k >= k_split)
        held_out = val_fraction > 0
    need = lagmod.n_features(lags) + 1
    if tr.sum() < need or (held_out and va.sum() < 1):
        raise SagtwinError(
            f"lags={lags} need at least {need} NaN-free training regression rows and one validation row; "
            f"the data have {t} instants ({int(tr.sum())} and {int(va.sum())} usable rows)"
        )
    k_tr = reg.k[tr]
    y_mean, y_std = y_arr[k_tr].mean(axis=0), _safe_std(y_arr[k_tr])
    u_mean, u_std = u_arr[k_tr].mean(axis=0), _safe_std(u_arr[k_tr])
    for j in constant_inputs:  # exactly the held value: the normalised column is exactly 0
        u_mean[j], u_std[j] = u_arr[0, j], 1.0
    x_mean, x_std = _x_scaling(lags, y_mean, y_std, u_mean, u_std)
    return _Prepared(
        lags=lags,
        x=(reg.x - x_mean) / x_std,
        y=(reg.y - y_mean) / y_std,
        k=reg.k,
        valid=reg.valid,
        train=tr,
        val=va,
        y_mean=y_mean,
        y_std=y_std,
        u_mean=u_mean,
        u_std=u_std,
        k_split=k_split,
        n_instants=t,
        constant_inputs=tuple(constant_inputs),
    )


def _drop_constant(net: list[np.ndarray], cols: np.ndarray) -> list[np.ndarray]:
    """One CV's network with the rows of ``L`` and ``W1`` of the dropped inputs set to exactly 0."""
    if not cols.size:
        return net
    L, W1, b1, W2, b2 = (np.array(a) for a in net)
    L[cols] = 0.0
    W1[cols] = 0.0
    return [L, W1, b1, W2, b2]


def _restart_generator(seed: int, cv: int, restart: int) -> Any:
    import torch

    state = np.random.SeedSequence([int(seed), int(cv), int(restart)]).generate_state(2, dtype=np.uint32)
    return torch.Generator().manual_seed(int(state[0]) << 32 | int(state[1]))


def arx_solution(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, float]:
    """Least-squares ``(coef (d,), intercept)`` of ``y ~ x @ coef + intercept`` (normalised rows)."""
    a = np.column_stack((x, np.ones(len(x))))
    coef = np.linalg.lstsq(a, y, rcond=None)[0]
    return coef[:-1], float(coef[-1])


def _init_params(x: np.ndarray, y: np.ndarray, neurons: int, linear: bool, gen: Any) -> list:
    """Initial ``[L (d, 1), W1 (d, h), b1 (h,), W2 (h, 1), b2 (1,)]`` (float64 tensors) for one CV.

    ``linear``: the bypass at the least-squares ARX solution of the rows and the tanh part small
    (output weights ``1e-3 N(0, 1/h)``): the network starts as the ARX. Else ``L = 0`` and a
    full-scale random tanh part. Either way ``W1 ~ N(0, 1/d)``, ``b1 ~ N(0, 0.25)``, drawn first.
    """
    import torch

    d, h = x.shape[1], neurons
    f64 = torch.float64
    W1 = torch.randn(d, h, generator=gen, dtype=f64) / math.sqrt(d)
    b1 = 0.5 * torch.randn(h, generator=gen, dtype=f64)
    W2 = torch.randn(h, 1, generator=gen, dtype=f64) / math.sqrt(h)
    if linear:
        coef, intercept = arx_solution(x, y)
        L = torch.from_numpy(coef.copy())[:, None]
        b2 = torch.tensor([intercept], dtype=f64)
        W2 = W2 * _TINY_GAIN
    else:
        L = torch.zeros(d, 1, dtype=f64)
        b2 = torch.zeros(1, dtype=f64)
    return [p.requires_grad_() for p in (L, W1, b1, W2, b2)]


def _penalty(params: Sequence[Any]) -> Any:
    """Weight decay of one CV's network: squared W1 and W2 (not the bypass L, not the biases)."""
    return (params[1] ** 2).sum() + (params[3] ** 2).sum()


@dataclass
class _Optimised:
    iterations: int  # L-BFGS iterations run
    best_iteration: int  # iterations at the kept parameters
    best_val: float  # validation loss of the kept parameters (inf without validation)


def _optimise(
    params: list[Any],
    objective: Callable[[], Any],
    validate: Callable[[], float] | None,
    max_iter: int,
    chunk: int,
    patience: int,
    min_improvement: float,
) -> _Optimised:
    """Full-batch L-BFGS on ``objective()`` in chunks, keeping the best parameters (in place).

    With ``validate``: the validation loss is computed at the start and after each chunk, the best
    parameters are kept and the run stops after ``patience`` chunks without a relative improvement
    of ``min_improvement``. Without: exactly ``max_iter`` iterations (or until converged).
    """
    import torch

    opt = torch.optim.LBFGS(
        params,
        lr=1.0,
        max_iter=chunk,
        history_size=20,
        line_search_fn="strong_wolfe",
        tolerance_grad=1e-10,
        tolerance_change=1e-14,
    )

    def closure() -> Any:
        opt.zero_grad()
        loss = objective()
        loss.backward()
        return loss

    def snapshot() -> list[Any]:
        return [p.detach().clone() for p in params]

    best_val = validate() if validate is not None else math.inf
    best, best_iter, bad, iters = snapshot(), 0, 0, 0
    prev_loss = math.inf
    while iters < max_iter:
        opt.param_groups[0]["max_iter"] = min(chunk, max_iter - iters)
        loss = float(opt.step(closure).detach())
        iters = int(opt.state[params[0]].get("n_iter", iters + chunk))
        if not math.isfinite(loss):
            break
        if validate is None:
            best, best_iter = snapshot(), iters
        else:
            val = validate()
            if val < best_val * (1.0 - min_improvement):
                best_val, best, best_iter, bad = val, snapshot(), iters, 0
            else:
                bad += 1
                if bad >= patience:
                    break
        if abs(prev_loss - loss) <= 1e-13 * max(1.0, abs(loss)):
            break  # L-BFGS converged
        prev_loss = loss
    with torch.no_grad():
        for p, v in zip(params, best):
            p.copy_(v)
    return _Optimised(iterations=iters, best_iteration=best_iter, best_val=best_val)


@dataclass
class _CvFit:
    params: list[np.ndarray]
    train_mse: float
    val_mse: float
    iterations: list[int]  # per phase
    best_iteration: list[int]  # per phase: iterations at the kept parameters
    restart: int


def _fit_cv(
    prep: _Prepared,
    j: int,
    neurons: int,
    restart: int,
    linear_init: bool,
    gen: Any,
    weight_decay: float,
    max_iter: int,
    chunk: int,
    patience: int,
    min_improvement: float,
) -> _CvFit:
    """Train one CV's network (Eq. 5) from one initialisation, with validation early stopping.

    ``linear_init``: *linear first*, it starts as the ARX and trains every weight. Else
    *nonlinear first*: a random tanh network trained with the bypass held at ``L = 0``, then every
    weight (two early-stopped phases). ``restart`` only labels the fit (``gen`` draws the weights).
    """
    import torch

    xt = torch.from_numpy(prep.x_train)
    yt = torch.from_numpy(np.ascontiguousarray(prep.y_train[:, j : j + 1]))
    xv = torch.from_numpy(prep.x_val)
    yv = torch.from_numpy(np.ascontiguousarray(prep.y_val[:, j : j + 1]))
    has_val = len(xv) > 0
    linear = bool(linear_init)
    params = _init_params(prep.x_train, prep.y_train[:, j], neurons, linear, gen)

    def mse(x: Any, y: Any) -> Any:
        return ((forward(x, *params, torch.tanh) - y) ** 2).mean()

    def objective() -> Any:
        loss = mse(xt, yt)
        return loss + weight_decay * _penalty(params) if weight_decay else loss

    def validate() -> float:
        with torch.no_grad():
            return float(mse(xv, yv))

    phases = [params] if linear else [params[1:], params]
    iterations, best = [], []
    for free in phases:
        res = _optimise(
            free, objective, validate if has_val else None, max_iter, chunk, patience, min_improvement
        )
        iterations.append(res.iterations)
        best.append(res.best_iteration)
    with torch.no_grad():
        train_mse = float(mse(xt, yt))
        val_mse = float(mse(xv, yv)) if len(xv) else math.nan
    return _CvFit(
        params=[p.detach().numpy().copy() for p in params],
        train_mse=train_mse,
        val_mse=val_mse,
        iterations=iterations,
        best_iteration=best,
        restart=restart,
    )


def _windows(prep: _Prepared, steps: int, part: str) -> np.ndarray:
    """First rows of the free-run windows (``steps`` consecutive rows, all of one part)."""
    if len(prep.k) < steps:
        return np.empty(0, dtype=np.int64)
    rows = prep.train if part == "train" else prep.val
    return np.flatnonzero(np.lib.stride_tricks.sliding_window_view(rows, steps).all(axis=1))


def _free_run(nets: Sequence[Sequence[Any]], xw: Any, m: int) -> Any:
    """Parallel (simulation) mode of both CVs' networks over windows ``xw (B, S, d)`` (torch).

    ``xw[:, s]`` is the measured normalised regressor of the window's instant ``s``. Its CV part is
    used at ``s = 0`` only: each prediction is shifted in as the newest CV values (the oldest
    dropped) for the next instant; the MV part is always the measured one. Returns the
    predictions ``(B, S, 2)``.
    """
    import torch

    hist = xw[:, 0, : lagmod.N_CV * m]
    preds = []
    for s in range(xw.shape[1]):
        x = torch.cat((hist, xw[:, s, lagmod.N_CV * m :]), 1)
        p = torch.cat([forward(x, *net, torch.tanh) for net in nets], 1)
        preds.append(p)
        hist = torch.cat((p, hist[:, : -lagmod.N_CV]), 1)
    return torch.stack(preds, 1)


def _refine(
    prep: _Prepared,
    nets_in: list[list[np.ndarray]],
    steps: int,
    weight_decay: float,
    max_iter: int,
    chunk: int,
    patience: int,
    min_improvement: float,
) -> tuple[list[list[np.ndarray]], dict[str, Any]]:
    """Second stage: both CVs' networks on the multi-step free-run error (parallel mode)."""
    import torch

    m = prep.lags
    x = torch.from_numpy(np.nan_to_num(prep.x))
    y = torch.from_numpy(np.nan_to_num(prep.y))
    tr = _windows(prep, steps, "train")
    va = _windows(prep, steps, "val")
    if len(tr) == 0:
        raise SagtwinError(f"refine_steps={steps}: no window of {steps} NaN-free rows in the training part")
    offs = np.arange(steps)
    xw_tr, yw_tr = x[tr[:, None] + offs], y[tr[:, None] + offs]
    xw_va, yw_va = x[va[:, None] + offs], y[va[:, None] + offs]
    params = [torch.from_numpy(a.copy()).requires_grad_() for net in nets_in for a in net]
    nets = [params[5 * j : 5 * j + 5] for j in range(lagmod.N_CV)]

    def msm(xw: Any, yw: Any) -> Any:  # mean multi-step squared error, summed over the CVs
        return ((_free_run(nets, xw, m) - yw) ** 2).mean(dim=(0, 1)).sum()

    def objective() -> Any:
        loss = msm(xw_tr, yw_tr)
        return loss + weight_decay * sum(_penalty(n) for n in nets) if weight_decay else loss

    def validate() -> float:
        with torch.no_grad():
            return float(msm(xw_va, yw_va))

    has_val = len(va) > 0
    start_val = validate() if has_val else None
    with torch.no_grad():
        start_train = float(msm(xw_tr, yw_tr))
    res = _optimise(
        params, objective, validate if has_val else None, max_iter, chunk, patience, min_improvement
    )
    with torch.no_grad():
        end_train = float(msm(xw_tr, yw_tr))
    info = {
        "steps": int(steps),
        "train_windows": len(tr),
        "val_windows": len(va),
        "train_msm_before": start_train,
        "train_msm_after": end_train,
        "val_msm_before": start_val,
        "val_msm_after": res.best_val if has_val else None,
        "iterations": res.iterations,
        "best_iteration": res.best_iteration,
    }
    return [[p.detach().numpy().copy() for p in net] for net in nets], info


def _refit_bypass(net: Sequence[np.ndarray], x: np.ndarray, y: np.ndarray) -> list[np.ndarray]:
    """One CV's network with ``L`` and ``b2`` re-solved by least squares on rows ``x``, ``y``.

    The tanh units are kept; the bypass is the exact minimiser of the one-step squared error of
    Eq. 5 given them (it is not weight-decayed).
    """
    L, W1, b1, W2, b2 = net
    coef, intercept = arx_solution(x, y - (np.tanh(x @ W1 + b1) @ W2)[:, 0])
    return [coef[:, None], W1, b1, W2, np.array([intercept])]


def _rmse_pct(mse_norm: float, prep: _Prepared, j: int) -> float | None:
    """RMSE in % of the CV's training mean, from a normalised MSE (None if undefined)."""
    if not math.isfinite(mse_norm):
        return None
    return 100.0 * math.sqrt(mse_norm) * float(prep.y_std[j]) / float(prep.y_mean[j])


def _prune(
    prep: _Prepared, j: int, net: list[np.ndarray], alpha: float, tolerance: float
) -> tuple[list[np.ndarray], dict[str, Any]]:
    """Switch one CV's tanh units off unless they earn their place on the validation rows.

    The network is compared with the least-squares ARX of the same training rows (its own linear
    part alone): the units are kept only when the network's validation MSE is more than
    ``tolerance`` below the ARX's **and** significantly so (one-sided Diebold-Mariano
    ``p < alpha``), the rule by which :func:`select_order` admits a larger order. Otherwise the
    result is that ARX (``W1``, ``b1``, ``W2`` zero).
    """
    coef, intercept = arx_solution(prep.x_train, prep.y_train[:, j])
    e_lin = (prep.x_val @ coef + intercept - prep.y_val[:, j]) ** 2
    e_net = (forward(prep.x_val, *net, np.tanh)[:, 0] - prep.y_val[:, j]) ** 2
    mse_lin, mse_net = float(e_lin.mean()), float(e_net.mean())
    p = diebold_mariano(e_lin - e_net).p_value
    keep = mse_net < (1.0 - tolerance) * mse_lin and p < alpha
    info = {"kept": bool(keep), "val_mse_net": mse_net, "val_mse_arx": mse_lin, "p_value": p}
    if keep:
        return net, info
    L, W1, b1, W2, b2 = net
    off = [
        coef[:, None].copy(),
        np.zeros_like(W1),
        np.zeros_like(b1),
        np.zeros_like(W2),
        np.array([intercept]),
    ]
    return off, info


def train_narx(
    y: np.ndarray,
    u: np.ndarray,
    lags: int = 12,
    neurons: int = 2,
    *,
    restarts: int = 3,
    seed: int = 0,
    val_fraction: float = 0.2,
    weight_decay: float = DEFAULT_WEIGHT_DECAY,
    max_iter: int = 2000,
    chunk: int = 25,
    patience: int = 4,
    min_improvement: float = 1e-4,
    threads: int = DEFAULT_THREADS,
    linear_init: bool = True,
    refine_steps: int = 0,
    refine_max_iter: int = 500,
    refit: bool = False,
    prune: bool = True,
    alpha: float = 0.05,
    tolerance: float = 0.02,
    constant_inputs: tuple[int, ...] = (),
    validation: np.ndarray | None = None,
) -> NarxModel:
    """Train the NARX of one segment ``y (T, 2)``, ``u (T, 3)`` (see the module docstring).

    Args:
        lags: m = n.
        neurons: tanh units per CV.
        restarts: initialisations per CV; the lowest validation MSE wins.
        seed: seeds every restart's torch generator.
        val_fraction: last fraction of the instants held out for early stopping and selection
            (0: no validation, train to convergence or ``max_iter``).
        weight_decay: L2 penalty on the tanh units' weights ``W1`` and ``W2`` (normalised units;
            not on the linear bypass ``L`` nor the biases).
        max_iter: L-BFGS iterations per restart at most; ``chunk`` iterations between validations,
            stop after ``patience`` validations without a relative improvement ``min_improvement``.
        threads: torch intra-op threads (determinism holds per thread count).
        linear_init: every restart starts as the ARX (least-squares bypass, small tanh part);
            else *nonlinear first* (random tanh network with ``L = 0``, then every weight).
        refine_steps: 0 (default: the paper's Eq. 5 only) or the horizon, in instants, of the
            second, parallel-mode stage (free-run error with the measured MVs, early stopping on
            the validation windows); ``refine_max_iter`` L-BFGS iterations at most.
        refit: re-solve the bypass ``L``, ``b2`` by least squares on all rows (training and
            validation) with the tanh units fixed, before any refinement; needs ``val_fraction``
            in (0, 1). The validation metrics are then in-sample for the bypass.
        prune: switch a CV's tanh units off (the model becomes the ARX of the training rows)
            unless its validation MSE beats that ARX's by more than ``tolerance`` with one-sided
            Diebold-Mariano ``p < alpha``.
        constant_inputs: MVs (0 feed, 1 solids, 2 speed) dropped from the regressors: held at
            their median over the segment for the fit, their weights exactly 0 in the model.
        validation: bool per instant, True where held out (e.g. :func:`lags.blocked_validation`
            over segments joined by :func:`~sagtwin_ros.twin.dataset.join_segments`); replaces the
            tail split of ``val_fraction`` for early stopping, restarts and pruning (:func:`split_rows`).

    Raises SagtwinError for malformed data or a segment too short for ``lags`` (message names both).
    """
    lags = lagmod.check_lags(lags)
    constant_inputs = lagmod.check_mvs(constant_inputs)
    neurons = check_neurons(neurons)
    refine_steps = check_refine_steps(refine_steps)
    if restarts < 1:
        raise SagtwinError(f"restarts must be >= 1, got {restarts}")
    if refit and validation is None and not 0.0 < float(val_fraction) < 1.0:
        raise SagtwinError(f"refit needs a validation fraction in (0, 1), got {val_fraction}")
    t0 = time.perf_counter()
    prep = _prepare(y, u, lags, val_fraction, constant_inputs, validation)
    u = lagmod.hold_constant(np.asarray(u, dtype=float), constant_inputs)
    dropped = lagmod.mv_columns(lags, constant_inputs)
    c = lagmod.N_CV
    fits: list[_CvFit] = []
    per_restart: list[list[float | None]] = []
    opt_kw = dict(max_iter=max_iter, chunk=chunk, patience=patience, min_improvement=min_improvement)
    refine_info: dict[str, Any] | None = None
    with torch_settings(threads):
        for j in range(c):
            cands = [
                _fit_cv(
                    prep, j, neurons, r, linear_init, _restart_generator(seed, j, r), weight_decay, **opt_kw
                )
                for r in range(int(restarts))
            ]
            scores = [f.val_mse if len(prep.x_val) else f.train_mse for f in cands]
            fits.append(cands[int(np.argmin([v if math.isfinite(v) else math.inf for v in scores]))])
            per_restart.append([v if math.isfinite(v) else None for v in scores])
        nets = [f.params for f in fits]
        prune_info: list[dict[str, Any]] | None = None
        if prune and len(prep.x_val):
            pruned = [_prune(prep, j, net, alpha, tolerance) for j, net in enumerate(nets)]
            nets, prune_info = [p[0] for p in pruned], [p[1] for p in pruned]
        t1 = time.perf_counter()
        if refit:
            rows = prep.valid
            nets = [_refit_bypass(net, prep.x[rows], prep.y[rows, j]) for j, net in enumerate(nets)]
        if refine_steps:
            ref_kw = dict(opt_kw, max_iter=refine_max_iter)
            nets, refine_info = _refine(prep, nets, refine_steps, weight_decay, **ref_kw)
    nets = [_drop_constant(net, dropped) for net in nets]
    params = {
        name: np.stack([net[i][..., 0] if name in ("L", "W2") else net[i] for net in nets])
        for i, name in enumerate(_WEIGHTS)
    }
    params["b2"] = params["b2"].reshape(c)
    for name, arr in params.items():
        if not np.isfinite(arr).all():
            raise SagtwinError(f"NARX training diverged (lags={lags}, neurons={neurons}): non-finite {name}")
    model = NarxModel(
        lags=lags,
        neurons=neurons,
        **params,
        y_mean=prep.y_mean,
        y_std=prep.y_std,
        u_mean=prep.u_mean,
        u_std=prep.u_std,
        constant_inputs=constant_inputs,
    )
    # Fit metrics of the final model on the validated split (normalised by the training rows).
    y_arr, _ = lagmod.check_series(y, u)
    err = (model.simulate_one_step(y, u) - y_arr)[prep.k] / prep.y_std
    mse_tr = (err[prep.train] ** 2).mean(axis=0)
    mse_va = (err[prep.val] ** 2).mean(axis=0) if prep.val.any() else np.full(c, math.nan)
    y_hist, u_hist = lagmod.windows(*lagmod.check_series(y, u), lags)
    tanh = model.tanh_part(y_hist[prep.train], u_hist[prep.train]) / prep.y_std
    model.metrics = {
        "train_mse_norm": [float(v) for v in mse_tr],
        "val_mse_norm": [float(v) if math.isfinite(v) else None for v in mse_va],
        "train_rmse_pct": [_rmse_pct(float(v), prep, j) for j, v in enumerate(mse_tr)],
        "val_rmse_pct": [_rmse_pct(float(v), prep, j) for j, v in enumerate(mse_va)],
        "tanh_rms_norm": [float(v) for v in np.sqrt((tanh**2).mean(axis=0))],
        "restart_scores": per_restart,
        "chosen_restart": [f.restart for f in fits],
        "iterations": [f.iterations for f in fits],
        "best_iteration": [f.best_iteration for f in fits],
        "n_train_rows": int(prep.train.sum()),
        "n_val_rows": int(prep.val.sum()),
        "n_instants": prep.n_instants,
        "val_start_instant": prep.k_split if validation is None else None,
        "validation": "tail" if validation is None else "mask",
        "restarts": int(restarts),
        "seed": int(seed),
        "val_fraction": float(val_fraction),
        "weight_decay": float(weight_decay),
        "threads": int(threads),
        "linear_init": bool(linear_init),
        "prune": prune_info,
        "refine_steps": refine_steps,
        "refine": refine_info,
        "refit": bool(refit),
        "stage1_s": t1 - t0,
        "train_s": time.perf_counter() - t0,
    }
    return model
