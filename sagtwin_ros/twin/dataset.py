"""Prepared data sets (``sagtwin prepare`` output) as arrays of instants for the twin.

A :class:`Segment` holds one contiguous segment of instants (the prepared data's period, e.g. 30 s;
:attr:`Segment.dt_s`): ``y`` (T, 2) = [bearing pressure kPa, motor power kW], ``u`` (T, 3) = [feed
t/h, solids %, speed rpm], ``usp`` (T, 3) their setpoints (``None`` when the export had none: the
mill model can still be trained, the regulatory model cannot), ``lim`` (T, 2) = y^LIM [kPa, kW]
(the expert rule base's defaults when the export had no limit columns).

The training pool. ``sagtwin prepare`` also writes ``pool.csv``: every nominal segment except the
test set, in time order (:func:`load_pool` splits it back into segments at its time gaps). The mill
model is fitted on a selection of it (:func:`training_segments`): every segment of at least
``min_instants`` contributes, and when together they exceed ``max_instants`` each contributes at
most a common share ``s`` of instants, a longer segment its middle ``s`` instants (water-filling:
the largest ``s`` with ``sum(min(T_i, s)) <= max_instants``). So the fit sees every operating point
of the history, not the one of its largest segment, within a bounded cost; the middle of a segment
is the part farthest from the transients that end it. :func:`join_segments` makes one series of
them with an all-NaN instant between two segments (no regression row spans two).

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
from typing import Any

import numpy as np

from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.historian import HistorianData, read_csv
from sagtwin_ros.signals import CV_NAMES, LIMIT_NAMES, MV_NAMES, SP_NAMES, fill_limits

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


def split_segments(seg: Segment, rtol: float = 0.5) -> list[Segment]:
    """The runs of consecutive instants of ``seg``: a new one starts where the time step exceeds
    ``(1 + rtol)`` times the median step (a ``pool.csv`` holds several segments)."""
    if len(seg) < 2:
        return [seg] if len(seg) else []
    steps = np.diff(seg.epoch_s)
    dt = float(np.median(steps))
    cuts = np.flatnonzero(steps > (1.0 + rtol) * dt) + 1
    bounds = [0, *cuts.tolist(), len(seg)]
    return [seg.slice(a, b) for a, b in zip(bounds[:-1], bounds[1:], strict=True)]


def load_pool(directory: str | os.PathLike[str], default_limits: np.ndarray) -> list[Segment] | None:
    """The segments of ``directory/pool.csv`` (time order), or None when the data set has none (a
    data set prepared before the file existed: the training set is ``train.csv`` alone)."""
    from sagtwin_ros.prepare import POOL_FILE

    p = Path(directory) / POOL_FILE
    if not p.is_file():
        return None
    segs = split_segments(load_segment(p, default_limits))
    for i, s in enumerate(segs):
        s.source = f"{p} [segment {i + 1} of {len(segs)}]"
    return segs


def water_fill(lengths: list[int] | np.ndarray, budget: int) -> np.ndarray:
    """Instants taken from each of segments of ``lengths`` so that at most ``budget`` are taken:
    ``min(T_i, s)`` with the largest integer share ``s`` that fits (all of them when they fit)."""
    n = np.asarray(lengths, dtype=np.int64)
    if n.size == 0 or int(n.sum()) <= budget:
        return n.copy()
    lo, hi = 0, int(n.max())  # sum(min(n, lo)) <= budget < sum(min(n, hi))
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if int(np.minimum(n, mid).sum()) <= budget:
            lo = mid
        else:
            hi = mid
    return np.minimum(n, lo)


def training_segments(
    segments: list[Segment], max_instants: int, min_instants: int
) -> tuple[list[Segment], dict[str, Any]]:
    """The segments the mill model is fitted on and a summary (module docstring, water-filling).

    Segments shorter than ``min_instants`` are left out; ``segments`` in time order stay in it.
    SagtwinError when none is left.
    """
    kept = [s for s in segments if len(s) >= min_instants]
    if not kept:
        longest = max((len(s) for s in segments), default=0)
        raise SagtwinError(
            f"no training segment of at least {min_instants} instants (the longest has {longest}); "
            "a longer nominal run of the mill is needed"
        )
    take = water_fill([len(s) for s in kept], int(max_instants))
    out = []
    for s, n in zip(kept, take, strict=True):
        a = (len(s) - int(n)) // 2
        out.append(s if n == len(s) else s.slice(a, a + int(n)))
    capped = int(take.sum()) < sum(len(s) for s in kept)
    info = {
        "segments_available": len(segments),
        "instants_available": int(sum(len(s) for s in segments)),
        "segments": len(out),
        "instants": int(take.sum()),
        "min_instants": int(min_instants),
        "max_instants": int(max_instants),
        "share_instants": int(take.max()) if capped else None,
        "segments_trimmed": int(sum(1 for s, n in zip(kept, take, strict=True) if n < len(s))),
    }
    return out, info


def validation_segments(lengths: list[int] | np.ndarray, fraction: float) -> np.ndarray | None:
    """Which segments (of ``lengths`` instants, in time order) are held out whole for validation.

    Every ``K``-th segment, ``K = round(1 / fraction)``, is held out: those with ``i % K == phase``,
    for the phase whose held-out share of the instants is closest to ``fraction`` (the earliest
    phase on a tie). So the validation data are other operating points than the fitted ones,
    spread over the history. Returns a bool array (True: held out), or None when there are fewer
    than 2 segments or no phase holds out a share within ``[fraction / 2, 2 fraction]`` (a single
    segment is validated on its tail instead). Uses the lengths only, never the data's values.
    """
    n = np.asarray(lengths, dtype=np.int64)
    if not 0.0 < float(fraction) < 1.0:
        raise SagtwinError(f"the validation fraction must be in (0, 1), got {fraction}")
    total = int(n.sum())
    if n.size < 2 or total <= 0:
        return None
    k = max(2, int(round(1.0 / float(fraction))))
    best: tuple[float, np.ndarray] | None = None
    for phase in range(min(k, n.size)):
        held = np.arange(n.size) % k == phase
        share = int(n[held].sum()) / total
        if held.all() or not fraction / 2 <= share <= 2 * fraction:
            continue
        if best is None or abs(share - fraction) < best[0]:
            best = (abs(share - fraction), held)
    return None if best is None else best[1]


def join_segments(segments: list[Segment]) -> Segment:
    """One :class:`Segment` of ``segments`` with an all-NaN instant between two of them (its time is
    one median step after the instant before it); setpoints only when every segment has them."""
    if not segments:
        raise SagtwinError("no segment to join")
    if len(segments) == 1:
        return segments[0]
    dt = float(np.nanmedian([s.dt_s for s in segments])) if any(len(s) > 1 for s in segments) else 1.0
    with_sp = all(s.usp is not None for s in segments)

    def stack(get: Any, width: int) -> np.ndarray:
        parts: list[np.ndarray] = []
        for i, s in enumerate(segments):
            if i:
                parts.append(np.full((1, width), np.nan))
            parts.append(get(s))
        return np.concatenate(parts)

    epoch: list[np.ndarray] = []
    for i, s in enumerate(segments):
        if i:
            epoch.append(np.array([segments[i - 1].epoch_s[-1] + dt]))
        epoch.append(s.epoch_s)
    return Segment(
        epoch_s=np.concatenate(epoch),
        y=stack(lambda s: s.y, 2),
        u=stack(lambda s: s.u, 3),
        usp=stack(lambda s: s.usp, 3) if with_sp else None,
        lim=stack(lambda s: s.lim, 2),
        source=segments[0].source.rsplit(" [", 1)[0],
        sha256=segments[0].sha256,
    )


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
    y = np.column_stack([cols[c] for c in CV_NAMES])
    u = np.column_stack([cols[c] for c in MV_NAMES])
    usp = np.column_stack([cols[c] for c in SP_NAMES]) if all(c in cols for c in SP_NAMES) else None
    logged = np.column_stack([cols[c] for c in LIMIT_NAMES]) if all(c in cols for c in LIMIT_NAMES) else None
    lim = fill_limits(logged, default_limits, len(y))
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
