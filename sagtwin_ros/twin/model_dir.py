"""The twin's model directory: everything a forecast needs, with metadata, written atomically.

Layout::

    MODELDIR/
      metadata.json        format, versions, training window, data hash, orders, envelope, notes
      expert.yaml          the rule base the twin's expert model runs (copied at identify time)
      regulatory.json      the regulatory state-space model (Eq. 2/4); absent in a plant-only model
      narx/                the mill model: narx.pt (tensors only, loaded with weights_only) + narx.json
      arx.json             the linear ARX peer (same lags), for the evaluation's baselines
      order_selection.json the tables of orders tried, with their fits

Plant-only models. When the training data have no setpoint columns (or ``sagtwin identify
--plant-only``), only the mill model is identified: ``metadata.json`` then says
``"closed_loop": {"available": false, "reason": "..."}`` and :func:`load_model` returns
``TwinModel.regulatory = None``; :meth:`TwinModel.twin` gives a twin that runs plant-only
forecasts and refuses every closed-loop start with that reason. Otherwise ``"closed_loop":
{"available": true, "order": n}``. A directory written before this key existed is a closed-loop
model (the format version is still 1).

The training envelope (``metadata.json: envelope``, :class:`Envelope`): per CV, MV and setpoint,
the training data's min, max, 0.5 and 99.5 percentiles, median and robust spread, so that a
forecast whose start or trajectory leaves the data the models were fitted on can be flagged.

A directory from another format version, with missing files, a corrupt or inconsistent file
(bad JSON, a non-numeric, NaN or out-of-range value in ``metadata.json``, truncated weights, wrong
shapes) or a tampered rule base gives a one-line :class:`~sagtwin_ros.errors.SagtwinError`
naming the file and the key.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import tempfile
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sagtwin_ros import __version__
from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.expert import ExpertSystem
from sagtwin_ros.files import json_safe
from sagtwin_ros.signals import CV_NAMES, MV_NAMES, SP_NAMES, UNITS
from sagtwin_ros.twin.arx import ArxModel
from sagtwin_ros.twin.dataset import Segment, file_sha256
from sagtwin_ros.twin.forecast import DigitalTwin, PlantModel
from sagtwin_ros.twin.narx import NarxModel
from sagtwin_ros.twin.regulatory import RegulatoryModel

FORMAT = "sagtwin-model"
FORMAT_VERSION = 1


# ---------------------------------------------------------------------------------- the envelope
ENVELOPE_STATS: tuple[str, ...] = ("min", "max", "p005", "p995", "median", "spread")
"""Per column: extremes, 0.5 / 99.5 percentiles, median, robust spread ``1.4826 MAD`` (column unit)."""


@dataclass(frozen=True)
class Envelope:
    """The training data's range per column (CVs, MVs and setpoints), for out-of-envelope flags.

    Attributes:
        names: the columns (historian names, e.g. ``"feed_tph"``).
        stats: ``(len(names), 6)`` array of :data:`ENVELOPE_STATS` in each column's unit.
        counts: finite training values per column.

    :meth:`outside` is the vectorised check: ``values (..., k)`` of the columns ``names`` (k of
    them, any order) give a bool mask of the same shape, True where a value lies below
    ``p005 - margin * spread`` or above ``p995 + margin * spread`` (``bounds="range"``: min and
    max instead of the percentiles). NaN is never outside (a missing value is reported elsewhere).
    A constant column has ``spread = 0`` and ``p005 = p995``: any other value is outside unless
    ``margin`` is given in the column's unit through :meth:`limits`.
    """

    names: tuple[str, ...]
    stats: np.ndarray
    counts: tuple[int, ...]

    @classmethod
    def from_columns(cls, columns: Mapping[str, np.ndarray]) -> Envelope:
        """The envelope of the finite values of each column (columns without one are left out)."""
        names, rows, counts = [], [], []
        for name, values in columns.items():
            v = np.asarray(values, dtype=float)
            v = v[np.isfinite(v)]
            if not v.size:
                continue
            p005, p995, med = np.percentile(v, [0.5, 99.5, 50.0])
            spread = 1.4826 * float(np.median(np.abs(v - med)))
            names.append(str(name))
            rows.append([float(v.min()), float(v.max()), float(p005), float(p995), float(med), spread])
            counts.append(int(v.size))
        return cls(tuple(names), np.array(rows, dtype=float).reshape(-1, len(ENVELOPE_STATS)), tuple(counts))

    @classmethod
    def from_segment(cls, seg: Segment) -> Envelope:
        """The envelope of a training segment: its CVs, MVs and (when present) setpoints."""
        cols: dict[str, np.ndarray] = {}
        for j, name in enumerate(CV_NAMES):
            cols[name] = seg.y[:, j]
        for j, name in enumerate(MV_NAMES):
            cols[name] = seg.u[:, j]
        if seg.usp is not None:
            for j, name in enumerate(SP_NAMES):
                cols[name] = seg.usp[:, j]
        return cls.from_columns(cols)

    def to_dict(self) -> dict[str, Any]:
        """JSON-safe form (``metadata.json: envelope``)."""
        return {
            "quantiles_pct": [0.5, 99.5],
            "spread": "1.4826 x median absolute deviation",
            "columns": {
                name: {
                    **{k: float(v) for k, v in zip(ENVELOPE_STATS, row)},
                    "n": n,
                    "unit": UNITS.get(name, ""),
                }
                for name, row, n in zip(self.names, self.stats, self.counts)
            },
        }

    @classmethod
    def from_dict(cls, d: Any, where: str = "envelope") -> Envelope:
        """Rebuild from :meth:`to_dict`; one-line SagtwinError naming the key on bad content."""
        if not isinstance(d, Mapping) or not isinstance(d.get("columns"), Mapping):
            raise SagtwinError(f"{where}: expected a mapping with 'columns'")
        names, rows, counts = [], [], []
        for name, entry in d["columns"].items():
            if not isinstance(entry, Mapping):
                raise SagtwinError(f"{where}.columns.{name}: expected a mapping")
            row = []
            for k in ENVELOPE_STATS:
                row.append(_finite(entry.get(k), f"{where}.columns.{name}.{k}"))
            if not (row[0] <= row[2] <= row[4] <= row[3] <= row[1]) or row[5] < 0:
                raise SagtwinError(
                    f"{where}.columns.{name}: expected min <= p005 <= median <= p995 <= max and spread >= 0"
                )
            n = entry.get("n", 0)
            if isinstance(n, bool) or not isinstance(n, int) or n < 0:
                raise SagtwinError(f"{where}.columns.{name}.n: expected a count, got {n!r}")
            names.append(str(name))
            rows.append(row)
            counts.append(n)
        return cls(tuple(names), np.array(rows, dtype=float).reshape(-1, len(ENVELOPE_STATS)), tuple(counts))

    def limits(
        self, names: Iterable[str], margin: float = 0.0, bounds: str = "percentile"
    ) -> tuple[np.ndarray, np.ndarray]:
        """``(lo, hi)`` arrays for ``names``: p005/p995 (or min/max) widened by ``margin`` spreads."""
        idx = self._index(names)
        if bounds == "percentile":
            lo, hi = self.stats[idx, 2], self.stats[idx, 3]
        elif bounds == "range":
            lo, hi = self.stats[idx, 0], self.stats[idx, 1]
        else:
            raise SagtwinError(f"envelope: bounds must be 'percentile' or 'range', got {bounds!r}")
        if not (math.isfinite(margin) and margin >= 0):
            raise SagtwinError(f"envelope: margin must be a finite number >= 0, got {margin}")
        w = margin * self.stats[idx, 5]
        return lo - w, hi + w

    def outside(
        self, values: Any, names: Iterable[str], margin: float = 0.0, bounds: str = "percentile"
    ) -> np.ndarray:
        """Bool mask ``(..., k)``: True where ``values (..., k)`` of ``names`` leave the envelope."""
        names = list(names)
        v = np.asarray(values, dtype=float)
        if v.shape[-1:] != (len(names),):
            raise SagtwinError(
                f"envelope: values must have shape (..., {len(names)}) for {names}, got {v.shape}"
            )
        lo, hi = self.limits(names, margin, bounds)
        with np.errstate(invalid="ignore"):
            return (v < lo) | (v > hi)

    def _index(self, names: Iterable[str]) -> np.ndarray:
        idx = []
        for name in names:
            if name not in self.names:
                raise SagtwinError(f"envelope: no column {name!r} (it has {', '.join(self.names)})")
            idx.append(self.names.index(name))
        return np.array(idx, dtype=np.int64)


# ---------------------------------------------------------------------------------- the model
@dataclass
class TwinModel:
    """A loaded model directory (``regulatory`` is None for a plant-only model)."""

    path: Path
    metadata: dict[str, Any]
    expert: ExpertSystem
    regulatory: RegulatoryModel | None
    narx: NarxModel
    arx: ArxModel | None
    envelope: Envelope | None = None

    @property
    def closed_loop_reason(self) -> str | None:
        """Why the model has no closed loop (None when it has one)."""
        cl = self.metadata.get("closed_loop") or {}
        if self.regulatory is not None:
            return None
        return str(cl.get("reason") or "the model has no regulatory model")

    @property
    def default_limits(self) -> np.ndarray:
        """y^LIM [kPa, kW] in force when the data hold none: the mill's own (``metadata["limits"]``,
        from ``sagtwin onboard`` / ``identify --mill``), else the expert rule base's."""
        lim = self.metadata.get("limits")
        if isinstance(lim, dict):
            return np.array([float(lim["bearing_pressure_kpa"]), float(lim["motor_power_kw"])])
        return np.asarray(self.expert.default_limits, dtype=float)

    @property
    def dt_s(self) -> float:
        """The training data's instant period, s."""
        return float(self.metadata["training"]["dt_s"])

    @property
    def constant_inputs(self) -> dict[str, float]:
        """``{MV name: training value}`` of the MVs dropped as constant (empty if none)."""
        return {str(k): float(v) for k, v in (self.metadata.get("constant_inputs") or {}).items()}

    def twin(
        self, plant: PlantModel | None = None, steps: int | None = None, n_e: int | None = None
    ) -> DigitalTwin:
        """The :class:`DigitalTwin` of this model (``plant`` default: the NARX; the metadata's N, N_E).

        A plant-only model gives a twin that refuses the closed loop with :attr:`closed_loop_reason`.
        """
        cfg = self.metadata["twin"]
        return DigitalTwin(
            self.expert,
            self.regulatory,
            self.narx if plant is None else plant,
            n_e=int(cfg["n_e"]) if n_e is None else int(n_e),
            steps=int(cfg["steps"]) if steps is None else int(steps),
            closed_loop_reason=self.closed_loop_reason,
            dt_s=self.dt_s,
        )


