"""The model versions of a running twin: every accepted retrain kept durably, and which one is live.

``narx_plant`` retrains its mill model (NARX) online; a candidate that passes the gate replaces
the live model at the job's swap instant. The versions must survive a crash of the node (the
launcher respawns it and it must go on with the live version, not the initial one) and a crash at
any point of the swap must leave a consistent live model. A version store is a directory::

    <store>/live.json               the live pointer (below)
    <store>/<lineage>/v2/           narx.pt, narx.json (the NARX files), version.json
    <store>/<lineage>/v3/ ...

Version 1 is the model directory's own NARX (never copied). A *lineage* is the series of versions
of one run of the graph (``<UTC start>_<pid>``): the first process of a launch starts a new one
(:meth:`VersionStore.start_lineage`), a respawned process continues the lineage ``live.json``
names (:meth:`VersionStore.load_live`). ``live.json`` holds ``lineage``, ``version``, ``path``
(relative to the store; "" for version 1), ``sha256`` (of the version's files), ``base`` (the
model directory it descends from: path, creation time, data hash), ``job`` and ``updated_utc``.

A swap takes two durable steps:

1. :meth:`VersionStore.save` (when the candidate has passed the gate, before its swap instant):
   the files are written into a hidden temporary directory beside ``v<N>``, fsynced, and renamed
   to ``v<N>`` (:func:`sagtwin_ros.files.atomic_dir`);
2. :meth:`VersionStore.set_live` (at the swap instant, before any output of the new model is
   published): ``live.json`` is replaced atomically (written beside, fsynced, renamed, directory
   fsynced: :func:`sagtwin_ros.files.write_with`).

A crash before step 2 leaves the previous version live (``v<N>`` is an orphan; a later save of
``v<N>`` replaces it); a crash after it, the new one. :meth:`VersionStore.load_live` checks the
live version's files against their hashes and, if they are damaged (a disk fault), falls back on
the newest intact version of the lineage, then on version 1, and says so.

Fault injection (tests only): ``SAGTWIN_CRASH_AT=<step>[,<step>...]`` makes the process exit at
once (:func:`crash_point`, status :data:`CRASH_EXIT`, no clean-up: as a SIGKILL) when it reaches
that step (one of :data:`CRASH_STEPS`). With a list, the n-th process of a node in its launch
(``$SAGTWIN_LAUNCH_START``, 1 outside ``sagtwin launch``) crashes at the n-th step, so one graph
run takes a respawned ``narx_plant`` through every step in turn.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.files import atomic_dir, write_with

LIVE_FILE = "live.json"
VERSION_FILE = "version.json"
FORMAT = "sagtwin-model-versions"
CRASH_ENV = "SAGTWIN_CRASH_AT"
CRASH_EXIT = 86  #: exit status of :func:`crash_point`
#: The steps of a retrain-and-swap at which :func:`crash_point` can end the process, in order.
CRASH_STEPS = (
    "version_files",  # the version's files are written in the temporary directory, not renamed
    "version_saved",  # v<N> is in place, live.json not rewritten
    "live_written",  # live.json.part is written, not renamed
    "live_saved",  # live.json names v<N>; the node has not swapped nor published yet
    "swap_applied",  # narx_plant swapped the model in memory; the swap instant is not published
    "swap_published",  # the swap instant's outputs and the RetrainEvent are published
)
_VERSION_DIR = re.compile(r"^v(\d+)$")


def crash_point(step: str) -> None:
    """Fault injection for the tests: exit the process at once (no clean-up, like SIGKILL) if this
    process's step of ``$SAGTWIN_CRASH_AT`` is ``step`` (see the module docstring)."""
    steps = [s.strip() for s in os.environ.get(CRASH_ENV, "").split(",")]
    if len(steps) == 1 and not steps[0]:
        return
    try:
        start = max(1, int(os.environ.get("SAGTWIN_LAUNCH_START", "1")))
    except ValueError:
        start = 1
    if start <= len(steps) and steps[start - 1] == step:
        print(f"crash_point: {CRASH_ENV} step {step!r}: exiting", flush=True)
        os._exit(CRASH_EXIT)


