"""``sagtwin prepare``: the data set directory (train, test, pool, summary), written atomically, and
reading it back (status, qualification criteria).
"""

from __future__ import annotations

import json
import os
import re
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from sagtwin_ros.errors import SagtwinError, printable
from sagtwin_ros.files import atomic_dir
from sagtwin_ros.historian import (
    HistorianData,
    read_csv,
    write_csv,
)
from sagtwin_ros.prepare.base import (
    PROGRESS_MIN_BYTES,
)
from sagtwin_ros.prepare.config import (
    load_prepare_config,
)
from sagtwin_ros.prepare.criteria import (
    PrepareFailed,
    PrepareResult,
)
from sagtwin_ros.prepare.filter import (
    prepare_data,
    summary_text,
)

# the command


class _Stages:
    """Stage progress on stderr (a tqdm bar), or nothing."""

    def __init__(self, enabled: bool, total: int) -> None:
        self.bar = None
        if enabled:
            from tqdm import tqdm

            self.bar = tqdm(total=total, desc="prepare", unit="step", file=sys.stderr, leave=False)

    def start(self, text: str) -> None:
        if self.bar is not None:
            self.bar.set_postfix_str(text)

    def done(self) -> None:
        if self.bar is not None:
            self.bar.update(1)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def run_prepare(
    history: str | os.PathLike[str],
    out: str | os.PathLike[str],
    tags: str | os.PathLike[str] | None = None,
    config_path: str | os.PathLike[str] | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Read ``history`` (with tag map ``tags``), prepare it and write ``out/`` atomically:
    ``train.csv``, ``test.csv``, ``train_raw.csv``, ``test_raw.csv`` and ``summary.json``
    (``"status": "ok"``). Returns the summary dict; ``summary["text"]`` is the printable summary.
    ``progress`` shows stage progress on stderr for inputs of 16 MiB or more.

    When filtering leaves nothing usable (no valid instant, a single segment), ``out`` becomes a
    directory holding only ``summary.json`` with ``"status": "failed"``, the ``reason`` and every
    count, and a :class:`SagtwinError` names that file. Unreadable input (a malformed CSV, a bad tag
    map or config) raises before anything is written.

    An existing ``out`` is replaced only if it is empty or a previous prepare output (it holds
    ``summary.json``), and never when it holds an input file or the working directory.
    """
    cfg = load_prepare_config(config_path)
    out_dir = Path(out)
    _check_out(out_dir, [p for p in (history, tags, config_path) if p is not None])
    try:
        size = os.path.getsize(history)
    except OSError:
        size = 0
    stages = _Stages(progress and size >= PROGRESS_MIN_BYTES, total=3)
    try:
        stages.start(f"reading {Path(history).name} ({size / 1e6:.0f} MB)")
        ranges = {k: (v[0], v[1]) for k, v in cfg["plausible_ranges"].items()}
        data = read_csv(history, tags, ranges=ranges)
        stages.done()
        stages.start("filtering")
        try:
            result = prepare_data(data, cfg, keep_segments=1, single_segment_ok=False)
        except PrepareFailed as exc:
            summary = exc.summary
            summary["tags"] = None if tags is None else str(tags)
            summary["out"] = str(out_dir)
            summary["text"] = summary_text(summary)
            with atomic_dir(out_dir) as tmp:
                (tmp / "summary.json").write_text(_json_text(summary), encoding="utf-8")
            raise SagtwinError(f"{exc}; see {out_dir / 'summary.json'}") from None
        stages.done()
        stages.start("writing")
        summary = result.summary
        pool = training_pool(result)
        summary["pool"] = {
            "file": POOL_FILE,
            "segments": int(summary["segment_count"]) - 1,
            "instants": int(pool.n_rows),
            "hours": round(pool.n_rows * float(summary["instant_s"]) / 3600.0, 3),
        }
        summary["tags"] = None if tags is None else str(tags)
        summary["out"] = str(out_dir)
        summary["text"] = summary_text(summary)
        with atomic_dir(out_dir) as tmp:
            for name in ("train", "test"):
                for suffix, d in (("", getattr(result, name)), ("_raw", getattr(result, f"{name}_raw"))):
                    write_csv(tmp / f"{name}{suffix}.csv", d.epoch_s, d.columns)
            write_csv(tmp / POOL_FILE, pool.epoch_s, pool.columns)
            (tmp / "summary.json").write_text(_json_text(summary), encoding="utf-8")
        stages.done()
    finally:
        stages.close()
    return summary


POOL_FILE = "pool.csv"


def training_pool(result: PrepareResult) -> HistorianData:
    """Every prepared segment except the test set, in time order, as one series (``pool.csv``).

    ``result`` from :func:`prepare_data` with ``keep_segments``. The segments are cleaned as
    ``train.csv`` is (it is one of them); two segments are at least two instants apart (an invalid
    window or a gap separates them), so the time steps tell them apart.
    """
    if result.segments is None:
        raise ValueError("training_pool needs a prepare_data result with keep_segments")
    test_start = float(result.test.epoch_s[0])
    segs = sorted(
        (s for s in result.segments if float(s.epoch_s[0]) != test_start), key=lambda s: float(s.epoch_s[0])
    )
    return HistorianData(
        epoch_s=np.concatenate([s.epoch_s for s in segs]),
        columns={c: np.concatenate([s.columns[c] for s in segs]) for c in segs[0].columns},
        source=f"{result.train.source.rsplit(' [', 1)[0]} [pool]",
    )


def dataset_status(directory: str | os.PathLike[str]) -> tuple[bool, str]:
    """Whether ``directory`` is a usable ``sagtwin prepare`` output: ``(ok, reason)``.

    ``ok`` is True when its ``summary.json`` says ``"status": "ok"`` (outputs written before the
    field existed count as ok) and ``train.csv`` and ``test.csv`` exist; ``reason`` is a one-line
    message naming the directory: what it holds, or why it cannot be used (no such directory, not a
    prepare output, a failed prepare and its reason, missing files).
    """
    d = Path(directory)
    if not d.is_dir():
        return False, f"{d}: no such directory (run 'sagtwin prepare' first)"
    path = d / "summary.json"
    if not path.is_file():
        return False, f"{d}: not a 'sagtwin prepare' output (no summary.json)"
    try:
        summary = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        return False, f"{path}: unreadable ({printable(exc, 80)}); run 'sagtwin prepare' again"
    if not isinstance(summary, dict):
        return False, f"{path}: not a prepare summary; run 'sagtwin prepare' again"
    status = summary.get("status", "ok")
    if status == "failed":
        reason = printable(summary.get("reason", "no reason recorded"), 600)
        return False, f"{d}: 'sagtwin prepare' failed: {reason} (see {path})"
    if status != "ok":
        return False, f"{path}: unknown status {printable(repr(status), 40)}; run 'sagtwin prepare' again"
    missing = [name for name in ("train.csv", "test.csv") if not (d / name).is_file()]
    if missing:
        return False, f"{d}: {', '.join(missing)} missing; run 'sagtwin prepare' again"
    sizes = []
    for name in ("train", "test"):
        entry = summary.get(name)
        if isinstance(entry, dict) and isinstance(entry.get("instants"), int):
            sizes.append(f"{name} {entry['instants']:,} instants")
    return True, f"{d}: prepared data set" + (f" ({', '.join(sizes)})" if sizes else "")


def qualification(directory: str | os.PathLike[str]) -> dict[str, Any] | None:
    """The data criteria a prepared data set was made with, absolute, for the online tracker
    (:class:`sagtwin_ros.online.Qualifier`): ``feed_min_tph``, ``solids_min_pct``,
    ``running_power_min_kw`` (only when the running rule was derived from the power), ``stop_min_s``
    and ``stop_margin_after_s``, and for :class:`sagtwin_ros.online.OperatingState`
    ``feed_deficit_fraction`` (absent: not checked), ``feed_deficit_min_s``, ``upset_min_s`` and
    ``upset_margin_after_s``. None when the directory holds no such summary (older outputs)."""
    path = Path(directory) / "summary.json"
    try:
        summary = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError):
        return None
    if not isinstance(summary, dict) or not isinstance(summary.get("thresholds"), dict):
        return None
    out: dict[str, Any] = {}
    for key, th in summary["thresholds"].items():
        if isinstance(th, dict) and isinstance(th.get("value"), int | float):
            out[key] = float(th["value"])
    cfg = summary.get("config") if isinstance(summary.get("config"), dict) else {}
    keys = ("stop_min_s", "stop_margin_after_s", "feed_deficit_fraction", "feed_deficit_min_s")
    for key in (*keys, "upset_min_s", "upset_margin_after_s"):
        if isinstance(cfg.get(key), int | float) and not isinstance(cfg.get(key), bool):
            out[key] = float(cfg[key])
    return out


def require_dataset(directory: str | os.PathLike[str]) -> Path:
    """``directory`` as a Path if :func:`dataset_status` says it is usable, else raise its reason."""
    ok, reason = dataset_status(directory)
    if not ok:
        raise SagtwinError(reason)
    return Path(directory)


def _json_text(summary: Mapping[str, Any]) -> str:
    """JSON with 2-space indentation, lists of numbers on one line (segment lengths can be many).

    Only lists that ``json.dumps`` spread over lines are joined (JSON strings hold no raw newline).
    """

    def one_line(match: re.Match[str]) -> str:
        return "[" + ", ".join(v.strip() for v in match.group(1).split(",")) + "]"

    return re.sub(r"\[\n\s*([-+0-9.eE,\s]+?)\n\s*\]", one_line, json.dumps(summary, indent=2)) + "\n"


#: Files of a previous ``sagtwin prepare`` output; a directory holding ``summary.json`` is one.
OUTPUT_FILES = ("train.csv", "test.csv", "train_raw.csv", "test_raw.csv", POOL_FILE, "summary.json")


def _check_out(out: Path, inputs: list[str | os.PathLike[str]]) -> None:
    """Refuse an ``out`` that is a file, holds an input or the working directory, or that is a
    non-empty directory which is not a previous prepare output (no ``summary.json``)."""
    if not out.exists():
        return
    if not out.is_dir():
        raise SagtwinError(f"{out}: exists and is not a directory")
    real = out.resolve()
    for path in [Path.cwd(), *map(Path, inputs)]:
        inside = path.resolve()
        if inside == real or real in inside.parents:
            raise SagtwinError(
                f"{out}: refusing to replace a directory that holds {path}; choose another --out"
            )
    if any(out.iterdir()) and not (out / "summary.json").is_file():
        raise SagtwinError(
            f"{out}: exists and is not a previous prepare output (no summary.json); "
            "remove it or choose another --out"
        )
