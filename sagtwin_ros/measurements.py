"""Measured sample streams the ``process`` node publishes as a DCS bridge would (ROS-free).

Three sources:

- ``dataset``: the prepared test set (30-s instants) of a ``sagtwin prepare`` directory, with a
  scenario of the paper applied from its onset (:func:`sagtwin_ros.scenarios.disturb`) or a
  physics scenario (a fresh simulation in which the mill itself changes);
- ``simulation``: a fresh run of the simulated plant (:mod:`sagtwin_ros.plant.simulate`) with its
  raw 5-s historian samples, outages and events; the twin aggregates them to instants itself;
- ``bag``: the ProcessSample messages of a recorded bag (an MCAP of the recorder, of
  ``ros2 bag record`` or of ``sagtwin bag from-csv``, or a rosbag2 sqlite3 bag), read with rosbags
  and decoded from the schema embedded in the bag (:func:`bag_stream`): a replay.

The simulated process does not depend on the twin (the twin is advisory: it writes nothing to
the plant), so the stream is computed when the node configures and then published in time.
"""

from __future__ import annotations

import math
import os
import shutil
import tempfile
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sagtwin_ros.errors import SagtwinError, printable
from sagtwin_ros.signals import (
    CV_NAMES,
    FLAG_NAMES,
    LIMIT_NAMES,
    MEASURED_COLS,
    MV_NAMES,
    SP_NAMES,
    fill_limits,
)
from sagtwin_ros.stamps import order_recorded

SOURCES = ("dataset", "simulation", "bag")

SAMPLE_TYPE = "sagtwin_msgs/msg/ProcessSample"
#: default measurement topic of a replay: ``process/sample`` under any namespace
SAMPLE_TOPIC_SUFFIX = "process/sample"
#: name of the MCAP metadata record with the replay hints of a sample bag (``onset_s``, ...)
BAG_METADATA_NAME = "sagtwin_replay"


@dataclass
class SampleStream:
    """Samples in time order: ``t_s`` (K,) epoch s, ``values`` (K, 10) in
    :data:`sagtwin_ros.online.FIELDS` order, ``expert_online``/``mill_running`` (K,) flags;
    ``onset_s`` the scenario onset (epoch s, NaN for none); ``period_s`` the sample period."""

    t_s: np.ndarray
    values: np.ndarray
    expert_online: np.ndarray
    mill_running: np.ndarray
    onset_s: float
    period_s: float
    description: str
    quality: np.ndarray | None = None
    """(K,) uint8 quality of each sample (bag source; None = all good)."""
    notes: list[str] = field(default_factory=list)
    """Diagnostics of the source (dropped samples, salvage), one line each."""

    def __len__(self) -> int:
        return len(self.t_s)


def _from_segment(seg: object, onset_s: float, description: str) -> SampleStream:
    n = len(seg)  # type: ignore[arg-type]
    usp = seg.usp if seg.usp is not None else np.full((n, 3), np.nan)  # type: ignore[attr-defined]
    values = np.column_stack([seg.y, seg.u, usp, seg.lim])  # type: ignore[attr-defined]
    ones = np.ones(n, dtype=bool)
    return SampleStream(seg.epoch_s.copy(), values, ones, ones.copy(), onset_s, seg.dt_s, description)  # type: ignore[attr-defined]


def dataset_stream(
    dataset: str | os.PathLike[str],
    scenario: str = "nominal",
    onset_fraction: float = 0.25,
    hours: float = 0.0,
    default_limits: np.ndarray | None = None,
) -> SampleStream:
    """The prepared test set (first ``hours`` of it; 0 = all) with ``scenario`` from its onset
    (``onset_fraction`` of the stream's length)."""
    from sagtwin_ros.expert import ExpertSystem
    from sagtwin_ros.scenarios import SCENARIOS, disturb, physics_segment
    from sagtwin_ros.twin.dataset import load_dataset

    if scenario not in SCENARIOS:
        raise SagtwinError(f"unknown scenario '{scenario}' (known: {', '.join(SCENARIOS)})")
    if not 0.0 < onset_fraction < 1.0:
        raise SagtwinError(f"onset_fraction must be in (0, 1), got {onset_fraction}")
    if hours < 0:
        raise SagtwinError(f"hours must be >= 0, got {hours}")
    lim = ExpertSystem.from_yaml().default_limits if default_limits is None else default_limits
    if scenario.startswith("physics_"):
        days = max(hours / 24.0, 1.0) if hours else 3.0
        seg, _ = physics_segment(
            scenario, days=days, onset_day=days * onset_fraction, seed=7, default_limits=lim
        )
    else:
        _, seg = load_dataset(dataset, lim)
    if hours:
        n = int(round(hours * 3600.0 / seg.dt_s))
        if n < 2:
            raise SagtwinError(f"--hours {hours} is shorter than two instants")
        seg = seg.slice(0, min(n, len(seg)))
    onset = int(len(seg) * onset_fraction)
    if not scenario.startswith("physics_"):
        seg = disturb(scenario, seg, onset)
    onset_s = float("nan") if scenario == "nominal" else float(seg.epoch_s[onset])
    return _from_segment(seg, onset_s, f"{seg.source}, scenario {scenario}")


