"""The DCS tag map: which OPC UA node feeds (or receives) which message field, in which units.

A YAML file (``config/dcs_tags.yaml`` matches the DCS simulator)::

    sample_period_s: 5.0          # one sample per source-timestamp period (the DCS scan), s
    defaults: {mode: subscription, period_s: 1.0}
    tags:
      motor_power:                # the tag's name (free text, used in logs and diagnostics)
        node_id: "ns=2;s=SAG.MotorPower.PV"   # or "nsu=urn:sagtwin:dcs-sim;s=SAG.MotorPower.PV"
        field: cv.motor_power_kw  # ProcessSample field the value goes to
        scale: 1000.0             # field value = raw * scale + offset   (MW -> kW)
        offset: 0.0
        direction: read           # read (DCS -> ROS) | write (ROS -> DCS)
        mode: subscription        # read tags: subscription | poll
        period_s: 1.0             # subscription publishing interval / poll period, s
      bp_limit_advice:
        node_id: "ns=2;s=SAG.Advisory.BearingPressureLimit"
        field: advisory_limits.bearing_pressure_limit_kpa
        direction: write
        min: 5000.0               # write bounds, in the field's units (kPa): others are rejected
        max: 7500.0
        period_s: 5.0             # write tags: minimum time between two writes, s (> 0)

Read fields are the ``ProcessSample`` paths (:data:`READ_FIELDS`). Write fields are the advisory
outputs of the twin: ``forecast.cv[i].<cv>`` (step ``i`` of the forecast trajectory, ``-1`` the
end of the horizon) and ``advisory_limits.<limit>`` (:func:`parse_write_field`). Only tags with
``direction: write`` can ever be written (the whitelist), only within ``[min, max]`` and at most
once per ``period_s`` (> 0; default ``sample_period_s``, the DCS scan): of the values that come
within a period, the newest is written when it ends and the others are dropped (counted). The
``defaults``' ``mode`` and ``period_s`` apply to the read tags only (there ``period_s`` is a publishing
interval).

Every mistake raises :class:`~sagtwin_ros.errors.SagtwinError` with a one-line message that
names the file and the key (``dcs_tags.yaml: tags.motor_power.scale: expected a number``).
"""

from __future__ import annotations

import math
import os
import re
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from sagtwin_ros.errors import SagtwinError

CV_FIELDS = ("bearing_pressure_kpa", "motor_power_kw")
LIMIT_FIELDS = ("bearing_pressure_limit_kpa", "motor_power_limit_kw")
#: ProcessSample fields a read tag may feed
READ_FIELDS: tuple[str, ...] = (
    "cv.bearing_pressure_kpa",
    "cv.motor_power_kw",
    "mv.feed_tph",
    "mv.solids_pct",
    "mv.speed_rpm",
    "sp.feed_sp_tph",
    "sp.solids_sp_pct",
    "sp.speed_sp_rpm",
    "limits.bearing_pressure_limit_kpa",
    "limits.motor_power_limit_kw",
    "expert_online",
    "mill_running",
)
#: read fields that are booleans in the message (a raw value != 0 is True)
BOOL_FIELDS = ("expert_online", "mill_running")
_FORECAST_RE = re.compile(r"^forecast\.cv\[(-?\d+)\]\.(\w+)$")
_LIMITS_RE = re.compile(r"^advisory_limits\.(\w+)$")

_TAG_KEYS = {"node_id", "field", "scale", "offset", "direction", "mode", "period_s", "min", "max"}
_TOP_KEYS = {"sample_period_s", "defaults", "tags"}
_DEFAULT_KEYS = {"scale", "offset", "mode", "period_s"}


@dataclass(frozen=True)
class WriteField:
    """A parsed write field: ``source`` is ``"forecast"`` (with ``step``) or ``"advisory_limits"``."""

    source: str
    name: str
    step: int = 0


def parse_write_field(text: str) -> WriteField | None:
    """Parse ``forecast.cv[i].<cv>`` or ``advisory_limits.<limit>``; None when not a write field."""
    m = _FORECAST_RE.match(text)
    if m and m.group(2) in CV_FIELDS:
        return WriteField("forecast", m.group(2), int(m.group(1)))
    m = _LIMITS_RE.match(text)
    if m and m.group(1) in LIMIT_FIELDS:
        return WriteField("advisory_limits", m.group(1))
    return None


