"""Recover an unfinished MCAP recording (writer killed, disk full, power lost) into a finished bag.

An MCAP file is a sequence of records ``opcode (1 byte) | length (8 bytes) | body``. A recording
that was never finished lacks the summary and footer, and its last record may be cut short. The
recovery:

1. checks the MCAP magic, then walks the record headers and stops before the first record that
   does not fit in the file (the truncated tail), or at the end of the data section
   (``DataEnd``) of a finished file;
2. reads the complete records with the ``mcap`` package's non-seeking
   :class:`mcap.stream_reader.StreamReader` (chunks are decompressed and their CRC checked one by
   one; reading stops at the first damaged chunk, so what is recovered is always a prefix of the
   recording);
3. writes every schema, channel (with its metadata: offered QoS, type hash), message, attachment
   and metadata record into a new finished rosbag2-compatible MCAP with
   :class:`sagtwin_ros.bag.writer.BagWriter` (written as ``<out>.active``, or
   ``<out>.recovering`` when the input is ``<out>.active`` itself, renamed at the end).

The input is never modified or deleted.
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

from mcap.exceptions import EndOfFile, McapError
from mcap.opcode import Opcode
from mcap.records import Attachment, Channel, Chunk, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk

from sagtwin_ros.bag.writer import ACTIVE_SUFFIX, BagWriter, active_path
from sagtwin_ros.errors import SagtwinError

MCAP_MAGIC = b"\x89MCAP0\r\n"


class _Limited:
    """Read-only view of the first ``limit`` bytes of a binary file."""

    def __init__(self, f: IO[bytes], limit: int) -> None:
        self._f = f
        self._left = limit

    def read(self, n: int = -1) -> bytes:
        if n < 0 or n > self._left:
            n = self._left
        data = self._f.read(n)
        self._left -= len(data)
        return data


def scan_records(f: IO[bytes], size: int, start: int = len(MCAP_MAGIC)) -> tuple[int, bool, int]:
    """Walk the record headers of an MCAP file from byte ``start`` (a record's start; default: after
    the magic).

    Returns
    -------
    (end, finished, chunks)
        ``end``: byte offset where the readable data section ends (start of ``DataEnd`` in a
        finished file, else the end of the last complete record); ``finished``: a ``DataEnd``
        record was found; ``chunks``: complete Chunk records before ``end``.
    """
    pos = start
    chunks = 0
    while pos + 9 <= size:
        f.seek(pos)
        opcode, length = struct.unpack("<BQ", f.read(9))
        if opcode == Opcode.DATA_END:
            return pos, True, chunks
        end = pos + 9 + length
        if end > size:
            break
        if opcode == Opcode.CHUNK:
            chunks += 1
        pos = end
    return pos, False, chunks


def default_output(path: Path) -> Path:
    """``x.mcap.active`` -> ``x.mcap``; anything else -> ``<stem>.recovered.mcap``."""
    name = path.name
    if name.endswith(".mcap" + ACTIVE_SUFFIX):
        return path.with_name(name[: -len(ACTIVE_SUFFIX)])
    stem = name[: -len(".mcap")] if name.endswith(".mcap") else name
    return path.with_name(stem + ".recovered.mcap")


def recover(path: str | Path, out: str | Path | None = None) -> dict[str, Any]:
    """Write every message of every complete chunk of the MCAP ``path`` into a finished bag ``out``.

    Parameters
    ----------
    path
        An unfinished (``*.mcap.active``), truncated or finished MCAP file (profile ``ros2``).
    out
        The finished bag to write (``*.mcap``, must not exist). Default: ``x.mcap`` for
        ``x.mcap.active``, else ``<stem>.recovered.mcap`` next to the input.

    Returns
    -------
    dict
        ``input``, ``output``, ``messages``, ``topics`` (messages per topic), ``chunks`` (complete
        chunks recovered), ``input_finished`` (the input had its data-section end),
        ``dropped_bytes`` (unreadable tail), ``stop_reason``, ``start_ns``/``end_ns`` (log times
        of the first/last recovered message, ns) and ``text`` (a one-paragraph summary).

    Raises
    ------
    SagtwinError
        The input is missing, not an MCAP file, not a ROS 2 MCAP, or ``out`` is invalid.
    """
    src = Path(path)
    dst = Path(out) if out is not None else default_output(src)
    if not src.is_file():
        raise SagtwinError(f"no such file: {src}")
    if dst.resolve() == src.resolve():
        raise SagtwinError(f"the output must differ from the input: {dst}")
    size = src.stat().st_size
    with src.open("rb") as f:
        if f.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
            raise SagtwinError(f"{src} is not an MCAP file (it does not start with the MCAP magic)")
        end, finished, _ = scan_records(f, size)
        f.seek(0)
        reader = StreamReader(_Limited(f, end), emit_chunks=True, record_size_limit=None)  # type: ignore[arg-type]
        records = reader.records
        try:
            first = next(records)
        except (EndOfFile, McapError, StopIteration):
            raise SagtwinError(f"{src} is not a readable MCAP file (no header record)") from None
        if not isinstance(first, Header):
            raise SagtwinError(f"{src} is not a readable MCAP file (it does not begin with a header record)")
        if first.profile != "ros2":
            raise SagtwinError(f"{src} has MCAP profile {first.profile!r}, not 'ros2': not a ROS 2 bag")
        # Written as <out>.active, or <out>.recovering when <out>.active is the input itself.
        work = active_path(dst)
        if work.exists() and work.resolve() == src.resolve():
            work = dst.with_name(dst.name + ".recovering")
        with BagWriter(dst, work_path=work) as writer:
            stats = _copy(records, writer)
        output = writer.path

    dropped = 0 if finished else size - end
    if stats["stop_reason"] == "":
        stats["stop_reason"] = (
            "end of data" if finished or dropped == 0 else f"truncated record at byte {end}"
        )
    topics = stats["topics"]
    text = (
        f"recovered {stats['messages']} messages on {len(topics)} topics from {stats['chunks']} complete "
        f"chunks of {src} into {output}"
        + (f"; dropped the unreadable last {dropped} bytes" if dropped else "")
        + f" ({stats['stop_reason']}); the input is kept: delete it once {output} is checked"
    )
    return {
        "input": str(src),
        "output": str(output),
        "messages": stats["messages"],
        "topics": topics,
        "chunks": stats["chunks"],
        "input_finished": finished,
        "dropped_bytes": dropped,
        "stop_reason": stats["stop_reason"],
        "start_ns": stats["start_ns"],
        "end_ns": stats["end_ns"],
        "text": text,
    }


def _copy(records: Any, writer: BagWriter) -> dict[str, Any]:
    """Copy the records of a stream (after its header) into ``writer``; returns statistics."""
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    channel_map: dict[int, int] = {}  # input channel id -> output channel id
    counts: dict[str, int] = {}
    stats: dict[str, Any] = {"messages": 0, "chunks": 0, "stop_reason": "", "start_ns": None, "end_ns": None}

    def handle(record: Any) -> None:
        if isinstance(record, Schema):
            schemas[record.id] = record
        elif isinstance(record, Channel):
            channels[record.id] = record
        elif isinstance(record, Message):
            out_id = channel_map.get(record.channel_id)
            if out_id is None:
                ch = channels.get(record.channel_id)
                if ch is None:
                    return  # a message of an unknown channel cannot be decoded: skip it
                schema = schemas.get(ch.schema_id)
                out_id = writer.add_channel(
                    ch.topic,
                    schema.name if schema else "",
                    schema.encoding if schema else "",
                    schema.data if schema else b"",
                    ch.message_encoding,
                    dict(ch.metadata),
                )
                channel_map[record.channel_id] = out_id
            writer.write_channel(out_id, record.log_time, record.data, record.publish_time, record.sequence)
            topic = channels[record.channel_id].topic
            counts[topic] = counts.get(topic, 0) + 1
            stats["messages"] += 1
            t = record.log_time
            stats["start_ns"] = t if stats["start_ns"] is None else min(stats["start_ns"], t)
            stats["end_ns"] = t if stats["end_ns"] is None else max(stats["end_ns"], t)
        elif isinstance(record, Metadata):
            if record.name != "rosbag2":  # the writer writes a fresh, complete one
                writer.add_metadata(record.name, record.metadata)
        elif isinstance(record, Attachment):
            writer.add_attachment(
                record.name, record.media_type, record.data, record.log_time, record.create_time
            )

    _walk(records, handle, stats)
    stats["topics"] = counts
    return stats


def _walk(records: Any, handle: Callable[[Any], None], stats: dict[str, Any]) -> None:
    """Hand every record of a stream to ``handle``, a chunk's records one by one; stop at the first
    damaged chunk or unreadable record (what is kept is a prefix). Counts ``stats["chunks"]`` and
    sets ``stats["stop_reason"]`` when it stops early."""
    try:
        for record in records:
            if isinstance(record, Chunk):
                try:
                    inner = breakup_chunk(record, validate_crc=True)
                except Exception as exc:  # noqa: BLE001 - zstd/lz4/CRC/struct errors of a damaged chunk
                    stats["stop_reason"] = f"damaged chunk after {stats['chunks']} good chunks: {exc}"
                    return
                stats["chunks"] += 1
                for rec in inner:
                    handle(rec)
            else:
                handle(record)
    except EndOfFile:
        pass  # the end of the readable part
    except (McapError, ValueError, struct.error, UnicodeDecodeError) as exc:
        stats["stop_reason"] = f"unreadable record after {stats['chunks']} good chunks: {exc}"


def newest_published(
    path: str | Path, start: int = len(MCAP_MAGIC), channels: dict[int, str] | None = None
) -> dict[str, int]:
    """Per topic, the newest publish time (ns) of the messages in the complete chunks of ``path``
    from byte ``start`` on: what :func:`recover` would recover of them.

    ``start`` must be a record's start (e.g. the file size a writer had after a chunk);
    ``channels`` (channel id -> topic) names the channels registered before ``start`` (a channel's
    record is in the chunk of its first message). A missing or unreadable file gives ``{}``.
    Reading stops at the first damaged chunk, as :func:`recover` does.
    """
    topics = dict(channels or {})
    newest: dict[str, int] = {}

    def handle(record: Any) -> None:
        if isinstance(record, Channel):
            topics[record.id] = record.topic
        elif isinstance(record, Message):
            topic = topics.get(record.channel_id)
            if topic is not None and record.publish_time > newest.get(topic, -1):
                newest[topic] = record.publish_time

    try:
        with Path(path).open("rb") as f:
            size = f.seek(0, 2)
            end, _, _ = scan_records(f, size, start)
            f.seek(start)
            reader = StreamReader(_Limited(f, end - start), skip_magic=True, emit_chunks=True)  # type: ignore[arg-type]
            _walk(reader.records, handle, {"chunks": 0, "stop_reason": ""})
    except OSError:
        pass
    return newest


__all__ = ["recover", "default_output", "scan_records", "newest_published"]
