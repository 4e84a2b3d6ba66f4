"""Atomic, durable output files and directories: a reader never sees a half-written output that
looks complete, and a crash or a power loss leaves either the old file or the new one.

Every writer builds the output beside its destination (``NAME.part`` for a file, a hidden
temporary directory for a directory), flushes it to disk (``fsync``), renames it into place and
flushes the parent directory, so the rename itself survives a power loss. A failure at any point
removes the partial output and leaves an existing destination untouched. A destination that is a
directory where a file is expected (or the reverse) is a one-line :class:`SagtwinError`.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import tempfile
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from sagtwin_ros.errors import SagtwinError


def fsync_dir(path: str | os.PathLike[str]) -> None:
    """Flush a directory's entries (a rename into it) to disk; a no-op where not supported."""
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def check_file_target(path: str | os.PathLike[str], what: str = "output") -> Path:
    """Refuse, before any work is done, a file output whose path is an existing directory or whose
    parent is an existing file. Returns the path."""
    p = Path(path)
    if p.is_dir():
        raise SagtwinError(f"{p}: is a directory; the {what} is a file, give a file name")
    for parent in p.parents:
        if parent.exists():
            if not parent.is_dir():
                raise SagtwinError(f"{p}: {parent} is a file, not a directory")
            break
    return p


def write_bytes_atomic(path: str | os.PathLike[str], data: bytes, mode: int | None = None) -> Path:
    """Write ``data`` to ``path`` atomically and durably (see the module docstring). ``mode``
    (e.g. ``0o600`` for a private key) is the file's permission bits from its creation on, so a
    secret is never readable by others, not even while it is written."""
    return write_with(path, lambda fh: fh.write(data), perm=mode)


def write_text_atomic(path: str | os.PathLike[str], text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically and durably (creating the parent directory)."""
    return write_bytes_atomic(path, text.encode("utf-8"))


def write_json_atomic(path: str | os.PathLike[str], obj: Any, *, sort_keys: bool = False) -> Path:
    """``obj`` as indented JSON (numpy scalars as floats), written atomically."""
    return write_text_atomic(path, json.dumps(obj, indent=2, sort_keys=sort_keys, default=float))


def write_with(
    path: str | os.PathLike[str], fill: Callable[[Any], Any], *, mode: str = "wb", perm: int | None = None
) -> Path:
    """Open ``path.part``, let ``fill(fh)`` write it, then fsync and rename it into place.

    ``perm``: permission bits of the new file (default: 0o666 minus the umask). On any exception
    (including KeyboardInterrupt) the ``.part`` file is removed and the exception propagates; an
    existing ``path`` is left as it was.
    """
    p = check_file_target(path)
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise SagtwinError(f"{p.parent}: cannot create the directory: {exc.strerror or exc}") from None
    part = p.with_name(p.name + ".part")
    try:
        part.unlink(missing_ok=True)  # a stale part of a killed writer: never reuse its permissions
        fd = os.open(part, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666 if perm is None else perm)
        if perm is not None:
            os.fchmod(fd, perm)  # exact bits, whatever the umask
        with os.fdopen(fd, mode) as fh:
            fill(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(part, p)
    except BaseException as exc:
        part.unlink(missing_ok=True)
        if isinstance(exc, OSError) and not isinstance(exc, SagtwinError):
            raise SagtwinError(f"{p}: cannot write: {exc.strerror or exc}") from None
        raise
    fsync_dir(p.parent)
    return p


def fsync_tree(root: str | os.PathLike[str]) -> None:
    """fsync every file and directory under ``root`` (before renaming a built directory into place)."""
    for dirpath, _dirs, files in os.walk(root):
        for name in files:
            fp = os.path.join(dirpath, name)
            try:
                fd = os.open(fp, os.O_RDONLY)
            except OSError:
                continue
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        fsync_dir(dirpath)


@contextmanager
def atomic_dir(out: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a fresh temporary directory beside ``out``; on success it replaces ``out`` durably.

    On any error the temporary directory is removed and an existing ``out`` is left untouched.
    The caller decides beforehand whether ``out`` may be replaced at all.
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise SagtwinError(f"{out}: exists and is not a directory")
    parent = out.absolute().parent
    parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".tmp", dir=parent))
    old: Path | None = None
    try:
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o777 & ~umask)
        yield tmp
        fsync_tree(tmp)
        if out.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".old", dir=parent))
            os.rmdir(old)
            os.rename(out, old)
        os.rename(tmp, out)
        fsync_dir(parent)
    except BaseException:
        if old is not None and old.exists() and not out.exists():
            os.rename(old, out)
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def json_safe(v: Any) -> Any:
    """``v`` with non-finite floats as None and numpy scalars as Python numbers (for strict JSON)."""
    if isinstance(v, Mapping):
        return {str(k): json_safe(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [json_safe(x) for x in v]
    if isinstance(v, np.ndarray):
        return json_safe(v.tolist())
    if isinstance(v, bool | np.bool_):
        return bool(v)
    if isinstance(v, int | np.integer):
        return int(v)
    if isinstance(v, float | np.floating):
        return float(v) if math.isfinite(v) else None
    return v