class InFlight:
    """The instants a flow-controlled publisher has sent and not yet had acknowledged.

    A sample may be published when its instant (the window ``[k, k + instant_s)`` it falls in) is
    already in flight, or when fewer than ``limit`` instants are. Counted in instants, not in plant
    seconds: after a gap in the samples (a historian outage longer than ``limit`` instants) the
    next sample is far ahead in plant time, yet it must go out, since the consumer closes the
    window before the gap only when a sample of a later window arrives.
    """

    def __init__(self, limit: int, instant_s: float = 30.0) -> None:
        if limit < 1:
            raise SagtwinError(f"max_in_flight must be >= 1, got {limit}")
        self.limit = int(limit)
        self.instant_s = float(instant_s)
        self._keys: deque[float] = deque()

    def key(self, t_s: float) -> float:
        """The start of the instant of a sample stamped ``t_s`` (s)."""
        return math.floor(t_s / self.instant_s + 1e-9) * self.instant_s

    def may_publish(self, t_s: float) -> bool:
        """Whether a sample stamped ``t_s`` may go out now."""
        k = self.key(t_s)
        if self._keys and k <= self._keys[-1] + 1e-6:
            return True
        return len(self._keys) < self.limit

    def published(self, t_s: float) -> None:
        """A sample stamped ``t_s`` went out."""
        k = self.key(t_s)
        if not self._keys or k > self._keys[-1] + 1e-6:
            self._keys.append(k)

    def acknowledged(self, t_s: float) -> None:
        """The consumer acknowledged the instant stamped ``t_s`` (and so every earlier one)."""
        while self._keys and self._keys[0] <= t_s + 1e-6:
            self._keys.popleft()

    def __len__(self) -> int:
        return len(self._keys)


def simulation_stream(hours: float, seed: int = 11) -> SampleStream:
    """A fresh simulated plant run of ``hours`` with its raw 5-s samples (rows the historian
    logged; the communication outages are gaps)."""
    return simulation_run(hours, seed)[0]


def simulation_run(
    hours: float, seed: int = 11, plant: Any = None
) -> tuple[SampleStream, list[tuple[str, float, float]]]:
    """:func:`simulation_stream` and the plant's events of the same run: ``(kind, start, end)``,
    epoch s (stops, starvation, manual periods, outages, stuck sensors, ...). ``plant``: a
    :class:`~sagtwin_ros.plant.PlantSpec` (default the reference mill), e.g. one whose config
    injects ``sensors.faults``."""
    from sagtwin_ros.plant import load_plant

    if not hours > 0:
        raise SagtwinError(f"hours must be > 0 for the simulation source, got {hours}")
    plant = load_plant() if plant is None else plant
    res = plant.simulate(days=hours / 24.0, seed=seed)
    keep = res.logged
    cols = res.columns
    names = (*CV_NAMES, *MV_NAMES, *SP_NAMES, *LIMIT_NAMES)
    values = np.column_stack([np.asarray(cols[c], dtype=float)[keep] for c in names])
    flags = [np.asarray(cols[c])[keep] > 0.5 for c in FLAG_NAMES]
    stream = SampleStream(
        res.epoch_s[keep],
        values,
        flags[0],
        flags[1],
        float("nan"),
        float(plant.cfg.get("sample_s", 5.0)),
        f"simulated plant, {hours:g} h, seed {seed}",
    )
    return stream, list(res.events)