def _sha256(paths: list[Path]) -> str:
    h = hashlib.sha256()
    for p in paths:
        h.update(p.name.encode("utf-8") + b"\0")
        h.update(p.read_bytes())
    return h.hexdigest()


def _utc() -> str:
    return datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ")


def base_identity(tm: Any) -> dict[str, str]:
    """What identifies the model directory a lineage descends from."""
    meta = tm.metadata
    return {
        "model_dir": str(Path(tm.path).resolve()),
        "created_utc": str(meta.get("created_utc", "")),
        "data_sha256": str(meta.get("training", {}).get("data_sha256", "")),
    }


@dataclass
class LiveModel:
    """What :meth:`VersionStore.load_live` found: the NARX in service and where it came from."""

    narx: Any
    version: int
    lineage: str
    job: int
    note: str
    """What happened, one line (for the node's diagnostics), e.g. a fallback."""


class VersionStore:
    """A directory of model versions with an atomic live pointer (see the module docstring).

    Args:
        root: the store directory (created when needed).
        tm: the loaded model directory (:class:`sagtwin_ros.twin.model_dir.TwinModel`): its NARX is
            version 1 and its identity the lineage's base.
    """

    def __init__(self, root: str | os.PathLike[str], tm: Any) -> None:
        self.root = Path(root)
        self.tm = tm
        self.base = base_identity(tm)
        self.lineage = ""
        try:
            self.root.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise SagtwinError(
                f"{self.root}: cannot create the model version store: {exc.strerror}"
            ) from None

    @property
    def live_path(self) -> Path:
        return self.root / LIVE_FILE

    # ---- reading --------------------------------------------------------------------------------
    def read_live(self) -> dict[str, Any] | None:
        """The live pointer, or None if there is none or it is unreadable."""
        try:
            d = json.loads(self.live_path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError):
            return None
        return d if isinstance(d, dict) and d.get("format") == FORMAT else None

    def versions(self, lineage: str) -> list[int]:
        """The version numbers kept in ``lineage`` (complete directories only), ascending."""
        d = self.root / lineage
        if not lineage or not d.is_dir():
            return []
        out = []
        for p in d.iterdir():
            m = _VERSION_DIR.match(p.name)
            if m and p.is_dir() and (p / VERSION_FILE).is_file():
                out.append(int(m.group(1)))
        return sorted(out)

    def _load_version(self, lineage: str, version: int) -> tuple[Any, dict[str, Any]]:
        """The NARX of one kept version, checked against its recorded hash (SagtwinError if not)."""
        from sagtwin_ros.twin.narx import META_FILE, WEIGHTS_FILE, NarxModel

        d = self.root / lineage / f"v{version}"
        try:
            info = json.loads((d / VERSION_FILE).read_text(encoding="utf-8"))
            files = [d / WEIGHTS_FILE, d / META_FILE]
            digest = _sha256(files)
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise SagtwinError(f"{d}: unreadable version ({exc})") from None
        if not isinstance(info, dict) or info.get("sha256") != digest:
            raise SagtwinError(f"{d}: the files do not match their recorded hash (damaged)")
        return NarxModel.load(d), info

    def load_live(self) -> LiveModel:
        """The live version of the store for this model directory (see the module docstring).

        Continues the lineage ``live.json`` names; a pointer to another model directory, a missing
        or unreadable pointer give version 1 of a new lineage. Never raises for a damaged store:
        what was done is in ``note``.
        """
        live = self.read_live()
        if live is None:
            self.start_lineage()
            return LiveModel(self.tm.narx, 1, self.lineage, 0, "no live model version stored: version 1")
        if live.get("base") != self.base:
            self.start_lineage()
            return LiveModel(
                self.tm.narx,
                1,
                self.lineage,
                0,
                "the stored live version descends from another model "
                f"({(live.get('base') or {}).get('model_dir')}): version 1 of this one",
            )
        self.lineage = str(live.get("lineage", ""))
        want = int(live.get("version", 1) or 1)
        if want <= 1:
            return LiveModel(self.tm.narx, 1, self.lineage, 0, "live model version 1 (the model directory's)")
        problems = []
        for v in [want] + [v for v in reversed(self.versions(self.lineage)) if v < want]:
            try:
                narx, info = self._load_version(self.lineage, v)
            except SagtwinError as exc:
                problems.append(str(exc))
                continue
            note = f"live model version {v} reloaded ({self.root / self.lineage / f'v{v}'})"
            if v != want:
                note = f"live version {want} is damaged ({'; '.join(problems)}): fell back on version {v}"
                self.set_live(v, int(info.get("job", 0)))
            return LiveModel(narx, v, self.lineage, int(info.get("job", 0)), note)
        self.set_live(1, 0)
        return LiveModel(
            self.tm.narx,
            1,
            self.lineage,
            0,
            f"no intact version ({'; '.join(problems)}): fell back on version 1",
        )

    # ---- writing --------------------------------------------------------------------------------
    def start_lineage(self) -> str:
        """Begin a new lineage whose live version is 1 (the model directory's NARX)."""
        base = f"{datetime.now(UTC).strftime('%Y%m%dT%H%M%SZ')}_{os.getpid()}"
        name, n = base, 1
        while (self.root / name).exists() or name == self.lineage:
            n += 1
            name = f"{base}_{n}"
        self.lineage = name
        self.set_live(1, 0)
        return self.lineage

    def save(self, version: int, narx: Any, job: int = 0, info: dict[str, Any] | None = None) -> Path:
        """Step 1 of a swap: keep ``narx`` durably as ``v<version>`` of the lineage (not live yet)."""
        from sagtwin_ros.twin.narx import META_FILE, WEIGHTS_FILE

        if not self.lineage:
            raise SagtwinError("version store: no lineage (call load_live or start_lineage first)")
        if version < 2:
            raise SagtwinError(f"version store: version {version} < 2 (version 1 is the model directory's)")
        out = self.root / self.lineage / f"v{int(version)}"
        try:
            with atomic_dir(out) as tmp:
                narx.save(tmp)
                meta = {
                    "version": int(version),
                    "job": int(job),
                    "saved_utc": _utc(),
                    "sha256": _sha256([tmp / WEIGHTS_FILE, tmp / META_FILE]),
                    **(info or {}),
                }
                (tmp / VERSION_FILE).write_text(json.dumps(meta, indent=1, default=str), encoding="utf-8")
                crash_point("version_files")
        except OSError as exc:
            raise SagtwinError(f"{out}: cannot keep the model version: {exc.strerror or exc}") from None
        crash_point("version_saved")
        return out

    def set_live(self, version: int, job: int = 0) -> None:
        """Step 2 of a swap: make ``version`` (1, or one kept by :meth:`save`) the live one."""
        if version >= 2 and not (self.root / self.lineage / f"v{int(version)}" / VERSION_FILE).is_file():
            raise SagtwinError(f"version store: v{version} of {self.lineage} is not kept")
        data = {
            "format": FORMAT,
            "lineage": self.lineage,
            "version": int(version),
            "path": f"{self.lineage}/v{int(version)}" if version >= 2 else "",
            "job": int(job),
            "base": self.base,
            "updated_utc": _utc(),
        }
        text = json.dumps(data, indent=1).encode("utf-8")

        def fill(fh: Any) -> None:
            fh.write(text)
            fh.flush()
            crash_point("live_written")

        write_with(self.live_path, fill)
        crash_point("live_saved")

    def prune_temporaries(self) -> int:
        """Remove what a crash in the middle of :meth:`save` left (hidden temporary directories);
        returns how many."""
        n = 0
        d = self.root / self.lineage if self.lineage else None
        if d is None or not d.is_dir():
            return 0
        for p in d.iterdir():
            if p.name.startswith(".v") and p.name.endswith((".tmp", ".old")) and p.is_dir():
                shutil.rmtree(p, ignore_errors=True)
                n += 1
        return n
