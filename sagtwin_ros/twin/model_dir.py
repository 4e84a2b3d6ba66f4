"""The twin's model directory: everything a forecast needs, with metadata, written atomically.

Layout::

    MODELDIR/
      metadata.json        format, versions, training window, data hash, orders, fit metrics
      expert.yaml          the rule base the twin's expert model runs (copied at identify time)
      regulatory.json      the regulatory state-space model (Eq. 2/4)
      narx/                the mill model: narx.pt (tensors only, loaded with weights_only) + narx.json
      arx.json             the linear ARX peer (same lags), for the evaluation's baselines
      order_selection.json the tables of orders tried, with their fits

A directory from another format version, with missing files, or with a tampered rule base gives
a one-line :class:`~sagtwin_ros.errors.SagtwinError`.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sagtwin_ros import __version__
from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.expert import ExpertSystem
from sagtwin_ros.twin.arx import ArxModel
from sagtwin_ros.twin.dataset import file_sha256
from sagtwin_ros.twin.narx import NarxModel
from sagtwin_ros.twin.regulatory import RegulatoryModel

FORMAT = "sagtwin-model"
FORMAT_VERSION = 1


@dataclass
class TwinModel:
    """A loaded model directory."""

    path: Path
    metadata: dict[str, Any]
    expert: ExpertSystem
    regulatory: RegulatoryModel
    narx: NarxModel
    arx: ArxModel | None


def save_model(
    out: str | os.PathLike[str],
    expert_path: str | os.PathLike[str],
    regulatory: RegulatoryModel,
    narx: NarxModel,
    arx: ArxModel | None,
    metadata: dict[str, Any],
    order_tables: dict[str, Any],
) -> Path:
    """Write a model directory atomically (built beside ``out``, then renamed into place).

    An existing ``out`` is replaced only if it is empty or is a model directory itself.
    """
    dest = Path(out)
    if dest.exists():
        if not dest.is_dir():
            raise SagtwinError(f"{dest}: exists and is not a directory")
        if any(dest.iterdir()) and not (dest / "metadata.json").is_file():
            raise SagtwinError(f"{dest}: exists and is not a model directory; refusing to replace it")
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{dest.name}.", dir=dest.parent))
    try:
        shutil.copyfile(expert_path, tmp / "expert.yaml")
        (tmp / "regulatory.json").write_text(json.dumps(regulatory.to_dict(), indent=1))
        narx.save(tmp / "narx")
        if arx is not None:
            arx.save(tmp / "arx.json")
        (tmp / "order_selection.json").write_text(json.dumps(order_tables, indent=1, default=float))
        meta = {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "sagtwin_version": __version__,
            "expert_sha256": file_sha256(tmp / "expert.yaml"),
            **metadata,
        }
        (tmp / "metadata.json").write_text(json.dumps(meta, indent=2, sort_keys=True, default=float))
        if dest.exists():
            old = dest.with_name(f".{dest.name}.old")
            shutil.rmtree(old, ignore_errors=True)
            os.replace(dest, old)
            os.replace(tmp, dest)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, dest)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return dest


def load_model(path: str | os.PathLike[str]) -> TwinModel:
    """Load and validate a model directory."""
    d = Path(path)
    meta_p = d / "metadata.json"
    if not d.is_dir():
        raise SagtwinError(f"{d}: no such model directory (run 'sagtwin identify' first)")
    if not meta_p.is_file():
        raise SagtwinError(f"{d}: not a model directory (metadata.json missing)")
    try:
        meta = json.loads(meta_p.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise SagtwinError(f"{meta_p}: corrupt metadata ({exc})") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise SagtwinError(f"{meta_p}: not a sagtwin model (format {meta.get('format')!r})")
    if meta.get("format_version") != FORMAT_VERSION:
        raise SagtwinError(
            f"{d}: model format version {meta.get('format_version')!r} is not supported "
            f"(this sagtwin {__version__} reads version {FORMAT_VERSION}); re-run 'sagtwin identify'"
        )
    for name in ("expert.yaml", "regulatory.json", "narx"):
        if not (d / name).exists():
            raise SagtwinError(f"{d}: model directory is incomplete ({name} missing)")
    if file_sha256(d / "expert.yaml") != meta.get("expert_sha256"):
        raise SagtwinError(
            f"{d / 'expert.yaml'}: does not match the hash in metadata.json (edited or corrupt)"
        )
    expert = ExpertSystem.from_yaml(d / "expert.yaml")
    try:
        reg_dict = json.loads((d / "regulatory.json").read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise SagtwinError(f"{d / 'regulatory.json'}: corrupt ({exc})") from None
    regulatory = RegulatoryModel.from_dict(reg_dict)
    narx = NarxModel.load(d / "narx")
    arx = ArxModel.load(d / "arx.json") if (d / "arx.json").exists() else None
    return TwinModel(path=d, metadata=meta, expert=expert, regulatory=regulatory, narx=narx, arx=arx)
