"""Simulated plants: one directory per mill, loaded by :func:`load_plant`.

A plant directory (``config/plants/<name>/`` for the shipped ones, or any directory) holds::

    plant.yaml     the simulation: mill, nominal point, DCS loops, operator, events, sensors, and
                   ``controller``, the plant's supervisory control (see below)
    export.yaml    a tag map (historian.load_export_tag_map format): the plant historian's own column
                   names and units; the schema columns it maps are exactly those it logs
    expert.yaml    (optional) the plant's own expert rule base, when ``controller`` names it

``controller`` in ``plant.yaml``::

    controller: {kind: expert, rules: ../../expert.yaml}   # a fuzzy expert system (expert.py)
    controller: {kind: pi_load, kc: ..., ti_s: ...}        # a PI load loop (dcs.LoadController)

``rules`` is relative to the plant directory (also when ``--plant-config`` replaces its
``plant.yaml`` with a file elsewhere, so that a copy of a plant's file keeps its rule base). A
``plant.yaml`` without ``controller`` (a copy of an older default config) runs the default rule base
``config/expert.yaml``; the summary of ``sagtwin simulate`` names the controller it ran.

Every caller that simulates a plant (``sagtwin simulate``, ``soak``, the physics scenarios,
``dcs-sim``, the measurement sources, tests, benchmarks) goes through :func:`load_plant`.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from sagtwin_ros.config import config_dir, default_config_path, load_yaml
from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.expert import ExpertSystem
from sagtwin_ros.plant.dcs import LoadController

if TYPE_CHECKING:
    from sagtwin_ros.historian import ExportTagMap
    from sagtwin_ros.plant.critical import CriticalLimits
    from sagtwin_ros.plant.disturbances import Disturbances
    from sagtwin_ros.plant.simulate import LimitsHook, SimulationResult

#: The plant simulated when none is named: the reference (default) mill.
DEFAULT_PLANT = "reference"
#: Sub-directory of the config directory that holds the shipped plants.
PLANTS_SUBDIR = "plants"
PLANT_FILE = "plant.yaml"
EXPORT_FILE = "export.yaml"
CONTROLLER_KINDS: tuple[str, ...] = ("expert", "pi_load")


@dataclass(frozen=True)
class PlantSpec:
    """A simulated plant, ready to run.

    Attributes:
        name: the directory's name (``reference``, ``pilot``, ``large`` for the shipped ones).
        directory: the plant directory.
        config_path: the ``plant.yaml`` that was loaded (``directory / plant.yaml`` unless
            overridden).
        cfg: its parsed content (a fresh dict per :func:`load_plant` call: callers may edit it,
            e.g. switch events off, before :meth:`simulate`).
        controller: the supervisory control: an :class:`ExpertSystem` or a
            :class:`LoadController`.
        controller_source: one line saying which controller runs (e.g. the rule-base file).
        export_tags: the plant historian's tag map (``export.yaml``), or None when absent.
    """

    name: str
    directory: Path
    config_path: Path
    cfg: dict[str, Any]
    controller: ExpertSystem | LoadController
    controller_source: str
    export_tags: Path | None

    @property
    def expert(self) -> ExpertSystem | None:
        """The plant's expert system, or None when its control is not an expert."""
        return self.controller if isinstance(self.controller, ExpertSystem) else None

    def export_tag_map(self) -> ExportTagMap:
        """The tag map of the plant's historian export (a one-line error when there is none)."""
        from sagtwin_ros.historian import load_export_tag_map

        if self.export_tags is None:
            raise SagtwinError(f"{self.directory}: no {EXPORT_FILE} (the plant historian's tag map)")
        return load_export_tag_map(self.export_tags)

    @property
    def critical(self) -> CriticalLimits:
        """The plant's physical critical limits (``plant.yaml: critical``, defaults from its mill)."""
        from sagtwin_ros.plant.critical import critical_limits
        from sagtwin_ros.plant.mill import params_from_config

        p, n = params_from_config(self.cfg.get("mill"), self.cfg.get("nominal"))
        return critical_limits(self.cfg, p, n)

    def simulate(
        self,
        days: float,
        seed: int,
        progress: bool = False,
        modify: Callable[[Disturbances, float, int], None] | None = None,
        limits_hook: LimitsHook | None = None,
    ) -> SimulationResult:
        """Run :func:`sagtwin_ros.plant.simulate.simulate` on :attr:`cfg` and :attr:`controller`."""
        from sagtwin_ros.plant.simulate import simulate

        return simulate(
            self.cfg, self.controller, days, seed, progress=progress, modify=modify, limits_hook=limits_hook
        )


