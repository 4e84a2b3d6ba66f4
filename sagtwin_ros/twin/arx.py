"""Linear ARX baseline of the mill model: the NARX regressors (:mod:`sagtwin_ros.twin.lags`), least squares.

For each CV ``j``: ``y_j[k] = x_k @ coef[j] + intercept[j]`` with the regressor ``x_k`` of
``lags`` previous CVs and the MVs ``u[k] .. u[k-lags+1]`` (newest first). Fitted per CV by
``numpy.linalg.lstsq`` on the NaN-free rows, with the columns centred and scaled for conditioning
(the solution is mapped back to physical units). MVs constant over the training data
(``constant_inputs``) are left out of the fit: their coefficients are exactly 0. ``predict_next``
has the NARX signature and is bit-identical batched or one at a time (rows are multiplied as a
stack of ``(1, d)`` products).
Saved as one JSON file (``arx.json`` in a directory, or any ``*.json`` path; coefficients as exact
float reprs).
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.signals import CV_NAMES, MV_NAMES
from sagtwin_ros.twin import lags as lagmod

FORMAT = "sagtwin-arx"
FORMAT_VERSION = 1
MODEL_FILE = "arx.json"


def _one_line(text: object) -> str:
    return " ".join(str(text).split())


@dataclass
class ArxModel:
    """A linear ARX model.

    Attributes:
        lags: m = n.
        coef: ``(2, 5 * lags)`` coefficients per CV on the physical regressor.
        intercept: ``(2,)`` (kPa, kW).
        metrics: fit summary (JSON-serialisable).
        constant_inputs: MVs (0 feed, 1 solids, 2 speed) dropped from the regressors (coefficients 0).
    """

    lags: int
    coef: np.ndarray
    intercept: np.ndarray
    metrics: dict[str, Any] = field(default_factory=dict)
    constant_inputs: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        self.lags = lagmod.check_lags(self.lags)
        self.constant_inputs = lagmod.check_mvs(self.constant_inputs)
        d = lagmod.n_features(self.lags)
        for name, shape in (("coef", (lagmod.N_CV, d)), ("intercept", (lagmod.N_CV,))):
            arr = np.array(getattr(self, name), dtype=float)
            if arr.shape != shape:
                raise SagtwinError(f"ARX {name} has shape {arr.shape}, expected {shape} for lags={self.lags}")
            if not np.isfinite(arr).all():
                raise SagtwinError(f"ARX {name} contains non-finite values")
            setattr(self, name, arr)
        cols = lagmod.mv_columns(self.lags, self.constant_inputs)
        if cols.size and np.any(self.coef[:, cols]):
            names = ", ".join(MV_NAMES[j] for j in self.constant_inputs)
            raise SagtwinError(f"ARX coefficients of the dropped constant input(s) {names} are not zero")
        self._coef_t = np.ascontiguousarray(self.coef.T)

    @classmethod
    def fit(
        cls,
        y: np.ndarray,
        u: np.ndarray,
        lags: int,
        val_fraction: float = 0.0,
        constant_inputs: tuple[int, ...] = (),
    ) -> ArxModel:
        """Least-squares fit on a segment ``y (T, 2)``, ``u (T, 3)``.

        ``val_fraction > 0`` fits on the first part only and reports the last part's MSE in
        ``metrics``. ``constant_inputs``: MVs left out (held at their median for the row mask,
        coefficients 0). SagtwinError when the segment has fewer NaN-free rows than coefficients + 1.
        """
        lags = lagmod.check_lags(lags)
        constant_inputs = lagmod.check_mvs(constant_inputs)
        if not 0.0 <= float(val_fraction) < 1.0:
            raise SagtwinError(f"val_fraction must be in [0, 1), got {val_fraction}")
        y, u = lagmod.check_series(y, u)
        reg = lagmod.regression_matrix(y, lagmod.hold_constant(u, constant_inputs), lags)
        t = len(reg.k) + lags
        k_split = int(round((1.0 - float(val_fraction)) * t))
        tr = reg.valid & (reg.k < k_split)
        va = reg.valid & (reg.k >= k_split)
        d = lagmod.n_features(lags)
        if tr.sum() < d + 1:
            raise SagtwinError(
                f"lags={lags} need at least {d + 1} NaN-free regression rows for the ARX fit; "
                f"the segment has {t} instants ({int(tr.sum())} usable rows)"
            )
        x, target = reg.x[tr], reg.y[tr]
        keep = np.ones(d, bool)
        keep[lagmod.mv_columns(lags, constant_inputs)] = False
        if constant_inputs:
            x = x[:, keep]
        x_mean, y_mean = x.mean(axis=0), target.mean(axis=0)
        x_std = x.std(axis=0)
        x_std = np.where(x_std > 1e-12 * np.maximum(1.0, np.abs(x_mean)), x_std, 1.0)
        sol, _, rank, _ = np.linalg.lstsq((x - x_mean) / x_std, target - y_mean, rcond=None)
        coef_kept = (sol / x_std[:, None]).T  # (2, d kept)
        intercept = y_mean - coef_kept @ x_mean
        if constant_inputs:
            coef = np.zeros((lagmod.N_CV, d))
            coef[:, keep] = coef_kept
        else:
            coef = coef_kept
        model = cls(lags=lags, coef=coef, intercept=intercept, constant_inputs=constant_inputs)
        y_std = target.std(axis=0)
        y_std = np.where(y_std > 0, y_std, 1.0)

        def mse(rows: np.ndarray) -> list[float | None]:
            if not rows.any():
                return [None] * lagmod.N_CV
            e = (model._predict_x(reg.x[rows]) - reg.y[rows]) / y_std
            return [float(v) for v in (e**2).mean(axis=0)]

        model.metrics = {
            "train_mse_norm": mse(tr),
            "val_mse_norm": mse(va),
            "rank": int(rank),
            "n_train_rows": int(tr.sum()),
            "n_val_rows": int(va.sum()),
            "n_instants": int(t),
            "val_fraction": float(val_fraction),
            "y_std": y_std.tolist(),
        }
        return model

    def _predict_x(self, x: np.ndarray) -> np.ndarray:
        return (x[..., None, :] @ self._coef_t)[..., 0, :] + self.intercept

    def predict_next(self, y_hist: np.ndarray, u_hist: np.ndarray) -> np.ndarray:
        """CVs ``(..., 2)`` of instant k from CVs ``(..., m, 2)`` (k-1 first) and MVs ``(..., n, 3)``."""
        x = lagmod.regressor(y_hist, u_hist)
        if x.shape[-1] != self._coef_t.shape[0]:
            raise SagtwinError(
                f"ARX with lags={self.lags} needs y_hist (..., {self.lags}, 2) and u_hist "
                f"(..., {self.lags}, 3), got {np.shape(y_hist)} and {np.shape(u_hist)}"
            )
        return self._predict_x(x)

    def predict_regressor(self, x: np.ndarray) -> np.ndarray:
        """CVs ``(..., 2)`` from regressors ``x (..., 5 * lags)`` of :func:`lags.regressor` (unchecked)."""
        return self._predict_x(x)

    def simulate_one_step(self, y: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Series-parallel one-step-ahead predictions ``(T, 2)`` (NaN where undefined)."""
        return lagmod.one_step(self.predict_next, y, u, self.lags)

    def multi_step(self, y: np.ndarray, u: np.ndarray, k: int | np.ndarray, steps: int) -> np.ndarray:
        """``steps`` instants from ``k`` with predictions fed back (see :func:`lags.multi_step`)."""
        return lagmod.multi_step(self.predict_next, y, u, self.lags, k, steps)

    @property
    def n_params(self) -> int:
        """Coefficients + intercepts."""
        return int(self.coef.size + self.intercept.size)

    def meta(self) -> dict[str, Any]:
        """The ``arx.json`` content."""
        return {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "lags": self.lags,
            "cv_names": list(CV_NAMES),
            "mv_names": list(MV_NAMES),
            "constant_inputs": [MV_NAMES[j] for j in self.constant_inputs],
            "coef": self.coef.tolist(),
            "intercept": self.intercept.tolist(),
            "metrics": self.metrics,
        }

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write the model as JSON; returns the file written.

        ``path`` ending in ``.json`` is the file itself; any other path is a directory (created if
        needed) that receives ``arx.json``.
        """
        out = model_file(path)
        try:
            out.parent.mkdir(parents=True, exist_ok=True)
            tmp = out.with_name(out.name + ".tmp")
            tmp.write_text(json.dumps(self.meta(), indent=1, allow_nan=False) + "\n", encoding="utf-8")
            os.replace(tmp, out)
        except (OSError, ValueError, TypeError) as exc:  # ValueError/TypeError: metrics not JSON
            raise SagtwinError(f"cannot write the ARX model to {out}: {_one_line(exc)}") from None
        return out

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> ArxModel:
        """Read a model written by :meth:`save` (same ``path`` rule); SagtwinError (one line) if
        missing, corrupt or incompatible."""
        path = model_file(path)
        if not path.is_file():
            raise SagtwinError(f"no ARX model in {path.parent}: {path.name} is missing")
        try:
            meta = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise SagtwinError(f"{path}: not a valid ARX model ({_one_line(exc)})") from None
        if not isinstance(meta, dict) or meta.get("format") != FORMAT:
            raise SagtwinError(f"{path}: not an ARX model (format != {FORMAT!r})")
        if meta.get("format_version") != FORMAT_VERSION:
            raise SagtwinError(
                f"{path}: format_version {meta.get('format_version')!r} is not supported "
                f"(this version reads {FORMAT_VERSION}); refit the model"
            )
        constant = meta.get("constant_inputs", [])
        if not isinstance(constant, list) or not all(c in MV_NAMES for c in constant):
            raise SagtwinError(
                f"{path}: 'constant_inputs' must be a list of {list(MV_NAMES)}, got {constant!r}"
            )
        try:
            return cls(
                lags=meta.get("lags"),
                coef=np.array(meta.get("coef"), dtype=float),
                intercept=np.array(meta.get("intercept"), dtype=float),
                metrics=dict(meta.get("metrics") or {}),
                constant_inputs=tuple(MV_NAMES.index(c) for c in constant),
            )
        except SagtwinError as exc:
            raise SagtwinError(f"{path}: incompatible ARX model: {exc}") from None
        except (TypeError, ValueError) as exc:
            raise SagtwinError(f"{path}: malformed ARX model ({_one_line(exc)})") from None


def model_file(path: str | os.PathLike[str]) -> Path:
    """The JSON file of an ARX model: ``path`` itself if it ends in ``.json``, else ``path/arx.json``."""
    p = Path(path)
    return p if p.suffix.lower() == ".json" else p / MODEL_FILE


def fit_arx(y: np.ndarray, u: np.ndarray, lags: int, val_fraction: float = 0.0) -> ArxModel:
    """Shorthand for :meth:`ArxModel.fit`."""
    return ArxModel.fit(y, u, lags, val_fraction)


def persistence(y: np.ndarray) -> np.ndarray:
    """The persistence forecast ``yhat[k] = y[k-1]`` ``(T, 2)`` (row 0 NaN): the naive baseline."""
    y = np.asarray(y, dtype=float)
    out = np.full_like(y, math.nan)
    out[1:] = y[:-1]
    return out