@dataclass(frozen=True)
class Tag:
    """One mapped OPC UA variable. ``min``/``max`` (write tags) are in the field's units."""

    name: str
    node_id: str
    field: str
    direction: str = "read"
    mode: str = "subscription"
    period_s: float = 1.0
    scale: float = 1.0
    offset: float = 0.0
    min: float | None = None
    max: float | None = None

    def to_field(self, raw: float) -> float:
        """DCS units -> message units: ``raw * scale + offset``."""
        return float(raw) * self.scale + self.offset

    def to_raw(self, value: float) -> float:
        """Message units -> DCS units (inverse of :meth:`to_field`)."""
        return (float(value) - self.offset) / self.scale

    def check_bounds(self, value: float) -> str | None:
        """None when ``value`` (message units) may be written, else the reason it may not."""
        if self.direction != "write":
            return f"tag {self.name!r} is not a write tag (direction {self.direction})"
        if not math.isfinite(value):
            return f"value {value} for tag {self.name!r} is not finite"
        assert self.min is not None and self.max is not None
        if not (self.min <= value <= self.max):
            return f"value {value:g} for tag {self.name!r} is outside [{self.min:g}, {self.max:g}]"
        return None


@dataclass(frozen=True)
class DcsTagMap:
    """The parsed tag map. ``tags`` keeps the file's order."""

    tags: dict[str, Tag]
    sample_period_s: float = 5.0
    source: str = "<tag map>"

    @property
    def reads(self) -> list[Tag]:
        return [t for t in self.tags.values() if t.direction == "read"]

    @property
    def writes(self) -> list[Tag]:
        return [t for t in self.tags.values() if t.direction == "write"]

    def write_tag_for_field(self, field: str) -> Tag | None:
        for t in self.writes:
            if t.field == field:
                return t
        return None


