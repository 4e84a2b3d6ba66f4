"""When the graph's messages were published and recorded: the times a bag keeps besides the data.

Every message of a bag has its header stamp (plant time), its publish time (the publisher's source
timestamp) and its log time (when the recorder received it). From them:

- :func:`read_times`: per sample its stamp and publish time, per prediction error its stamp and
  receive time;
- :func:`instant_latency`: per instant, from the sample that closed its window to its prediction
  error, ms (the twin's latency as the recorder saw it);
- :func:`late_instants`: the instants whose prediction error came later than a deadline (an
  instant period at real time): what a real-time user of the twin missed, e.g. during a link
  fault between the edge and the compute host.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from sagtwin_ros.errors import SagtwinError


def stamp_ns(data: bytes) -> int:
    """The header stamp of a serialized message starting with std_msgs/Header or Time (CDR)."""
    if len(data) < 12:
        return 0
    sec, nsec = struct.unpack_from("<iI", data, 4)
    return sec * 1_000_000_000 + nsec


def _stamp_s(data: bytes) -> float:
    return stamp_ns(data) / 1e9


def read_times(parts: Sequence[Path]) -> dict[str, Any]:
    """One pass over every message of the bag's parts (mcap): the count per topic, and for the
    samples (stamp s, publish ns) and the prediction errors (stamp s, receive ns), each sorted by
    stamp. Raises SagtwinError when a part cannot be read to its end."""
    from mcap.reader import make_reader

    counts: dict[str, int] = {}
    smp: list[tuple[float, int]] = []
    pe: list[tuple[float, int]] = []
    for p in parts:
        try:
            with open(p, "rb") as f:
                for _, channel, msg in make_reader(f).iter_messages():
                    topic = channel.topic
                    counts[topic] = counts.get(topic, 0) + 1
                    if topic.endswith("/process/sample"):
                        smp.append((_stamp_s(msg.data), int(msg.publish_time)))
                    elif topic.endswith("/prediction_error"):
                        pe.append((_stamp_s(msg.data), int(msg.log_time)))
        except Exception as exc:  # noqa: BLE001 - mcap raises many types for a bad file
            raise SagtwinError(f"{p}: cannot read the bag to its end ({exc})") from None
    s = np.array(sorted(smp), dtype=float).reshape(-1, 2)
    e = np.array(sorted(pe), dtype=float).reshape(-1, 2)
    return {
        "counts": counts,
        "sample_t": s[:, 0],
        "sample_pub_ns": s[:, 1],
        "pe_t": e[:, 0],
        "pe_log_ns": e[:, 1],
    }


def instant_latency(times: dict[str, Any], instant_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Per instant with a prediction error and a closing sample: (instant stamp s, latency ms)
    from the publish time of the sample that closed the instant's window to the error's receive
    time. As :class:`~sagtwin_ros.online.InstantBuilder` closes it: its last sample when that is
    the last one the source's period allows (stamp + period >= the window's end), else the first
    sample of a later window."""
    st, pub = times["sample_t"], times["sample_pub_ns"]
    t, log = times["pe_t"], times["pe_log_ns"]
    end = t + instant_s - 1e-6
    nxt = np.searchsorted(st, end, side="left")  # the first sample of a later window
    last = nxt - 1  # the window's last sample, if it has one
    period = float(np.median(np.diff(st))) if len(st) > 1 else instant_s
    has_last = last >= 0
    own = np.where(has_last, st[np.maximum(last, 0)], -np.inf)
    early = has_last & (own >= t - 1e-6) & (own + period >= end)
    idx = np.where(early, last, nxt)
    ok = idx < len(st)
    return t[ok], (log[ok] - pub[idx[ok]]) / 1e6


def late_instants(times: dict[str, Any], instant_s: float, deadline_s: float | None = None) -> dict[str, Any]:
    """The instants whose prediction error was received more than ``deadline_s`` (wall s) after the
    sample that closed them: what a user following the twin as it ran did not get in time.

    Default deadline: one instant of the run's own pace (``instant_s`` times the median wall time
    per plant second between consecutive samples: 30 s at real time, 1.5 s at x20), and at least 10
    times the run's median latency (a run at full speed is paced by the twin itself).

    Returns ``{"deadline_s", "late", "instants", "worst_s", "stretches"}``: ``late`` the count of
    ``instants`` (with a latency), ``worst_s`` the longest latency (s), ``stretches`` the runs of
    consecutive late instants as ``[first stamp s, last stamp s, count, worst latency s]``.
    """
    t, ms = instant_latency(times, instant_s)
    if deadline_s is None:
        st, log = times["sample_t"], times["sample_pub_ns"]
        dt, dlog = np.diff(st), np.diff(log) / 1e9
        ok = dt > 0
        pace = float(np.median(dlog[ok] / dt[ok])) if ok.any() else 1.0
        median_s = float(np.median(ms)) / 1e3 if len(ms) else 0.0
        deadline_s = max(instant_s * pace, 10.0 * median_s)
    deadline = float(deadline_s)
    late = ms > deadline * 1e3
    stretches: list[list[float]] = []
    prev = None
    for i in np.flatnonzero(late):
        if prev is not None and i == prev + 1:
            s = stretches[-1]
            s[1], s[2], s[3] = float(t[i]), s[2] + 1, max(s[3], float(ms[i]) / 1e3)
        else:
            stretches.append([float(t[i]), float(t[i]), 1, float(ms[i]) / 1e3])
        prev = i
    return {
        "deadline_s": round(deadline, 3),
        "late": int(late.sum()),
        "instants": len(t),
        "worst_s": round(float(ms.max()) / 1e3, 3) if len(ms) else None,
        "stretches": [[s[0], s[1], int(s[2]), round(s[3], 3)] for s in stretches],
    }