# ---------------------------------------------------------------------------------- writing
def check_model_out(out: str | os.PathLike[str], inputs: Iterable[str | os.PathLike[str]] = ()) -> Path:
    """Check that ``out`` may be written as a model directory, before any work is done.

    Refused, with a one-line SagtwinError: an existing file; a non-empty directory that is not a
    model directory (no ``metadata.json``); a directory that is or contains the working directory
    or one of ``inputs`` (the data set, the configs: replacing it would delete them); a location
    whose nearest existing parent is not a writable directory. Returns ``Path(out)``.
    """
    dest = Path(out)
    if dest.exists() or dest.is_symlink():
        if not dest.is_dir():
            raise SagtwinError(f"{dest}: exists and is not a directory; choose another --out")
        if any(dest.iterdir()) and not (dest / "metadata.json").is_file():
            raise SagtwinError(f"{dest}: exists and is not a model directory; refusing to replace it")
    resolved = dest.resolve()
    cwd = Path.cwd().resolve()
    if resolved == cwd or resolved in cwd.parents:
        raise SagtwinError(f"{dest}: is or contains the working directory; choose another --out")
    for item in inputs:
        p = Path(item).resolve()
        if p == resolved or resolved in p.parents:
            raise SagtwinError(
                f"{dest}: contains the input {item} (replacing the model directory would delete it); "
                "choose another --out"
            )
    parent = resolved.parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise SagtwinError(f"{dest}: cannot be created ({parent} is not a directory)")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise SagtwinError(f"{dest}: cannot be created ({parent} is not writable)")
    return dest


