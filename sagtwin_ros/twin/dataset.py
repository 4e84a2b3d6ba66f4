"""Prepared data sets (``sagtwin prepare`` output) as arrays of instants for the twin.

A :class:`Segment` holds one contiguous segment of instants (the prepared data's period, e.g. 30 s;
:attr:`Segment.dt_s`): ``y`` (T, 2) = [bearing pressure kPa, motor power kW], ``u`` (T, 3) = [feed
t/h, solids %, speed rpm], ``usp`` (T, 3) their setpoints (``None`` when the export had none: the
mill model can still be trained, the regulatory model cannot), ``lim`` (T, 2) = y^LIM [kPa, kW]
(the expert rule base's defaults when the export had no limit columns).

Constant columns. :func:`constant_columns` says which columns of a segment are *constant*: their
finite values between the 0.5 and 99.5 percentiles span at most ``CONSTANT_RTOL`` (1e-4) of their
magnitude, i.e. at least 99 % of the instants sit at one value (the speed of a fixed-speed mill).
Identification drops such an MV from the models' regressors (its weights are exactly zero, so
another constant value later cannot move a prediction); a constant CV cannot be modelled at all.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.historian import CV_COLUMNS, LIMIT_COLUMNS, MV_COLUMNS, SP_COLUMNS, HistorianData, read_csv

CONSTANT_RTOL = 1e-4
"""Largest p0.5..p99.5 span of a constant column, relative to its magnitude (see the module docstring)."""


@dataclass
class Segment:
    """One contiguous segment of instants (see the module docstring for units)."""

    epoch_s: np.ndarray
    y: np.ndarray
    u: np.ndarray
    usp: np.ndarray | None
    lim: np.ndarray
    source: str
    sha256: str

    def __len__(self) -> int:
        return len(self.epoch_s)

    @property
    def dt_s(self) -> float:
        """The instant period, s: the median step between instants (NaN for fewer than 2 instants)."""
        return float(np.median(np.diff(self.epoch_s))) if len(self.epoch_s) > 1 else float("nan")

    def check_uniform(self, rtol: float = 0.01) -> float:
        """The instant period ``dt_s`` (s) after checking that every step is ``dt_s`` (within ``rtol``).

        The models' lags count rows, so the rows must be consecutive instants of one period.
        Raises :class:`SagtwinError` naming the first bad row (a gap or a repeated time).
        """
        dt = self.dt_s
        if not (np.isfinite(dt) and dt > 0):
            raise SagtwinError(f"{self.source}: fewer than 2 instants, or repeated times; no instant period")
        steps = np.diff(self.epoch_s)
        bad = np.flatnonzero(np.abs(steps - dt) > rtol * dt)
        if bad.size:
            i = int(bad[0])
            raise SagtwinError(
                f"{self.source}: instants {i + 1} and {i + 2} are {steps[i]:g} s apart, not the period "
                f"{dt:g} s ({bad.size} such steps); a prepared segment must be contiguous "
                "(run 'sagtwin prepare')"
            )
        return dt

    def slice(self, start: int, stop: int) -> Segment:
        """Rows ``start:stop`` as a new segment (same source and hash)."""
        return Segment(
            epoch_s=self.epoch_s[start:stop],
            y=self.y[start:stop],
            u=self.u[start:stop],
            usp=None if self.usp is None else self.usp[start:stop],
            lim=self.lim[start:stop],
            source=self.source,
            sha256=self.sha256,
        )


def is_constant(values: np.ndarray, rtol: float = CONSTANT_RTOL) -> bool:
    """True when the finite ``values`` are constant (module docstring); True for no finite value."""
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return True
    lo, hi = np.percentile(v, [0.5, 99.5])
    scale = max(abs(float(lo)), abs(float(hi)))
    return bool(hi - lo <= rtol * scale) if scale > 0 else True


def constant_columns(
    values: np.ndarray, names: tuple[str, ...], rtol: float = CONSTANT_RTOL
) -> dict[str, float]:
    """``{name: value}`` of the constant columns of ``values`` (T, len(names)), value = their median."""
    a = np.asarray(values, dtype=float)
    out: dict[str, float] = {}
    for j, name in enumerate(names):
        if is_constant(a[:, j], rtol):
            col = a[:, j][np.isfinite(a[:, j])]
            out[name] = float(np.median(col)) if col.size else float("nan")
    return out


def file_sha256(path: str | os.PathLike[str]) -> str:
    """sha256 of a file's bytes (hex)."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def segment_from_historian(data: HistorianData, default_limits: np.ndarray, sha256: str = "") -> Segment:
    """A :class:`Segment` from prepared historian data (its instants)."""
    cols = data.columns
    y = np.column_stack([cols[c] for c in CV_COLUMNS])
    u = np.column_stack([cols[c] for c in MV_COLUMNS])
    usp = np.column_stack([cols[c] for c in SP_COLUMNS]) if all(c in cols for c in SP_COLUMNS) else None
    if all(c in cols for c in LIMIT_COLUMNS):
        lim = np.column_stack([cols[c] for c in LIMIT_COLUMNS])
        bad = ~np.isfinite(lim)
        if bad.any():
            lim = np.where(bad, np.asarray(default_limits)[None, :], lim)
    else:
        lim = np.broadcast_to(np.asarray(default_limits, dtype=float), (len(y), 2)).copy()
    return Segment(
        epoch_s=np.asarray(data.epoch_s, dtype=float),
        y=y,
        u=u,
        usp=usp,
        lim=lim,
        source=data.source,
        sha256=sha256,
    )


def load_segment(path: str | os.PathLike[str], default_limits: np.ndarray) -> Segment:
    """Read a prepared CSV (``train.csv`` / ``test.csv``) as a :class:`Segment`."""
    p = Path(path)
    if not p.is_file():
        raise SagtwinError(f"{p}: no such file (run 'sagtwin prepare' first)")
    seg = segment_from_historian(read_csv(p, check_units=False), default_limits, file_sha256(p))
    seg.source = str(p)
    return seg


def load_dataset(directory: str | os.PathLike[str], default_limits: np.ndarray) -> tuple[Segment, Segment]:
    """``(train, test)`` from a ``sagtwin prepare`` output directory."""
    from sagtwin_ros.prepare import require_dataset

    d = require_dataset(directory)
    return load_segment(d / "train.csv", default_limits), load_segment(d / "test.csv", default_limits)
