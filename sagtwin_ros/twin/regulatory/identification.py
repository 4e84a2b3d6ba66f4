"""Identification internals of the regulatory model (Eq. 4), in normalised coordinates.

PO-MOESP subspace identification for the initial guess (:func:`_moesp`), the exact least-squares
fit of ``B, D, x0`` and the offsets (:func:`_fit_linear`), and the refinement of all parameters by
Levenberg-Marquardt with an analytic Jacobian, robust losses (:class:`_Loss`) and McKelvey's local
coordinates (:func:`_refine`). :meth:`RegulatoryModel.identify` is the entry point; the method and
why: ``docs/regulatory-model.md``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view
from scipy import linalg
from scipy.fft import irfft, next_fast_len, rfft

from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.signals import MV_NAMES
from sagtwin_ros.twin.regulatory.base import (
    _GROWTH_LIMIT,
    _POWER_TOL,
    N_MV,
    _hold,
    _mad_sigma,
    _rows,
    _Unstable,
)

if TYPE_CHECKING:
    from sagtwin_ros.twin.regulatory.model import RegulatoryModel


@dataclass
class _Data:
    """A record in normalised coordinates: ``usp`` (held, finite), ``u``, the valid-row mask."""

    raw_usp: np.ndarray
    raw_u: np.ndarray
    usp: np.ndarray
    u: np.ndarray
    valid: np.ndarray
    usp_center: np.ndarray
    u_center: np.ndarray
    scale: np.ndarray
    active: np.ndarray  # inputs with variation
    out_active: np.ndarray  # outputs (MVs) with variation, not dropped as constant
    constant: np.ndarray  # MVs dropped as constant (constant_mvs)

    @property
    def n_valid(self) -> int:
        return int(self.valid.sum())

    @property
    def n_active(self) -> tuple[int, int]:
        """Active inputs and active outputs."""
        return int(self.active.sum()), int(self.out_active.sum())

    @classmethod
    def from_arrays(cls, usp: Any, u: Any, where: str, constant_mvs: tuple[int, ...] = ()) -> _Data:
        """Validate ``(T, 3)`` arrays; centres = means, scale = pooled std of setpoint and MV.

        The constant MVs and their setpoints are held at their median (module docstring).
        """
        sp = _rows(usp, f"{where}: usp")
        uu = _rows(u, f"{where}: u")
        if sp.shape != uu.shape:
            raise SagtwinError(f"{where}: usp and u must have the same shape, got {sp.shape} and {uu.shape}")
        constant = np.zeros(N_MV, bool)
        for j in constant_mvs:
            constant[int(j)] = True
            col = uu[:, j][np.isfinite(uu[:, j])]
            if not col.size:
                raise SagtwinError(f"{where}: {MV_NAMES[j]} has no finite value")
            uu[:, j] = float(np.median(col))
            col_sp = sp[:, j][np.isfinite(sp[:, j])]
            sp[:, j] = float(np.median(col_sp)) if col_sp.size else uu[0, j]
        valid = np.isfinite(sp).all(axis=1) & np.isfinite(uu).all(axis=1)
        if valid.sum() < 2:
            raise SagtwinError(f"{where}: fewer than 2 instants without NaN")
        c_sp = sp[valid].mean(axis=0)
        c_u = uu[valid].mean(axis=0)
        c_sp[constant], c_u[constant] = sp[0, constant], uu[0, constant]  # exactly the held values
        scale = np.sqrt(0.5 * (sp[valid].var(axis=0) + uu[valid].var(axis=0)))
        scale = np.where(scale > 1e-9 * np.maximum(np.abs(c_u), 1.0), scale, 1.0)
        return cls._build(sp, uu, valid, c_sp, c_u, scale, where, constant)

    def rescaled(self, usp_center: np.ndarray, u_center: np.ndarray, scale: np.ndarray) -> _Data:
        return self._build(
            self.raw_usp, self.raw_u, self.valid, usp_center, u_center, scale, "regulatory", self.constant
        )

    @classmethod
    def _build(
        cls,
        sp: np.ndarray,
        uu: np.ndarray,
        valid: np.ndarray,
        usp_center: np.ndarray,
        u_center: np.ndarray,
        scale: np.ndarray,
        where: str,
        constant: np.ndarray,
    ) -> _Data:
        held = _hold(sp)
        if not np.isfinite(held).all():
            raise SagtwinError(f"{where}: a setpoint column is entirely NaN")
        usp_n = (held - usp_center) / scale
        u_n = (uu - u_center) / scale
        active = (usp_n[valid].std(axis=0) > 1e-6) & ~constant
        out_active = (u_n[valid].std(axis=0) > 1e-6) & ~constant
        if not active.any():
            raise SagtwinError(f"{where}: the setpoints are constant; no loop can be identified")
        if not out_active.any():
            raise SagtwinError(f"{where}: the MVs are constant; no loop can be identified")
        u_n = np.where(np.isfinite(u_n), u_n, 0.0)
        return cls(sp, uu, usp_n, u_n, valid, usp_center, u_center, scale, active, out_active, constant)


@dataclass
class _Fit:
    theta: np.ndarray
    info: dict[str, Any]


def _identify(
    data: _Data,
    n: int,
    feedthrough: bool,
    horizon: int | None,
    max_iter: int,
    init: RegulatoryModel | None,
    loss: str,
) -> _Fit:
    """Subspace guess (or ``init``) then the simulation-error refinement (see the module docstring)."""
    m = N_MV
    us, ys, ok = data.usp, data.u, data.valid
    notes: list[str] = []
    inactive = [MV_NAMES[j] for j in range(m) if not data.active[j]]
    if inactive:
        notes.append("constant setpoint(s), their B and D columns fixed at 0: " + ", ".join(inactive))
    out_act = data.out_active
    dropped = [MV_NAMES[j] for j in range(m) if not out_act[j]]
    if dropped:
        notes.append("constant MV(s), held at their value (C and D rows and offset 0): " + ", ".join(dropped))
    if init is not None:
        theta0 = _pack(init.A, init.B, init.C, init.D, init.x0, np.zeros(N_MV))
        source = "init"
    else:
        i = max(10, 2 * n) if horizon is None else int(horizon)
        if i <= n:
            raise SagtwinError(f"regulatory identification: horizon {i} must exceed the order {n}")
        if out_act.all():
            A, C = _moesp(us[:, data.active], ys, ok, n, i)
        else:
            A, C_act = _moesp(us[:, data.active], ys[:, out_act], ok, n, i)
            C = np.zeros((N_MV, n))
            C[out_act] = C_act
        A, flipped = _stabilise(A)
        if flipped:
            notes.append("unstable subspace poles reflected into the unit disc")
        theta0 = _fit_linear(A, C, us, ys, ok, data.active, feedthrough, out_act)
        source = "moesp"
    free = _free_mask(n, data.active, feedthrough, out_act)
    loss_fn = _Loss(loss)
    sigma = _robust_scale(theta0, n, us, ys, ok)
    cost0 = loss_fn.cost(theta0, n, us, ys, ok, sigma)
    theta, nfev, iters = _refine(theta0, free, n, us, ys, ok, max_iter, loss_fn, sigma)
    if loss_fn.robust:  # second stage: the scale of the refined model's residuals
        sigma = _robust_scale(theta, n, us, ys, ok)
        theta, nfev2, iters2 = _refine(theta, free, n, us, ys, ok, max_iter, loss_fn, sigma)
        nfev, iters = nfev + nfev2, iters + iters2
    if not _spectral_radius(theta, n) < 1.0 and _spectral_radius(theta0, n) < 1.0 and math.isfinite(cost0):
        notes.append("refined model unstable: kept the initial guess")
        theta = theta0
    theta = _refit_x0(theta, n, us, ys, ok)
    cost = loss_fn.cost(theta, n, us, ys, ok, sigma)
    rho = _spectral_radius(theta, n)
    if not (rho < 1.0 and math.isfinite(cost)):
        raise SagtwinError(
            f"regulatory identification: order {n} gives an unstable model (spectral radius {rho:.3f})"
        )
    err = (_Sim(theta, n, us).y - ys)[ok]
    sd = ys[ok].std(axis=0)
    varies = sd > 1e-12 * np.maximum(np.abs(ys[ok].mean(axis=0)), 1.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        nr = np.sqrt((err**2).mean(axis=0)) / np.where(varies, sd, np.nan)
    info = {
        "order": n,
        "instants": int(len(us)),
        "valid_instants": int(ok.sum()),
        "initial_guess": source,
        "cost_initial": cost0,
        "cost": cost,
        "nfev": nfev,
        "iterations": iters,
        "spectral_radius": rho,
        "feedthrough": feedthrough,
        "loss": loss,
        "sigma": sigma.tolist(),
        "train_nrmse": {name: float(v) if np.isfinite(v) else None for name, v in zip(MV_NAMES, nr)},
        "K": "zero (e is an output bias)",
        "notes": notes,
    }
    return _Fit(theta, info)


def _refit_x0(theta: np.ndarray, n: int, us: np.ndarray, ys: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """Least-squares ``x0`` over the initial transient, the other parameters fixed.

    A robust loss may treat a badly fitted first instant as an outlier and leave ``x0`` wrong;
    ``x0`` only acts while ``A^k`` has not decayed, so it is re-fitted (exactly: the output is
    linear in it) on the valid rows among the first ``max(50, 10 n)`` instants.
    """
    try:
        sim = _Sim(theta, n, us)
    except _Unstable:
        return theta
    w = min(len(us), len(sim.h), max(50, 10 * n))
    rows = ok[:w]
    if rows.sum() * N_MV < n:
        return theta
    J = sim.h[:w][rows].reshape(-1, n)  # d y / d x0 = C A^k
    r = (sim.y[:w] - ys[:w])[rows].reshape(-1)
    out = theta.copy()
    x0 = slice(n * n + 2 * n * N_MV + N_MV * N_MV, n * n + 2 * n * N_MV + N_MV * N_MV + n)
    out[x0] -= linalg.lstsq(J, r)[0]
    return out


def _spectral_radius(theta: np.ndarray, n: int) -> float:
    return float(np.max(np.abs(np.linalg.eigvals(theta[: n * n].reshape(n, n)))))


def _moesp(us: np.ndarray, ys: np.ndarray, ok: np.ndarray, n: int, i: int) -> tuple[np.ndarray, np.ndarray]:
    """PO-MOESP: ``A, C`` of order ``n`` from ``i`` block rows (only windows without NaN rows)."""
    T, m = us.shape
    l = ys.shape[1]
    if T < 2 * i + n:
        raise SagtwinError(f"regulatory identification: {T} instants are too few for horizon {i}")
    cols = sliding_window_view(ok, 2 * i).all(axis=1)
    jv = int(cols.sum())
    if jv < 2 * i * (m + l):
        raise SagtwinError(
            f"regulatory identification: {jv} NaN-free windows of {2 * i} instants; need {2 * i * (m + l)}"
        )

    def hankel(a: np.ndarray) -> np.ndarray:
        w = sliding_window_view(a, 2 * i, axis=0)[cols]  # (j, dim, 2i)
        return w.transpose(2, 1, 0).reshape(2 * i * a.shape[1], -1)  # row r*dim + d = a[col + r, d]

    hu, hy = hankel(us), hankel(ys)
    up, uf = hu[: i * m], hu[i * m :]
    yp, yf = hy[: i * l], hy[i * l :]
    big = np.vstack([uf, up, yp, yf]) / math.sqrt(jv)
    r = linalg.qr(big.T, mode="r", check_finite=False)[0]
    L = r.T
    a = i * m
    b = a + i * (m + l)
    u_, s, _ = linalg.svd(L[b:, a:b], full_matrices=False)
    gam = u_[:, :n] * np.sqrt(s[:n])
    C = gam[:l].copy()
    A = linalg.lstsq(gam[:-l], gam[l:])[0]
    return A, C


def _stabilise(A: np.ndarray, r_max: float = 0.995) -> tuple[np.ndarray, bool]:
    """Reflect eigenvalues outside the unit disc (``lam -> 1 / conj(lam)``, capped at ``r_max``)."""
    lam, V = np.linalg.eig(A)
    bad = np.abs(lam) >= r_max
    if not bad.any():
        return A, False
    lam = lam.astype(complex)
    lam[bad] = np.minimum(1.0 / np.abs(lam[bad]), r_max) * np.exp(1j * np.angle(lam[bad]))
    A2 = (V * lam) @ np.linalg.inv(V)
    if np.abs(A2.imag).max() > 1e-8 * max(1.0, np.abs(A2.real).max()):
        rho = np.max(np.abs(np.linalg.eigvals(A)))
        return A * (0.95 / rho), True
    return A2.real, True


def _fit_linear(
    A: np.ndarray,
    C: np.ndarray,
    us: np.ndarray,
    ys: np.ndarray,
    ok: np.ndarray,
    active: np.ndarray,
    feedthrough: bool,
    out_active: np.ndarray | None = None,
) -> np.ndarray:
    """Exact least squares of the simulation error over ``B, D, x0, d0`` for given ``A, C``: theta."""
    n = A.shape[0]
    theta = _pack(A, np.zeros((n, N_MV)), C, np.zeros((N_MV, N_MV)), np.zeros(n), np.zeros(N_MV))
    J = _Sim(theta, n, us).jacobian()  # y is linear in B, D, x0, d0: J holds their regressors
    lin = np.zeros(theta.size, bool)
    lin[n * n : n * n + n * N_MV] = True
    lin[n * n + n * N_MV + N_MV * n :] = True
    lin &= _free_mask(n, active, feedthrough, out_active)
    sol = linalg.lstsq(J[ok][:, :, lin].reshape(-1, int(lin.sum())), ys[ok].reshape(-1))[0]
    theta[lin] = sol
    return theta


def _free_mask(
    n: int, active: np.ndarray, feedthrough: bool, out_active: np.ndarray | None = None
) -> np.ndarray:
    """Parameters that are estimated (constant inputs, constant outputs and, without feed-through,
    D stay 0)."""
    m = l = N_MV
    out = np.ones(l, bool) if out_active is None else np.asarray(out_active, bool)
    return np.concatenate(
        [
            np.ones(n * n, bool),
            np.tile(active, n),
            np.repeat(out, n),
            (out[:, None] & np.asarray(active, bool)[None, :]).ravel()
            if feedthrough
            else np.zeros(l * m, bool),
            np.ones(n, bool),
            out,
        ]
    )


def _pack(A: Any, B: Any, C: Any, D: Any, x0: Any, d0: Any) -> np.ndarray:
    """``theta = [vec A, vec B, vec C, vec D, x0, d0]`` (row-major); ``d0`` is the output offset."""
    return np.concatenate([np.asarray(a, dtype=float).ravel() for a in (A, B, C, D, x0, d0)])


def _unpack(theta: np.ndarray, n: int) -> tuple[np.ndarray, ...]:
    """Inverse of :func:`_pack`: ``A, B, C, D, x0, d0``."""
    m = l = N_MV
    sizes = [n * n, n * m, l * n, l * m, n]
    parts = np.split(np.asarray(theta, dtype=float), np.cumsum(sizes))
    return (
        parts[0].reshape(n, n),
        parts[1].reshape(n, m),
        parts[2].reshape(l, n),
        parts[3].reshape(l, m),
        parts[4],
        parts[5],
    )


def _similarity_tangent(theta: np.ndarray, n: int) -> np.ndarray:
    """``(P, n*n)`` directions along which only the state basis changes (``x -> (I + E) x``)."""
    A, B, C, _, x0, _ = _unpack(theta, n)
    cols = []
    for a in range(n):
        for b in range(n):
            E = np.zeros((n, n))
            E[a, b] = 1.0
            cols.append(_pack(E @ A - A @ E, E @ B, -C @ E, np.zeros((N_MV, N_MV)), E @ x0, np.zeros(N_MV)))
    return np.array(cols).T


LOSSES = ("huber", "cauchy", "l2")
"""Identification losses (see :meth:`RegulatoryModel.identify`)."""
_HUBER_K = 1.345  # 95 % efficiency at Gaussian errors
_CAUCHY_K = 2.385  # 95 % efficiency at Gaussian errors


class _Loss:
    """``cost = sum_i sigma_i^2 rho(r_i / sigma_i)`` and its IRLS weights ``w_i = rho'(z) / z``.

    ``l2``: ``rho = z^2 / 2`` (plain least squares, sigma irrelevant); ``huber``: quadratic up to
    ``|z| = 1.345``, linear beyond; ``cauchy``: ``k^2 / 2 log(1 + (z / k)^2)``, ``k = 2.385``.
    """

    def __init__(self, name: str) -> None:
        if name not in LOSSES:
            raise SagtwinError(
                f"regulatory identification: loss must be one of {', '.join(LOSSES)}, got {name!r}"
            )
        self.name = name
        self.robust = name != "l2"

    def evaluate(self, r: np.ndarray, sig: np.ndarray) -> tuple[float, np.ndarray]:
        """Cost and weights for residuals ``r`` with per-residual scales ``sig``."""
        if self.name == "l2":
            return 0.5 * float(r @ r), np.ones_like(r)
        z = np.abs(r / sig)
        if self.name == "huber":
            inner = z <= _HUBER_K
            rho = np.where(inner, 0.5 * z * z, _HUBER_K * z - 0.5 * _HUBER_K**2)
            w = np.where(inner, 1.0, _HUBER_K / np.maximum(z, 1e-300))
        else:
            q = (z / _CAUCHY_K) ** 2
            rho = 0.5 * _CAUCHY_K**2 * np.log1p(q)
            w = 1.0 / (1.0 + q)
        return float((sig * sig * rho).sum()), w

    def cost(
        self, theta: np.ndarray, n: int, us: np.ndarray, ys: np.ndarray, ok: np.ndarray, sigma: np.ndarray
    ) -> float:
        """The identification cost of ``theta`` (inf for a diverging model)."""
        try:
            y = _Sim(theta, n, us).y
        except _Unstable:
            return math.inf
        r = (y - ys)[ok]
        c = self.evaluate(r.reshape(-1), np.broadcast_to(sigma, r.shape).reshape(-1))[0]
        return c if math.isfinite(c) else math.inf


def _robust_scale(theta: np.ndarray, n: int, us: np.ndarray, ys: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """Per-MV residual scale ``1.4826 MAD`` of the free-run errors of ``theta`` (normalised units)."""
    try:
        r = (_Sim(theta, n, us).y - ys)[ok]
    except _Unstable:
        return np.ones(N_MV)
    return _mad_sigma(r)


def _refine(
    theta: np.ndarray,
    free: np.ndarray,
    n: int,
    us: np.ndarray,
    ys: np.ndarray,
    ok: np.ndarray,
    max_iter: int,
    loss: _Loss,
    sigma: np.ndarray,
    ftol: float = 1e-6,
    xtol: float = 1e-10,
) -> tuple[np.ndarray, int, int]:
    """Levenberg-Marquardt (IRLS for the robust losses) on the simulation error.

    At every iteration the step is restricted to ``Q``, an orthonormal basis of the complement of
    the similarity tangent at the current point (McKelvey's data-driven local coordinates: the
    ``n^2`` redundant directions of a full parameterisation are removed, re-centred every
    iteration). The step solves the Marquardt-scaled normal equations ``(J'WJ + lam diag) d =
    -J'Wr`` of ``J Q`` with the loss's IRLS weights ``W`` (some tens of parameters against tens
    of thousands of residuals: much cheaper than the SVD or LSMR iterations of scipy's trust-region
    solver, which needed 15 times longer here without converging), with Nielsen's damping update;
    a step is accepted only if it lowers the true cost. A trial point whose powers of ``A``
    diverge is rejected like any step that increases the cost.

    Returns the parameters, the number of simulations and of iterations.
    """
    target = ys[ok].reshape(-1)
    sig = np.tile(sigma, int(ok.sum()))
    all_ok = bool(ok.all())

    def residual(th: np.ndarray) -> tuple[_Sim | None, np.ndarray, float, np.ndarray]:
        try:
            sim = _Sim(th, n, us)
        except _Unstable:
            return None, target, math.inf, sig
        r = sim.y[ok].reshape(-1) - target
        c, w = loss.evaluate(r, sig)
        return (sim, r, c, w) if math.isfinite(c) else (None, r, math.inf, w)

    sim, r, cost, w = residual(theta)
    nfev = 1
    if sim is None:
        return theta, nfev, 0
    lam = 1e-3
    nu = 2.0
    iters = 0
    for _ in range(max_iter):
        iters += 1
        Q = _local_basis(theta, n, free)
        Qf = np.zeros((free.size, Q.shape[1]))
        Qf[free] = Q
        J = sim.jacobian_times(Qf)
        J = (J if all_ok else J[ok]).reshape(target.size, -1)
        sw = np.sqrt(w)
        Js = J * sw[:, None]
        H = Js.T @ Js
        g = Js.T @ (sw * r)
        d = np.maximum(np.diag(H), 1e-12 * max(float(np.max(np.diag(H))), 1e-300))
        if float(np.max(np.abs(g) / np.sqrt(d))) < 1e-12 * max(math.sqrt(2 * cost), 1e-300):
            break
        found = None
        for _ in range(30):
            try:
                step = -linalg.solve(H + lam * np.diag(d), g, assume_a="pos")
            except (linalg.LinAlgError, ValueError):
                lam *= 10.0
                continue
            th_new = theta.copy()
            th_new[free] += Q @ step
            sim_new, r_new, cost_new, w_new = residual(th_new)
            nfev += 1
            if sim_new is not None and cost_new < cost:
                pred = -(g @ step + 0.5 * step @ H @ step)
                ratio = (cost - cost_new) / pred if pred > 0 else 1.0
                lam *= max(1.0 / 3.0, 1.0 - (2.0 * ratio - 1.0) ** 3)
                nu = 2.0
                found = (th_new, sim_new, r_new, cost_new, w_new, float(np.linalg.norm(Q @ step)))
                break
            lam *= nu
            nu *= 2.0
        if found is None:
            break
        rel = (cost - found[3]) / max(cost, 1e-300)
        theta, sim, r, cost, w, dx = found
        if rel < ftol or dx < xtol * (float(np.linalg.norm(theta[free])) + xtol):
            break
    return theta, nfev, iters


def _local_basis(theta: np.ndarray, n: int, free: np.ndarray) -> np.ndarray:
    """Orthonormal basis of the free-parameter directions orthogonal to the similarity tangent."""
    tangent = _similarity_tangent(theta, n)[free]
    U, s, _ = linalg.svd(tangent, full_matrices=True)
    rank = int((s > s[0] * 1e-10).sum()) if s.size and s[0] > 0 else 0
    return U[:, rank:]


class _Sim:
    """FFT-based free run of ``theta`` (see :func:`_pack`) and the output sensitivities.

    ``x[k] = A^k x0 + sum_q A^q B us[k-1-q]``, ``y[k] = C x[k] + D us[k] + d0``; impulse
    responses truncated where ``A^k`` is negligible (:func:`_power_table`).
    """

    def __init__(self, theta: np.ndarray, n: int, us: np.ndarray) -> None:
        A, B, C, D, x0, d0 = _unpack(theta, n)
        self.us, self.C = us, C
        self.P = _power_table(A, len(us))  # (L, n, n)
        self.h = C @ self.P  # (L, l, n): C A^k
        x = _causal_conv(self.P @ B, us)
        x[: len(self.P)] += self.P @ x0
        self.x = x
        self.y = x @ C.T + us @ D.T + d0

    def jacobian(self) -> np.ndarray:
        """``(T, l, P)`` derivatives of ``y`` with respect to ``theta``."""
        return self.jacobian_times(np.eye(_n_theta(self.x.shape[1])))

    def jacobian_times(self, Q: np.ndarray) -> np.ndarray:
        """``(T, l, k)``: the Jacobian ``dy / dtheta`` times ``Q`` ``(P, k)``, without forming it.

        ``dy[k]/dA[p, q] = sum_j (C A^j)[:, p] x[k-1-j, q]`` and ``dy[k]/dB[p, c]`` likewise with
        ``us``: one FFT convolution of the impulse responses ``C A^j`` with ``[x, us]``; ``C``,
        ``D``, ``x0`` and ``d0`` enter through ``x``, ``us``, ``C A^k`` and a constant.
        """
        T, m = self.us.shape
        n = self.x.shape[1]
        l = self.C.shape[0]
        k = Q.shape[1]
        G = _causal_conv(self.h, np.concatenate([self.x, self.us], axis=1), outer=True)  # (T, l, n, n+m)
        out = (G.reshape(T * l, n * (n + m)) @ Q[_ab_rows(n, m)]).reshape(T, l, k)
        c0 = n * n + n * m
        QC = Q[c0 : c0 + l * n].reshape(l, n, k)
        QD = Q[c0 + l * n : c0 + l * n + l * m].reshape(l, m, k)
        Qx = Q[c0 + l * n + l * m : c0 + l * n + l * m + n]
        Qd = Q[c0 + l * n + l * m + n :]
        out += (self.x @ QC.transpose(1, 0, 2).reshape(n, l * k)).reshape(T, l, k)
        out += (self.us @ QD.transpose(1, 0, 2).reshape(m, l * k)).reshape(T, l, k)
        out[: len(self.h)] += self.h @ Qx
        out += Qd[None]
        return out


def _affine(z: np.ndarray, M: np.ndarray, off: np.ndarray) -> np.ndarray:
    """``M z + off`` for every row of ``z`` ``(b, k)``: ``(b, r)``.

    A broadcast product summed over its last, contiguous axis rather than ``@``: BLAS picks
    different kernels (and summation orders) for one vector and for a stack, numpy's reduction
    does the same thing for every row, so batched and single calls agree bit for bit. For the
    small matrices here it is about as fast.
    """
    w = np.add.reduce(z[:, None, :] * M, axis=2)
    w += off
    return w


def _n_theta(n: int) -> int:
    """Length of ``theta`` for order ``n``."""
    return n * n + 2 * n * N_MV + N_MV * N_MV + n + N_MV


def _ab_rows(n: int, m: int) -> np.ndarray:
    """Rows of ``theta`` for the ``(p, j)`` sensitivities, ``j < n``: ``A[p, j]``, else ``B[p, j - n]``."""
    p, j = np.divmod(np.arange(n * (n + m)), n + m)
    return np.where(j < n, p * n + j, n * n + p * m + (j - n))


def _power_table(A: np.ndarray, T: int) -> np.ndarray:
    """``A^0 .. A^(L-1)``, ``L <= T`` chosen so that every later power is negligible.

    Doubling: ``[A^0..A^(L-1)] -> [.., A^L A^0 .. A^L A^(L-1)]``; stops when
    ``max|A^L| * max_k |A^k| < tol`` (then ``|A^(L+k)| <= |A^L| |A^k|`` stays below it) or at ``T``.
    Raises :class:`_Unstable` when the powers grow beyond ``_GROWTH_LIMIT``.
    """
    n = A.shape[0]
    P = np.eye(n)[None]
    while len(P) < T:
        L = len(P)
        AL = A @ P[-1]
        peak = float(np.abs(P).max())
        big = float(np.abs(AL).max())
        if not math.isfinite(big) or big > _GROWTH_LIMIT:
            raise _Unstable
        if big * peak < _POWER_TOL:
            return P
        P = np.concatenate([P, (AL @ P)[: T - L]])
    if not np.isfinite(P).all() or float(np.abs(P).max()) > _GROWTH_LIMIT:
        raise _Unstable
    return P


def _powers(A: np.ndarray, count: int) -> np.ndarray:
    """``A^0 .. A^(count-1)`` exactly (no truncation), ``(count, n, n)``."""
    n = A.shape[0]
    P = np.empty((count, n, n))
    P[0] = np.eye(n)
    for k in range(1, count):
        P[k] = A @ P[k - 1]
    return P


def _causal_conv(kern: np.ndarray, sig: np.ndarray, outer: bool = False) -> np.ndarray:
    """Strictly causal convolution: ``out[k] = sum_{q=0}^{k-1} kern[q] @ sig[k-1-q]``.

    ``kern`` ``(L, a, b)`` and ``sig`` ``(T, b)`` give ``(T, a)``; with ``outer`` the product over
    ``b`` is not summed and ``sig`` may have any width ``c``: ``(T, a, b, c)`` with
    ``out[k, :, p, j] = sum_q kern[q, :, p] sig[k-1-q, j]``. Computed with real FFTs.
    """
    T = sig.shape[0]
    L = kern.shape[0]
    nfft = next_fast_len(T + L - 1, real=True)
    kf = rfft(kern, nfft, axis=0)
    sf = rfft(sig, nfft, axis=0)
    if outer:
        prod = kf[..., None] * sf[:, None, None, :]
    else:
        prod = np.einsum("fab,fb->fa", kf, sf)
    full = irfft(prod, nfft, axis=0)
    out = np.zeros((T, *full.shape[1:]))
    out[1:] = full[: T - 1]
    return out