def load_stream(
    source: str,
    dataset: str = "",
    scenario: str = "nominal",
    onset_fraction: float = 0.25,
    hours: float = 0.0,
    seed: int = 11,
    *,
    bag: str = "",
    bag_topic: str | Sequence[str] = SAMPLE_TOPIC_SUFFIX,
    start_s: float | None = None,
    end_s: float | None = None,
    salvage: bool = False,
) -> SampleStream:
    """The stream of ``source`` (see the module docstring); ``bag*``, ``start_s``, ``end_s``,
    ``salvage`` are for the ``bag`` source only (see :func:`bag_stream`)."""
    if source == "bag":
        if not bag:
            raise SagtwinError("source 'bag' needs a bag (the 'bag' parameter / launch argument)")
        return bag_stream(bag, bag_topic, start_s, end_s, salvage)
    if source == "dataset":
        if not dataset:
            raise SagtwinError("source 'dataset' needs a dataset directory (output of 'sagtwin prepare')")
        return dataset_stream(dataset, scenario, onset_fraction, hours)
    if source == "simulation":
        return simulation_stream(hours or 24.0, seed)
    raise SagtwinError(f"unknown source {source!r}; expected one of {', '.join(SOURCES)}")


# ---------------------------------------------------------------------------------- bag source
def _topic_matches(topic: str, pattern: str) -> bool:
    """``pattern`` starting with ``/`` names a topic exactly; otherwise it is a suffix after a ``/``
    (``process/sample`` matches ``/sag/process/sample`` and ``/process/sample``)."""
    pattern = pattern.strip()
    if pattern.startswith("/"):
        return topic == pattern
    return topic == "/" + pattern or topic.endswith("/" + pattern)


def _patterns(topic_suffix: str | Sequence[str]) -> list[str]:
    if isinstance(topic_suffix, str):
        items = topic_suffix.split(",")
    else:
        items = [t for item in topic_suffix for t in str(item).split(",")]
    out = [t.strip() for t in items if t.strip()]
    return out or [SAMPLE_TOPIC_SUFFIX]


