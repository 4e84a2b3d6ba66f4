"""``sagtwin bag from-csv``: a sample stream written as a measurement bag (a replay source).

The messages are the ``process`` node's, serialized by rclpy, so this module is on the ROS side;
the CSV reading it starts from is ROS-free (:func:`sagtwin_ros.measurements.historian_stream`).

The CSV is read with :func:`sagtwin_ros.historian.read_csv` (schema names, or the plant's names
through a tag map as for ``sagtwin prepare --tags``). Every row becomes, as the ``process`` node
publishes it:

- ``/<ns>/process/sample``: ``sagtwin_msgs/msg/ProcessSample`` stamped with the row time (the
  header and every sub-message; missing setpoints NaN; missing limits: the mill's y^LIM given
  (``--mill``: the one ``sagtwin onboard`` derived), else NaN (the twin then uses its model's);
  missing flags: true (the twin qualifies instants by its model's own data criteria); quality
  ``good``, or ``bad`` when a CV or an MV is missing);
- ``/clock``: ``rosgraph_msgs/msg/Clock`` with the row time;
- ``/<ns>/limits``: ``sagtwin_msgs/msg/Limits``, latched (transient local), whenever y^LIM
  changes.

Messages are serialized with :func:`rclpy.serialization.serialize_message` and written with
:class:`sagtwin_ros.bag.writer.BagWriter` (log time = sample time; offered QoS as the process
node offers them, :func:`sagtwin_ros.nodes.common.sample_qos` / ``QOS_LATCHED`` / ``QOS_CLOCK``;
RIHS01 type hashes of the installed interfaces). The output is atomic: it is written as
``<out>.active`` and renamed when complete; on any error the partial file is removed, so a file
named ``<out>`` is always a whole conversion.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.signals import LIMIT_COLS

SAMPLE_TYPE = "sagtwin_msgs/msg/ProcessSample"
LIMITS_TYPE = "sagtwin_msgs/msg/Limits"
CLOCK_TYPE = "rosgraph_msgs/msg/Clock"


def _qos_dict(qos: Any) -> dict[str, Any]:
    """An rclpy QoSProfile as the dict :func:`sagtwin_ros.bag.writer.normalize_qos_profiles` takes."""
    return {
        "history": int(qos.history),
        "depth": int(qos.depth),
        "reliability": int(qos.reliability),
        "durability": int(qos.durability),
    }


def write_stream_bag(
    stream: Any,
    out: str | os.PathLike[str],
    *,
    namespace: str = "sag",
    hints: Mapping[str, Any] | None = None,
    overwrite: bool = False,
    chunk_size: int | None = None,
) -> dict[str, Any]:
    """Write a :class:`sagtwin_ros.measurements.SampleStream` as a measurement bag ``out``.

    ``hints`` (e.g. ``onset_s``, ``description``) go into the MCAP metadata record
    ``sagtwin_replay``, which :func:`sagtwin_ros.measurements.bag_stream` reads back.
    ``chunk_size``: uncompressed bytes per chunk (default the writer's 256 KiB). Returns
    ``path``, ``samples``, ``topics`` (messages per topic), ``start_s``/``end_s``.
    """
    from rclpy.serialization import serialize_message
    from rosgraph_msgs.msg import Clock

    from sagtwin_ros.bag.schema import type_hash
    from sagtwin_ros.bag.writer import BagWriter
    from sagtwin_ros.measurements import BAG_METADATA_NAME
    from sagtwin_ros.nodes import common as c
    from sagtwin_ros.nodes.messages import limits_msg, sample_msg

    ns = "/" + namespace.strip("/") if namespace.strip("/") else ""
    t_sample, t_limits = f"{ns}/{c.SAMPLE}", f"{ns}/{c.LIMITS}"
    out_p = Path(out)
    if out_p.suffix != ".mcap":
        raise SagtwinError(f"the output bag must end in .mcap: {out_p}")
    if len(stream) == 0:
        raise SagtwinError("nothing to write: no samples")
    extra = {} if chunk_size is None else {"chunk_size": int(chunk_size)}
    writer = BagWriter(out_p, overwrite=overwrite, custom_data={"sagtwin": "measurement bag"}, **extra)
    try:
        writer.add_topic(t_sample, SAMPLE_TYPE, [_qos_dict(c.sample_qos())], type_hash(SAMPLE_TYPE))
        writer.add_topic(t_limits, LIMITS_TYPE, [_qos_dict(c.QOS_LATCHED)], type_hash(LIMITS_TYPE))
        writer.add_topic(c.CLOCK, CLOCK_TYPE, [_qos_dict(c.QOS_CLOCK)], type_hash(CLOCK_TYPE))
        if hints:
            writer.add_metadata(BAG_METADATA_NAME, {k: str(v) for k, v in hints.items()})
        last_lim: np.ndarray | None = None
        quality = stream.quality
        clk = Clock()
        for i in range(len(stream)):
            t = float(stream.t_s[i])
            ns_t = c.seconds_to_ns(t)
            v = stream.values[i]
            lim = v[LIMIT_COLS]
            if np.isfinite(lim).all() and (last_lim is None or not np.array_equal(lim, last_lim)):
                writer.write(t_limits, ns_t, serialize_message(limits_msg(lim, t)))
                last_lim = lim.copy()
            q = int(quality[i]) if quality is not None else 0
            msg = sample_msg(t, v, bool(stream.expert_online[i]), bool(stream.mill_running[i]), q)
            writer.write(t_sample, ns_t, serialize_message(msg))
            c.ns_to_stamp(ns_t, clk.clock)
            writer.write(c.CLOCK, ns_t, serialize_message(clk))
        counts = writer.counts()
        path = writer.close()
    except BaseException:
        active = writer.abort()
        try:
            active.unlink()
        except OSError:
            pass
        raise
    return {
        "path": str(path),
        "samples": len(stream),
        "topics": counts,
        "start_s": float(stream.t_s[0]),
        "end_s": float(stream.t_s[-1]),
    }


def csv_to_bag(
    history: str | os.PathLike[str],
    out: str | os.PathLike[str],
    *,
    tags: str | os.PathLike[str] | None = None,
    namespace: str = "sag",
    overwrite: bool = False,
    default_limits: Any = None,
) -> dict[str, Any]:
    """Convert the historian CSV ``history`` into the measurement bag ``out`` (module docstring).

    ``default_limits``: y^LIM [kPa, kW] for an export without limit columns (None: NaN, unknown).

    Returns a summary: ``path``, ``samples``, ``topics``, ``start_s``/``end_s``, ``warnings``
    and ``text``. Raises :class:`SagtwinError` on a bad CSV, tag map or output path.
    """
    out_p = Path(out)
    if out_p.suffix != ".mcap":
        raise SagtwinError(f"--out must end in .mcap: {out_p}")
    if out_p.exists() and not overwrite:
        raise SagtwinError(f"{out_p} exists already; not overwriting (use --force)")
    lim = None if default_limits is None else np.asarray(default_limits, dtype=float)
    from sagtwin_ros.measurements import historian_stream

    stream = historian_stream(history, tags, lim)
    res = write_stream_bag(
        stream,
        out_p,
        namespace=namespace,
        hints={"description": f"from {Path(history).name}", "source": str(history)},
        overwrite=overwrite,
    )
    span_h = (res["end_s"] - res["start_s"]) / 3600.0
    bad = int(np.count_nonzero(stream.quality)) if stream.quality is not None else 0
    res["warnings"] = stream.notes
    res["text"] = (
        f"wrote {res['path']}: {res['samples']:,} samples ({span_h:.2f} h, period {stream.period_s:g} s) "
        + ", ".join(f"{k} {v:,}" for k, v in res["topics"].items())
        + (f"; {bad:,} samples flagged bad (a CV or an MV missing)" if bad else "")
        + "".join(f"\n  warning: {w}" for w in stream.notes)
    )
    return res
