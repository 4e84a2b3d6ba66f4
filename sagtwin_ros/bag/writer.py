"""Write ROS 2 bags as single MCAP files that ``ros2 bag`` (Jazzy), rosbags and Foxglove read.

ROS-free: messages arrive already serialized (CDR bytes, e.g. from an rclpy ``raw=True``
subscription or :func:`rclpy.serialization.serialize_message`).

What is written (as rosbag2's MCAP storage plugin does)
--------------------------------------------------------
- Header profile ``ros2``; one Schema per message type (encoding ``ros2msg``, text from
  :func:`sagtwin_ros.bag.schema.message_definition`); one Channel per topic (message encoding
  ``cdr``, metadata ``offered_qos_profiles`` as YAML with Jazzy string enums and
  ``topic_type_hash`` ``RIHS01_...``).
- Messages in small zstd-compressed chunks: a chunk is closed when it holds ``chunk_size`` bytes
  (256 KiB by default) or when it has been open ``chunk_interval_s`` (5 s by default), whichever
  comes first, so a crash loses at most one chunk of data.
- On :meth:`BagWriter.close`: a complete ``rosbag2`` Metadata record (``serialized_metadata``: the
  whole BagMetadata, version 9, as YAML), the summary section (schemas, channels, Statistics,
  chunk and metadata indexes), the footer and the closing magic.

Path policy: finished and unfinished files never look alike
-----------------------------------------------------------
While recording, the data go to ``<name>.mcap.active``; only after the footer is written and the
file is fsync'ed is it renamed (atomically, same directory) to ``<name>.mcap`` and the directory
fsync'ed. Therefore:

- a file named ``*.mcap`` is always a finished, complete MCAP (with summary, Statistics and the
  ``rosbag2`` metadata), and
- a file named ``*.mcap.active`` is a recording in progress or an interrupted one (process killed,
  power lost); ``sagtwin bag recover`` turns it into a finished ``*.mcap``.

Crash safety: every write goes straight to the operating system (no user-space buffer), and the
writer only ever writes whole records at once (a chunk and its message indexes, a metadata
record). After SIGKILL the ``.active`` file therefore holds every chunk closed before the kill;
:func:`sagtwin_ros.bag.recover.recover` reads them back. (After a power loss, only what the OS
had flushed to disk survives, unless ``fsync_chunks=True``.)
"""

from __future__ import annotations

import fcntl
import os
import re
import time
from collections.abc import Mapping, Sequence
from datetime import UTC, datetime
from pathlib import Path
from types import TracebackType
from typing import Any

import yaml
from mcap.writer import CompressionType, Writer

from sagtwin_ros import __version__
from sagtwin_ros.bag.schema import message_definition, normalize_type_name
from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.files import fsync_dir

ACTIVE_SUFFIX = ".active"
"""Suffix appended to the bag file name while it is being written (``x.mcap.active``)."""

DEFAULT_CHUNK_SIZE = 256 * 1024
"""Uncompressed chunk size (bytes) at which a chunk is closed and written."""

DEFAULT_CHUNK_INTERVAL_S = 5.0
"""Longest time (s) a chunk with messages stays open before it is written."""

METADATA_VERSION = 9
"""rosbag2 BagMetadata version written (Jazzy: QoS enums as strings, ``ros_distro``)."""

ROS_DISTRO = "jazzy"
LIBRARY = f"sagtwin_ros/{__version__}"

INFINITE_NS = 2**63 - 1
"""rmw's "infinite" duration (ns); rosbag2 writes it as {sec: 9223372036, nsec: 854775807}."""

# QoS policy values as rosbag2 (Jazzy) writes them, indexed by their rmw enum value.
_QOS_ENUMS: dict[str, tuple[str, ...]] = {
    "history": ("system_default", "keep_last", "keep_all", "unknown"),
    "reliability": ("system_default", "reliable", "best_effort", "unknown", "best_available"),
    "durability": ("system_default", "transient_local", "volatile", "unknown", "best_available"),
    "liveliness": (
        "system_default",
        "automatic",
        "manual_by_node",
        "manual_by_topic",
        "unknown",
        "best_available",
    ),
}
_QOS_DURATIONS = ("deadline", "lifespan", "liveliness_lease_duration")
_QOS_KEYS = (
    "history",
    "depth",
    "reliability",
    "durability",
    "deadline",
    "lifespan",
    "liveliness",
    "liveliness_lease_duration",
    "avoid_ros_namespace_conventions",
)
_QOS_DEFAULTS: dict[str, Any] = {
    "history": "unknown",
    "depth": 0,
    "liveliness": "automatic",
    "avoid_ros_namespace_conventions": False,
}
_MODE_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")


