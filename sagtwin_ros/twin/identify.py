"""``sagtwin identify``: identify the regulatory model (Eq. 4) and the mill model (Eq. 5) offline.

Both with order selection (the smallest order whose fit is not significantly worse than larger
ones); the tables of orders tried are saved in the model directory. Parameters in
``config/twin.yaml``; the expert rule base (``config/expert.yaml`` by default) is copied into the
model directory as the twin's expert model.
"""

from __future__ import annotations

import os
import time
from datetime import UTC, datetime
from typing import Any

import numpy as np

from sagtwin_ros.config import default_config_path, load_config
from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.expert import ExpertSystem
from sagtwin_ros.historian import iso_times
from sagtwin_ros.twin import arx as arx_mod
from sagtwin_ros.twin import narx as narx_mod
from sagtwin_ros.twin import regulatory as reg_mod
from sagtwin_ros.twin.dataset import load_dataset
from sagtwin_ros.twin.model_dir import save_model


def twin_config(path: str | os.PathLike[str] | None = None) -> dict[str, Any]:
    """Load and check ``config/twin.yaml`` (or ``path``)."""
    cfg = load_config("twin.yaml", path)
    try:
        steps = int(cfg["steps"])
        n_e = int(cfg["n_e"])
        reg = cfg["regulatory"]
        nx = cfg["narx"]
        orders = [int(o) for o in reg["orders"]]
        lags = [int(v) for v in nx["lags"]]
        neurons = [int(v) for v in nx["neurons"]]
        out = {
            "steps": steps,
            "n_e": n_e,
            "regulatory": {"orders": orders, "alpha": float(reg["alpha"])},
            "narx": {
                "lags": lags,
                "neurons": neurons,
                "restarts": int(nx["restarts"]),
                "alpha": float(nx["alpha"]),
                "seed": int(nx["seed"]),
            },
        }
    except (KeyError, TypeError, ValueError) as exc:
        raise SagtwinError(f"twin config: missing or invalid entry ({exc})") from None
    if steps < 1 or n_e < 2 or not orders or not lags or not neurons or min(orders + lags + neurons) < 1:
        raise SagtwinError(
            "twin config: steps >= 1, n_e >= 2 and non-empty positive orders, lags and neurons"
        )
    return out


def run_identify(
    dataset: str | os.PathLike[str],
    out: str | os.PathLike[str],
    expert_config: str | os.PathLike[str] | None = None,
    config_path: str | os.PathLike[str] | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Identify both models on ``dataset/train.csv`` and write the model directory ``out``."""
    cfg = twin_config(config_path)
    expert_path = expert_config if expert_config is not None else default_config_path("expert.yaml")
    expert = ExpertSystem.from_yaml(expert_path)
    train, _test = load_dataset(dataset, expert.default_limits)
    if train.usp is None:
        raise SagtwinError(
            f"{train.source}: no setpoint columns (feed_sp_tph, solids_sp_pct, speed_sp_rpm); "
            "the regulatory model needs them"
        )
    need = max(cfg["narx"]["lags"]) + cfg["steps"] + 50
    if len(train) < need:
        raise SagtwinError(
            f"{train.source}: {len(train)} instants is too short for lags up to {max(cfg['narx']['lags'])}"
        )
    t0 = time.perf_counter()

    def say(msg: str) -> None:
        if progress:
            print(msg, flush=True)

    say(f"identify: regulatory model, orders {cfg['regulatory']['orders']} on {len(train):,} instants")
    reg, reg_table = reg_mod.select_order(
        train.usp, train.u, orders=cfg["regulatory"]["orders"], alpha=cfg["regulatory"]["alpha"]
    )
    t_reg = time.perf_counter() - t0
    say(f"          selected order {reg.order} ({t_reg:.1f} s)")
    say(f"identify: NARX mill model, lags {cfg['narx']['lags']} x neurons {cfg['narx']['neurons']}")
    t1 = time.perf_counter()
    narx, narx_table = narx_mod.select_order(
        train.y,
        train.u,
        lags_grid=cfg["narx"]["lags"],
        neurons_grid=cfg["narx"]["neurons"],
        restarts=cfg["narx"]["restarts"],
        alpha=cfg["narx"]["alpha"],
        seed=cfg["narx"]["seed"],
        progress=progress,
    )
    t_narx = time.perf_counter() - t1
    say(f"          selected {narx.lags} lags, {narx.neurons} neurons ({t_narx:.1f} s)")
    arx = arx_mod.ArxModel.fit(train.y, train.u, narx.lags)
    start, end = iso_times(np.array([train.epoch_s[0], train.epoch_s[-1]]))
    meta = {
        "created_utc": datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "training": {
            "dataset": str(dataset),
            "file": train.source,
            "data_sha256": train.sha256,
            "start_utc": str(start),
            "end_utc": str(end),
            "instants": len(train),
            "dt_s": train.dt_s,
        },
        "twin": {"steps": cfg["steps"], "n_e": cfg["n_e"]},
        "regulatory": {"order": reg.order},
        "narx": {"lags": narx.lags, "neurons": narx.neurons},
        "timing_s": {"regulatory": round(t_reg, 2), "narx": round(t_narx, 2)},
        "config": cfg,
    }
    path = save_model(out, expert_path, reg, narx, arx, meta, {"regulatory": reg_table, "narx": narx_table})
    total = time.perf_counter() - t0
    text = "\n".join(
        [
            f"identified on {train.source}: {len(train):,} instants ({len(train) * train.dt_s / 3600:.1f} h)",
            f"  regulatory model: order {reg.order} (of {cfg['regulatory']['orders']}), {t_reg:.1f} s",
            f"  NARX mill model:  {narx.lags} lags, {narx.neurons} neurons, {t_narx:.1f} s",
            f"  model directory:  {path}  [{total:.1f} s]",
        ]
    )
    return {**meta, "model_dir": str(path), "total_s": round(total, 2), "text": text}
