"""Measured sample streams the ``process`` node publishes as a DCS bridge would (ROS-free).

Two sources:

- ``dataset``: the prepared test set (30-s instants) of a ``sagtwin prepare`` directory, with a
  scenario of the paper applied from its onset (:func:`sagtwin_ros.scenarios.disturb`) or a
  physics scenario (a fresh simulation in which the mill itself changes);
- ``simulation``: a fresh run of the simulated plant (:mod:`sagtwin_ros.plant.simulate`) with its
  raw 5-s historian samples, outages and events; the twin aggregates them to instants itself.

The simulated process does not depend on the twin (the twin is advisory: it writes nothing to
the plant), so the stream is computed when the node configures and then published in time.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.historian import CV_COLUMNS, FLAG_COLUMNS, LIMIT_COLUMNS, MV_COLUMNS, SP_COLUMNS

SOURCES = ("dataset", "simulation")


@dataclass
class SampleStream:
    """Samples in time order: ``t_s`` (K,) epoch s, ``values`` (K, 10) in
    :data:`sagtwin_ros.tracking.FIELDS` order, ``expert_online``/``mill_running`` (K,) flags;
    ``onset_s`` the scenario onset (epoch s, NaN for none); ``period_s`` the sample period."""

    t_s: np.ndarray
    values: np.ndarray
    expert_online: np.ndarray
    mill_running: np.ndarray
    onset_s: float
    period_s: float
    description: str

    def __len__(self) -> int:
        return len(self.t_s)


def _from_segment(seg: object, onset_s: float, description: str) -> SampleStream:
    n = len(seg)  # type: ignore[arg-type]
    usp = seg.usp if seg.usp is not None else np.full((n, 3), np.nan)  # type: ignore[attr-defined]
    values = np.column_stack([seg.y, seg.u, usp, seg.lim])  # type: ignore[attr-defined]
    ones = np.ones(n, dtype=bool)
    return SampleStream(seg.epoch_s.copy(), values, ones, ones.copy(), onset_s, seg.dt_s, description)  # type: ignore[attr-defined]


def dataset_stream(
    dataset: str | os.PathLike[str],
    scenario: str = "nominal",
    onset_fraction: float = 0.25,
    hours: float = 0.0,
    default_limits: np.ndarray | None = None,
) -> SampleStream:
    """The prepared test set (first ``hours`` of it; 0 = all) with ``scenario`` from its onset
    (``onset_fraction`` of the stream's length)."""
    from sagtwin_ros.expert import ExpertSystem
    from sagtwin_ros.scenarios import SCENARIOS, disturb, physics_segment
    from sagtwin_ros.twin.dataset import load_dataset

    if scenario not in SCENARIOS:
        raise SagtwinError(f"unknown scenario '{scenario}' (known: {', '.join(SCENARIOS)})")
    if not 0.0 < onset_fraction < 1.0:
        raise SagtwinError(f"onset_fraction must be in (0, 1), got {onset_fraction}")
    if hours < 0:
        raise SagtwinError(f"hours must be >= 0, got {hours}")
    lim = ExpertSystem.from_yaml().default_limits if default_limits is None else default_limits
    if scenario.startswith("physics_"):
        days = max(hours / 24.0, 1.0) if hours else 3.0
        seg, _ = physics_segment(
            scenario, days=days, onset_day=days * onset_fraction, seed=7, default_limits=lim
        )
    else:
        _, seg = load_dataset(dataset, lim)
    if hours:
        n = int(round(hours * 3600.0 / seg.dt_s))
        if n < 2:
            raise SagtwinError(f"--hours {hours} is shorter than two instants")
        seg = seg.slice(0, min(n, len(seg)))
    onset = int(len(seg) * onset_fraction)
    if not scenario.startswith("physics_"):
        seg = disturb(scenario, seg, onset)
    onset_s = float("nan") if scenario == "nominal" else float(seg.epoch_s[onset])
    return _from_segment(seg, onset_s, f"{seg.source}, scenario {scenario}")


def simulation_stream(hours: float, seed: int = 11) -> SampleStream:
    """A fresh simulated plant run of ``hours`` with its raw 5-s samples (rows the historian
    logged; the communication outages are gaps)."""
    from sagtwin_ros.config import load_config
    from sagtwin_ros.expert import ExpertSystem
    from sagtwin_ros.plant.simulate import simulate

    if not hours > 0:
        raise SagtwinError(f"hours must be > 0 for the simulation source, got {hours}")
    cfg = load_config("plant.yaml")
    res = simulate(cfg, ExpertSystem.from_yaml(), days=hours / 24.0, seed=seed)
    keep = res.logged
    cols = res.columns
    names = (*CV_COLUMNS, *MV_COLUMNS, *SP_COLUMNS, *LIMIT_COLUMNS)
    values = np.column_stack([np.asarray(cols[c], dtype=float)[keep] for c in names])
    flags = [np.asarray(cols[c])[keep] > 0.5 for c in FLAG_COLUMNS]
    return SampleStream(
        res.epoch_s[keep],
        values,
        flags[0],
        flags[1],
        float("nan"),
        float(cfg.get("sample_s", 5.0)),
        f"simulated plant, {hours:g} h, seed {seed}",
    )


def load_stream(
    source: str,
    dataset: str = "",
    scenario: str = "nominal",
    onset_fraction: float = 0.25,
    hours: float = 0.0,
    seed: int = 11,
) -> SampleStream:
    """The stream of ``source`` (see the module docstring)."""
    if source == "dataset":
        if not dataset:
            raise SagtwinError("source 'dataset' needs a dataset directory (output of 'sagtwin prepare')")
        return dataset_stream(dataset, scenario, onset_fraction, hours)
    if source == "simulation":
        return simulation_stream(hours or 24.0, seed)
    raise SagtwinError(f"unknown source {source!r}; expected one of {', '.join(SOURCES)}")
