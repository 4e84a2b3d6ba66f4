"""The byte-level parsing of a historian CSV: decoding, the header, numeric fields and validated ISO 8601
times, vectorised (one pass over the bytes per column), every problem named by line and column.
"""

from __future__ import annotations

import io
import re
import warnings
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from sagtwin_ros.errors import SagtwinError, printable
from sagtwin_ros.historian.schema import (
    ALL_COLUMNS,
    REQUIRED_COLUMNS,
    TIME,
    _shown,
)
from sagtwin_ros.historian.tag_map import (
    ExportTagMap,
)

#: Longest time field accepted, characters.
_MAX_TIME_CHARS = 64


_LOADTXT_ERROR = re.compile(r"could not convert string (.*) to float64 at row (\d+), column (\d+)")


#: Days in each month of a common year.
_MONTH_DAYS = np.array([31, 28, 31, 30, 31, 30, 31, 31, 30, 31, 30, 31], dtype=np.int64)


#: Lengths of the ISO 8601 forms accepted (without zone): date; date + HH:MM; + :SS; + .f (1-9 digits).
_ISO_LENGTHS = (10, 16, 19, *range(21, 30))


#: Rows converted at a time by :func:`iso_epoch_us`.
_ISO_CHUNK = 1 << 16


def _label(name: str, raw_names: Mapping[str, str]) -> str:
    raw = raw_names.get(name, name)
    return f"'{name}'" if raw == name else f"'{name}' (file column '{printable(raw, 40)}')"


