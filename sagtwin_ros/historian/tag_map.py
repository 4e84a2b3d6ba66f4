"""The tag map of a historian export (``--tags FILE``): the plant's column names and units onto the
schema (``config/tags_example.yaml``).
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from sagtwin_ros.config import keys_text, number
from sagtwin_ros.errors import SagtwinError, printable
from sagtwin_ros.historian.schema import (
    ALL_COLUMNS,
    TIME,
    _shown,
)


@dataclass(frozen=True)
class ColumnMap:
    """Where one schema column comes from: ``value_schema = raw * scale + offset``.

    ``column`` is the plant's column name in the CSV header; ``scale`` and ``offset`` convert the
    plant's unit to the schema unit (e.g. ``scale: 6.894757`` for psi -> kPa).
    """

    column: str
    scale: float = 1.0
    offset: float = 0.0

    @property
    def is_identity(self) -> bool:
        """True when no unit conversion is applied."""
        return self.scale == 1.0 and self.offset == 0.0


@dataclass(frozen=True)
class ExportTagMap:
    """Mapping from the schema onto a plant's CSV columns (see ``config/tags_example.yaml``).

    ``columns`` holds only the explicitly mapped schema columns; :meth:`lookup` falls back to the
    schema name itself (identity) for the others.
    """

    time_column: str = TIME
    columns: Mapping[str, ColumnMap] = field(default_factory=dict)
    source: str = "<default: schema names>"

    def lookup(self, name: str) -> ColumnMap:
        """Return the mapping of schema column ``name`` (identity when not mapped)."""
        return self.columns.get(name) or ColumnMap(name)

    def is_explicit(self, name: str) -> bool:
        """True when the tag map names schema column ``name`` explicitly."""
        return name in self.columns


def export_tag_map_from_mapping(data: Mapping[str, Any], source: str = "<tag map>") -> ExportTagMap:
    """Validate a tag-map mapping (the parsed YAML) and return a :class:`ExportTagMap`.

    Raises :class:`SagtwinError` naming ``source`` and the offending key on unknown keys, unknown
    schema columns, a missing or empty ``column``, or a non-numeric / zero ``scale`` or ``offset``.
    """
    if not isinstance(data, Mapping):
        raise SagtwinError(
            f"{source}: expected a mapping with 'time' and 'columns', got {type(data).__name__}"
        )
    unknown = set(data) - {"time", "columns"}
    if unknown:
        raise SagtwinError(f"{source}: unknown top-level key(s) {keys_text(unknown)}; expected time, columns")
    time_column = TIME
    if data.get("time") is not None:
        entry = data["time"]
        if not isinstance(entry, Mapping):
            raise SagtwinError(
                f"{source}: time: expected a mapping like {{column: Timestamp}}, got {_shown(entry)}"
            )
        extra = set(entry) - {"column"}
        if extra:
            raise SagtwinError(f"{source}: time: unknown key(s) {keys_text(extra)}; only 'column'")
        time_column = _column_name(entry, f"{source}: time")
    columns: dict[str, ColumnMap] = {}
    raw_columns = data.get("columns")
    if raw_columns is None:
        raw_columns = {}
    if not isinstance(raw_columns, Mapping):
        raise SagtwinError(f"{source}: columns: expected a mapping of schema column -> {{column, scale}}")
    known = [c for c in ALL_COLUMNS if c != TIME]
    for name, entry in raw_columns.items():
        where = f"{source}: columns.{printable(name, 40)}"
        if name not in known:
            if name == TIME:
                raise SagtwinError(f"{where}: map the time column under the top-level 'time' key")
            raise SagtwinError(f"{where}: unknown schema column; known: {', '.join(known)}")
        if not isinstance(entry, Mapping):
            raise SagtwinError(
                f"{where}: expected a mapping like {{column: NAME, scale: 1.0}}, got {_shown(entry)}"
            )
        extra = set(entry) - {"column", "scale", "offset"}
        if extra:
            raise SagtwinError(f"{where}: unknown key(s) {keys_text(extra)}; expected column, scale, offset")
        scale = number(entry.get("scale", 1.0), f"{where}.scale")
        if scale == 0.0:
            raise SagtwinError(f"{where}.scale: must not be zero")
        offset = number(entry.get("offset", 0.0), f"{where}.offset")
        columns[name] = ColumnMap(_column_name(entry, where), scale, offset)
    return ExportTagMap(time_column=time_column, columns=columns, source=source)


def _column_name(entry: Mapping[str, Any], where: str) -> str:
    if "column" not in entry:
        raise SagtwinError(f"{where}: missing key 'column' (the plant's column name)")
    name = entry["column"]
    if isinstance(name, bool) or not isinstance(name, (str, int)) or not str(name).strip():
        raise SagtwinError(f"{where}.column: expected a column name, got {_shown(name)}")
    return str(name).strip()


def load_export_tag_map(
    tags: str | os.PathLike[str] | Mapping[str, Any] | ExportTagMap | None,
) -> ExportTagMap:
    """Return the tag map from a YAML file, an already parsed mapping, a :class:`ExportTagMap` or ``None``.

    ``None`` is the identity map (schema names, schema units).
    """
    if tags is None:
        return ExportTagMap()
    if isinstance(tags, ExportTagMap):
        return tags
    if isinstance(tags, Mapping):
        return export_tag_map_from_mapping(tags)
    from sagtwin_ros.config import load_yaml

    return export_tag_map_from_mapping(load_yaml(tags), str(tags))