def _fsync_tree(root: Path) -> None:
    """fsync every file under ``root`` and the directories themselves (the model survives a crash)."""
    for dirpath, _dirs, files in os.walk(root):
        for name in files:
            fd = os.open(os.path.join(dirpath, name), os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        fd = os.open(dirpath, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def save_model(
    out: str | os.PathLike[str],
    expert_path: str | os.PathLike[str],
    regulatory: RegulatoryModel | None,
    narx: NarxModel,
    arx: ArxModel | None,
    metadata: dict[str, Any],
    order_tables: dict[str, Any],
    inputs: Iterable[str | os.PathLike[str]] = (),
) -> Path:
    """Write a model directory atomically (built beside ``out``, fsynced, then renamed into place).

    ``regulatory`` None writes a plant-only model (no ``regulatory.json``; ``metadata`` should
    hold the ``closed_loop`` block saying why). ``out`` is checked by :func:`check_model_out`
    (with ``inputs``): an existing ``out`` is replaced only if it is empty or a model directory.
    """
    dest = check_model_out(out, inputs)
    tmp: Path | None = None
    try:
        dest.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{dest.name}.", dir=dest.parent))
        shutil.copyfile(expert_path, tmp / "expert.yaml")
        if regulatory is not None:
            (tmp / "regulatory.json").write_text(json.dumps(regulatory.to_dict(), indent=1))
        narx.save(tmp / "narx")
        if arx is not None:
            arx.save(tmp / "arx.json")
        (tmp / "order_selection.json").write_text(json.dumps(order_tables, indent=1, default=float))
        meta = {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "sagtwin_version": __version__,
            "expert_sha256": file_sha256(tmp / "expert.yaml"),
            **metadata,
        }
        (tmp / "metadata.json").write_text(
            json.dumps(json_safe(meta), indent=2, sort_keys=True, default=float, allow_nan=False)
        )
        _fsync_tree(tmp)
        if dest.exists():
            old = dest.with_name(f".{dest.name}.old")
            shutil.rmtree(old, ignore_errors=True)
            os.replace(dest, old)
            os.replace(tmp, dest)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, dest)
    except OSError as exc:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
        raise SagtwinError(f"{dest}: cannot write the model directory ({exc.strerror or exc})") from None
    except BaseException:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
        raise
    return dest


# ---------------------------------------------------------------------------------- reading
def _finite(value: Any, key: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise SagtwinError(f"{key}: expected a finite number, got {value!r}")
    return float(value)


def _get(meta: Mapping[str, Any], key: str) -> Any:
    cur: Any = meta
    for part in key.split("."):
        if not isinstance(cur, Mapping) or part not in cur:
            raise KeyError(key)
        cur = cur[part]
    return cur


def _non_finite_key(v: Any, path: str = "") -> str | None:
    """The dotted key of the first NaN or infinite number in a parsed JSON value, or None."""
    if isinstance(v, float) and not math.isfinite(v):
        return path or "(top level)"
    if isinstance(v, Mapping):
        for k, x in v.items():
            hit = _non_finite_key(x, f"{path}.{k}" if path else str(k))
            if hit:
                return hit
    if isinstance(v, list):
        for i, x in enumerate(v):
            hit = _non_finite_key(x, f"{path}[{i}]")
            if hit:
                return hit
    return None


def _check_metadata(meta: dict[str, Any], meta_p: Path) -> None:
    """Validate the keys a forecast or a node reads; one-line errors naming the file and key."""
    bad = _non_finite_key(meta)
    if bad:
        raise SagtwinError(f"{meta_p}: '{bad}' is NaN or infinite")

    def checked(key: str, required: bool, ok: Callable[[Any], bool], want: str) -> Any:
        try:
            v = _get(meta, key)
        except KeyError:
            if required:
                raise SagtwinError(f"{meta_p}: missing key '{key}'") from None
            return None
        if isinstance(v, bool) or not ok(v):
            raise SagtwinError(f"{meta_p}: '{key}' must be {want}, got {v!r}")
        return v

    def integer(key: str, low: int, required: bool = True) -> int | None:
        return checked(key, required, lambda v: isinstance(v, int) and v >= low, f"an integer >= {low}")

    def number(key: str, low: float, required: bool = True) -> float | None:
        v = checked(key, required, lambda v: isinstance(v, int | float) and v > low, f"a number > {low:g}")
        return None if v is None else float(v)

    integer("twin.steps", 1)
    integer("twin.n_e", 1)
    number("training.dt_s", 0.0)
    integer("narx.lags", 1)
    integer("narx.neurons", 1)
    cl = meta.get("closed_loop")
    if cl is not None:
        if not isinstance(cl, Mapping) or not isinstance(cl.get("available"), bool):
            raise SagtwinError(f"{meta_p}: 'closed_loop.available' must be true or false")
        if not cl["available"] and not isinstance(cl.get("reason"), str):
            raise SagtwinError(f"{meta_p}: 'closed_loop.reason' must say why there is no closed loop")
    if cl is None or cl["available"]:
        integer("regulatory.order", 1)
    if meta.get("limits") is not None:
        number("limits.bearing_pressure_kpa", 0.0)
        number("limits.motor_power_kw", 0.0)
    if meta.get("qualification") is not None:
        if not isinstance(meta["qualification"], Mapping):
            raise SagtwinError(f"{meta_p}: 'qualification' must be a mapping of thresholds")
        for key in ("feed_min_tph", "solids_min_pct", "running_power_min_kw"):
            if _get_or_none(meta, f"qualification.{key}") is not None:
                number(f"qualification.{key}", -1e-300)
    const = meta.get("constant_inputs")
    if const is not None:
        if not isinstance(const, Mapping) or not all(k in MV_NAMES for k in const):
            raise SagtwinError(f"{meta_p}: 'constant_inputs' must map MV names {list(MV_NAMES)} to values")
        for k, v in const.items():
            if isinstance(v, bool) or not isinstance(v, int | float):
                raise SagtwinError(f"{meta_p}: 'constant_inputs.{k}' must be a number, got {v!r}")
    det = meta.get("detector")
    if det is not None:
        if not isinstance(det, Mapping):
            raise SagtwinError(f"{meta_p}: 'detector' must be a mapping")
        for group in ("m_d", "n_e"):
            if group in det:
                if not isinstance(det[group], Mapping):
                    raise SagtwinError(f"{meta_p}: 'detector.{group}' must map the CVs to integers")
                for cv in det[group]:
                    integer(f"detector.{group}.{cv}", 1)
        integer("detector.n_d", 2, required=False)
        integer("detector.horizon_step", 1, required=False)
        alpha = number("detector.alpha", 0.0, required=False)
        if alpha is not None and not alpha < 1.0:
            raise SagtwinError(f"{meta_p}: 'detector.alpha' must be in (0, 1), got {alpha!r}")


def _get_or_none(meta: Mapping[str, Any], key: str) -> Any:
    try:
        return _get(meta, key)
    except KeyError:
        return None


def metadata_instant_s(metadata: Any) -> float:
    """The instant period recorded in a model's ``metadata.json`` (``training.dt_s``), s; 30 s for
    models that do not record it."""
    try:
        dt = float(metadata["training"]["dt_s"])
    except (KeyError, TypeError, ValueError):
        return 30.0
    return dt if math.isfinite(dt) and dt > 0 else 30.0


def model_dir_instant_s(path: str | os.PathLike[str]) -> float:
    """The instant period of the model in ``path``, s, read from its ``metadata.json`` without
    loading the model; 30 s for no path or an unreadable file (the nodes that load the model
    report a missing or bad one)."""
    if not os.fspath(path):
        return 30.0
    try:
        return metadata_instant_s(json.loads((Path(path) / "metadata.json").read_text()))
    except (OSError, ValueError):
        return 30.0


def load_model(path: str | os.PathLike[str]) -> TwinModel:
    """Load and validate a model directory (module docstring: plant-only models, errors)."""
    d = Path(path)
    meta_p = d / "metadata.json"
    if not d.is_dir():
        raise SagtwinError(f"{d}: no such model directory (run 'sagtwin identify' first)")
    if not meta_p.is_file():
        raise SagtwinError(f"{d}: not a model directory (metadata.json missing)")
    try:
        meta = json.loads(meta_p.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise SagtwinError(f"{meta_p}: corrupt metadata ({' '.join(str(exc).split())})") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        got = meta.get("format") if isinstance(meta, dict) else type(meta).__name__
        raise SagtwinError(f"{meta_p}: not a sagtwin model (format {got!r})")
    if meta.get("format_version") != FORMAT_VERSION:
        raise SagtwinError(
            f"{d}: model format version {meta.get('format_version')!r} is not supported "
            f"(this sagtwin {__version__} reads version {FORMAT_VERSION}); re-run 'sagtwin identify'"
        )
    _check_metadata(meta, meta_p)
    closed = bool((meta.get("closed_loop") or {"available": True})["available"])
    for name in ("expert.yaml", "narx") + (("regulatory.json",) if closed else ()):
        if not (d / name).exists():
            raise SagtwinError(f"{d}: model directory is incomplete ({name} missing)")
    if file_sha256(d / "expert.yaml") != meta.get("expert_sha256"):
        raise SagtwinError(
            f"{d / 'expert.yaml'}: does not match the hash in metadata.json (edited or corrupt)"
        )
    expert = ExpertSystem.from_yaml(d / "expert.yaml")
    regulatory = None
    if closed:
        reg_p = d / "regulatory.json"
        try:
            reg_dict = json.loads(reg_p.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise SagtwinError(f"{reg_p}: corrupt ({' '.join(str(exc).split())})") from None
        try:
            regulatory = RegulatoryModel.from_dict(reg_dict)
        except SagtwinError as exc:
            raise SagtwinError(f"{reg_p}: {exc}") from None
        if regulatory.order != meta["regulatory"]["order"]:
            raise SagtwinError(
                f"{meta_p}: 'regulatory.order' is {meta['regulatory']['order']} but {reg_p.name} has order "
                f"{regulatory.order}"
            )
    narx = NarxModel.load(d / "narx")
    for key in ("lags", "neurons"):
        if getattr(narx, key) != meta["narx"][key]:
            raise SagtwinError(
                f"{meta_p}: 'narx.{key}' is {meta['narx'][key]} but narx/narx.json has {getattr(narx, key)}"
            )
    const = meta.get("constant_inputs")
    if const is not None and sorted(MV_NAMES.index(k) for k in const) != list(narx.constant_inputs):
        raise SagtwinError(
            f"{meta_p}: 'constant_inputs' {sorted(const)} disagree with narx/narx.json "
            f"{[MV_NAMES[j] for j in narx.constant_inputs]}"
        )
    arx = ArxModel.load(d / "arx.json") if (d / "arx.json").exists() else None
    envelope = Envelope.from_dict(meta["envelope"], f"{meta_p}: envelope") if "envelope" in meta else None
    return TwinModel(
        path=d, metadata=meta, expert=expert, regulatory=regulatory, narx=narx, arx=arx, envelope=envelope
    )