def default_bag_name(mode: str, start: datetime) -> str:
    """File name of a bag started at ``start`` in ``mode``: ``sagtwin_<YYYYmmddTHHMMSSZ>_<mode>.mcap``.

    ``start`` is converted to UTC (a naive datetime is taken as UTC). ``mode`` must be a short
    word (letters, digits, ``_ . -``).
    """
    if not _MODE_RE.match(mode or ""):
        raise SagtwinError(f"bad bag mode {mode!r}: use letters, digits, '_', '.' or '-' (e.g. 'run')")
    if start.tzinfo is None:
        start = start.replace(tzinfo=UTC)
    return f"sagtwin_{start.astimezone(UTC):%Y%m%dT%H%M%SZ}_{mode}.mcap"


def active_path(path: str | Path) -> Path:
    """Where the bag ``path`` (``x.mcap``) lives while it is written: ``x.mcap.active``."""
    p = Path(path)
    return p.with_name(p.name + ACTIVE_SUFFIX)


# ---------------------------------------------------------------------------------------------
# QoS profiles


def active_in_use(path: str | Path) -> bool:
    """True if a live :class:`BagWriter` (in any process) is writing the file ``path`` now.

    A recording in progress holds its ``.active`` file under an exclusive ``flock``; an abandoned
    one (its recorder was killed) is unlocked. A missing file is not in use.
    """
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_CLOEXEC", 0))
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except BlockingIOError:
        return True
    except OSError:
        return False
    finally:
        os.close(fd)  # also drops the shared lock just taken
    return False


def _duration(value: Any, key: str) -> dict[str, int]:
    """A QoS duration as ``{sec, nsec}`` from ``{sec, nsec}`` or an int of ns."""
    if isinstance(value, bool):
        raise SagtwinError(f"QoS {key}: expected {{sec, nsec}} or nanoseconds, got {value!r}")
    if isinstance(value, int):
        ns = min(max(value, 0), INFINITE_NS)
        return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}
    if isinstance(value, Mapping) and set(value) <= {"sec", "nsec"}:
        try:
            return {"sec": int(value.get("sec", 0)), "nsec": int(value.get("nsec", 0))}
        except (TypeError, ValueError):
            pass
    raise SagtwinError(f"QoS {key}: expected {{sec, nsec}} or nanoseconds, got {value!r}")


def _enum(value: Any, key: str) -> str:
    names = _QOS_ENUMS[key]
    if isinstance(value, int) and not isinstance(value, bool) and 0 <= value < len(names):
        return names[value]
    if isinstance(value, str) and value.lower() in names:
        return value.lower()
    raise SagtwinError(f"QoS {key}: {value!r} is not one of {', '.join(names)}")


def normalize_qos_profiles(profiles: Sequence[Mapping[str, Any]] | str | None) -> list[dict[str, Any]]:
    """Offered QoS profiles in rosbag2 Jazzy form (string enums, durations as ``{sec, nsec}``).

    Parameters
    ----------
    profiles
        A list of dicts (keys ``history, depth, reliability, durability, deadline, lifespan,
        liveliness, liveliness_lease_duration, avoid_ros_namespace_conventions``; enums as Jazzy
        strings like ``reliable`` or as rmw integers; durations as ``{sec, nsec}`` or int ns), or
        the same as a YAML string (as found in a channel's ``offered_qos_profiles``), or None/"".
        ``reliability`` and ``durability`` are required; the others default to what DDS reports
        for a remote publisher (``history: unknown``, ``depth: 0``, durations 0 = unspecified).
    """
    if profiles is None:
        return []
    if isinstance(profiles, str):
        if not profiles.strip():
            return []
        try:
            profiles = yaml.safe_load(profiles)
        except yaml.YAMLError as exc:
            raise SagtwinError(f"offered_qos_profiles is not valid YAML: {exc}".splitlines()[0]) from None
        if profiles is None:
            return []
    if not isinstance(profiles, Sequence) or isinstance(profiles, str | bytes):
        raise SagtwinError(f"offered_qos_profiles must be a list of QoS dicts, got {type(profiles).__name__}")
    out: list[dict[str, Any]] = []
    for item in profiles:
        if not isinstance(item, Mapping):
            raise SagtwinError(f"offered_qos_profiles: each profile must be a dict, got {item!r}")
        unknown = sorted(set(item) - set(_QOS_KEYS))
        if unknown:
            raise SagtwinError(
                f"offered_qos_profiles: unknown QoS keys {unknown} (known: {', '.join(_QOS_KEYS)})"
            )
        for required in ("reliability", "durability"):
            if required not in item:
                raise SagtwinError(f"offered_qos_profiles: a profile lacks '{required}'")
        merged = {**_QOS_DEFAULTS, **item}
        prof: dict[str, Any] = {}
        for key in _QOS_KEYS:
            value = merged.get(key)
            if key in _QOS_ENUMS:
                prof[key] = _enum(value, key)
            elif key in _QOS_DURATIONS:
                prof[key] = _duration(0 if value is None else value, key)
            elif key == "depth":
                if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                    raise SagtwinError(f"QoS depth: expected a non-negative integer, got {value!r}")
                prof[key] = value
            else:
                prof[key] = bool(value)
        out.append(prof)
    return out