def _read_bytes(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise SagtwinError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise SagtwinError(f"{path}: is a directory, expected a CSV file") from None
    except OSError as exc:
        raise SagtwinError(f"{path}: cannot read: {exc.strerror or exc}") from None


def _normalise_bytes(raw: bytes, src: str) -> bytes:
    """Strip a BOM, convert CR/CRLF to LF, drop double quotes and trailing blank lines."""
    if raw.startswith(b"\xef\xbb\xbf"):
        raw = raw[3:]
    if b"\r" in raw:
        raw = raw.replace(b"\r\n", b"\n").replace(b"\r", b"\n")
    if b'"' in raw:
        raw = raw.replace(b'"', b"")
    if not raw or raw.isspace():
        raise SagtwinError(f"{src}: empty file (a header row and data rows are required)")
    if b"\x00" in raw[:65536]:
        raise SagtwinError(f"{src}: binary file, expected a CSV text file")
    end = len(raw)
    while raw[end - 1] in b"\n\t ":  # cheap scan of the tail; copy only when it must change
        end -= 1
    if end != len(raw) - 1 or raw[-1] != 10:
        raw = raw[:end] + b"\n"
    return raw


def _decode(data: bytes) -> str:
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        return data.decode("latin-1")


def _isnumber(text: bytes) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _header_index(names: list[str], tagmap: ExportTagMap, src: str) -> dict[str, int]:
    """Return ``{schema name: field index}`` of the columns found in the header."""
    if names and (_isnumber(names[0].encode()) or re.match(r"^\d{4}-\d{2}-\d{2}", names[0])):
        raise SagtwinError(
            f"{src}: line 1 looks like data ({_shown(names[0])}); a header row with column names is required"
        )
    positions: dict[str, list[int]] = {}
    for i, name in enumerate(names):
        positions.setdefault(name, []).append(i)

    wanted = {TIME: tagmap.time_column} | {c: tagmap.lookup(c).column for c in ALL_COLUMNS if c != TIME}
    index: dict[str, int] = {}
    missing: list[str] = []
    for schema, rawname in wanted.items():
        found = positions.get(rawname)
        if found is None:
            required = schema in REQUIRED_COLUMNS or tagmap.is_explicit(schema)
            required = required or (schema == TIME and tagmap.time_column != TIME)
            if required:
                missing.append(schema if rawname == schema else f"{schema} (as '{printable(rawname, 40)}')")
            continue
        if len(found) > 1:
            raise SagtwinError(
                f"{src}: column '{printable(rawname, 40)}' appears {len(found)} times in the header (line 1)"
            )
        index[schema] = found[0]
    if missing:
        have = printable(", ".join(n for n in names if n), 160)
        what = "column" if len(missing) == 1 else "columns"
        hint = "" if tagmap.columns or tagmap.time_column != TIME else "; map plant names with --tags"
        raise SagtwinError(f"{src}: missing required {what} {', '.join(missing)} (header: {have}){hint}")
    return index


class _FieldBounds:
    """Byte offsets of every line and comma of the data part of a CSV (after the header)."""

    def __init__(self, arr: np.ndarray, n_fields: int, src: str) -> None:
        self.arr = arr
        self.k = n_fields
        self.nl = np.flatnonzero(arr == 10)
        n = len(self.nl)
        self.n_rows = n
        self.line_start = np.empty(n, dtype=np.int64)
        self.line_start[0] = 0
        self.line_start[1:] = self.nl[:-1] + 1
        commas = np.flatnonzero(arr == 44)
        per_line = np.diff(np.searchsorted(commas, self.nl), prepend=0)
        bad = np.flatnonzero(per_line != n_fields - 1)
        if bad.size:
            i = int(bad[0])
            if self.nl[i] == self.line_start[i]:
                raise SagtwinError(
                    f"{src}: line {i + 2} is empty; expected {n_fields} fields as in the header"
                )
            got = int(per_line[i]) + 1
            raise SagtwinError(f"{src}: line {i + 2}: expected {n_fields} fields as in the header, got {got}")
        self.commas = commas.reshape(n, n_fields - 1)

    def field(self, j: int) -> tuple[np.ndarray, np.ndarray]:
        """Return (start, end) byte offsets (end exclusive) of field ``j`` on every line."""
        start = self.line_start if j == 0 else self.commas[:, j - 1] + 1
        end = self.nl if j == self.k - 1 else self.commas[:, j]
        return start, end


def _field_text(arr: np.ndarray, ts: np.ndarray, te: np.ndarray, i: int) -> str:
    return _decode(bytes(arr[ts[i] : te[i]])).strip()


def _parse_numeric(
    raw: bytes, usecols: list[int], names: list[str], bounds: _FieldBounds, src: str
) -> np.ndarray:
    """Parse the columns ``usecols`` of the data lines as float64, blanks as NaN; shape (n, len).

    numpy's C parser (``np.loadtxt``) rejects empty fields, so blanks are first filled with
    ``nan`` by ``bytes.replace``; the field bounds tell which replacements are needed at all.
    """
    n = bounds.n_rows
    blank = []
    for j in range(bounds.k):
        start, end = bounds.field(j)
        blank.append(end == start)
    middle = any(blank[j].any() for j in range(1, bounds.k - 1))
    adjacent = any((blank[j] & blank[j + 1]).any() for j in range(1, bounds.k - 1))
    filled = raw
    for _ in range(2 if adjacent else 1 if middle else 0):  # ",,," needs two passes (no overlap)
        filled = filled.replace(b",,", b",nan,")
    if bounds.k > 1 and blank[-1].any():
        filled = filled.replace(b",\n", b",nan\n")
    if bounds.k > 1 and blank[0].any():
        filled = filled.replace(b"\n,", b"\nnan,")
    for attempt in range(2):
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", UserWarning)
                table = np.loadtxt(
                    io.BytesIO(filled),
                    delimiter=",",
                    skiprows=1,
                    usecols=usecols,
                    dtype=np.float64,
                    comments=None,
                    ndmin=2,
                    encoding="latin-1",
                    quotechar=None,
                )
            break
        except ValueError as exc:
            m = _LOADTXT_ERROR.search(str(exc))
            if m is None:
                first_line = (str(exc).splitlines() or [type(exc).__name__])[0]
                raise SagtwinError(f"{src}: malformed CSV: {printable(first_line, 120)}") from None
            text, row, col = m.group(1).strip("'\""), int(m.group(2)), int(m.group(3))
            if attempt == 0 and not text.strip():
                # whitespace-only fields are blanks too; slow path only when they occur
                filled = re.sub(rb"(?<=[,\n])[ \t]+(?=[,\n])", b"nan", filled)
                continue
            name = names[col - 1] if 0 < col <= len(names) else f"#{col}"
            raise SagtwinError(
                f"{src}: line {row + 2}, column '{printable(name, 40)}': not a number: {_shown(text)}"
            ) from None
    if table.shape[0] != n:  # cannot happen after the field-count check; guard anyway
        raise SagtwinError(f"{src}: malformed CSV: parsed {table.shape[0]} rows, expected {n}")
    return table


def _parse_iso(arr: np.ndarray, ts: np.ndarray, lens: np.ndarray, src: str, column: str) -> np.ndarray:
    """Parse ISO 8601 time fields into float64 epoch seconds UTC (vectorised, see :func:`iso_epoch_us`).

    ``arr`` holds the data bytes, ``ts`` and ``lens`` the start and length of each row's time field.
    Zones (``Z``, ``+HH:MM``, ``-HHMM``) and surrounding blanks are removed here; errors name the
    first bad line and show the field as written.
    """
    n = len(ts)
    width = int(lens.max())
    if width > _MAX_TIME_CHARS:
        i = int(np.argmax(lens > _MAX_TIME_CHARS))
        raise SagtwinError(
            f"{src}: line {i + 2}, column '{column}': time field too long ({int(lens[i])} chars)"
        )
    te = ts + lens

    def fail(i: int, problem: str | None = None) -> SagtwinError:
        text = printable(_field_text(arr, ts, te, i), 40)
        why = f": {problem}" if problem else ""
        return SagtwinError(
            f"{src}: line {i + 2}, column '{column}': cannot parse time '{text}'{why} "
            "(expected ISO 8601 UTC like 2026-01-01T00:00:05Z, or epoch seconds as in the first row)"
        )

    lens = lens.astype(np.int64)
    if (lens == width).all() and width in (19, 20) and (width == 19 or (arr[ts + 19] == ord("Z")).all()):
        # fast path: every field is YYYY-MM-DDTHH:MM:SS[Z] (what write_csv writes), read in place
        us, bad = iso_epoch_us(arr, ts, np.full(n, 19, dtype=np.int64))
        if bad.any():
            i = int(np.argmax(bad))
            raise fail(i, _iso_problem(bytes(arr[ts[i] : ts[i] + 19])))
        return us.astype(np.float64) / 1e6
    # gather each field into a fixed-width byte matrix (zero-copy windows, then one fancy index)
    padded = arr if int(ts.max()) + width <= len(arr) else np.concatenate([arr, np.zeros(width, np.uint8)])
    b = np.lib.stride_tricks.sliding_window_view(padded, width)[ts].copy()
    rows = np.arange(n)
    if not (lens == width).all():
        b[np.arange(width)[None, :] >= lens[:, None]] = 0
    if (b == 32).any() or (b == 9).any():  # surrounding blanks ("T" may also be a space)
        stripped = np.strings.strip(b.view(f"S{width}").ravel())
        b = np.zeros((n, width), dtype=np.uint8)
        b[:] = stripped.astype(f"S{width}").view(np.uint8).reshape(n, width)
        lens = np.strings.str_len(stripped).astype(np.int64)
        blank = np.flatnonzero(lens == 0)
        if blank.size:
            raise SagtwinError(f"{src}: line {int(blank[0]) + 2}, column '{column}': blank time")
    # zone: "Z" (UTC), "+HH:MM" / "-HH:MM" / "+HHMM" offsets; none means UTC
    last = b[rows, lens - 1]
    z = (last == ord("Z")) | (last == ord("z"))
    b[rows[z], lens[z] - 1] = 0
    lens = lens - z
    offset_min = np.zeros(n, dtype=np.int64)
    for size, colon in ((6, True), (5, False)):
        pos = np.maximum(lens - size, 0)
        sign = b[rows, pos]
        cand = ((sign == ord("+")) | (sign == ord("-"))) & (lens - size >= 16)
        if colon:
            cand &= b[rows, np.minimum(pos + 3, width - 1)] == ord(":")
        if not cand.any():
            continue
        r = rows[cand]
        p = pos[cand]
        dig = [
            b[r, np.minimum(p + d, width - 1)].astype(np.int64) - 48
            for d in (1, 2, 4 if colon else 3, 5 if colon else 4)
        ]
        if any(((d < 0) | (d > 9)).any() for d in dig):
            bad_row = r[np.flatnonzero(np.any([(d < 0) | (d > 9) for d in dig], axis=0))[0]]
            raise SagtwinError(f"{src}: line {int(bad_row) + 2}, column '{column}': bad UTC offset in time")
        minutes = (dig[0] * 10 + dig[1]) * 60 + dig[2] * 10 + dig[3]
        offset_min[r] = np.where(b[r, p] == ord("-"), -minutes, minutes)
        for d in range(size):
            b[r, np.minimum(p + d, width - 1)] = 0
        lens[cand] = p
    us, bad = iso_epoch_us(b.ravel(), np.arange(n, dtype=np.int64) * width, lens)
    if bad.any():
        i = int(np.argmax(bad))
        raise fail(i, _iso_problem(bytes(b[i, : lens[i]])))
    return us.astype(np.float64) / 1e6 - offset_min * 60.0


def iso_epoch_us(buf: np.ndarray, starts: np.ndarray, lens: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Convert ISO 8601 UTC times without zone to integer microseconds since 1970-01-01.

    Field ``i`` is ``buf[starts[i] : starts[i] + lens[i]]`` (``buf`` a flat uint8 array). Accepted
    forms: ``YYYY-MM-DD``, then optionally ``T`` (or ``t`` or a space) and ``HH:MM``, ``:SS`` and
    ``.f`` with 1 to 9 fraction digits (truncated to whole microseconds). Every field is validated:
    digits and separators in place, month 01-12, a day that exists in that month (leap years), hour
    00-23, minute and second 00-59.

    Integer arithmetic on the digits, vectorised: chunks of rows, one contiguous byte vector per
    character position, the calendar (days in the month, days since 1970 as in H. Hinnant's
    ``days_from_civil``) once per run of rows on the same date. numpy's datetime string parser is
    not used (the pinned numpy crashes in it on a large array holding one invalid date). Returns
    ``(microseconds int64, bad bool)``; the microseconds of bad rows are 0.
    """
    n = len(starts)
    us = np.zeros(n, dtype=np.int64)
    bad = np.ones(n, dtype=bool)
    starts = np.asarray(starts, dtype=np.int64)
    lens = np.asarray(lens, dtype=np.int64)
    for first in range(0, n, _ISO_CHUNK):  # chunks stay in the CPU cache
        last = min(first + _ISO_CHUNK, n)
        ts, ln = starts[first:last], lens[first:last]
        ok_len = np.isin(ln, _ISO_LENGTHS)
        for length in np.unique(ln[ok_len]).tolist():
            if (ln == length).all():
                us[first:last], bad[first:last] = _iso_layout(buf, ts, length)
                break
            idx = np.flatnonzero(ln == length)
            us[first + idx], bad[first + idx] = _iso_layout(buf, ts[idx], length)
    return us, bad


def _iso_layout(buf: np.ndarray, ts: np.ndarray, length: int) -> tuple[np.ndarray, np.ndarray]:
    """Fields of ``length`` characters starting at ``buf[ts]`` -> (microseconds, bad)."""
    m = len(ts)
    wrong = np.zeros(m, dtype=bool)

    def digit(i: int, top: int = 9) -> np.ndarray:
        d = buf[ts + i] - np.uint8(48)  # uint8 wraps below "0"
        wrong.__ior__(d > top)
        return d

    def pair(i: int, top: int = 9) -> np.ndarray:
        return digit(i, top).astype(np.int16) * 10 + digit(i + 1)

    def sep(i: int, *chars: int) -> None:
        c = buf[ts + i]
        ok = c == chars[0]
        for other in chars[1:]:
            ok |= c == other
        wrong.__ior__(~ok)

    year = (pair(0).astype(np.int32) * 100 + pair(2)).astype(np.int64)
    month = pair(5, top=1).astype(np.int64)
    day = pair(8, top=3).astype(np.int64)
    sep(4, 45)  # "-"
    sep(7, 45)
    second_of_day = np.zeros(m, dtype=np.int32)
    micro = np.zeros(m, dtype=np.int32)
    if length >= 16:
        sep(10, 84, 116, 32)  # "T", "t" or " "
        sep(13, 58)  # ":"
        hour = pair(11, top=2)
        wrong |= hour > 23
        second_of_day = hour.astype(np.int32) * 3600 + pair(14, top=5) * 60
    if length >= 19:
        sep(16, 58)
        second_of_day += pair(17, top=5)
    if length >= 21:
        sep(19, 46)  # "."
        for i in range(20, 26):
            micro *= 10
            if i < length:
                micro += digit(i)
        for i in range(26, length):
            digit(i)  # validated, truncated to microseconds
    # the calendar once per run of equal dates (a time series changes date once a day)
    key = (year * 16 + month) * 32 + day
    start = np.flatnonzero(np.concatenate([[True], key[1:] != key[:-1]]))
    ys, ms, ds = year[start], month[start], day[start]
    leap = (ys % 4 == 0) & ((ys % 100 != 0) | (ys % 400 == 0))
    last_day = _MONTH_DAYS[np.clip(ms - 1, 0, 11)] + ((ms == 2) & leap)
    bad_date = (ms < 1) | (ms > 12) | (ds < 1) | (ds > last_day)
    # days from the civil date (proleptic Gregorian), valid for every year 0000-9999
    y = ys - (ms <= 2)
    era = y // 400
    yoe = y - era * 400
    doy = (153 * (ms + np.where(ms > 2, -3, 9)) + 2) // 5 + ds - 1
    days = era * 146097 + yoe * 365 + yoe // 4 - yoe // 100 + doy - 719468
    counts = np.diff(np.append(start, m))
    wrong |= np.repeat(bad_date, counts)
    value = (np.repeat(days, counts) * 86400 + second_of_day) * 1_000_000 + micro
    value[wrong] = 0
    return value, wrong


def _iso_problem(field: bytes) -> str | None:
    """What is wrong with one ISO time (without zone), for the error message; None if unclear."""
    text = _decode(field.rstrip(b"\x00"))
    m = re.fullmatch(r"(\d{4})-(\d{2})-(\d{2})(?:[Tt ](\d{2}):(\d{2})(?::(\d{2})(?:\.\d{1,9})?)?)?", text)
    if m is None:
        return None
    year, month, day = int(m.group(1)), int(m.group(2)), int(m.group(3))
    hour, minute, second = (int(g) if g else 0 for g in m.group(4, 5, 6))
    if not 1 <= month <= 12:
        return f"month {month:02d} does not exist"
    leap = year % 4 == 0 and (year % 100 != 0 or year % 400 == 0)
    last = int(_MONTH_DAYS[month - 1]) + (month == 2 and leap)
    if not 1 <= day <= last:
        return f"day {day:02d} does not exist in {year:04d}-{month:02d} ({last} days)"
    if hour > 23:
        return f"hour {hour:02d} is out of range 00-23"
    if minute > 59:
        return f"minute {minute:02d} is out of range 00-59"
    if second > 59:
        return f"second {second:02d} is out of range 00-59"
    return None
