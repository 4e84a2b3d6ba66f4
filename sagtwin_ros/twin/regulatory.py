"""The regulatory control model (paper Eq. 2, 4, 6): MV setpoints -> MVs, a discrete state space.

The DCS loops of the three manipulated variables (MVs) are modelled as one linear MIMO system
sampled at the instants of the prepared data (``dt_s``, e.g. 30 s)::

    x[k+1] = A x[k] + B usp[k] + K e          (Eq. 2)
    u[k]   = C x[k] + D usp[k] + e

``usp`` are the setpoints and ``u`` the MVs, both ``[feed t/h, solids %, speed rpm]``; ``e`` is a
constant additive disturbance (bias) re-estimated online. (The paper prints ``B`` in the output
equation; that is a misprint for the feed-through ``D``.)

Units and coordinates
---------------------
The public API takes and returns physical units (t/h, %, rpm). Internally the model works in
normalised deviation variables: ``(usp - usp_center) / scale`` in, ``(u - u_center) / scale``
out, with one positive ``scale`` per channel shared by the setpoint and its MV (pooled standard
deviation over the training data) and ``usp_center`` the training mean of the setpoints. The
output centre ``u_center`` is the MVs' mean plus an identified offset: a loop's static relation
between setpoint and MV is affine (e.g. the solids follow the feed), and a linear model without
that offset would spend a slow pole on it. ``A, B, C, D, K`` and the state ``x`` are stored in
these coordinates (:attr:`RegulatoryModel.ss`); the bias ``e`` of :class:`RegulatoryState` is
in physical units and ``K`` acts on ``e / scale``.

Identification (Eq. 4)
----------------------
:meth:`RegulatoryModel.identify` minimises the simulation (output) error of the free run with
``e = 0`` from an estimated initial state ``x0`` over the whole training horizon:

1. initial guess by subspace identification (PO-MOESP, of the N4SID family, in numpy): the
   extended observability matrix from an LQ factorisation of the block-Hankel data matrices gives
   ``A, C``; ``B, D, x0`` and the offset then follow exactly from a linear least-squares fit of
   the simulation error (the output is linear in them);
2. refinement over all of ``A, B, C, D, x0`` and the offset by Levenberg-Marquardt with an
   analytic Jacobian (the output sensitivities are causal convolutions of the impulse responses
   ``C A^j`` with the state and input sequences, computed by FFT). The matrices are free; the
   similarity-transform redundancy (``n^2`` directions) is removed by data-driven local
   coordinates (McKelvey), re-centred at every iteration. The step comes from the normal
   equations of the projected Jacobian: scipy's ``least_squares`` does the same job with an SVD
   (``trf``) or LSMR per iteration, which on 17,000 instants took 15 times longer and had not
   converged when stopped, so the small solver is written out here (see :func:`_refine`).

The loss. The paper's Eq. 4 sums the norms ``||u_k - û_k||`` (not their squares), a criterion
that is robust to instants the model cannot describe. That matters here: when ore runs short the
feed cannot follow its setpoint for an hour, by 1,000 t/h, and such a period outweighs weeks of
normal operation in a least-squares fit (on the simulated plant's training set it raised the
test NRMSE of the feed from 0.05 to 0.36 and gave every order a pole at 0.99). The default is
the Cauchy loss ``k^2/2 log(1 + (r / (k sigma))^2)`` per residual, ``sigma`` the MV's robust
residual scale (MAD) and ``k = 2.385`` (95 % efficient for Gaussian errors): quadratic for normal
errors, and an instant of starvation counts barely more than a large normal error. It is
minimised by iteratively reweighted Gauss-Newton within the LM, in two stages (``sigma`` from the
initial guess, then from the refined model). ``loss="huber"`` (convex, linear tails) and
``loss="l2"`` (plain least squares) are available.

Constant MVs. An MV that is constant over the training data (``constant_mvs``, e.g. the speed of
a fixed-speed mill) is dropped from the identification: the MV and its setpoint are held at their
median, the setpoint's ``B`` and ``D`` columns and the MV's ``C`` and ``D`` rows and offset are
fixed at 0, so the model predicts the training value plus the Eq. 6 bias (i.e. the MV's current
value); it is left out of the order test. An MV whose normalised variation is below ``1e-6``
is treated the same way, and so is a setpoint's input column (``B``, ``D`` at 0).

Stability is checked, not imposed: a diverging trial model is rejected, and a refined model with
spectral radius ``>= 1`` is replaced by the stable initial guess (or the order fails). There is no
randomness anywhere: the result is a deterministic function of the data.

``K`` is not identifiable from Eq. 4 (it multiplies ``e = 0``). We set **K = 0**: ``e`` is then a
pure output bias, in physical units, with an immediate effect. With a constant ``e`` any other
choice only changes how the bias's effect builds up after the start of the estimation window:
once the loops have settled (a few instants, against ``N_E = 120``), ``K e`` has moved the state
by the constant ``(I - A)^-1 K e`` and the output by ``C (I - A)^-1 K e``, which a K = 0 model
reproduces exactly with a rescaled bias. A non-zero ``K`` (e.g. a Kalman gain from an innovation
form) would thus add parameters without changing the Eq. 6 predictions, and it makes ``x0`` and
``e`` nearly collinear when ``A`` has slow modes. Models from a dict may carry any ``K``; Eq. 6
and the predictions below handle it.

Online learning (Eq. 6)
-----------------------
:meth:`RegulatoryModel.estimate` fits ``x0`` (the state at the first instant of the window) and
``e`` to the last ``N_E`` instants by linear least squares and returns the state propagated to
the end of the window, i.e. the state of the first instant after it, plus ``e``. For a given
``N_E`` the whole computation is one precomputed ``(n + 3) x 6 N_E`` matrix (cached per
``N_E``) applied to the stacked window. Rows with a NaN (or Inf) MV or setpoint are excluded from
the fit; NaN setpoints are held at the previous value for the state propagation, as a DCS holds.

Order selection
---------------
:func:`select_order` identifies every order on the first ``1 - holdout`` of the record, free-runs
each model over the held-out tail (continuing from the fit, ``e = 0``) and keeps the smallest
order that no higher order beats significantly: an F-test on the held-out residual sums of
squares (winsorised at 3 robust standard deviations), with the number of residuals replaced by
the effective number of independent residuals (simulation errors are strongly autocorrelated:
with the raw count every small gain would be "significant"). The selected order is then
re-identified on the whole record (Eq. 4).

Speed: :meth:`RegulatoryModel.step`, :meth:`~RegulatoryModel.predict` and
:meth:`~RegulatoryModel.estimate` are plain numpy on small arrays (a few microseconds for one
scenario) and give the same numbers, bit for bit, for a batch as for its members one by one
(``estimate`` to rounding).
"""

