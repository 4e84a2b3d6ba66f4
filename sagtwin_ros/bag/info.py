"""Summaries of ROS 2 bags: our single-file MCAPs and rosbag2 bags (sqlite3 or mcap).

ROS-free: reads through rosbags' :class:`rosbags.highlevel.AnyReader`, which opens a bare
``.mcap`` file (profile ``ros2``), a ``.db3`` file, or a rosbag2 directory (with
``metadata.yaml``).
"""

from __future__ import annotations

from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from sagtwin_ros.bag.recover import MCAP_MAGIC
from sagtwin_ros.bag.writer import ACTIVE_SUFFIX
from sagtwin_ros.errors import SagtwinError, printable


def _qos_dict(qos: Any) -> dict[str, Any]:
    """A rosbags ``Qos`` as a plain dict (enum values as lower-case Jazzy strings)."""
    return {
        "reliability": qos.reliability.name.lower(),
        "durability": qos.durability.name.lower(),
        "history": qos.history.name.lower(),
        "depth": int(qos.depth),
        "liveliness": qos.liveliness.name.lower(),
    }


def _storage_of(path: Path) -> str:
    if path.is_dir():
        return "rosbag2 directory"
    return {".mcap": "mcap", ".db3": "sqlite3", ".bag": "rosbag1"}.get(path.suffix, path.suffix)


def _recover_hint(path: Path) -> str:
    return f"if the recording was interrupted, try 'sagtwin bag recover {path}'"


def _mcap_ros_distro(path: Path) -> str | None:
    """``ros_distro`` of the ``rosbag2`` metadata record of a finished MCAP, if there is one."""
    import yaml
    from mcap.reader import make_reader

    try:
        with path.open("rb") as f:
            for record in make_reader(f).iter_metadata():
                if record.name == "rosbag2":
                    distro = yaml.safe_load(record.metadata.get("serialized_metadata", "")).get("ros_distro")
                    return str(distro) if distro else None
    except Exception:  # no or unreadable metadata: the field is optional
        return None
    return None


def bag_info(path: str | Path, *, scan_messages: bool = True) -> dict[str, Any]:
    """Describe a bag: topics, types, message counts, offered QoS, time span.

    Parameters
    ----------
    path
        A ``.mcap`` file, a ``.db3`` file or a rosbag2 directory.
    scan_messages
        Read every message's timestamp to give each topic its first/last time (decompresses
        the whole bag). If False, per-topic times are None.

    Returns
    -------
    dict
        ``path``, ``storage``, ``ros_distro``, ``message_count``, ``start_ns``, ``end_ns``
        (log/receive times of the first and last message, ns since the epoch; None if empty),
        ``duration_s`` (s), and ``topics``: a list of dicts ``name``, ``type``,
        ``message_count``, ``qos`` (list of offered profiles), ``type_hash``, ``first_ns``,
        ``last_ns``.

    Raises
    ------
    SagtwinError
        Missing path, unfinished recording (``*.active``), not a bag, or a corrupt/truncated
        file (with a hint to run ``sagtwin bag recover``).
    """
    from rosbags.highlevel import AnyReader, AnyReaderError
    from rosbags.rosbag1 import ReaderError as ReaderError1
    from rosbags.rosbag2 import ReaderError as ReaderError2

    p = Path(path)
    if not p.exists():
        raise SagtwinError(f"no such bag: {p}")
    if p.is_file() and p.name.endswith(ACTIVE_SUFFIX):
        raise SagtwinError(
            f"{p} is an unfinished recording (still being written, or its recorder was killed); "
            f"run 'sagtwin bag recover {p}' to turn it into a finished bag"
        )
    if p.is_file() and p.suffix == ".mcap":
        with p.open("rb") as f:
            if f.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
                raise SagtwinError(f"{p} is not an MCAP file (it does not start with the MCAP magic)")
    if p.is_file() and p.suffix not in (".mcap", ".db3", ".bag"):
        raise SagtwinError(f"{p}: not a bag (expected a .mcap or .db3 file or a rosbag2 directory)")

    errors = (AnyReaderError, ReaderError1, ReaderError2, OSError, ValueError, KeyError, EOFError)
    first: dict[str, int] = {}
    last: dict[str, int] = {}
    try:
        with AnyReader([p]) as reader:
            topics: dict[str, dict[str, Any]] = {}
            for conn in reader.connections:
                t = topics.setdefault(
                    conn.topic,
                    {
                        "name": conn.topic,
                        "type": conn.msgtype,
                        "message_count": 0,
                        "qos": [],
                        "type_hash": conn.digest or "",
                        "first_ns": None,
                        "last_ns": None,
                    },
                )
                if t["type"] != conn.msgtype:
                    t["type"] = f"{t['type']}, {conn.msgtype}"
                t["message_count"] += int(conn.msgcount)
                for q in getattr(conn.ext, "offered_qos_profiles", None) or []:
                    t["qos"].append(_qos_dict(q))
            if scan_messages:
                for conn, stamp, _raw in reader.messages():
                    if conn.topic not in first or stamp < first[conn.topic]:
                        first[conn.topic] = stamp
                    if conn.topic not in last or stamp > last[conn.topic]:
                        last[conn.topic] = stamp
            message_count = int(reader.message_count)
            start_ns = int(reader.start_time) if message_count else None
            end_ns = int(reader.end_time) - 1 if message_count else None
            try:
                ros_distro = getattr(reader.readers[0], "ros_distro", None)
            except Exception:  # a storage without the field
                ros_distro = None
    except FileNotFoundError as exc:
        raise SagtwinError(f"cannot read {p}: {exc}") from None
    except Exception as exc:  # noqa: BLE001 - rosbags/mcap/zstd raise many types for a damaged file
        text = str(exc).strip()
        detail = printable(text.splitlines()[0], 200) if text else type(exc).__name__
        if not isinstance(exc, errors):  # e.g. ZstdError, MemoryError (a damaged length field)
            detail = f"{type(exc).__name__}: {detail}"
        raise SagtwinError(f"cannot read {p} ({detail}); {_recover_hint(p)}") from None

    if not ros_distro and p.is_file() and p.suffix == ".mcap":
        ros_distro = _mcap_ros_distro(p)
    for name, t in topics.items():
        t["first_ns"] = first.get(name)
        t["last_ns"] = last.get(name)
    if first:
        start_ns = min(first.values())
        end_ns = max(last.values())
    duration_s = (end_ns - start_ns) / 1e9 if start_ns is not None and end_ns is not None else 0.0
    return {
        "path": str(p),
        "storage": _storage_of(p),
        "ros_distro": ros_distro,
        "message_count": message_count,
        "start_ns": start_ns,
        "end_ns": end_ns,
        "duration_s": duration_s,
        "topics": sorted(topics.values(), key=lambda t: t["name"]),
    }


