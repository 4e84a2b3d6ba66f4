"""The regulatory model's state-space object (paper Eq. 2, 6): setpoints -> MVs, and its state.

:class:`RegulatoryModel` holds ``A, B, C, D, K`` in normalised coordinates and the channel
scalings, predicts the MVs from the setpoints (:meth:`~RegulatoryModel.predict`,
:meth:`~RegulatoryModel.step`), re-estimates the state and the bias online from the last ``N_E``
instants (:meth:`~RegulatoryModel.estimate`, Eq. 6) and saves and loads itself. Its
:meth:`~RegulatoryModel.identify` (Eq. 4) calls :mod:`~sagtwin_ros.twin.regulatory.identification`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy import linalg

from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.files import json_safe
from sagtwin_ros.signals import MV_NAMES, MV_UNITS
from sagtwin_ros.twin.jobs import blas_single_thread
from sagtwin_ros.twin.regulatory.base import (
    _LIFT_MAX,
    _MIN_FIT_ROWS,
    DT_S,
    FORMAT,
    FORMAT_VERSION,
    N_MV,
    _float_matrix,
    _frozen,
    _hold,
    _n_params,
    _rows,
)
from sagtwin_ros.twin.regulatory.identification import _affine, _Data, _identify, _Loss, _powers, _unpack


@dataclass(frozen=True)
class RegulatoryState:
    """The regulatory model's state at an instant and its bias (Eq. 6 result).

    Attributes
    ----------
    x : numpy.ndarray
        ``(..., n)`` state at the instant (normalised model coordinates, see the module docstring).
    e : numpy.ndarray
        ``(..., 3)`` constant additive MV bias, physical units ``[t/h, %, rpm]``.
    n_valid : numpy.ndarray
        ``(...)`` number of window rows used by the estimate (int).
    """

    x: np.ndarray
    e: np.ndarray
    n_valid: np.ndarray


class RegulatoryModel:
    """Discrete state-space model of the three MV loops (Eq. 2) with internal normalisation.

    Parameters
    ----------
    A, B, C, D : array_like
        ``(n, n)``, ``(n, 3)``, ``(3, n)``, ``(3, 3)`` in normalised coordinates.
    K : array_like, optional
        ``(n, 3)`` gain of the bias in the state equation (acting on ``e / scale``); default 0.
    usp_center, u_center : array_like
        ``(3,)`` operating point of the setpoints and of the MVs (t/h, %, rpm).
    scale : array_like
        ``(3,)`` positive per-channel scale shared by setpoint and MV (t/h, %, rpm).
    dt_s : float
        Sampling period, s (default 30).
    x0 : array_like, optional
        ``(n,)`` the identified initial state of the training record (normalised coordinates).
    info : dict, optional
        JSON-safe notes from the identification (fit, cost, timing, ...).

    Attributes
    ----------
    A, B, C, D, K : numpy.ndarray
        Read-only model matrices (normalised coordinates).
    usp_center, u_center, scale : numpy.ndarray
        ``(3,)`` normalisation, physical units.
    order : int
        State dimension ``n``.
    dt_s : float
        Sampling period, s.
    """

    def __init__(
        self,
        A: Any,
        B: Any,
        C: Any,
        D: Any,
        K: Any = None,
        *,
        usp_center: Any,
        u_center: Any,
        scale: Any,
        dt_s: float = DT_S,
        x0: Any = None,
        info: Mapping[str, Any] | None = None,
    ) -> None:
        A = _float_matrix(A, "A")
        n = A.shape[0]
        if A.shape != (n, n) or n < 1:
            raise SagtwinError(f"regulatory model: A must be square with n >= 1, got shape {A.shape}")
        shapes = {"B": (n, N_MV), "C": (N_MV, n), "D": (N_MV, N_MV), "K": (n, N_MV)}
        mats = {"B": B, "C": C, "D": D, "K": np.zeros((n, N_MV)) if K is None else K}
        for name, want in shapes.items():
            mats[name] = _float_matrix(mats[name], name)
            if mats[name].shape != want:
                raise SagtwinError(
                    f"regulatory model: {name} must have shape {want} for order {n}, got {mats[name].shape}"
                )
        vecs = {}
        for name, v in (("usp_center", usp_center), ("u_center", u_center), ("scale", scale)):
            try:
                vecs[name] = np.array(v, dtype=float).reshape(-1)
            except (TypeError, ValueError):
                raise SagtwinError(f"regulatory model: {name} is not numeric") from None
            if vecs[name].shape != (N_MV,) or not np.isfinite(vecs[name]).all():
                raise SagtwinError(f"regulatory model: {name} must have 3 finite values")
        if not (vecs["scale"] > 0).all():
            raise SagtwinError("regulatory model: scale must be > 0")
        if not (math.isfinite(dt_s) and dt_s > 0):
            raise SagtwinError(f"regulatory model: dt_s must be finite and > 0, got {dt_s}")
        try:
            x0 = np.zeros(n) if x0 is None else np.array(x0, dtype=float).reshape(-1)
        except (TypeError, ValueError):
            raise SagtwinError("regulatory model: x0 is not numeric") from None
        if x0.shape != (n,) or not np.isfinite(x0).all():
            raise SagtwinError(f"regulatory model: x0 must have {n} finite values")
        self.A = _frozen(A)
        self.B = _frozen(mats["B"])
        self.C = _frozen(mats["C"])
        self.D = _frozen(mats["D"])
        self.K = _frozen(mats["K"])
        self.usp_center = _frozen(vecs["usp_center"])
        self.u_center = _frozen(vecs["u_center"])
        self.scale = _frozen(vecs["scale"])
        self.x0 = _frozen(x0)
        self.order = int(n)
        self.dt_s = float(dt_s)
        self.info: dict[str, Any] = dict(info or {})
        # The fused step matrix in physical units: [x; usp; e] -> [x_next; u].
        s, c_sp, c_u = self.scale, self.usp_center, self.u_center
        Bp = self.B / s[None, :]
        Kp = self.K / s[None, :]
        Cp = s[:, None] * self.C
        Dp = s[:, None] * self.D / s[None, :]
        top = np.hstack([self.A, Bp, Kp])
        bottom = np.hstack([Cp, Dp, np.eye(N_MV)])
        self._M = _frozen(np.vstack([top, bottom]))
        self._off = _frozen(np.concatenate([-Bp @ c_sp, c_u - Dp @ c_sp]))
        self._est_cache: dict[int, tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]] = {}
        self._lift_cache: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    # ------------------------------------------------------------------ properties
    @property
    def ss(self) -> Any:
        """``control.StateSpace(A, B, C, D, dt_s)`` in normalised coordinates.

        Inputs are ``(usp - usp_center) / scale``, outputs ``(u - u_center) / scale``, the state is the
        model's ``x`` (the bias ``e`` is not part of it).
        """
        import control  # local import: python-control is only needed for analysis, not the hot path

        return control.StateSpace(
            np.array(self.A), np.array(self.B), np.array(self.C), np.array(self.D), self.dt_s
        )

    @property
    def spectral_radius(self) -> float:
        """Largest eigenvalue modulus of ``A`` (< 1: stable)."""
        return float(np.max(np.abs(np.linalg.eigvals(self.A))))

    @property
    def n_params(self) -> int:
        """Identifiable parameters of the order: ``n (m + l) + l m`` (with D; m = l = 3)."""
        return _n_params(self.order, bool(np.any(self.D)))

    def __repr__(self) -> str:
        return f"RegulatoryModel(order={self.order}, dt_s={self.dt_s:g}, rho={self.spectral_radius:.4f})"

    # ------------------------------------------------------------------ identification
    @classmethod
    def identify(
        cls,
        usp: Any,
        u: Any,
        order: int,
        *,
        feedthrough: bool = True,
        horizon: int | None = None,
        max_iter: int = 60,
        loss: str = "cauchy",
        init: RegulatoryModel | None = None,
        dt_s: float = DT_S,
        constant_mvs: tuple[int, ...] = (),
    ) -> RegulatoryModel:
        """Identify a model of ``order`` states on one contiguous record (Eq. 4).

        Parameters
        ----------
        usp, u : array_like
            ``(T, 3)`` setpoints and MVs of consecutive instants ``[t/h, %, rpm]``; NaN rows are
            excluded from the objective (NaN setpoints are held for the simulation).
        order : int
            State dimension ``n >= 1``.
        feedthrough : bool
            Identify ``D`` (default); otherwise ``D = 0``.
        horizon : int, optional
            Block rows of the subspace step (default ``max(10, 2 order)``).
        max_iter : int
            Iteration budget of each Levenberg-Marquardt stage.
        loss : {"cauchy", "huber", "l2"}
            Per-residual loss of the simulation error (see the module docstring): robust
            ``cauchy`` (default), ``huber``, or plain least squares ``l2``.
        init : RegulatoryModel, optional
            Start from this model (same order, its scaling and ``x0``) instead of the subspace
            guess; used to re-fit a selected order on a longer record.
        dt_s : float
            The record's instant period, s (stored with the model).
        constant_mvs : tuple of int
            MVs (0 feed, 1 solids, 2 speed) constant over the record, dropped (module docstring).

        Returns
        -------
        RegulatoryModel
            With ``info`` holding the training fit (NRMSE per MV), costs and timing.

        Raises
        ------
        SagtwinError
            Bad shapes, infinite values, too few valid rows, or no stable model of this order.
        """
        order = int(order)
        if order < 1:
            raise SagtwinError(f"regulatory identification: order must be >= 1, got {order}")
        _Loss(loss)  # fail early on a bad name
        data = _Data.from_arrays(usp, u, "regulatory identification", constant_mvs)
        if init is not None:
            if init.order != order:
                raise SagtwinError(f"regulatory identification: init has order {init.order}, not {order}")
            data = data.rescaled(np.array(init.usp_center), np.array(init.u_center), np.array(init.scale))
        need = max(_MIN_FIT_ROWS, 2 * _n_params(order, feedthrough, *data.n_active))
        if data.n_valid < need:
            raise SagtwinError(
                f"regulatory identification: {data.n_valid} valid instants; order {order} needs {need}"
            )
        t0 = time.perf_counter()
        with blas_single_thread():
            fit = _identify(data, order, feedthrough, horizon, max_iter, init, loss)
        fit.info["fit_s"] = round(time.perf_counter() - t0, 3)
        A, B, C, D, x0, d0 = _unpack(fit.theta, order)
        return cls(
            A,
            B,
            C,
            D,
            usp_center=data.usp_center,
            u_center=data.u_center + data.scale * d0,
            scale=data.scale,
            dt_s=dt_s,
            x0=x0,
            info=fit.info,
        )

    # ------------------------------------------------------------------ simulation
    def step(self, x: Any, e: Any, usp: Any) -> tuple[np.ndarray, np.ndarray]:
        """One instant of Eq. 2: ``(x[k+1], u[k])`` from ``x[k]``, the bias and ``usp[k]``.

        Parameters
        ----------
        x : array_like
            ``(..., n)`` state (normalised coordinates).
        e : array_like
            ``(..., 3)`` bias ``[t/h, %, rpm]``.
        usp : array_like
            ``(..., 3)`` setpoints ``[t/h, %, rpm]`` (finite; not checked here).

        Returns
        -------
        x_next : numpy.ndarray
            ``(..., n)`` with the broadcast batch shape of the inputs.
        u : numpy.ndarray
            ``(..., 3)`` MVs ``[t/h, %, rpm]``.
        """
        n = self.order
        x = np.asarray(x, dtype=float)
        e = np.asarray(e, dtype=float)
        usp = np.asarray(usp, dtype=float)
        if x.ndim == 1 and e.ndim == 1 and usp.ndim == 1:  # one scenario: the same kernel on (1, .)
            w = self._kernel(np.concatenate((x, usp, e))[None, :])[0]
            return w[:n], w[n:]
        if x.ndim == e.ndim == usp.ndim == 2 and x.shape[0] == e.shape[0] == usp.shape[0]:
            # (B, .) rows, as the twin's loop passes them: no broadcasting needed (same kernel)
            w = self._kernel(np.concatenate((x, usp, e), axis=1))
            return w[:, :n], w[:, n:]
        batch = np.broadcast_shapes(x.shape[:-1], e.shape[:-1], usp.shape[:-1])
        z = np.concatenate([np.broadcast_to(a, (*batch, a.shape[-1])) for a in (x, usp, e)], axis=-1).reshape(
            -1, n + 2 * N_MV
        )
        w = self._kernel(z).reshape(*batch, n + N_MV)
        return w[..., :n], w[..., n:]

    def predict(self, state: RegulatoryState, usp_future: Any) -> np.ndarray:
        """Predict the MVs of the next ``N`` instants from a state (Eq. 2 with constant ``e``).

        Parameters
        ----------
        state : RegulatoryState
            State at the first predicted instant (e.g. from :meth:`estimate`) with ``x`` of shape
            ``(..., n)`` and ``e`` ``(..., 3)``; shared or batched.
        usp_future : array_like
            ``(..., N, 3)`` setpoints of the predicted instants ``[t/h, %, rpm]``, finite.

        Returns
        -------
        numpy.ndarray
            ``(..., N, 3)`` predicted MVs ``[t/h, %, rpm]``, batch shape broadcast between the
            state and the setpoints. Batched calls give the same numbers, bit for bit, as the
            corresponding single calls.

        Notes
        -----
        Up to ``N = 64`` the whole horizon is one affine map ``[x; usp_1..N; e] -> u_1..N``
        (cached per ``N``: the stacked Eq. 2), applied in one vectorised product; longer
        horizons step Eq. 2 instant by instant. Both agree with :meth:`step` to rounding.
        """
        n = self.order
        sp = np.asarray(usp_future, dtype=float)
        if sp.ndim < 2 or sp.shape[-1] != N_MV:
            raise SagtwinError(f"regulatory predict: setpoints must have shape (..., N, 3), got {sp.shape}")
        if not np.isfinite(sp).all():
            raise SagtwinError("regulatory predict: the future setpoints contain NaN or Inf")
        x = np.asarray(state.x, dtype=float)
        e = np.asarray(state.e, dtype=float)
        if x.shape[-1:] != (n,) or e.shape[-1:] != (N_MV,):
            raise SagtwinError(
                f"regulatory predict: state x must be (..., {n}) and e (..., 3), got {x.shape}, {e.shape}"
            )
        steps = sp.shape[-2]
        if sp.ndim == 2 and x.ndim == 1 and e.ndim == 1:  # one scenario (same arithmetic as a batch)
            batch: tuple[int, ...] = ()
            b = 1
            sp = sp[None]
            x = x[None]
            e = e[None]
        else:
            batch = np.broadcast_shapes(sp.shape[:-2], x.shape[:-1], e.shape[:-1])
            b = math.prod(batch)
            sp = np.broadcast_to(sp, (*batch, steps, N_MV)).reshape(b, steps, N_MV)
            x = np.broadcast_to(x, (*batch, n)).reshape(b, n)
            e = np.broadcast_to(e, (*batch, N_MV)).reshape(b, N_MV)
        if steps <= _LIFT_MAX:
            M, off = self._lifted(steps)
            z = np.concatenate((x, sp.reshape(b, steps * N_MV), e), axis=1)
            return _affine(z, M, off).reshape(*batch, steps, N_MV)
        z = np.empty((b, n + 2 * N_MV))
        z[:, :n] = x
        z[:, n + N_MV :] = e
        out = np.empty((steps, b, N_MV))
        sp_t = sp.transpose(1, 0, 2)
        for i in range(steps):
            z[:, n : n + N_MV] = sp_t[i]
            w = _affine(z, self._M, self._off)
            z[:, :n] = w[:, :n]
            out[i] = w[:, n:]
        return out.transpose(1, 0, 2).reshape(*batch, steps, N_MV)

    def _kernel(self, z: np.ndarray) -> np.ndarray:
        """One step ``[x; usp; e] -> [x_next; u]`` for ``z`` of shape ``(b, n + 6)``."""
        return _affine(z, self._M, self._off)

    def _lifted(self, steps: int) -> tuple[np.ndarray, np.ndarray]:
        """The stacked Eq. 2 over ``steps`` instants, physical units: ``u = M [x; usp; e] + off``."""
        hit = self._lift_cache.get(steps)
        if hit is not None:
            return hit
        n = self.order
        M1, off1 = np.asarray(self._M), np.asarray(self._off)
        A, Bp, Kp = M1[:n, :n], M1[:n, n : n + N_MV], M1[:n, n + N_MV :]
        Cp, Dp = M1[n:, :n], M1[n:, n : n + N_MV]
        bx, bu = off1[:n], off1[n:]
        dim = n + N_MV * steps + N_MV
        X = np.zeros((n, dim))
        X[:, :n] = np.eye(n)
        cx = np.zeros(n)
        M = np.zeros((steps * N_MV, dim))
        off = np.zeros(steps * N_MV)
        for i in range(steps):
            rows = slice(i * N_MV, (i + 1) * N_MV)
            cols = slice(n + i * N_MV, n + (i + 1) * N_MV)
            M[rows] = Cp @ X
            M[rows, cols] += Dp
            M[rows, dim - N_MV :] += np.eye(N_MV)
            off[rows] = Cp @ cx + bu
            X = A @ X
            X[:, cols] += Bp
            X[:, dim - N_MV :] += Kp
            cx = A @ cx + bx
        entry = (_frozen(M), _frozen(off))
        if len(self._lift_cache) >= 16:
            self._lift_cache.pop(next(iter(self._lift_cache)))
        self._lift_cache[steps] = entry
        return entry

    def simulate(self, usp: Any, x0: Any = None, e: Any = None) -> np.ndarray:
        """Free-run the model over a record: the MVs for setpoints ``usp`` ``(T, 3)``.

        ``x0`` ``(n,)`` is the state of the first instant (default: the identified training
        ``x0``), ``e`` the bias (default 0). NaN setpoints are held. Returns ``(T, 3)``.
        """
        sp = _hold(_rows(usp, "regulatory simulate: usp"))
        if not np.isfinite(sp).all():
            raise SagtwinError("regulatory simulate: a setpoint column is entirely NaN")
        x = np.array(self.x0 if x0 is None else x0, dtype=float)
        bias = np.zeros(N_MV) if e is None else np.asarray(e, dtype=float)
        return self.predict(RegulatoryState(x, bias, np.asarray(0)), sp)

    def steady_state(self, usp: Any, e: Any = None) -> np.ndarray:
        """The state ``(..., n)`` at rest under constant setpoints ``usp`` ``(..., 3)`` and bias ``e``.

        ``x = (I - A)^-1 (B (usp - usp_center) / scale + K e / scale)``: a start for
        :meth:`predict` when no history is available.
        """
        usp_n = (np.asarray(usp, dtype=float) - self.usp_center) / self.scale
        rhs = usp_n @ self.B.T
        if e is not None:
            rhs = rhs + (np.asarray(e, dtype=float) / self.scale) @ self.K.T
        return np.linalg.solve(np.eye(self.order) - self.A, rhs[..., None])[..., 0]

    # ------------------------------------------------------------------ Eq. 6
    def min_valid(self, n_e: int) -> int:
        """Fewest rows without NaN an Eq. 6 window of ``n_e`` instants must keep (the default of
        :meth:`estimate`)."""
        return max(self.order + 1, int(n_e) // 2, 1)

    def estimate(self, usp_past: Any, u_past: Any, *, min_valid: int | None = None) -> RegulatoryState:
        """Eq. 6: re-estimate ``x0`` and ``e`` on a window and return the state after it.

        Parameters
        ----------
        usp_past, u_past : array_like
            ``(..., N_E, 3)`` setpoints and MVs of the last ``N_E`` instants ``[t/h, %, rpm]``,
            oldest first; leading dimensions are independent windows.
        min_valid : int, optional
            Fewest rows without NaN a window must keep (default ``max(order + 1, N_E // 2)``).

        Returns
        -------
        RegulatoryState
            ``x`` ``(..., n)``: the state of the first instant after the window (ready for
            :meth:`predict`); ``e`` ``(..., 3)``: the bias ``[t/h, %, rpm]``; ``n_valid``.

        Raises
        ------
        SagtwinError
            Wrong shapes, or a window with fewer than ``min_valid`` valid rows.
        """
        sp = np.asarray(usp_past, dtype=float)
        uu = np.asarray(u_past, dtype=float)
        if sp.shape != uu.shape or sp.ndim < 2 or sp.shape[-1] != N_MV or sp.shape[-2] < 1:
            raise SagtwinError(
                f"regulatory estimate: usp_past and u_past must be (..., N_E, 3), got {sp.shape}, {uu.shape}"
            )
        n_e = sp.shape[-2]
        need = self.min_valid(n_e) if min_valid is None else max(int(min_valid), 1)
        n = self.order
        if sp.ndim == 2 and n_e >= need and np.isfinite(sp).all() and np.isfinite(uu).all():
            G, g0, _ = self._estimator(n_e)  # one window without NaN: one matrix-vector product
            z = G @ np.concatenate((uu.reshape(-1), sp.reshape(-1))) + g0
            return RegulatoryState(z[:n], z[n:], np.asarray(n_e))
        batch = sp.shape[:-2]
        b = math.prod(batch)
        sp2 = sp.reshape(b, n_e, N_MV)
        uu2 = uu.reshape(b, n_e, N_MV)
        row_ok = np.isfinite(sp2).all(axis=-1) & np.isfinite(uu2).all(axis=-1)  # (b, N_E)
        n_valid = row_ok.sum(axis=-1)
        if (n_valid < need).any():
            i = int(np.argmax(n_valid < need))
            where = f" (window {tuple(int(v) for v in np.unravel_index(i, batch))})" if batch else ""
            raise SagtwinError(
                f"regulatory estimate: {int(n_valid[i])} of {n_e} rows without NaN{where}; need {need}"
            )
        G, g0, parts = self._estimator(n_e)
        full = row_ok.all(axis=-1)
        z = np.empty((b, n + N_MV))
        if full.any():
            stacked = np.concatenate(
                [uu2[full].reshape(-1, n_e * N_MV), sp2[full].reshape(-1, n_e * N_MV)], axis=1
            )
            z[full] = stacked @ G.T + g0
        for i in np.flatnonzero(~full):
            z[i] = self._estimate_masked(sp2[i], uu2[i], row_ok[i], parts)
        z = z.reshape(*batch, n + N_MV)
        return RegulatoryState(z[..., :n], z[..., n:], n_valid.reshape(batch))

    def _estimator(self, n_e: int) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
        """Cached Eq. 6 matrices for windows of ``n_e`` rows.

        With ``theta = [x0; e/s]`` (normalised) the stacked window outputs are
        ``u_n = Phi theta + T usp_n`` and the end state ``x_N = H_x theta + R usp_n``, so the least-
        squares solution is linear in the window: ``[x_N; e] = G [u; usp] + g0`` in physical units.
        """
        hit = self._est_cache.get(n_e)
        if hit is not None:
            return hit
        n, l, m = self.order, N_MV, N_MV
        A, B, C, D, K = (np.asarray(a) for a in (self.A, self.B, self.C, self.D, self.K))
        P = _powers(A, n_e + 1)  # A^0 .. A^N
        O = C @ P[:n_e]  # (N, l, n)
        g = C @ P[: max(n_e - 1, 1)] @ B  # Markov parameters C A^q B, (N-1, l, m)
        T = np.zeros((n_e, l, n_e, m))
        for i in range(n_e):
            T[i, :, i, :] = D
            if i:
                T[i, :, :i, :] = g[i - 1 :: -1][:i].transpose(1, 0, 2)
        CK = C @ P[:n_e] @ K  # (N, l, l)
        Fe = np.eye(l)[None] + np.concatenate([np.zeros((1, l, l)), np.cumsum(CK, axis=0)[:-1]])
        R = (P[n_e - 1 :: -1][:n_e] @ B).transpose(1, 0, 2).reshape(n, n_e * m)  # A^{N-1-j} B
        Ge = P[:n_e].sum(axis=0) @ K
        Phi = np.hstack([O.reshape(n_e * l, n), Fe.reshape(n_e * l, l)])
        Tm = T.reshape(n_e * l, n_e * m)
        Hx = np.hstack([P[n_e], Ge])  # x_N = Hx theta + R usp_n
        H = np.vstack([Hx, np.hstack([np.zeros((l, n)), np.eye(l)])])
        Rt = np.vstack([R, np.zeros((l, n_e * m))])
        Pinv = linalg.pinv(Phi)
        Zu = H @ Pinv
        Zs = Rt - Zu @ Tm
        s = np.asarray(self.scale)
        out_scale = np.concatenate([np.ones(n), s])
        in_scale = np.tile(1.0 / s, n_e)
        Gu = out_scale[:, None] * Zu * in_scale[None, :]
        Gs = out_scale[:, None] * Zs * in_scale[None, :]
        g0 = -(Gu @ np.tile(self.u_center, n_e) + Gs @ np.tile(self.usp_center, n_e))
        G = np.hstack([Gu, Gs])
        parts = {"Phi": Phi, "T": Tm, "H": H, "Rt": Rt}
        entry = (_frozen(G), _frozen(g0), parts)
        if len(self._est_cache) >= 8:
            self._est_cache.pop(next(iter(self._est_cache)))
        self._est_cache[n_e] = entry
        return entry

    def _estimate_masked(
        self, sp: np.ndarray, uu: np.ndarray, ok: np.ndarray, parts: Mapping[str, np.ndarray]
    ) -> np.ndarray:
        """Eq. 6 on one window with excluded rows: ``[x_N; e]`` (the slow path, a small lstsq)."""
        s = np.asarray(self.scale)
        sp_n = (_hold(sp) - self.usp_center) / s
        u_n = (uu - self.u_center) / s
        rows = np.repeat(ok, N_MV)
        y = u_n.reshape(-1) - parts["T"] @ sp_n.reshape(-1)
        theta = linalg.pinv(parts["Phi"][rows]) @ y[rows]
        z = parts["H"] @ theta + parts["Rt"] @ sp_n.reshape(-1)
        z[self.order :] *= s
        return z

    # ------------------------------------------------------------------ serialisation
    def to_dict(self) -> dict[str, Any]:
        """JSON-safe description (lists of floats) for :meth:`from_dict`."""
        return {
            "format": FORMAT,
            "version": FORMAT_VERSION,
            "order": self.order,
            "dt_s": self.dt_s,
            "mv_names": list(MV_NAMES),
            "units": list(MV_UNITS),
            "coordinates": "normalised: inputs (usp - usp_center) / scale, outputs (u - u_center) / scale",
            "usp_center": self.usp_center.tolist(),
            "u_center": self.u_center.tolist(),
            "scale": self.scale.tolist(),
            "A": self.A.tolist(),
            "B": self.B.tolist(),
            "C": self.C.tolist(),
            "D": self.D.tolist(),
            "K": self.K.tolist(),
            "x0": self.x0.tolist(),
            "info": json_safe(self.info),
        }

    @classmethod
    def from_dict(cls, d: Any) -> RegulatoryModel:
        """Rebuild a model from :meth:`to_dict` output.

        Raises
        ------
        SagtwinError
            One line naming the problem: not a dict, wrong format or version, a missing key, a
            non-numeric, non-finite or wrongly shaped matrix, an order mismatch.
        """
        where = "regulatory model dict"
        if not isinstance(d, Mapping):
            raise SagtwinError(f"{where}: expected a mapping, got {type(d).__name__}")
        if d.get("format") != FORMAT:
            raise SagtwinError(f"{where}: format is {d.get('format')!r}, expected {FORMAT!r}")
        if d.get("version") != FORMAT_VERSION:
            raise SagtwinError(
                f"{where}: version {d.get('version')!r} is not supported (expected {FORMAT_VERSION})"
            )
        for key in ("order", "dt_s", "usp_center", "u_center", "scale", "A", "B", "C", "D"):
            if key not in d:
                raise SagtwinError(f"{where}: missing '{key}'")
        arrays = {}
        for key in ("A", "B", "C", "D", "K", "usp_center", "u_center", "scale", "x0"):
            if key not in d or d[key] is None:
                continue
            try:
                arr = np.array(d[key], dtype=float)
            except (TypeError, ValueError):
                raise SagtwinError(f"{where}: '{key}' is not a numeric array") from None
            if not np.isfinite(arr).all():
                raise SagtwinError(f"{where}: '{key}' contains NaN or Inf")
            arrays[key] = arr
        order, dt_s = d["order"], d["dt_s"]
        if isinstance(order, bool) or not isinstance(order, int | float) or order != int(order) or order < 1:
            raise SagtwinError(f"{where}: 'order' must be a positive integer, got {order!r}")
        if arrays["A"].shape != (int(order), int(order)):
            raise SagtwinError(
                f"{where}: A has shape {arrays['A'].shape}, order {int(order)} needs a square matrix"
            )
        if isinstance(dt_s, bool) or not isinstance(dt_s, int | float):
            raise SagtwinError(f"{where}: 'dt_s' must be a number, got {dt_s!r}")
        try:
            model = cls(
                arrays["A"],
                arrays["B"],
                arrays["C"],
                arrays["D"],
                arrays.get("K"),
                usp_center=arrays["usp_center"],
                u_center=arrays["u_center"],
                scale=arrays["scale"],
                dt_s=float(dt_s),
                x0=arrays.get("x0"),
                info=d.get("info") if isinstance(d.get("info"), Mapping) else None,
            )
        except SagtwinError as exc:
            raise SagtwinError(f"{where}: {str(exc).removeprefix('regulatory model: ')}") from None
        if not model.spectral_radius < 1.0:
            raise SagtwinError(f"{where}: A is unstable (spectral radius {model.spectral_radius:.4f} >= 1)")
        return model


def identify(usp: Any, u: Any, order: int, **kwargs: Any) -> RegulatoryModel:
    """Module-level alias of :meth:`RegulatoryModel.identify`."""
    return RegulatoryModel.identify(usp, u, order, **kwargs)