from __future__ import annotations

import contextlib
import math
import time
import warnings
from collections.abc import Callable, Iterable, Mapping
from concurrent.futures import Executor
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view
from scipy import linalg, stats
from scipy.fft import irfft, next_fast_len, rfft

from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.signals import MV_NAMES, MV_UNITS
from sagtwin_ros.twin.jobs import InlineExecutor, Note, run_job, summarise_notes

try:  # optional: keeps BLAS single-threaded during identification (see _blas_single_thread)
    from threadpoolctl import ThreadpoolController
except ImportError:  # pragma: no cover - the fallback only loses speed on a loaded machine
    ThreadpoolController = None

DT_S = 30.0
"""Default sampling period of a model, s; :func:`select_order` and ``identify`` take the data's own."""
N_MV = 3
FORMAT = "sagtwin.regulatory"
FORMAT_VERSION = 1

_POWER_TOL = 1e-13  # impulse responses are truncated where A^k is below this (normalised units)
_GROWTH_LIMIT = 1e8  # A^k beyond this: the model is unstable, the trial point is rejected
_MIN_FIT_ROWS = 50  # fewest valid rows identify() accepts (besides twice the parameter count)
_LIFT_MAX = 64  # predict() horizons up to this use the stacked (lifted) map, longer ones step


_THREADPOOLS: Any = None