def _iso(ns: int | None) -> str:
    """ns since the epoch -> ``YYYY-mm-dd HH:MM:SS.mmm`` (UTC), or ``-``."""
    if ns is None:
        return "-"
    return datetime.fromtimestamp(ns / 1e9, UTC).strftime("%Y-%m-%d %H:%M:%S.%f")[:-3]


def _stamp_text(ns: int | None) -> str:
    return "-" if ns is None else f"{_iso(ns)} UTC ({ns} ns)"


def _qos_text(profiles: list[dict[str, Any]]) -> str:
    if not profiles:
        return "-"
    kinds = sorted({f"{q['reliability']}/{q['durability']}" for q in profiles})
    return f"{len(profiles)}x " + ",".join(kinds)


def info_text(info: dict[str, Any]) -> str:
    """A human-readable summary of :func:`bag_info`'s dict: header lines and a topic table."""
    lines = [
        f"bag:       {info['path']}",
        f"storage:   {info['storage']}" + (f" (ROS {info['ros_distro']})" if info.get("ros_distro") else ""),
        f"start:     {_stamp_text(info['start_ns'])}",
        f"end:       {_stamp_text(info['end_ns'])}",
        f"duration:  {info['duration_s']:.3f} s",
        f"messages:  {info['message_count']}",
        f"topics:    {len(info['topics'])}",
    ]
    if info["topics"]:
        header = (
            "topic",
            "type",
            "count",
            "offered QoS (reliability/durability)",
            "first (UTC)",
            "last (UTC)",
        )
        rows = [
            (
                t["name"],
                t["type"],
                str(t["message_count"]),
                _qos_text(t["qos"]),
                _iso(t["first_ns"]),
                _iso(t["last_ns"]),
            )
            for t in info["topics"]
        ]
        widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]
        right = {2}

        def fmt(row: tuple[str, ...]) -> str:
            cells = [c.rjust(w) if i in right else c.ljust(w) for i, (c, w) in enumerate(zip(row, widths))]
            return "  ".join(cells).rstrip()

        lines.append("")
        lines.append(fmt(header))
        lines.append("  ".join("-" * w for w in widths))
        lines.extend(fmt(r) for r in rows)
    return "\n".join(lines)