def plants_dir() -> Path:
    """The directory of the shipped plants (``config/plants``)."""
    return config_dir() / PLANTS_SUBDIR


def plant_names() -> list[str]:
    """Names of the shipped plants (directories of :func:`plants_dir` with a ``plant.yaml``)."""
    root = plants_dir()
    if not root.is_dir():
        return []
    return sorted(p.name for p in root.iterdir() if (p / PLANT_FILE).is_file())


def plant_directory(name_or_dir: str | os.PathLike[str] | None = None) -> Path:
    """The directory of a plant: a name of :func:`plant_names` or a path to a plant directory."""
    if name_or_dir is None:
        name_or_dir = DEFAULT_PLANT
    text = os.fspath(name_or_dir)
    path = Path(text)
    bare = os.sep not in text and (os.altsep is None or os.altsep not in text) and text not in (".", "..")
    if bare and (plants_dir() / text / PLANT_FILE).is_file():  # a shipped plant's name wins
        return plants_dir() / text
    if path.is_dir():
        return path
    known = ", ".join(plant_names()) or "none"
    if bare:
        raise SagtwinError(f"unknown plant '{text}' (shipped plants: {known}; or give a plant directory)")
    raise SagtwinError(f"{path}: plant directory does not exist (shipped plants: {known})")


def load_plant(
    name_or_dir: str | os.PathLike[str] | None = None,
    *,
    plant_config: str | os.PathLike[str] | None = None,
    expert_config: str | os.PathLike[str] | None = None,
) -> PlantSpec:
    """Load a simulated plant.

    Args:
        name_or_dir: a shipped plant's name (``reference`` by default, ``pilot``, ``large``) or
            the path of a plant directory.
        plant_config: a ``plant.yaml`` to use instead of the directory's (the directory still
            gives the name, ``export.yaml`` and the folder that relative rule paths start from).
        expert_config: an expert rule base to run instead of the one the plant names (only for
            an expert-controlled plant).

    Returns a :class:`PlantSpec`; every problem is a one-line :class:`SagtwinError`.
    """
    from sagtwin_ros.plant.defaults import complete_config
    from sagtwin_ros.plant.mill import params_from_config

    directory = plant_directory(name_or_dir)
    config_path = Path(plant_config) if plant_config is not None else directory / PLANT_FILE
    if plant_config is None and not config_path.is_file():
        raise SagtwinError(f"{directory}: not a plant directory (no {PLANT_FILE})")
    cfg = load_yaml(config_path)
    ctl = cfg.get("controller")
    if ctl is None:
        ctl = {"kind": "expert"}
    if not isinstance(ctl, Mapping) or ctl.get("kind") not in CONTROLLER_KINDS:
        kinds = " or ".join(CONTROLLER_KINDS)
        raise SagtwinError(f"{config_path}: controller: expected a mapping with kind: {kinds}, got {ctl!r}")
    controller: ExpertSystem | LoadController
    if ctl["kind"] == "expert":
        extra = sorted(set(ctl) - {"kind", "rules"})
        if extra:
            raise SagtwinError(
                f"{config_path}: controller: unknown key(s) {', '.join(extra)}; expected kind, rules"
            )
        if expert_config is not None:
            rules = Path(expert_config)
        elif ctl.get("rules") is not None:
            rules = directory / str(ctl["rules"])
        else:
            rules = default_config_path("expert.yaml")
        controller = ExpertSystem.from_yaml(rules)
        source = f"expert system {os.path.normpath(rules)}"
    else:
        if expert_config is not None:
            raise SagtwinError(
                f"--expert-config: plant '{directory.name}' has no expert system (controller kind pi_load)"
            )
        _, nom = params_from_config(cfg.get("mill"), cfg.get("nominal"))
        full = complete_config(cfg, nom)
        lo, hi = (float(v) for v in full["operator"]["feed_sp_range_tph"])
        controller = LoadController.from_mapping(
            ctl, f"{config_path}: controller", nom.bearing_pressure_kpa, (lo, hi)
        )
        source = (
            f"PI load loop on the bearing pressure (setpoint {controller.setpoint_kpa:g} kPa, "
            f"kc {controller.kc:g} (t/h)/kPa, ti {controller.ti_s:g} s)"
        )
    export = directory / EXPORT_FILE
    return PlantSpec(
        name=directory.resolve().name,
        directory=directory,
        config_path=config_path,
        cfg=cfg,
        controller=controller,
        controller_source=source,
        export_tags=export if export.is_file() else None,
    )