def _blas_single_thread() -> contextlib.AbstractContextManager[Any]:
    """Limit BLAS to one thread for the identification's many mid-sized products.

    On a small machine that is busy with other work, multi-threaded OpenBLAS products of the
    size used here (e.g. ``J^T J`` of 50,000 x 100) were measured 10 to 100 times slower than
    single-threaded ones (threads waiting on each other); single-threaded they are consistent.
    Needs ``threadpoolctl``; without it this does nothing.
    """
    global _THREADPOOLS
    if ThreadpoolController is None:
        return contextlib.nullcontext()
    if _THREADPOOLS is None:
        _THREADPOOLS = ThreadpoolController()
    return _THREADPOOLS.limit(limits=1, user_api="blas")


class _Unstable(Exception):
    """Raised inside the identification when a trial model's powers grow without bound."""


# ---------------------------------------------------------------------------------------------
# state and model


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
        with _blas_single_thread():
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
            "info": _json_safe(self.info),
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


# ---------------------------------------------------------------------------------------------
# fit measures and order selection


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


def _mad_sigma(r: np.ndarray) -> np.ndarray:
    """Per-column robust standard deviation ``1.4826 MAD`` (RMS where the MAD is 0)."""
    mad = 1.4826 * np.median(np.abs(r - np.median(r, axis=0)), axis=0)
    rms = np.sqrt((r * r).mean(axis=0))
    return np.where(mad > 1e-12, mad, np.where(rms > 1e-12, rms, 1.0))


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


def _n_params(order: int, feedthrough: bool, m_act: int = N_MV, l_act: int = N_MV) -> int:
    """Identifiable parameters ``n (m + l) + l m`` with ``m`` active inputs and ``l`` active outputs."""
    return order * (m_act + l_act) + (l_act * m_act if feedthrough else 0)


# ---------------------------------------------------------------------------------------------
# identification internals (normalised coordinates)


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


# ---------------------------------------------------------------------------------------------
# small helpers


def _rows(a: Any, where: str) -> np.ndarray:
    try:
        arr = np.array(a, dtype=float)
    except (TypeError, ValueError):
        raise SagtwinError(f"{where}: not a numeric array") from None
    if arr.ndim != 2 or arr.shape[1] != N_MV:
        raise SagtwinError(f"{where}: expected shape (T, 3) [feed t/h, solids %, speed rpm], got {arr.shape}")
    if np.isinf(arr).any():
        raise SagtwinError(f"{where}: contains Inf (row {int(np.argmax(np.isinf(arr).any(axis=1)))})")
    return arr


def _hold(a: np.ndarray) -> np.ndarray:
    """Hold every column's last finite value over NaN (the first finite value before it starts)."""
    a = np.array(a, dtype=float)
    if np.isfinite(a).all():
        return a
    idx = np.arange(len(a))
    for j in range(a.shape[1]):
        good = np.isfinite(a[:, j])
        if not good.any():
            continue
        last = np.where(good, idx, -1)
        np.maximum.accumulate(last, out=last)
        last[last < 0] = int(np.argmax(good))
        a[:, j] = a[last, j]
    return a


def _float_matrix(a: Any, name: str) -> np.ndarray:
    try:
        arr = np.array(a, dtype=float)
    except (TypeError, ValueError):
        raise SagtwinError(f"regulatory model: {name} is not a numeric matrix") from None
    if arr.ndim != 2:
        raise SagtwinError(f"regulatory model: {name} must be a matrix, got {arr.ndim} dimension(s)")
    if not np.isfinite(arr).all():
        raise SagtwinError(f"regulatory model: {name} contains NaN or Inf")
    return arr


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a


def _json_safe(v: Any) -> Any:
    if isinstance(v, Mapping):
        return {str(k): _json_safe(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_json_safe(x) for x in v]
    if isinstance(v, np.ndarray):
        return _json_safe(v.tolist())
    if isinstance(v, bool | np.bool_):
        return bool(v)
    if isinstance(v, int | np.integer):
        return int(v)
    if isinstance(v, float | np.floating):
        return float(v) if math.isfinite(v) else None
    return v
