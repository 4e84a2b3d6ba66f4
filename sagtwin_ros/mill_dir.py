"""A mill directory: one plant's configuration and work products, so no command needs a hand edit.

``sagtwin onboard`` writes it from a historian export and a tag map; every later command accepts
``--mill DIR`` and takes its inputs and outputs from it (an explicit option always wins)::

    DIR/
      mill.yaml        index: name, the export it was derived from, closed loop available or why not
      tags.yaml        the tag map of the plant's historian export (names and units -> the schema)
      prepare.yaml     the filter of ``sagtwin prepare`` (thresholds derived from the data)
      twin.yaml        identification and forecast settings of ``sagtwin identify``
      detector.yaml    the disturbance detectors of ``sagtwin calibrate`` / tracking
      expert.yaml      the twin's expert model (absent: no expert model, the closed loop is refused)
      onboard.json     what onboard derived and why, and what the user should confirm
      dataset/         ``sagtwin prepare`` output          (default --out / --dataset)
      model/           ``sagtwin identify`` output         (default --out / --model)
      evaluation.json, plots/   ``sagtwin evaluate`` output

Only ``mill.yaml`` is required; a missing file falls back to the shipped default of that config.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sagtwin_ros.config import load_yaml
from sagtwin_ros.errors import SagtwinError

FORMAT = "sagtwin-mill"
FORMAT_VERSION = 1
INDEX = "mill.yaml"

#: The configuration files a mill directory may hold, by role.
CONFIG_FILES: dict[str, str] = {
    "tags": "tags.yaml",
    "prepare": "prepare.yaml",
    "twin": "twin.yaml",
    "detector": "detector.yaml",
    "expert": "expert.yaml",
}
#: Work products, by role (paths inside the mill directory).
PRODUCTS: dict[str, str] = {
    "dataset": "dataset",
    "model": "model",
    "evaluation": "evaluation.json",
    "plots": "plots",
    "calibration": "calibration.json",
}


@dataclass(frozen=True)
class MillDir:
    """A loaded mill directory (see the module docstring)."""

    path: Path
    meta: dict[str, Any]

    @property
    def name(self) -> str:
        """The mill's name (``mill.yaml: name``, else the directory name)."""
        return str(self.meta.get("name") or self.path.name)

    def config(self, role: str) -> Path | None:
        """The mill's config file of ``role`` (a key of :data:`CONFIG_FILES`), or None if absent."""
        p = self.path / CONFIG_FILES[role]
        return p if p.is_file() else None

    def product(self, role: str) -> Path:
        """Where the work product ``role`` (a key of :data:`PRODUCTS`) lives."""
        return self.path / PRODUCTS[role]

    @property
    def history(self) -> Path | None:
        """The historian export the mill was onboarded from (``mill.yaml: source.history``)."""
        src = self.meta.get("source") or {}
        h = src.get("history") if isinstance(src, dict) else None
        if not h:
            return None
        p = Path(str(h))
        return p if p.is_absolute() else (self.path / p)

    @property
    def closed_loop(self) -> tuple[bool, str]:
        """``(available, reason)``: whether the closed-loop twin can be built for this mill."""
        cl = self.meta.get("closed_loop") or {}
        if not isinstance(cl, dict):
            return True, ""
        return bool(cl.get("available", True)), str(cl.get("reason", ""))


def load_mill(path: str | os.PathLike[str]) -> MillDir:
    """Load and check a mill directory; one-line errors for a missing or foreign directory."""
    d = Path(path)
    if not d.is_dir():
        raise SagtwinError(f"{d}: no such mill directory (create it with 'sagtwin onboard')")
    index = d / INDEX
    if not index.is_file():
        raise SagtwinError(f"{d}: not a mill directory ({INDEX} missing; create it with 'sagtwin onboard')")
    meta = load_yaml(index)
    if meta.get("format") != FORMAT:
        raise SagtwinError(f"{index}: not a sagtwin mill index (format {meta.get('format')!r})")
    if meta.get("format_version") != FORMAT_VERSION:
        raise SagtwinError(
            f"{index}: mill format version {meta.get('format_version')!r} is not supported "
            f"(this sagtwin reads version {FORMAT_VERSION}); re-run 'sagtwin onboard'"
        )
    return MillDir(path=d, meta=meta)
