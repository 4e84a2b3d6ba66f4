"""The digital twin h (paper Eq. 1): expert -> regulatory -> mill model, in closed loop.

Timing (instants of the prepared data's period ``dt``, e.g. 30 s, the expert's cycle): at instant
``k`` the measured history goes up to ``k - 1``. For ``i = 0 .. N-1`` (horizon step ``h = i + 1``,
i.e. ``dt`` .. ``N dt`` ahead):

1. the expert model proposes the setpoints of instant ``k+i`` from the CVs and MVs of instant
   ``k+i-1`` (measured for ``i = 0``, predicted after), their least-squares slopes over
   ``expert.slope_instants + 1`` instants, the previous setpoints and the limits y^LIM of ``k+i``;
2. the regulatory model turns them into the MVs of ``k+i`` (its state and bias re-estimated by
   Eq. 6 over the ``n_e`` instants before ``k``);
3. the mill model (NARX) predicts the CVs of ``k+i`` from the CVs of ``k+i-1 .. k+i-m`` and the
   MVs of ``k+i .. k+i-n+1``, predictions fed back where there are no measurements.

``plant_only`` mode feeds the mill model the measured MVs instead (no expert, no regulatory
model). A twin without a regulatory model (``regulatory=None``: a plant-only model directory, whose
training data had no setpoints) runs ``plant_only`` forecasts and refuses every closed-loop start
with :class:`ForecastRefused` giving the reason. Every path is batched: leading dimension ``B`` =
scenarios or instants; a single forecast is the batch of one. A free run is simply a long horizon
with a y^LIM trajectory.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.expert import ExpertSystem


class ForecastRefused(SagtwinError):
    """The twin refuses to forecast (e.g. NaN in the history window); the message says why.

    ``kind`` says what is missing: ``"history"`` (too few valid instants before ``k``: a start, a
    stop, an outage; the refusal ends by itself as valid instants arrive), ``"setpoints"``,
    ``"limits"``, ``"closed_loop"`` (the model has none); ``progress`` is ``(have, need)`` valid
    instants for a ``"history"`` refusal (``None`` when not counted).
    """

    def __init__(self, message: str, kind: str = "history", progress: tuple[int, int] | None = None):
        super().__init__(message)
        self.kind = kind
        self.progress = progress


class PlantModel(Protocol):
    """What the twin needs from a mill model (NARX or the ARX baseline)."""

    lags: int

    def predict_next(self, y_hist: np.ndarray, u_hist: np.ndarray) -> np.ndarray:
        """CVs ``(B, 2)`` of instant k from CVs ``(B, m, 2)`` of k-1..k-m and MVs ``(B, n, 3)``
        of k..k-n+1."""
        ...


class RegulatoryLike(Protocol):
    """What the twin needs from the regulatory model."""

    order: int

    def estimate(self, usp_past: np.ndarray, u_past: np.ndarray):  # noqa: ANN201 - RegulatoryState
        """Eq. 6 over a window; returns a state with ``x`` (n,) and ``e`` (3,) at the window's end."""
        ...

    def step(self, x: np.ndarray, e: np.ndarray, usp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(x_next, u)`` for setpoints ``usp`` (B, 3)."""
        ...


def _regressor_kernel(plant: object):  # noqa: ANN202 - a bound method or None
    """``plant.predict_regressor`` when it is the kernel of the plant's ``predict_next``, else None.

    That is, when the most derived class defining ``predict_next`` also defines
    ``predict_regressor`` (NarxModel, ArxModel): a subclass or wrapper that overrides
    ``predict_next`` alone keeps its override.
    """
    for cls in type(plant).__mro__:
        if "predict_next" in cls.__dict__:
            return plant.predict_regressor if "predict_regressor" in cls.__dict__ else None  # type: ignore[attr-defined]
    return None


@dataclass
class TwinStart:
    """Initial conditions of a batch of forecasts (all arrays with leading dim B).

    ``y_hist`` (B, H, 2) and ``u_hist`` (B, H, 3): the last H measured instants, oldest first;
    ``sp_prev`` (B, 3): the setpoints of the last measured instant; ``x`` (B, n), ``e`` (B, 3):
    the regulatory model's state at the first forecast instant and its bias.
    """

    y_hist: np.ndarray
    u_hist: np.ndarray
    sp_prev: np.ndarray
    x: np.ndarray
    e: np.ndarray

    def repeat(self, b: int) -> TwinStart:
        """The same start for ``b`` scenarios."""
        return TwinStart(
            *(np.repeat(a, b, axis=0) for a in (self.y_hist, self.u_hist, self.sp_prev, self.x, self.e))
        )


@dataclass
class TwinForecast:
    """Forecast trajectories for instants k .. k+N-1: ``y`` (B, N, 2) kPa/kW, ``u`` (B, N, 3),
    ``sp`` (B, N, 3) (t/h, %, rpm), ``state`` (B, N) expert state indices (-1: hold)."""

    y: np.ndarray
    u: np.ndarray
    sp: np.ndarray
    state: np.ndarray


class DigitalTwin:
    """Expert -> regulatory -> mill model in closed loop (see the module docstring).

    Args:
        expert: the expert model (the same engine and rule base as the plant's expert).
        regulatory: the identified regulatory model, or None (plant-only: closed loop refused).
        plant: the mill model (NARX, or the ARX baseline).
        n_e: Eq. 6 estimation horizon, instants.
        steps: default horizon N, instants (e.g. 5 x 30 s = 2.5 min).
        closed_loop_reason: why there is no closed loop (the message of the refusals) when
            ``regulatory`` is None; default "the model has no regulatory model".
        dt_s: the instant period, s (for :attr:`horizon_s`; default the regulatory model's, if any).
    """

    def __init__(
        self,
        expert: ExpertSystem,
        regulatory: RegulatoryLike | None,
        plant: PlantModel,
        n_e: int = 120,
        steps: int = 5,
        closed_loop_reason: str | None = None,
        dt_s: float | None = None,
    ) -> None:
        if n_e < 1 or steps < 1:
            raise SagtwinError("twin: n_e and steps must be >= 1")
        self.expert = expert
        self.regulatory = regulatory
        self.plant = plant
        self.n_e = int(n_e)
        self.steps = int(steps)
        self.closed_loop_reason = (
            None if regulatory is not None else (closed_loop_reason or "the model has no regulatory model")
        )
        if dt_s is None and regulatory is not None:
            dt_s = getattr(regulatory, "dt_s", None)
        self.dt_s = None if dt_s is None else float(dt_s)
        self._s = expert.slope_instants
        self.history = max(plant.lags, self._s + 1)

    @property
    def closed_loop(self) -> bool:
        """True when the twin can run the closed loop (it has a regulatory model)."""
        return self.regulatory is not None

    @property
    def horizon_s(self) -> float | None:
        """The default horizon in seconds, ``steps * dt_s`` (None when the period is unknown)."""
        return None if self.dt_s is None else self.steps * self.dt_s

    def _refuse_closed_loop(self) -> None:
        if self.regulatory is None:
            raise ForecastRefused(f"closed-loop forecast refused: {self.closed_loop_reason}", "closed_loop")

    @property
    def warmup(self) -> int:
        """Instants of measured history a forecast needs before instant k."""
        return max(self.history, self.n_e)

    # ------------------------------------------------------------------ initial conditions
    def start(
        self, y: np.ndarray, u: np.ndarray, usp: np.ndarray | None, k: int, mode: str = "closed_loop"
    ) -> TwinStart:
        """Initial conditions for a forecast at instant ``k`` from measured arrays (rows < k used).

        Raises :class:`ForecastRefused` when the history is too short or holds NaN.
        """
        if mode not in ("closed_loop", "plant_only"):
            raise SagtwinError(f"twin: mode must be 'closed_loop' or 'plant_only', got {mode!r}")
        if mode == "closed_loop":
            self._refuse_closed_loop()
        h = self.history
        need = self.warmup if mode == "closed_loop" else h
        if k < need:
            raise ForecastRefused(
                f"instant {k}: needs {need} instants of history, has {k}", progress=(k, need)
            )
        yh = y[k - h : k]
        uh = u[k - h : k]
        if not (np.isfinite(yh).all() and np.isfinite(uh).all()):
            ok = np.isfinite(yh).all(axis=-1) & np.isfinite(uh).all(axis=-1)
            trailing = int(np.argmin(ok[::-1])) if not ok.all() else h  # valid instants just before k
            raise ForecastRefused(
                f"instant {k}: NaN or Inf in the CV/MV history window (last {h} instants)",
                progress=(trailing, h),
            )
        n_x = int(self.regulatory.order) if mode == "closed_loop" else 0  # type: ignore[union-attr]
        if mode == "closed_loop":
            if usp is None:
                raise ForecastRefused(
                    "closed-loop forecast needs setpoints; the data set has none", "setpoints"
                )
            sp_win = usp[k - self.n_e : k]
            u_win = u[k - self.n_e : k]
            if not np.isfinite(usp[k - 1]).all():
                raise ForecastRefused(f"instant {k}: NaN setpoint at instant {k - 1}", "setpoints")
            try:
                st = self.regulatory.estimate(sp_win, u_win)  # type: ignore[union-attr]
            except SagtwinError as exc:  # too few valid rows after a stop or an outage: warming up
                rows = np.isfinite(sp_win).all(axis=-1) & np.isfinite(u_win).all(axis=-1)
                min_valid = getattr(self.regulatory, "min_valid", None)
                need_rows = int(min_valid(self.n_e)) if callable(min_valid) else self.n_e
                raise ForecastRefused(
                    f"instant {k}: warming up: {exc}", progress=(int(rows.sum()), need_rows)
                ) from None
            x = np.asarray(st.x, dtype=float)[None, :]
            e = np.asarray(st.e, dtype=float)[None, :]
            sp_prev = usp[k - 1][None, :]
        else:
            x = np.zeros((1, n_x))
            e = np.zeros((1, 3))
            sp_prev = (usp[k - 1] if usp is not None else np.full(3, np.nan))[None, :]
        return TwinStart(yh[None].copy(), uh[None].copy(), np.array(sp_prev, dtype=float), x, e)

    # ------------------------------------------------------------------ the loop (Eq. 1)
    def rollout(
        self,
        start: TwinStart,
        limits: np.ndarray,
        steps: int | None = None,
        measured_u: np.ndarray | None = None,
        measured_sp: np.ndarray | None = None,
    ) -> TwinForecast:
        """Run the closed loop for ``steps`` instants for a batch of starts.

        Args:
            start: batched initial conditions (B).
            limits: y^LIM for each forecast instant: ``(B, N, 2)``, ``(B, 2)`` or ``(2,)`` (kPa, kW).
            steps: N (default ``self.steps``).
            measured_u: ``(B, N, 3)`` measured MVs: plant-only mode (no expert, no regulatory model).
            measured_sp: ``(B, N, 3)`` reported as ``sp`` in plant-only mode.
        """
        n_steps = self.steps if steps is None else int(steps)
        if measured_u is None:
            self._refuse_closed_loop()
        b, h = start.y_hist.shape[:2]
        lim = np.asarray(limits, dtype=float)
        if lim.ndim == 1:
            lim = lim[None, None, :]
        elif lim.ndim == 2:
            lim = lim[:, None, :]
        lim = np.broadcast_to(lim, (b, n_steps, 2))
        m = self.plant.lags
        s = self._s
        Y = np.empty((b, h + n_steps, 2))
        U = np.empty((b, h + n_steps, 3))
        Y[:, :h] = start.y_hist
        U[:, :h] = start.u_hist
        SP = np.empty((b, n_steps, 3))
        ST = np.full((b, n_steps), -1, dtype=np.int64)
        sp = np.asarray(start.sp_prev, dtype=float)
        x = np.asarray(start.x, dtype=float)
        e = np.asarray(start.e, dtype=float)
        # At B = 1 the bookkeeping costs more than the maths: the methods are looked up once, and
        # the mill model gets its regressor kept rolling (predict_regressor: the arithmetic of
        # predict_next without rebuilding the reversed windows every step).
        predict_x = _regressor_kernel(self.plant)
        if predict_x is not None:
            # The regressor of lags.regressor kept rolling, newest first: the CV part
            # y[k-1] .. y[k-m] and the MV part without its newest row, u[k-1] .. u[k-m+1].
            y_reg = Y[:, h - m : h][:, ::-1].reshape(b, -1)
            u_tail = U[:, h - m + 1 : h][:, ::-1].reshape(b, -1)
        expert = self.expert
        slopes, raw_vector, decide_raw = expert.slopes, expert.raw_vector, expert.decide_raw
        reg_step = self.regulatory.step if self.regulatory is not None else None
        for i in range(n_steps):
            j = h + i
            if measured_u is None:
                z = raw_vector(
                    Y[:, j - 1],
                    slopes(Y[:, j - 1 - s : j]),
                    U[:, j - 1],
                    slopes(U[:, j - 1 - s : j]),
                    sp,
                    lim[:, i],
                )
                dec = decide_raw(z)
                sp = dec.setpoints
                ST[:, i] = dec.state
                x, U[:, j] = reg_step(x, e, sp)  # type: ignore[misc]
            else:
                U[:, j] = measured_u[:, i]
                if measured_sp is not None:
                    sp = measured_sp[:, i]
            SP[:, i] = sp
            if predict_x is None:
                Y[:, j] = self.plant.predict_next(Y[:, j - m : j][:, ::-1], U[:, j - m + 1 : j + 1][:, ::-1])
            else:
                xr = np.concatenate((y_reg, U[:, j], u_tail), axis=1)
                Y[:, j] = y_new = predict_x(xr)
                y_reg = np.concatenate((y_new, y_reg[:, : 2 * m - 2]), axis=1)
                u_tail = xr[:, 2 * m : 5 * m - 3]
        return TwinForecast(y=Y[:, h:], u=U[:, h:], sp=SP, state=ST)

    # ------------------------------------------------------------------ conveniences
    def forecast(
        self,
        y: np.ndarray,
        u: np.ndarray,
        usp: np.ndarray | None,
        lim: np.ndarray,
        k: int,
        steps: int | None = None,
        limits: np.ndarray | None = None,
    ) -> TwinForecast:
        """One closed-loop forecast at instant ``k`` (batch of one; arrays (N, ...)).

        ``limits`` overrides y^LIM over the horizon ((N, 2) or (2,)); by default the measured
        limits of the last instant are held (``lim[k-1]``).
        """
        n_steps = self.steps if steps is None else int(steps)
        st = self.start(y, u, usp, k)
        lim_f = np.asarray(lim[k - 1] if limits is None else limits, dtype=float)
        if not np.isfinite(lim_f).all():
            raise ForecastRefused(f"instant {k}: limits y^LIM are not finite", "limits")
        out = self.rollout(st, lim_f if lim_f.ndim == 1 else lim_f[None], n_steps)
        return TwinForecast(y=out.y[0], u=out.u[0], sp=out.sp[0], state=out.state[0])

    def forecast_scenarios(
        self,
        y: np.ndarray,
        u: np.ndarray,
        usp: np.ndarray | None,
        k: int,
        limit_scenarios: np.ndarray,
        steps: int | None = None,
    ) -> TwinForecast:
        """Many what-if y^LIM scenarios from the same instant in one vectorised call.

        ``limit_scenarios``: ``(B, 2)`` constant limits or ``(B, N, 2)`` trajectories (kPa, kW).
        """
        lim_s = np.asarray(limit_scenarios, dtype=float)
        if lim_s.ndim not in (2, 3) or lim_s.shape[-1] != 2 or not np.isfinite(lim_s).all():
            raise SagtwinError("limit scenarios must be a finite (B, 2) or (B, N, 2) array (kPa, kW)")
        st = self.start(y, u, usp, k).repeat(lim_s.shape[0])
        return self.rollout(st, lim_s, steps)
