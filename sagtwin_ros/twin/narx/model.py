"""The NARX mill model (paper Eq. 3): one network per CV, fast numpy inference, saving and loading.

:class:`NarxModel` predicts the CVs one instant ahead from the regressor of past CVs and MVs
(:meth:`~NarxModel.predict_next`, the normalisation folded into the weights, no torch in the hot
path), and saves itself atomically (weights ``narx.pt``, metadata ``narx.json``).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.signals import CV_NAMES, MV_NAMES
from sagtwin_ros.twin import lags as lagmod
from sagtwin_ros.twin.narx.base import (
    FORMAT,
    FORMAT_VERSION,
    META_FILE,
    WEIGHTS_FILE,
    _one_line,
    check_neurons,
    forward,
    n_params,
)


@dataclass
class NarxModel:
    """A trained NARX mill model (see the module docstring).

    Attributes:
        lags: m = n, previous instants of the CVs and MVs.
        neurons: hidden tanh units per CV.
        L: ``(2, d)`` linear bypass weights per CV, on normalised regressors (``d = 5 * lags``).
        W1: ``(2, d, h)`` input weights of the tanh units per CV.
        b1: ``(2, h)`` hidden biases.
        W2: ``(2, h)`` output weights of the tanh units.
        b2: ``(2,)`` output biases (normalised units).
        y_mean, y_std: ``(2,)`` CV scaling (kPa, kW).
        u_mean, u_std: ``(3,)`` MV scaling (t/h, %, rpm).
        metrics: fit summary (training/validation MSE, times, settings); JSON-serialisable.
        constant_inputs: MVs (0 feed, 1 solids, 2 speed) that were constant over the training data
            and are dropped from the regressors: their columns of ``L`` and ``W1`` are exactly 0,
            so their value never moves a prediction (it must still be finite).
    """

    lags: int
    neurons: int
    L: np.ndarray
    W1: np.ndarray
    b1: np.ndarray
    W2: np.ndarray
    b2: np.ndarray
    y_mean: np.ndarray
    y_std: np.ndarray
    u_mean: np.ndarray
    u_std: np.ndarray
    metrics: dict[str, Any] = field(default_factory=dict)
    constant_inputs: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        self.lags = lagmod.check_lags(self.lags)
        self.neurons = check_neurons(self.neurons)
        self.constant_inputs = lagmod.check_mvs(self.constant_inputs)
        c, d, h = lagmod.N_CV, lagmod.n_features(self.lags), self.neurons
        shapes = {
            "L": (c, d),
            "W1": (c, d, h),
            "b1": (c, h),
            "W2": (c, h),
            "b2": (c,),
            "y_mean": (c,),
            "y_std": (c,),
            "u_mean": (lagmod.N_MV,),
            "u_std": (lagmod.N_MV,),
        }
        for name, shape in shapes.items():
            arr = np.array(getattr(self, name), dtype=float)
            if arr.shape != shape:
                raise SagtwinError(
                    f"NARX {name} has shape {arr.shape}, expected {shape} for lags={self.lags}, neurons={h}"
                )
            if not np.isfinite(arr).all():
                raise SagtwinError(f"NARX {name} contains non-finite values")
            setattr(self, name, arr)
        if (self.y_std <= 0).any() or (self.u_std <= 0).any():
            raise SagtwinError("NARX scaling has a non-positive standard deviation")
        cols = lagmod.mv_columns(self.lags, self.constant_inputs)
        if cols.size and (np.any(self.L[:, cols]) or np.any(self.W1[:, cols, :])):
            names = ", ".join(MV_NAMES[j] for j in self.constant_inputs)
            raise SagtwinError(f"NARX weights of the dropped constant input(s) {names} are not zero")
        self._build_inference()

    # -- inference
    def _build_inference(self) -> None:
        c, h, d = lagmod.N_CV, self.neurons, self.n_features
        x_mean, x_std = self.x_scaling()
        z = x_mean / x_std
        li = np.empty((d, c))
        wi = np.empty((d, c * h))
        bi = np.empty(c * h)
        wo = np.zeros((c * h, c))
        bo = np.empty(c)
        for j in range(c):
            cols = slice(j * h, (j + 1) * h)
            li[:, j] = self.L[j] / x_std * self.y_std[j]
            wi[:, cols] = self.W1[j] / x_std[:, None]
            bi[cols] = self.b1[j] - z @ self.W1[j]
            wo[cols, j] = self.W2[j] * self.y_std[j]
            bo[j] = (self.b2[j] - z @ self.L[j]) * self.y_std[j] + self.y_mean[j]
        self._li, self._wi, self._bi, self._wo, self._bo = li, wi, bi, wo, bo

    def x_scaling(self) -> tuple[np.ndarray, np.ndarray]:
        """Mean and std ``(5 * lags,)`` of every regressor element (the per-variable scaling tiled)."""
        return _x_scaling(self.lags, self.y_mean, self.y_std, self.u_mean, self.u_std)

    @property
    def n_features(self) -> int:
        """Regressor length ``5 * lags``."""
        return lagmod.n_features(self.lags)

    @property
    def n_params(self) -> int:
        """Trainable parameters of both networks."""
        return n_params(self.lags, self.neurons)

    def predict_next(self, y_hist: np.ndarray, u_hist: np.ndarray) -> np.ndarray:
        """CVs ``(..., 2)`` of instant k (kPa, kW) from CVs ``(..., m, 2)`` and MVs ``(..., n, 3)``.

        ``y_hist[..., 0, :]`` is ``y[k-1]`` (newest first) and ``u_hist[..., 0, :]`` is ``u[k]``;
        leading dimensions are a batch. Numpy only; bit-identical batched or one at a time.
        """
        x = lagmod.regressor(y_hist, u_hist)
        if x.shape[-1] != self._wi.shape[0]:
            raise SagtwinError(
                f"NARX with lags={self.lags} needs y_hist (..., {self.lags}, 2) and u_hist "
                f"(..., {self.lags}, 3), got {np.shape(y_hist)} and {np.shape(u_hist)}"
            )
        return self.predict_regressor(x)

    def predict_regressor(self, x: np.ndarray) -> np.ndarray:
        """CVs ``(..., 2)`` from regressors ``x (..., 5 * lags)`` of :func:`lags.regressor` (unchecked)."""
        xs = x[..., None, :]
        return forward(xs, self._li, self._wi, self._bi, self._wo, self._bo, np.tanh)[..., 0, :]

    def tanh_part(self, y_hist: np.ndarray, u_hist: np.ndarray) -> np.ndarray:
        """The tanh units' contribution ``(..., 2)`` to :meth:`predict_next` (kPa, kW)."""
        x = lagmod.regressor(y_hist, u_hist)[..., None, :]
        return (np.tanh(x @ self._wi + self._bi) @ self._wo)[..., 0, :]

    def adapted(
        self, y: np.ndarray, u: np.ndarray, prior_rows: float, outputs: tuple[int, ...] | None = None
    ) -> NarxModel:
        """A copy retrained on a short recent segment: Eq. 5 with a Gaussian prior at this model.

        For each CV the linear bypass ``L`` and the bias ``b2`` are re-estimated by least squares on
        the regression rows of ``y (T, 2)``, ``u (T, 3)`` (normalised as in training), with the tanh
        units held fixed and a ridge penalty ``prior_rows * ||L - L_live||^2`` pulling the weights
        toward the live ones (the bias is not penalised, so a level shift is learnt in full).
        ``prior_rows`` says how many instants of evidence the live model counts for: the update is
        well posed with fewer recent instants than weights, as after a detection (N_E = M_D + N_E^+).
        ``outputs``: the CVs (0 pressure, 1 power) to re-estimate; the others keep the live weights
        (default: both). Each CV has its own weights, so this is exact, not an approximation.
        """
        ci = self.constant_inputs
        reg = lagmod.regression_matrix(y, lagmod.hold_constant(u, ci, self.u_mean), self.lags)
        rows = reg.valid
        if int(rows.sum()) < 10:
            raise SagtwinError(f"retrain: only {int(rows.sum())} valid regression rows (lags {self.lags})")
        x_mean, x_std = self.x_scaling()
        xn = (reg.x[rows] - x_mean) / x_std
        keep = np.ones(self.n_features, bool)
        keep[lagmod.mv_columns(self.lags, ci)] = False
        L = self.L.copy()
        b2 = self.b2.copy()
        lam = float(prior_rows)
        for j in range(lagmod.N_CV) if outputs is None else outputs:
            hidden = np.tanh(xn @ self.W1[j] + self.b1[j]) @ self.W2[j] if self.neurons else 0.0
            r = (reg.y[rows, j] - self.y_mean[j]) / self.y_std[j] - hidden
            xa = xn[:, keep] if ci else xn  # the dropped inputs stay out (their weights stay 0)
            a = np.column_stack([xa, np.ones(len(xa))])
            pen = np.full(a.shape[1], lam)
            pen[-1] = 0.0
            theta0 = np.concatenate([self.L[j][keep] if ci else self.L[j], [self.b2[j]]])
            theta = np.linalg.solve(a.T @ a + np.diag(pen), a.T @ r + pen * theta0)
            if ci:
                L[j, keep] = theta[:-1]
            else:
                L[j] = theta[:-1]
            b2[j] = theta[-1]
        metrics = dict(self.metrics) | {"adapted_rows": int(rows.sum()), "adapted_prior_rows": lam}
        return NarxModel(
            lags=self.lags,
            neurons=self.neurons,
            L=L,
            W1=self.W1.copy(),
            b1=self.b1.copy(),
            W2=self.W2.copy(),
            b2=b2,
            y_mean=self.y_mean.copy(),
            y_std=self.y_std.copy(),
            u_mean=self.u_mean.copy(),
            u_std=self.u_std.copy(),
            metrics=metrics,
            constant_inputs=self.constant_inputs,
        )

    def simulate_one_step(self, y: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Series-parallel one-step-ahead predictions ``(T, 2)`` over a segment (NaN where undefined)."""
        return lagmod.one_step(self.predict_next, y, u, self.lags)

    def multi_step(self, y: np.ndarray, u: np.ndarray, k: int | np.ndarray, steps: int) -> np.ndarray:
        """``steps`` instants from ``k`` with predictions fed back (see :func:`lags.multi_step`)."""
        return lagmod.multi_step(self.predict_next, y, u, self.lags, k, steps)

    # -- files
    def state_dict(self) -> dict[str, Any]:
        """The weights as a torch state dict (float64 tensors)."""
        import torch

        return {name: torch.tensor(getattr(self, name), dtype=torch.float64) for name in _WEIGHTS}

    def meta(self) -> dict[str, Any]:
        """The ``narx.json`` content."""
        import torch

        return {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "structure": "y = x L + tanh(x W1 + b1) W2 + b2 per CV, normalised units",
            "lags": self.lags,
            "neurons": self.neurons,
            "cv_names": list(CV_NAMES),
            "mv_names": list(MV_NAMES),
            "constant_inputs": [MV_NAMES[j] for j in self.constant_inputs],
            "scaling": {name: getattr(self, name).tolist() for name in _SCALING},
            "metrics": self.metrics,
            "torch_version": torch.__version__,
        }

    def save(self, dirpath: str | os.PathLike[str]) -> Path:
        """Write ``narx.pt`` and ``narx.json`` into ``dirpath`` (created if needed); returns it."""
        import torch

        out = Path(dirpath)
        try:
            out.mkdir(parents=True, exist_ok=True)
            tmp = out / (WEIGHTS_FILE + ".tmp")
            torch.save(self.state_dict(), tmp)
            os.replace(tmp, out / WEIGHTS_FILE)
            tmp = out / (META_FILE + ".tmp")
            tmp.write_text(json.dumps(self.meta(), indent=2, allow_nan=False) + "\n", encoding="utf-8")
            os.replace(tmp, out / META_FILE)
        except (OSError, ValueError, TypeError) as exc:  # ValueError/TypeError: metrics not JSON
            raise SagtwinError(f"cannot write the NARX model to {out}: {_one_line(exc)}") from None
        return out

    @classmethod
    def load(cls, dirpath: str | os.PathLike[str]) -> NarxModel:
        """Read a model written by :meth:`save`; SagtwinError (one line) if missing/corrupt/incompatible."""
        import torch

        src = Path(dirpath)
        meta_path, weights_path = src / META_FILE, src / WEIGHTS_FILE
        for p in (meta_path, weights_path):
            if not p.is_file():
                raise SagtwinError(f"no NARX model in {src}: {p.name} is missing")
        try:
            meta = json.loads(meta_path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise SagtwinError(f"{meta_path}: not a valid NARX description ({_one_line(exc)})") from None
        if not isinstance(meta, dict) or meta.get("format") != FORMAT:
            raise SagtwinError(f"{meta_path}: not a NARX model description (format != {FORMAT!r})")
        version = meta.get("format_version")
        if version != FORMAT_VERSION:
            why = " (version 1 has no linear bypass)" if version == 1 else ""
            raise SagtwinError(
                f"{meta_path}: format_version {version!r} is not supported{why} "
                f"(this version reads {FORMAT_VERSION}); retrain the model with 'sagtwin identify'"
            )
        try:
            state = torch.load(weights_path, map_location="cpu", weights_only=True)
        except Exception as exc:  # any unpickling / zip / tensor error means a corrupt file
            raise SagtwinError(
                f"{weights_path}: corrupt or unreadable weights "
                f"({type(exc).__name__}: {_one_line(exc)[:120]})"
            ) from None
        if not isinstance(state, dict) or set(state) != set(_WEIGHTS):
            keys = sorted(state) if isinstance(state, dict) else type(state).__name__
            raise SagtwinError(f"{weights_path}: expected tensors {list(_WEIGHTS)}, got {keys}")
        arrays: dict[str, Any] = {}
        for name in _WEIGHTS:
            t = state[name]
            if not isinstance(t, torch.Tensor):
                raise SagtwinError(f"{weights_path}: {name} is not a tensor")
            arrays[name] = t.detach().to(torch.float64).numpy().copy()
        scaling = meta.get("scaling")
        if not isinstance(scaling, dict) or set(scaling) != set(_SCALING):
            raise SagtwinError(f"{meta_path}: scaling must have {list(_SCALING)}")
        constant = meta.get("constant_inputs", [])
        if not isinstance(constant, list) or not all(c in MV_NAMES for c in constant):
            raise SagtwinError(
                f"{meta_path}: 'constant_inputs' must be a list of {list(MV_NAMES)}, got {constant!r}"
            )
        try:
            for name in _SCALING:
                arrays[name] = np.array(scaling[name], dtype=float)
            model = cls(
                lags=meta.get("lags"),
                neurons=meta.get("neurons"),
                metrics=dict(meta.get("metrics") or {}),
                constant_inputs=tuple(MV_NAMES.index(c) for c in constant),
                **arrays,
            )
        except SagtwinError as exc:
            raise SagtwinError(f"{src}: incompatible NARX model: {exc}") from None
        except (TypeError, ValueError) as exc:
            raise SagtwinError(f"{meta_path}: malformed NARX description ({_one_line(exc)})") from None
        return model


_WEIGHTS: tuple[str, ...] = ("L", "W1", "b1", "W2", "b2")
_SCALING: tuple[str, ...] = ("y_mean", "y_std", "u_mean", "u_std")


def _x_scaling(
    lags: int, y_mean: np.ndarray, y_std: np.ndarray, u_mean: np.ndarray, u_std: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    m = int(lags)
    mean = np.concatenate((np.tile(y_mean, m), np.tile(u_mean, m)))
    std = np.concatenate((np.tile(y_std, m), np.tile(u_std, m)))
    return mean, std