def qos_profiles_yaml(profiles: Sequence[Mapping[str, Any]]) -> str:
    """The YAML text rosbag2 stores in a channel's ``offered_qos_profiles`` metadata."""
    if not profiles:
        return ""
    return yaml.safe_dump([dict(p) for p in profiles], sort_keys=False, default_flow_style=False).strip()


# ---------------------------------------------------------------------------------------------
# The writer


class _DirectFile:
    """Unbuffered binary sink for :class:`mcap.writer.Writer`: each ``write`` reaches the OS at once.

    The mcap Writer calls ``write`` once per whole record group (a chunk, its message indexes, a
    metadata record), so what a SIGKILL can cut short is at most the record being written.

    The file is held under an exclusive ``flock`` while it is open: the kernel releases it when
    the writer closes it or its process dies (even by SIGKILL), so :func:`active_in_use` tells a
    recording in progress from an abandoned one.
    """

    def __init__(self, path: Path, on_write: Any, fsync_writes: bool) -> None:
        self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0), 0o644)
        try:
            fcntl.flock(self._fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:  # a file system without flock: the file is still written, only unlocked
            pass
        self._pos = 0
        self._on_write = on_write
        self._fsync = fsync_writes

    def write(self, data: bytes | bytearray | memoryview) -> int:
        view = memoryview(data)
        total = len(view)
        while view:
            n = os.write(self._fd, view)
            view = view[n:]
        self._pos += total
        if total:
            if self._fsync:
                os.fsync(self._fd)
            self._on_write()
        return total

    def tell(self) -> int:
        return self._pos

    def flush(self) -> None:
        """Nothing is buffered here; kept for the file-like protocol."""

    def fsync(self) -> None:
        os.fsync(self._fd)

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1


class _Channel:
    __slots__ = ("id", "topic", "type_name", "encoding", "qos", "type_hash", "count")

    def __init__(
        self, cid: int, topic: str, type_name: str, encoding: str, qos: list[dict[str, Any]], type_hash: str
    ) -> None:
        self.id = cid
        self.topic = topic
        self.type_name = type_name
        self.encoding = encoding
        self.qos = qos
        self.type_hash = type_hash
        self.count = 0


class BagWriter:
    """Writes one rosbag2-compatible MCAP file (see the module docstring for the path policy).

    Parameters
    ----------
    path
        Final file name, ending in ``.mcap``. Data go to ``path + ".active"`` until :meth:`close`.
        Parent directories are created.
    chunk_size
        Uncompressed size (bytes) at which a chunk is written (default 256 KiB).
    chunk_interval_s
        A chunk holding messages is written at the latest this long (s) after its first message,
        checked on every :meth:`write` and by :meth:`flush_if_due`.
    compression
        ``"zstd"`` (default), ``"lz4"`` or ``"none"``.
    fsync_chunks
        fsync after every chunk (survives power loss; costs a disk sync per chunk).
    custom_data
        Free key/value strings stored in the rosbag2 metadata's ``custom_data``.
    overwrite
        Replace an existing finished ``path`` (never an existing ``.active`` file).
    work_path
        Where the data go until :meth:`close` instead of ``path + ".active"`` (must not end in
        ``.mcap``; same directory as ``path`` so that the final rename is atomic).

    Raises
    ------
    SagtwinError
        Bad path, or the file or its ``.active`` twin already exists.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        chunk_size: int = DEFAULT_CHUNK_SIZE,
        chunk_interval_s: float = DEFAULT_CHUNK_INTERVAL_S,
        compression: str = "zstd",
        fsync_chunks: bool = False,
        custom_data: Mapping[str, str] | None = None,
        overwrite: bool = False,
        work_path: str | Path | None = None,
    ) -> None:
        self.path = Path(path)
        if self.path.suffix != ".mcap":
            raise SagtwinError(f"bag file name must end in .mcap: {self.path}")
        if chunk_size <= 0:
            raise SagtwinError(f"chunk_size must be positive, got {chunk_size}")
        if not chunk_interval_s > 0:
            raise SagtwinError(f"chunk_interval_s must be positive, got {chunk_interval_s}")
        if work_path is not None and (
            Path(work_path).suffix == ".mcap" or Path(work_path).parent != self.path.parent
        ):
            raise SagtwinError(
                f"work_path must not end in .mcap and must be next to {self.path}: {work_path}"
            )
        comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
        if compression not in comp:
            raise SagtwinError(f"compression must be one of {', '.join(comp)}, got {compression!r}")
        self.custom_data = {str(k): str(v) for k, v in (custom_data or {}).items()}
        self.active_path = Path(work_path) if work_path is not None else active_path(self.path)
        if self.active_path.exists():
            raise SagtwinError(
                f"an unfinished recording {self.active_path} exists: recover it "
                f"('sagtwin bag recover {self.active_path}') or remove it"
            )
        if self.path.exists() and not overwrite:
            raise SagtwinError(f"bag {self.path} exists already; not overwriting")
        self._overwrite = overwrite
        self._interval_s = float(chunk_interval_s)
        self._chunk_open_since: float | None = None
        self._schemas: dict[tuple[str, str, bytes], int] = {}
        self._channels: dict[int, _Channel] = {}
        self._by_topic: dict[str, _Channel] = {}
        self._sequence: dict[int, int] = {}
        self._start_ns: int | None = None
        self._end_ns: int | None = None
        self.message_count = 0
        """Messages accepted by :meth:`write` so far."""
        self.messages_in_file = 0
        """Messages already in the file (in written chunks): what would survive a crash now."""
        self.published_in_file: dict[str, int] = {}
        """Per topic, the latest publish time (ns) of the messages already in the file."""
        self._published_open: dict[str, int] = {}  # the same for the messages of the open chunk
        self.bytes_in_file = 0
        """Size of the file after its last write, bytes: a record's start, where the next one goes."""
        self.closed = False
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._file = _DirectFile(self.active_path, self._chunk_written, fsync_chunks)
        except OSError as exc:
            raise SagtwinError(f"cannot create {self.active_path}: {exc.strerror}") from None
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=comp[compression])
        self._writer.start(profile="ros2", library=LIBRARY)

    # -- set-up ------------------------------------------------------------------------------

    def add_topic(
        self,
        topic: str,
        type_name: str,
        offered_qos_profiles: Sequence[Mapping[str, Any]] | str | None,
        type_hash: str,
    ) -> int:
        """Register a topic (schema + channel); returns its channel id.

        Parameters
        ----------
        topic
            Fully qualified topic name, e.g. ``/sagtwin/cv``.
        type_name
            ``pkg/msg/Type``; its schema text is built from the installed ``.msg`` files.
        offered_qos_profiles
            The publishers' offered QoS (see :func:`normalize_qos_profiles`).
        type_hash
            ``RIHS01_<sha256 hex>`` (rclpy: ``str(endpoint_info.topic_type_hash)``), or "".

        Registering a topic again with the same type returns the existing channel id.

        Raises
        ------
        SagtwinError
            Unknown type, bad QoS, or the topic is registered with another type.
        """
        self._check_open()
        type_name = normalize_type_name(type_name)
        existing = self._by_topic.get(topic)
        if existing is not None:
            if existing.type_name != type_name:
                raise SagtwinError(
                    f"topic {topic} is recorded as {existing.type_name}; cannot add it again as {type_name}"
                )
            return existing.id
        qos = normalize_qos_profiles(offered_qos_profiles)
        text = message_definition(type_name)
        metadata = {"offered_qos_profiles": qos_profiles_yaml(qos), "topic_type_hash": str(type_hash or "")}
        return self.add_channel(topic, type_name, "ros2msg", text.encode("utf-8"), "cdr", metadata)

    def add_channel(
        self,
        topic: str,
        schema_name: str,
        schema_encoding: str,
        schema_data: bytes,
        message_encoding: str,
        metadata: Mapping[str, str],
    ) -> int:
        """Register a channel with an explicit schema (as read from another MCAP); returns its id.

        ``metadata`` is copied to the channel as is; its ``offered_qos_profiles`` (YAML) and
        ``topic_type_hash`` also feed the rosbag2 metadata.
        """
        self._check_open()
        skey = (schema_name, schema_encoding, bytes(schema_data))
        schema_id = self._schemas.get(skey)
        if schema_id is None:
            schema_id = self._writer.register_schema(schema_name, schema_encoding, bytes(schema_data))
            self._schemas[skey] = schema_id
        meta = {str(k): str(v) for k, v in metadata.items()}
        cid = self._writer.register_channel(topic, message_encoding, schema_id, meta)
        try:
            qos = normalize_qos_profiles(meta.get("offered_qos_profiles", ""))
        except SagtwinError:
            qos = []
        ch = _Channel(cid, topic, schema_name, message_encoding, qos, meta.get("topic_type_hash", ""))
        self._channels[cid] = ch
        self._by_topic.setdefault(topic, ch)
        self._sequence[cid] = 0
        return cid

    # -- data --------------------------------------------------------------------------------

    def write(self, topic: str, log_time_ns: int, data: bytes, publish_time_ns: int | None = None) -> None:
        """Append one serialized message of a registered topic.

        Parameters
        ----------
        topic
            A topic registered with :meth:`add_topic`.
        log_time_ns
            Receive time, ns since the Unix epoch.
        data
            The CDR-serialized message.
        publish_time_ns
            Publish (source) time, ns since the Unix epoch; defaults to ``log_time_ns``.
        """
        ch = self._by_topic.get(topic)
        if ch is None:
            raise SagtwinError(f"topic {topic} was not added to the bag (call add_topic first)")
        self.write_channel(ch.id, log_time_ns, data, publish_time_ns)

    def write_channel(
        self,
        channel_id: int,
        log_time_ns: int,
        data: bytes,
        publish_time_ns: int | None = None,
        sequence: int | None = None,
    ) -> None:
        """Append one serialized message to a channel (the fast path of :meth:`write`).

        ``sequence`` defaults to a per-channel counter starting at 1. Times in ns since the epoch.
        A disk error (e.g. disk full) raises :class:`OSError`; the file is then unusable for more
        data: call :meth:`abort` and recover the ``.active`` file.
        """
        if self.closed:
            raise RuntimeError(f"bag {self.path} is closed")
        ch = self._channels[channel_id]
        if sequence is None:
            sequence = self._sequence[channel_id] = self._sequence[channel_id] + 1
        now = time.monotonic()
        if self._chunk_open_since is not None and now - self._chunk_open_since >= self._interval_s:
            self._writer.flush()  # writes the old chunk; this message opens a new one
        if self._chunk_open_since is None:
            self._chunk_open_since = now
        # Count first: if this message completes the chunk, the chunk is written inside
        # add_message and _chunk_written() must see it counted.
        ch.count += 1
        self.message_count += 1
        pub = log_time_ns if publish_time_ns is None else publish_time_ns
        if pub > self._published_open.get(ch.topic, -1):
            self._published_open[ch.topic] = pub
        if self._start_ns is None or log_time_ns < self._start_ns:
            self._start_ns = log_time_ns
        if self._end_ns is None or log_time_ns > self._end_ns:
            self._end_ns = log_time_ns
        self._writer.add_message(
            channel_id,
            log_time=log_time_ns,
            data=data,
            publish_time=log_time_ns if publish_time_ns is None else publish_time_ns,
            sequence=sequence & 0xFFFFFFFF,
        )

    def _chunk_written(self) -> None:
        # Called by _DirectFile after each write to the file: every message counted so far is in
        # the file now, and the open chunk (if any) is empty.
        self._chunk_open_since = None
        self.messages_in_file = self.message_count
        self.bytes_in_file = self._file.tell()
        for topic, pub in self._published_open.items():
            if pub > self.published_in_file.get(topic, -1):
                self.published_in_file[topic] = pub
        self._published_open.clear()

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        """Write a Metadata record (key/value strings). The name ``rosbag2`` is reserved."""
        self._check_open()
        if name == "rosbag2":
            raise SagtwinError("the metadata name 'rosbag2' is reserved for the bag's own metadata")
        self._writer.add_metadata(name, {str(k): str(v) for k, v in data.items()})

    def add_attachment(
        self, name: str, media_type: str, data: bytes, log_time_ns: int, create_time_ns: int
    ) -> None:
        """Write an Attachment record (a file stored in the bag; times in ns since the epoch)."""
        self._check_open()
        self._writer.add_attachment(create_time_ns, log_time_ns, name, media_type, data)

    def flush(self) -> None:
        """Write the open chunk now (if it holds messages)."""
        self._check_open()
        self._writer.flush()

    def flush_if_due(self) -> bool:
        """Write the open chunk if it has been open ``chunk_interval_s`` or longer; True if written.

        Call it periodically (e.g. from a 1-s timer) so that data still reach the file when
        messages stop arriving.
        """
        if self.closed or self._chunk_open_since is None:
            return False
        if time.monotonic() - self._chunk_open_since < self._interval_s:
            return False
        self._writer.flush()
        return True

    # -- information -------------------------------------------------------------------------

    def counts(self) -> dict[str, int]:
        """Messages written per topic."""
        out: dict[str, int] = {}
        for ch in self._channels.values():
            out[ch.topic] = out.get(ch.topic, 0) + ch.count
        return out

    def channel_topics(self) -> dict[int, str]:
        """Channel id -> topic of every registered channel."""
        return {cid: ch.topic for cid, ch in self._channels.items()}

    @property
    def topics(self) -> list[str]:
        """Registered topics, in registration order."""
        return list(dict.fromkeys(ch.topic for ch in self._channels.values()))

    def rosbag2_metadata(self) -> dict[str, Any]:
        """The rosbag2 BagMetadata (version 9) of what has been written so far."""
        start = self._start_ns or 0
        duration = (self._end_ns - start) if self._end_ns is not None else 0
        return {
            "version": METADATA_VERSION,
            "storage_identifier": "mcap",
            "duration": {"nanoseconds": duration},
            "starting_time": {"nanoseconds_since_epoch": start},
            "message_count": self.message_count,
            "topics_with_message_count": [
                {
                    "topic_metadata": {
                        "name": ch.topic,
                        "type": ch.type_name,
                        "serialization_format": ch.encoding,
                        "offered_qos_profiles": ch.qos,
                        "type_description_hash": ch.type_hash,
                    },
                    "message_count": ch.count,
                }
                for ch in self._channels.values()
            ],
            "compression_format": "",
            "compression_mode": "",
            "relative_file_paths": [self.path.name],
            "files": [
                {
                    "path": self.path.name,
                    "starting_time": {"nanoseconds_since_epoch": start},
                    "duration": {"nanoseconds": duration},
                    "message_count": self.message_count,
                }
            ],
            "custom_data": dict(self.custom_data) or None,
            "ros_distro": ROS_DISTRO,
        }

    # -- finishing ---------------------------------------------------------------------------

    def close(self) -> Path:
        """Finish the file (metadata, summary, footer), fsync it and rename it to its final name.

        Idempotent. Returns the final path.
        """
        if self.closed:
            return self.path
        self._writer.flush()
        serialized = yaml.safe_dump(self.rosbag2_metadata(), sort_keys=False, default_flow_style=False)
        self._writer.add_metadata("rosbag2", {"serialized_metadata": serialized})
        self._writer.finish()
        self._file.fsync()
        self._file.close()
        self.closed = True
        if self.path.exists() and not self._overwrite:
            raise SagtwinError(
                f"bag {self.path} appeared while recording; the data stay in {self.active_path}"
            )
        os.replace(self.active_path, self.path)
        fsync_dir(self.path.parent)
        return self.path

    def abort(self) -> Path:
        """Stop without finishing: close the file and leave it as ``*.mcap.active`` (for recovery).

        Use after a write error (disk full). Idempotent. Returns the ``.active`` path.
        """
        if not self.closed:
            self.closed = True
            self._file.close()
        return self.active_path

    def _check_open(self) -> None:
        if self.closed:
            raise RuntimeError(f"bag {self.path} is closed")

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        # The data written so far are valid whatever went wrong in the with-block: finish the file.
        self.close()


def utc_now() -> datetime:
    """The current time as an aware UTC datetime."""
    return datetime.now(UTC)
