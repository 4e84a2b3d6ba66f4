"""Atomic output files: a reader never sees a half-written report that looks complete."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any


def write_text_atomic(path: str | os.PathLike[str], text: str) -> Path:
    """Write ``text`` to ``path.part`` and rename it into place (creating the parent directory)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    part = p.with_name(p.name + ".part")
    part.write_text(text)
    os.replace(part, p)
    return p


def write_json_atomic(path: str | os.PathLike[str], obj: Any, *, sort_keys: bool = False) -> Path:
    """``obj`` as indented JSON (numpy scalars as floats), written atomically."""
    return write_text_atomic(path, json.dumps(obj, indent=2, sort_keys=sort_keys, default=float))
