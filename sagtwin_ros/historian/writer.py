"""Writing a historian CSV: schema names, or a plant's own names and units through a tag map."""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.historian.schema import (
    ALL_COLUMNS,
    TIME,
    WRITE_FORMATS,
    iso_times,
)
from sagtwin_ros.historian.tag_map import (
    ColumnMap,
    ExportTagMap,
    load_export_tag_map,
)


def export_format(name: str, cmap: ColumnMap) -> str:
    """printf format of schema column ``name`` written in a plant's unit (``raw = (v - offset) / scale``).

    The raw value gets as many decimals as keep the schema resolution of :data:`WRITE_FORMATS`
    (``d + ceil(log10 |scale|)`` for ``%.df``), so that reading it back through the tag map gives
    the schema value within half a unit of the schema format's last digit. A flag with
    ``scale = +-1`` and an integer offset stays an integer (``%d``).
    """
    fmt = WRITE_FORMATS[name]
    if fmt == "%d":
        if abs(cmap.scale) == 1.0 and float(cmap.offset).is_integer():
            return "%d"
        return "%.6g"
    decimals = int(fmt[2:-1])
    return f"%.{max(0, decimals + math.ceil(math.log10(abs(cmap.scale)) - 1e-12))}f"


def write_csv(
    path: str | os.PathLike[str],
    epoch_s: np.ndarray,
    columns: Mapping[str, np.ndarray],
    chunk_rows: int = 100_000,
    progress: object | None = None,
    tags: str | os.PathLike[str] | Mapping[str, Any] | ExportTagMap | None = None,
) -> None:
    """Write a historian CSV atomically (a ``.part`` file renamed when complete).

    ``columns`` maps column names of :data:`ALL_COLUMNS` (any subset, in schema order when
    written) to arrays as long as ``epoch_s``. NaN is written as an empty field.
    ``progress``, if given, is called with the number of rows written so far.

    ``tags`` (a tag map, as for :func:`read_csv`), if given, writes the file as that plant's
    historian would export it: its time column name, only the schema columns the tag map names
    (each one must be in ``columns``) under the plant's column names, in the plant's units
    (``raw = (value - offset) / scale``, formats from :func:`export_format`). Reading the file
    back with ``read_csv(path, tags=<the same tag map>)`` gives the schema values to the written
    precision.
    """
    unknown = set(columns) - set(ALL_COLUMNS)
    if unknown:
        raise ValueError(f"unknown historian columns: {sorted(unknown)}")
    if tags is None:
        names = [c for c in ALL_COLUMNS if c in columns and c != TIME]
        header = [TIME, *names]
        formats = [WRITE_FORMATS[c] for c in names]
    else:
        tagmap = load_export_tag_map(tags)
        names = [c for c in ALL_COLUMNS if tagmap.is_explicit(c)]
        missing = [c for c in names if c not in columns]
        if missing:
            raise SagtwinError(f"{tagmap.source}: maps {', '.join(missing)}, which the data do not have")
        header = [tagmap.time_column, *(tagmap.columns[c].column for c in names)]
        formats = [export_format(c, tagmap.columns[c]) for c in names]
    n = len(epoch_s)
    for name in names:
        if len(columns[name]) != n:
            raise ValueError(f"column {name} has {len(columns[name])} rows, expected {n}")
    times = iso_times(epoch_s)
    row_fmt = "%s," + ",".join(formats) + "\n"
    ints = [j for j, f in enumerate(formats) if f == "%d"]
    data = np.column_stack([np.asarray(columns[c], dtype=np.float64) for c in names])
    if tags is not None:
        for j, c in enumerate(names):
            m = tagmap.columns[c]
            if not m.is_identity:
                data[:, j] = (data[:, j] - m.offset) / m.scale
    out = Path(path)
    part = out.with_name(out.name + ".part")
    try:
        with open(part, "w", encoding="utf-8", newline="") as fh:
            fh.write(",".join(header) + "\n")
            for start in range(0, n, chunk_rows):
                block = data[start : start + chunk_rows].tolist()
                stamps = times[start : start + chunk_rows].tolist()
                if ints:  # %d needs ints; the flags are 0/1 without NaN
                    for row in block:
                        for j in ints:
                            row[j] = int(row[j])
                text = "".join([row_fmt % (s, *r) for s, r in zip(stamps, block, strict=True)])
                fh.write(text.replace("nan", ""))
                if progress is not None:
                    progress(min(start + chunk_rows, n))
        os.replace(part, out)
    except BaseException:
        part.unlink(missing_ok=True)
        raise