def _typestore() -> Any:
    """Jazzy's standard types plus the installed sagtwin_msgs (for bags without definitions)."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    from sagtwin_ros.bag.schema import message_definition

    store = get_typestore(Stores.ROS2_JAZZY)
    try:
        store.register(get_types_from_msg(message_definition(SAMPLE_TYPE), SAMPLE_TYPE))
    except SagtwinError:
        pass  # sagtwin_msgs not installed here: only bags with embedded definitions are readable
    return store


def _bag_hints(path: Path) -> dict[str, str]:
    """The ``sagtwin_replay`` metadata record of an MCAP (e.g. ``onset_s``), or {}."""
    if not (path.is_file() and path.suffix == ".mcap"):
        return {}
    try:
        from mcap.reader import make_reader

        with path.open("rb") as f:
            for record in make_reader(f).iter_metadata():
                if record.name == BAG_METADATA_NAME:
                    return dict(record.metadata)
    except Exception:  # noqa: BLE001 - the hints are optional
        return {}
    return {}


def _mcap_problem(path: Path) -> str | None:
    """Why an MCAP file cannot be read as a finished bag (truncated / unfinished), or None."""
    from sagtwin_ros.bag.recover import MCAP_MAGIC, scan_records

    size = path.stat().st_size
    with path.open("rb") as f:
        if f.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
            return "it does not start with the MCAP magic (not an MCAP file)"
        end, finished, chunks = scan_records(f, size)
        if not finished:
            return (
                f"it is truncated or unfinished: its data stop after {chunks} complete chunks at byte "
                f"{end:,} of {size:,} (no end-of-data record, no summary)"
            )
        f.seek(size - len(MCAP_MAGIC))
        if f.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
            return "its footer is missing or damaged (it does not end with the MCAP magic)"
    return None


def _salvage(path: Path, workdir: Path) -> tuple[Path, str]:
    """Every complete chunk of ``path`` into a finished bag in ``workdir``; (path, one-line report)."""
    from sagtwin_ros.bag.recover import recover

    out = workdir / (path.stem.removesuffix(".mcap") + ".salvaged.mcap")
    rep = recover(path, out)
    dropped = int(rep["dropped_bytes"])
    size = path.stat().st_size
    note = (
        f"salvaged {rep['messages']:,} messages from {rep['chunks']} complete chunks of {path}; "
        f"dropped {dropped:,} of {size:,} bytes ({100.0 * dropped / max(size, 1):.1f} %; "
        f"{rep['stop_reason']})"
    )
    return out, note


def bag_stream(
    path: str | os.PathLike[str],
    topic_suffix: str | Sequence[str] = SAMPLE_TOPIC_SUFFIX,
    start_s: float | None = None,
    end_s: float | None = None,
    salvage: bool = False,
) -> SampleStream:
    """The ProcessSample messages of a bag, in stamp order (a replay source).

    Parameters
    ----------
    path
        A ``.mcap`` file (ours, ``ros2 bag record``'s or ``sagtwin bag from-csv``'s), a ``.db3``
        file or a rosbag2 directory. Messages are decoded with the definition embedded in the
        bag (Jazzy's standard types and the installed sagtwin_msgs for a bag without one).
    topic_suffix
        Which topic(s) to read: a name starting with ``/`` is exact, otherwise a suffix after a
        ``/`` (default ``process/sample`` under any namespace). Several (a list, or comma
        separated) are merged in stamp order. More than one topic matching a suffix is an error.
    start_s, end_s
        Keep samples with ``start_s <= t - t0 < end_s``, ``t0`` the stamp of the bag's first
        sample (s); None for no bound.
    salvage
        A truncated/unfinished/corrupt MCAP is an error unless ``salvage`` is set: then every
        complete chunk is recovered (:func:`sagtwin_ros.bag.recover.recover`) into a temporary
        file and read; what was dropped is reported in ``notes``.

    Time stamps are the messages' header stamps (the log time when a stamp is zero). A sample
    stamped far ahead of the stream that later samples do not continue (a bogus stamp, e.g. int32
    max s) is dropped and reported in ``notes`` (:func:`sagtwin_ros.stamps.order_recorded`: the
    rule of the nodes); a sample whose stamp is not after the previous one (time going backwards,
    or a duplicate) is dropped, counted and reported in ``notes``.

    Raises
    ------
    SagtwinError
        Missing or unreadable bag, a bag without a matching topic (the message lists its
        topics), a wrong message type on the topic, or an empty selection.
    """
    from rosbags.highlevel import AnyReader

    p = Path(path).expanduser()
    if not p.exists():
        raise SagtwinError(f"no such bag: {p}")
    if p.is_file() and p.name.endswith(".active"):
        if not salvage:
            raise SagtwinError(
                f"{p} is an unfinished recording; replay it with --salvage (salvage:=true), or "
                f"turn it into a finished bag first with 'sagtwin bag recover {p}'"
            )
    elif p.is_file() and p.suffix not in (".mcap", ".db3"):
        raise SagtwinError(f"{p}: not a bag (expected a .mcap or .db3 file or a rosbag2 directory)")
    for name, bound in (("start_s", start_s), ("end_s", end_s)):
        if bound is not None and not math.isfinite(bound):
            raise SagtwinError(f"{name} must be finite, got {bound}")
    if start_s is not None and end_s is not None and not end_s > start_s:
        raise SagtwinError(f"end_s ({end_s:g}) must be after start_s ({start_s:g})")
    patterns = _patterns(topic_suffix)
    notes: list[str] = []
    workdir: Path | None = None
    is_mcap = p.is_file() and (p.suffix == ".mcap" or p.name.endswith(".mcap.active"))
    try:
        src = p
        if is_mcap:
            problem = _mcap_problem(p)
            if problem is not None and "MCAP magic (not" in problem:
                raise SagtwinError(f"cannot replay {p}: {problem}")
            if problem is not None:
                if not salvage:
                    raise SagtwinError(
                        f"cannot replay {p}: {problem}; replay what can be read with --salvage "
                        f"(salvage:=true), or recover it first with 'sagtwin bag recover {p}'"
                    )
                workdir = Path(tempfile.mkdtemp(prefix="sagtwin_salvage_"))
                src, note = _salvage(p, workdir)
                notes.append(note)
        try:
            return _read_bag(AnyReader, src, p, patterns, start_s, end_s, notes)
        except SagtwinError as exc:
            if not (is_mcap and workdir is None and "cannot read" in str(exc)):
                raise
            if not salvage:
                raise SagtwinError(
                    f"{exc}; the MCAP may be corrupt: replay what can be read with --salvage (salvage:=true)"
                ) from None
            workdir = Path(tempfile.mkdtemp(prefix="sagtwin_salvage_"))
            src, note = _salvage(p, workdir)
            notes.append(note)
            return _read_bag(AnyReader, src, p, patterns, start_s, end_s, notes)
    finally:
        if workdir is not None:
            shutil.rmtree(workdir, ignore_errors=True)


def _read_bag(
    any_reader: Any,
    src: Path,
    shown: Path,
    patterns: list[str],
    start_s: float | None,
    end_s: float | None,
    notes: list[str],
) -> SampleStream:
    """Read and check the samples of ``src`` (``shown`` is the name used in messages)."""
    ts: list[float] = []
    rows: list[list[float]] = []
    flags: list[tuple[bool, bool, int]] = []
    try:
        with any_reader([src], default_typestore=_typestore()) as reader:
            topics: dict[str, set[str]] = {}
            for conn in reader.connections:
                topics.setdefault(conn.topic, set()).add(conn.msgtype)
            chosen: list[str] = []
            for pat in patterns:
                hits = sorted(t for t in topics if _topic_matches(t, pat))
                if not hits:
                    have = ", ".join(f"{t} [{', '.join(sorted(v))}]" for t, v in sorted(topics.items()))
                    raise SagtwinError(
                        f"{shown} has no topic {pat!r}"
                        + ("" if pat.startswith("/") else " (under any namespace)")
                        + f"; its topics: {have or 'none'} (choose one with --topics / bag_topic:=)"
                    )
                if len(hits) > 1:
                    raise SagtwinError(
                        f"{shown}: {len(hits)} topics match {pat!r} ({', '.join(hits)}); "
                        "choose one with --topics / bag_topic:="
                    )
                chosen.extend(h for h in hits if h not in chosen)
            for topic in chosen:
                wrong = sorted(topics[topic] - {SAMPLE_TYPE})
                if wrong:
                    raise SagtwinError(
                        f"{shown}: topic {topic} carries {', '.join(wrong)}, not {SAMPLE_TYPE}; "
                        "a replay needs the measurement samples (choose another with --topics)"
                    )
            conns = [c for c in reader.connections if c.topic in chosen]
            for conn, log_ns, raw in reader.messages(connections=conns):
                try:
                    m = reader.deserialize(raw, conn.msgtype)
                    st = m.header.stamp
                    t_ns = int(st.sec) * 1_000_000_000 + int(st.nanosec)
                    rows.append(
                        [
                            m.cv.bearing_pressure_kpa,
                            m.cv.motor_power_kw,
                            m.mv.feed_tph,
                            m.mv.solids_pct,
                            m.mv.speed_rpm,
                            m.sp.feed_sp_tph,
                            m.sp.solids_sp_pct,
                            m.sp.speed_sp_rpm,
                            m.limits.bearing_pressure_limit_kpa,
                            m.limits.motor_power_limit_kw,
                        ]
                    )
                    flags.append((bool(m.expert_online), bool(m.mill_running), int(m.quality)))
                except AttributeError as exc:
                    raise SagtwinError(
                        f"{shown}: the {SAMPLE_TYPE} definition in the bag does not match the installed "
                        f"one ({exc}); was it recorded with another version of sagtwin_msgs?"
                    ) from None
                ts.append((t_ns if t_ns > 0 else int(log_ns)) / 1e9)
    except SagtwinError:
        raise
    except Exception as exc:  # noqa: BLE001 - rosbags/mcap/zstd raise many types for a bad file
        text = str(exc).strip()
        detail = printable(text.splitlines()[0], 200) if text else type(exc).__name__
        raise SagtwinError(f"cannot read {shown} ({type(exc).__name__}: {detail})") from None

    if not ts:
        raise SagtwinError(f"{shown}: topic(s) {', '.join(chosen)} hold no messages")
    t = np.asarray(ts, dtype=float)
    # A stamp far ahead is believed only once later samples continue it (one bogus stamp would
    # otherwise make every later sample "backwards"); then keep a sample only if its stamp is
    # after every kept one: time going backwards is dropped.
    order, bad, events = order_recorded(t)
    if len(bad):
        notes.append(
            f"{len(bad):,} sample(s) of {shown} stamped far ahead of the stream dropped as bad stamps "
            f"(first at sample {int(bad[0])}, {t[int(bad[0])]:.3f} s); "
            + "; ".join(e for e in events if e.startswith("bad stamp"))[:500]
        )
    t = t[order]
    keep = np.ones(len(t), dtype=bool)
    keep[1:] = t[1:] > np.maximum.accumulate(t)[:-1]
    dropped = int((~keep).sum())
    if dropped:
        first_bad = int(np.flatnonzero(~keep)[0])
        notes.append(
            f"time goes backwards (or repeats) in {shown}: dropped {dropped:,} of {len(t):,} samples "
            f"whose stamp is not after an earlier one (first at sample {first_bad}, "
            f"{t[first_bad]:.3f} s after {np.max(t[:first_bad]):.3f} s)"
        )
    t = t[keep]
    values = np.asarray(rows, dtype=float)[order][keep]
    fl = np.asarray(flags, dtype=np.int64).reshape(-1, 3)[order][keep]
    t0 = float(t[0])
    sel = np.ones(len(t), dtype=bool)
    if start_s is not None:
        sel &= t - t0 >= start_s
    if end_s is not None:
        sel &= t - t0 < end_s
    if not sel.any():
        raise SagtwinError(
            f"{shown}: the selection start {start_s if start_s is not None else 0:g} s .. end "
            f"{end_s if end_s is not None else math.inf:g} s holds no sample (the bag's samples span "
            f"0 .. {t[-1] - t0:.0f} s from its first sample)"
        )
    t, values, fl = t[sel], values[sel], fl[sel]
    period = float(np.median(np.diff(t))) if len(t) > 1 else 30.0
    hints = _bag_hints(src)
    try:
        onset = float(hints.get("onset_s", "nan"))
    except ValueError:
        onset = float("nan")
    if math.isfinite(onset) and not t[0] <= onset <= t[-1]:
        onset = float("nan")
    span = f"{(t[-1] - t[0]) / 3600.0:.2f} h"
    desc = f"bag {shown} ({', '.join(chosen)}, {span}" + (
        f", {hints['description']})" if hints.get("description") else ")"
    )
    return SampleStream(
        t,
        values,
        fl[:, 0].astype(bool),
        fl[:, 1].astype(bool),
        onset,
        period,
        desc,
        quality=fl[:, 2].astype(np.uint8),
        notes=notes,
    )


def historian_stream(
    history: str | os.PathLike[str],
    tags: str | os.PathLike[str] | None = None,
    default_limits: np.ndarray | None = None,
) -> Any:
    """The rows of a historian CSV as a :class:`~sagtwin_ros.measurements.SampleStream`."""
    from sagtwin_ros.historian import read_csv

    data = read_csv(history, tags)
    n = data.n_rows
    cols = data.columns
    if default_limits is None:
        default_limits = np.full(2, np.nan)  # unknown: no mill's y^LIM assumed
    parts = []
    for name in (*CV_NAMES, *MV_NAMES, *SP_NAMES):
        parts.append(np.asarray(cols[name], dtype=float) if name in cols else np.full(n, np.nan))
    logged = np.column_stack(
        [np.asarray(cols[name], dtype=float) if name in cols else np.full(n, np.nan) for name in LIMIT_NAMES]
    )
    parts.append(fill_limits(logged, default_limits))
    values = np.column_stack(parts)
    flags = [
        (np.asarray(cols[name]) > 0.5) if name in cols else np.ones(n, dtype=bool) for name in FLAG_NAMES
    ]
    bad = ~np.isfinite(values[:, MEASURED_COLS]).all(axis=1)
    quality = np.where(bad, 2, 0).astype(np.uint8)  # QUALITY_BAD when a CV or an MV is missing
    period = float(np.median(np.diff(data.epoch_s))) if n > 1 else 5.0
    stream = SampleStream(
        np.asarray(data.epoch_s, dtype=float),
        values,
        flags[0],
        flags[1],
        float("nan"),
        period,
        f"historian {history}",
        quality=quality,
        notes=list(data.warnings),
    )
    return stream