def _number(value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise SagtwinError(f"{where}: expected a number, got {value!r}")
    v = float(value)
    if not math.isfinite(v):
        raise SagtwinError(f"{where}: expected a finite number, got {value!r}")
    return v


def _check_node_id(text: Any, where: str) -> str:
    if not isinstance(text, str) or not text.strip():
        raise SagtwinError(f"{where}: expected a NodeId string such as 'ns=2;s=SAG.Feed.PV', got {text!r}")
    from asyncua import ua

    try:
        ua.NodeId.from_string(text.strip())
    except Exception:  # noqa: BLE001 - asyncua raises several types for a malformed NodeId
        raise SagtwinError(f"{where}: not a valid NodeId: {text!r}") from None
    return text.strip()


def parse_dcs_tag_map(data: Any, source: str = "<tag map>") -> DcsTagMap:
    """Validate a loaded YAML mapping and return the :class:`DcsTagMap`."""
    if not isinstance(data, Mapping):
        raise SagtwinError(f"{source}: expected a mapping with a 'tags' key")
    unknown = set(data) - _TOP_KEYS
    if unknown:
        raise SagtwinError(f"{source}: unknown key {sorted(unknown)[0]!r} (expected {sorted(_TOP_KEYS)})")
    period = _number(data.get("sample_period_s", 5.0), f"{source}: sample_period_s")
    if period <= 0:
        raise SagtwinError(f"{source}: sample_period_s: must be > 0, got {period:g}")
    defaults = data.get("defaults") or {}
    if not isinstance(defaults, Mapping):
        raise SagtwinError(f"{source}: defaults: expected a mapping")
    bad = set(defaults) - _DEFAULT_KEYS
    if bad:
        raise SagtwinError(
            f"{source}: defaults.{sorted(bad)[0]}: unknown key (expected {sorted(_DEFAULT_KEYS)})"
        )
    raw_tags = data.get("tags")
    if not isinstance(raw_tags, Mapping) or not raw_tags:
        raise SagtwinError(f"{source}: tags: expected a non-empty mapping of tag name -> settings")

    tags: dict[str, Tag] = {}
    read_fields: dict[str, str] = {}
    write_fields: dict[str, str] = {}
    node_ids: dict[str, str] = {}
    for name, spec in raw_tags.items():
        key = f"{source}: tags.{name}"
        if not isinstance(spec, Mapping):
            raise SagtwinError(f"{key}: expected a mapping with node_id, field, ...")
        unknown = set(spec) - _TAG_KEYS
        if unknown:
            raise SagtwinError(f"{key}.{sorted(unknown)[0]}: unknown key (expected {sorted(_TAG_KEYS)})")
        merged = {**defaults, **spec} if spec.get("direction", "read") == "read" else dict(spec)
        if "scale" in defaults and "scale" not in merged:
            merged["scale"] = defaults["scale"]
        if "offset" in defaults and "offset" not in merged:
            merged["offset"] = defaults["offset"]
        for req in ("node_id", "field"):
            if req not in merged:
                raise SagtwinError(f"{key}.{req}: missing")
        node_id = _check_node_id(merged["node_id"], f"{key}.node_id")
        direction = merged.get("direction", "read")
        if direction not in ("read", "write"):
            raise SagtwinError(f"{key}.direction: expected 'read' or 'write', got {direction!r}")
        mode = merged.get("mode", "subscription")
        if mode not in ("subscription", "poll"):
            raise SagtwinError(f"{key}.mode: expected 'subscription' or 'poll', got {mode!r}")
        field = merged["field"]
        if not isinstance(field, str):
            raise SagtwinError(f"{key}.field: expected a field path string, got {field!r}")
        scale = _number(merged.get("scale", 1.0), f"{key}.scale")
        if scale == 0.0:
            raise SagtwinError(f"{key}.scale: must not be 0")
        offset = _number(merged.get("offset", 0.0), f"{key}.offset")
        period_s = _number(merged.get("period_s", 1.0 if direction == "read" else period), f"{key}.period_s")
        if period_s <= 0:
            what = (
                "the subscription publishing interval / poll period"
                if direction == "read"
                else "the minimum time between two writes (advisory writes are rate-limited)"
            )
            raise SagtwinError(f"{key}.period_s: must be > 0 ({what}), got {period_s:g}")
        lo = hi = None
        if direction == "read":
            if field not in READ_FIELDS:
                raise SagtwinError(
                    f"{key}.field: unknown read field {field!r} (expected one of {list(READ_FIELDS)})"
                )
            if field in read_fields:
                raise SagtwinError(f"{key}.field: {field} is already fed by tag {read_fields[field]!r}")
            for b in ("min", "max"):
                if b in spec:
                    raise SagtwinError(f"{key}.{b}: bounds are for write tags only")
            read_fields[field] = str(name)
        else:
            if parse_write_field(field) is None:
                raise SagtwinError(
                    f"{key}.field: unknown write field {field!r} (expected forecast.cv[i].<cv> or "
                    f"advisory_limits.<limit>, cv in {list(CV_FIELDS)}, limit in {list(LIMIT_FIELDS)})"
                )
            if field in write_fields:
                raise SagtwinError(f"{key}.field: {field} is already written by tag {write_fields[field]!r}")
            if "mode" in spec:
                raise SagtwinError(f"{key}.mode: write tags have no mode")
            for b in ("min", "max"):
                if b not in merged:
                    raise SagtwinError(f"{key}.{b}: missing (a write tag needs bounds)")
            lo = _number(merged["min"], f"{key}.min")
            hi = _number(merged["max"], f"{key}.max")
            if lo >= hi:
                raise SagtwinError(f"{key}: min ({lo:g}) must be below max ({hi:g})")
            write_fields[field] = str(name)
        if node_id in node_ids:
            raise SagtwinError(f"{key}.node_id: {node_id} is already used by tag {node_ids[node_id]!r}")
        node_ids[node_id] = str(name)
        tags[str(name)] = Tag(
            name=str(name),
            node_id=node_id,
            field=field,
            direction=direction,
            mode=mode if direction == "read" else "write",
            period_s=period_s,
            scale=scale,
            offset=offset,
            min=lo,
            max=hi,
        )
    if not read_fields:
        raise SagtwinError(f"{source}: tags: no read tag (direction: read) is mapped")
    return DcsTagMap(tags=tags, sample_period_s=period, source=source)


def load_dcs_tag_map(path: str | os.PathLike[str]) -> DcsTagMap:
    """Load and validate a tag map YAML file."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise SagtwinError(f"{p}: cannot read the tag map: {exc.strerror}") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" (line {mark.line + 1})" if mark is not None else ""
        raise SagtwinError(f"{p}: malformed YAML{where}") from None
    return parse_dcs_tag_map(data, p.name)
