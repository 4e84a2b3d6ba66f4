"""``dcs_bridge`` node: the mill's DCS tags over OPC UA -> ``process/sample``; advisory writes back.

A thin ROS shell around :class:`sagtwin_ros.opcua.client.DcsClient`, which runs asyncua on its
own asyncio thread (never in the rclpy executor) and hands over assembled samples:

- publishes ``process/sample`` (ProcessSample, ``sample_qos``) from that thread as each sample is
  assembled; ``header.stamp`` is the OPC UA source timestamp of the sample, bad values are NaN
  with ``QUALITY_BAD``, stale ones NaN with ``QUALITY_STALE`` (booleans: False);
- subscribes ``forecast`` (Forecast) and ``advisory/limits`` (Limits, latched) and, only when
  ``write_enabled`` is true (default false), writes the mapped advisory tags of the tag map. Writes
  go to whitelisted tags within their bounds only; a rejected write is logged with the reason,
  reported on ``/diagnostics`` and written nowhere;
- ``/diagnostics`` (1 s): ``dcs_bridge: connection`` (OK connected, STALE connected but without a
  value change for ``silence_timeout_s``, WARN reconnecting, ERROR refused; reconnects, server
  restarts, last error), ``dcs_bridge: samples`` (counts, bad/stale values, late values dropped and
  timeline resets (WARN for 10 s after either grows; so do samples whose source timestamp is
  outside what a ROS stamp holds, 1970..2038, which are dropped), latency p50/p99 from the OPC UA source
  timestamp to the publish, ms), ``dcs_bridge: writes`` (written, rejected, failed, dropped by the
  rate limit) and one ``dcs_bridge: timeline`` status per timeline reset (a restarted server);
  one ``dcs_bridge: stamps`` status per source time far ahead held, dropped as a bad stamp, or
  confirmed as a real jump (:class:`~sagtwin_ros.opcua.samples.SampleAssembler`; the values of the
  other tags go on meanwhile).

Parameters (all read-only, see ``config/dcs_bridge.yaml``): ``endpoint``, ``tag_map``,
``security_policy``, ``security_mode``, ``certificate``, ``private_key``, ``pki_dir``,
``server_certificate``, ``username``, ``password_file``, ``allow_insecure``, ``write_enabled``,
``max_age_s``, ``timeout_s``, ``reconnect_initial_s``, ``reconnect_max_s``,
``assembly_timeout_s``, ``silence_timeout_s``, ``stamp_jump_periods``, ``stamp_confirm``. The
password comes from a file only (a ``password`` parameter is refused: parameters are readable on
the DDS domain); it is never logged nor published.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from typing import Any

import numpy as np
from rclpy.node import Node

from sagtwin_msgs.msg import Forecast, Limits, ProcessSample
from sagtwin_ros.config import default_config_path
from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.nodes import common as c
from sagtwin_ros.opcua.client import ClientConfig, DcsClient
from sagtwin_ros.opcua.samples import QUALITY_NAMES, Sample
from sagtwin_ros.opcua.server import read_password_file
from sagtwin_ros.opcua.tag_map import load_dcs_tag_map, parse_write_field

_LATENCY_WINDOW = 2000
_MAX_STAMP_S = float(2**31)  # first second a builtin_interfaces/Time (int32 s) cannot hold, epoch s
_WARN_HOLD_S = 10.0  # a drop counter that grew keeps its status WARN this long, s


class DcsBridgeNode(Node):
    """The DCS bridge node (see the module docstring)."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__("dcs_bridge", **kwargs)

        def p(name: str, default: Any, description: str) -> Any:
            return c.declare(self, name, default, description, read_only=True)

        endpoint = p("endpoint", "opc.tcp://127.0.0.1:4840", "OPC UA endpoint of the DCS")
        tag_map = p("tag_map", "", "tag map YAML ('' = config/dcs_tags.yaml)")
        policy = p("security_policy", "Basic256Sha256", "Basic256Sha256 | None (None needs allow_insecure)")
        mode = p("security_mode", "SignAndEncrypt", "SignAndEncrypt | Sign | None")
        cert = p("certificate", "", "client certificate, DER or PEM ('' = generated into pki_dir)")
        key = p("private_key", "", "private key of the client certificate (PEM)")
        pki_dir = p("pki_dir", "", "directory for a generated client certificate ('' = ~/.sagtwin/pki)")
        server_cert = p(
            "server_certificate", "", "pinned server certificate ('' = the first connection's, then only it)"
        )
        username = p("username", "", "OPC UA user name (required; no anonymous login)")
        if "password" in getattr(self, "_parameter_overrides", {}):
            # not declared, so never published on /parameter_events nor readable by `ros2 param`
            raise SagtwinError(
                "password: not a parameter (a ROS parameter is readable by anyone on the DDS domain); "
                "put the password in a file readable by this user only and set password_file"
            )
        password_file = p("password_file", "", "file whose first line is the OPC UA password (required)")
        allow_insecure = p("allow_insecure", False, "accept an endpoint without security (default false)")
        self.write_enabled = bool(
            p("write_enabled", False, "write advisory outputs to the DCS (default false)")
        )
        max_age = p("max_age_s", 30.0, "a value whose source timestamp is older is STALE, s")
        timeout_s = p("timeout_s", 4.0, "OPC UA request timeout, s")
        backoff0 = p("reconnect_initial_s", 0.5, "first reconnect delay, s (doubles up to reconnect_max_s)")
        backoff1 = p("reconnect_max_s", 30.0, "longest reconnect delay, s")
        assembly = p("assembly_timeout_s", 2.0, "publish an incomplete sample after this long, s (wall)")
        silence = p(
            "silence_timeout_s",
            0.0,
            "connected without a value change this long (wall s) -> STALE; 0 = 6 sample periods",
        )

        jump, confirm = c.declare_stamp_guard(self, "sample periods", "values (source time)")
        if not password_file:
            raise SagtwinError("password_file: required (a file whose first line is the OPC UA password)")
        password = read_password_file(password_file)
        self.tag_map = load_dcs_tag_map(tag_map or default_config_path("dcs_tags.yaml"))
        cfg = ClientConfig(
            endpoint=endpoint,
            security_policy=policy,
            security_mode=mode,
            certificate=cert,
            private_key=key,
            pki_dir=pki_dir,
            server_certificate=server_cert,
            username=username,
            password=password,
            allow_insecure=bool(allow_insecure),
            max_age_s=float(max_age),
            timeout_s=float(timeout_s),
            backoff_initial_s=float(backoff0),
            backoff_max_s=float(backoff1),
            assembly_timeout_s=float(assembly),
            silence_timeout_s=float(silence),
            stamp_jump_periods=float(jump),
            stamp_confirm=int(confirm),
        )
        history = c.declare(
            self,
            "sample_history",
            c.SAMPLE_HISTORY,
            "samples kept for a late joiner (a respawned node rebuilds its history from them)",
            read_only=True,
        )
        self.pub = self.create_publisher(ProcessSample, c.SAMPLE, c.sample_qos(int(history)))
        self.diag = c.Diagnostics(self)
        # only the forecasts made from now on go to the DCS (a respawned bridge must not write old ones)
        self.create_subscription(Forecast, c.FORECAST, self._on_forecast, c.QOS_STREAM_LIVE)
        self.create_subscription(Limits, c.ADVISORY_LIMITS, self._on_limits, c.QOS_LATCHED)
        self._lock = threading.Lock()
        self.latency_ms: deque[float] = deque(maxlen=_LATENCY_WINDOW)
        self.quality_counts = {name: 0 for name in QUALITY_NAMES.values()}
        self.published = 0
        self.bad_stamps = 0  #: samples not published: source timestamp outside 1970..2038
        self.last_bad_stamp = ""
        self.writes_skipped_disabled = 0
        self._closed = False
        self._events_reported = 0
        self._stamp_events_reported = 0
        # counters whose growth makes a status WARN for _WARN_HOLD_S: name -> (last value, when it grew)
        self._grew: dict[str, tuple[int, float]] = {}
        self.client = DcsClient(cfg, self.tag_map, self._on_sample, log=self._log)
        self.create_timer(1.0, self._diag_tick)
        self.client.start()
        self.get_logger().info(
            f"bridging {endpoint} ({len(self.tag_map.reads)} read tags, "
            f"{len(self.tag_map.writes)} write tags, "
            f"writes {'ENABLED' if self.write_enabled else 'disabled'})"
        )

    # ------------------------------------------------------------------ logging (any thread)
    def _log(self, level: str, msg: str) -> None:
        log = self.get_logger()
        if level == "error":
            log.error(msg, throttle_duration_sec=5.0)
        elif level in ("warning", "warn"):
            log.warning(msg)
        else:
            log.info(msg)

    # ------------------------------------------------------------------ DCS -> ROS (client thread)
    def _on_sample(self, s: Sample) -> None:
        if self._closed:
            return
        if not 0.0 <= s.stamp_s < _MAX_STAMP_S:
            # a ROS stamp holds 1970..2038 only (int32 s): a DCS clock or a glitched source timestamp
            # far off; not published (it would also hold back every later sample downstream)
            with self._lock:
                self.bad_stamps += 1
                self.last_bad_stamp = f"{s.stamp_s:.0f} s"
            return
        msg = ProcessSample()
        c.ns_to_stamp(c.seconds_to_ns(s.stamp_s), msg.header.stamp)
        v = s.values
        msg.cv.bearing_pressure_kpa = v["cv.bearing_pressure_kpa"]
        msg.cv.motor_power_kw = v["cv.motor_power_kw"]
        msg.mv.feed_tph = v["mv.feed_tph"]
        msg.mv.solids_pct = v["mv.solids_pct"]
        msg.mv.speed_rpm = v["mv.speed_rpm"]
        msg.sp.feed_sp_tph = v["sp.feed_sp_tph"]
        msg.sp.solids_sp_pct = v["sp.solids_sp_pct"]
        msg.sp.speed_sp_rpm = v["sp.speed_sp_rpm"]
        msg.limits.bearing_pressure_limit_kpa = v["limits.bearing_pressure_limit_kpa"]
        msg.limits.motor_power_limit_kw = v["limits.motor_power_limit_kw"]
        msg.expert_online = bool(v["expert_online"] == 1.0)
        msg.mill_running = bool(v["mill_running"] == 1.0)
        msg.quality = int(s.quality)
        for sub in (msg.cv, msg.mv, msg.sp, msg.limits):
            sub.header.stamp = msg.header.stamp
        self.pub.publish(msg)
        lat = (time.time() - s.stamp_s) * 1000.0
        with self._lock:
            self.published += 1
            self.latency_ms.append(lat)
            self.quality_counts[QUALITY_NAMES[s.quality]] += 1

    # ------------------------------------------------------------------ ROS -> DCS (executor)
    def _write(self, field: str, value: float) -> None:
        tag = self.tag_map.write_tag_for_field(field)
        if tag is None:
            return
        res = self.client.write(tag.name, value)
        if not res.accepted and not res.throttled:  # throttled writes are counted, not reported one by one
            self.diag.report("writes", c.WARN, f"rejected: {res.reason}", {"tag": tag.name, "value": value})

    def _disabled(self) -> bool:
        if self.write_enabled:
            return False
        with self._lock:
            self.writes_skipped_disabled += 1
            first = self.writes_skipped_disabled == 1
        if first:
            self.get_logger().info("write_enabled is false: advisory outputs are not written to the DCS")
        return True

    def _on_forecast(self, msg: Forecast) -> None:
        if self._disabled():
            return
        n = len(msg.cv)
        for tag in self.tag_map.writes:
            wf = parse_write_field(tag.field)
            if wf is None or wf.source != "forecast":
                continue
            i = wf.step if wf.step >= 0 else n + wf.step
            if not (0 <= i < n):
                self.client._reject(
                    f"forecast step {wf.step} for tag {tag.name!r}: the forecast has {n} steps"
                )
                self.diag.report(
                    "writes", c.WARN, f"rejected: forecast has no step {wf.step}", {"tag": tag.name}
                )
                continue
            self._write(tag.field, float(getattr(msg.cv[i], wf.name)))

    def _on_limits(self, msg: Limits) -> None:
        if self._disabled():
            return
        for tag in self.tag_map.writes:
            wf = parse_write_field(tag.field)
            if wf is not None and wf.source == "advisory_limits":
                self._write(tag.field, float(getattr(msg, wf.name)))

    # ------------------------------------------------------------------ diagnostics
    def latency_percentiles(self) -> tuple[float, float]:
        """(p50, p99) of the last samples' latency from the OPC UA source timestamp to the publish, ms."""
        with self._lock:
            lat = np.fromiter(self.latency_ms, float)
        if lat.size == 0:
            return math.nan, math.nan
        return float(np.percentile(lat, 50)), float(np.percentile(lat, 99))

    def _grown(self, name: str, value: int) -> bool:
        """True while counter ``name`` grew in the last :data:`_WARN_HOLD_S` seconds."""
        now = time.monotonic()
        last, when = self._grew.get(name, (0, -math.inf))
        if value > last:
            when = now
        self._grew[name] = (value, when)
        return now - when < _WARN_HOLD_S

    def _diag_tick(self) -> None:
        cl = self.client
        st = cl.stats
        asm = cl.assembler
        # timeline resets (a restarted server, a clock set back): one event status each
        total = asm.timeline_resets
        new = min(total - self._events_reported, len(cl.events))
        for reason in cl.events[len(cl.events) - new :] if new > 0 else []:
            self.diag.report("timeline", c.WARN, reason, {"timeline_resets": total})
        self._events_reported = total
        # source times far ahead: held, dropped as bad stamps or confirmed (one event status each)
        total = asm.stamp_events_total
        new = min(total - self._stamp_events_reported, len(asm.stamp_events))
        for text in asm.stamp_events[len(asm.stamp_events) - new :] if new > 0 else []:
            self.diag.report("stamps", c.WARN, text, {"values_held": asm.guard.n_held, **asm.guard.counts})
        self._stamp_events_reported = total
        silent = cl.silent_for()
        limit = cl.silence_limit_s
        if cl.state == "connected" and silent is not None and silent > limit:
            level = c.STALE
            message = f"connected, but no value change for {silent:.0f} s (silence_timeout_s {limit:g} s)"
        else:
            level = {"connected": c.OK, "refused": c.ERROR}.get(cl.state, c.WARN)
            message = f"{cl.state}" + (
                f": {st.last_error}" if cl.state != "connected" and st.last_error else ""
            )
        self.diag.set(
            "connection",
            level,
            message,
            {
                "endpoint": cl.config.endpoint,
                "state": cl.state,
                "security": f"{cl.config.security_policy}/{cl.config.security_mode}",
                "connects": st.connects,
                "reconnects": st.reconnects,
                "server_restarts": st.server_restarts,
                "seconds_since_value": "" if silent is None else f"{silent:.1f}",
                "silence_timeout_s": f"{limit:g}",
                "last_error": st.last_error,
                "warnings": "; ".join(cl.warnings),
            },
        )
        p50, p99 = self.latency_percentiles()
        with self._lock:
            qc = dict(self.quality_counts)
            published = self.published
            bad_stamps, last_bad_stamp = self.bad_stamps, self.last_bad_stamp
        bad = qc["bad"] + qc["stale"]
        late = self._grown("late_values", asm.late_values)
        resets = self._grown("timeline_resets", asm.timeline_resets)
        stamps = self._grown("bad_stamps", bad_stamps)
        ahead = self._grown("far_ahead_dropped", asm.guard.counts["dropped"])
        if level == c.STALE:
            s_level = c.STALE
        else:
            s_level = c.OK if published and bad == 0 and not (late or resets or stamps or ahead) else c.WARN
        message = f"{published} samples published, {qc['bad']} bad, {qc['stale']} stale"
        if bad_stamps:
            message += (
                f", {bad_stamps} dropped with a source timestamp outside 1970..2038 (last {last_bad_stamp})"
            )
        if asm.late_values:
            message += f", {asm.late_values} late values dropped"
        if asm.guard.counts["dropped"]:
            message += f", {asm.guard.counts['dropped']} values dropped with a source time far ahead"
        if asm.timeline_resets:
            message += f", {asm.timeline_resets} timeline reset(s)"
        self.diag.set(
            "samples",
            s_level,
            message,
            {
                "published": published,
                **{f"quality_{k}": v for k, v in qc.items()},
                "bad_values": st.bad_values,
                "stale_values": st.stale_values,
                "late_values_dropped": asm.late_values,
                "bad_stamps_dropped": bad_stamps,
                "far_ahead_values_held": asm.guard.n_held,
                "far_ahead_values_dropped": asm.guard.counts["dropped"],
                "source_time_jumps_confirmed": asm.guard.counts["confirmed"],
                "timeline_resets": asm.timeline_resets,
                "last_timeline_reset": st.last_timeline_reset,
                "latency_p50_ms": f"{p50:.1f}",
                "latency_p99_ms": f"{p99:.1f}",
            },
        )
        self.diag.set(
            "writes",
            c.WARN if st.rejected_writes or st.failed_writes else c.OK,
            f"writes {'enabled' if self.write_enabled else 'disabled'}: {st.writes} written, "
            f"{st.rejected_writes} rejected, {st.failed_writes} failed, {st.dropped_writes} dropped by the "
            "rate limit",
            {
                "write_enabled": self.write_enabled,
                "written": st.writes,
                "rejected": st.rejected_writes,
                "failed": st.failed_writes,
                "throttled": st.throttled_writes,
                "dropped_rate_limit": st.dropped_writes,
                "deferred_written": st.deferred_writes,
                "skipped_disabled": self.writes_skipped_disabled,
                "last_rejection": st.last_rejection,
            },
        )
        self.diag.publish()

    def close(self) -> None:
        """Stop the OPC UA thread (spin_node calls it before destroy_node)."""
        self._closed = True
        self.client.stop()


def main(args: list[str] | None = None) -> int:
    """``ros2 run sagtwin_ros dcs_bridge`` / console script ``dcs_bridge``."""
    return c.spin_node(DcsBridgeNode, args)
