"""``sagtwin identify``: identify the regulatory model (Eq. 4) and the mill model (Eq. 5) offline.

Both with order selection (the smallest order whose fit is not significantly worse than larger
ones); the tables of orders tried are saved in the model directory. Parameters in
``config/twin.yaml``; the expert rule base (``config/expert.yaml`` by default) is copied into the
model directory as the twin's expert model.

What the data decide:

* **Plant-only.** Without setpoint columns in the training data (or with ``plant_only``), only
  the mill model (NARX and its ARX peer) is identified; the model directory says why there is no
  closed loop (``metadata.json: closed_loop``) and the twin refuses closed-loop forecasts with
  that reason. With setpoints, the closed loop needs the expert rule base to run at the data's
  instant period: its ``cycle_s`` must equal the period, or the identification is refused.
* **Constant inputs.** An MV constant over the training segment
  (:func:`~sagtwin_ros.twin.dataset.constant_columns`, e.g. the speed of a fixed-speed mill) is
  dropped from the NARX and ARX regressors (weights exactly 0) and from the regulatory model; the
  summary says so in one line and ``metadata.json: constant_inputs`` holds its value. A constant
  CV cannot be modelled: refused.
* **The sample period.** The instant period is the training data's own (``training.dt_s``; the
  rows must be consecutive instants); the horizon is ``steps`` instants of it
  (``twin.horizon_s``).
* **The envelope.** ``metadata.json: envelope`` holds the training range of every CV, MV and
  setpoint (:class:`~sagtwin_ros.twin.model_dir.Envelope`).

Speed: the order grids of both models run as one set of jobs in ``workers`` worker processes
(:mod:`sagtwin_ros.twin.jobs`, config ``workers``, default 2): the regulatory orders in a thread
of this process that waits for them while the NARX grid is submitted to the same pool, then the
final fits of both. Results do not depend on the number of workers. Numerical warnings raised by
the fits become counted one-line notes in the summary and ``metadata.json: warnings``.
"""

from __future__ import annotations

import os
import sys
import threading
import time
from collections.abc import Mapping
from concurrent.futures import ThreadPoolExecutor
from datetime import UTC, datetime
from typing import Any

import numpy as np

from sagtwin_ros.config import default_config_path, finite, load_config, whole
from sagtwin_ros.errors import SagtwinError, printable
from sagtwin_ros.expert import ExpertSystem
from sagtwin_ros.historian import iso_times
from sagtwin_ros.prepare import POOL_FILE
from sagtwin_ros.prepare import qualification as prepare_qualification
from sagtwin_ros.signals import CV_NAMES, MV_NAMES, SP_NAMES, UNITS
from sagtwin_ros.twin import arx as arx_mod
from sagtwin_ros.twin import lags as lagmod
from sagtwin_ros.twin import narx as narx_mod
from sagtwin_ros.twin import regulatory as reg_mod
from sagtwin_ros.twin.dataset import (
    Segment,
    constant_columns,
    file_sha256,
    join_segments,
    load_dataset,
    load_pool,
    training_segments,
    validation_segments,
)
from sagtwin_ros.twin.jobs import (
    Note,
    WarningRecorder,
    default_workers,
    is_parallel,
    job_pool,
    summarise_notes,
)
from sagtwin_ros.twin.model_dir import Envelope, check_model_out, save_model

NO_SETPOINTS_REASON = (
    f"the training data have no setpoint columns ({', '.join(SP_NAMES)}): "
    "the regulatory model cannot be identified"
)
PLANT_ONLY_REASON = "identified with --plant-only: no regulatory model"

#: ``narx.data``: ``pool`` fits the mill model on every nominal segment but the test set
#: (``pool.csv``, within ``max_instants``), ``train`` on ``train.csv`` alone (the paper).
NARX_DATA: tuple[str, ...] = ("pool", "train")
#: ``narx.validation``: ``segments`` holds whole segments out (other operating points, about 20 % of
#: the instants; the tail of a single segment), ``blocks`` 20 % in blocks spread over the data
#: (inside segments too), ``tail`` the last 20 %.
NARX_VALIDATION: tuple[str, ...] = ("segments", "blocks", "tail")
DEFAULT_MAX_INSTANTS = 25_000
VAL_FRACTION = 0.2
VAL_BLOCKS = 4
#: Segments shorter than this many times the largest lag are left out of the mill model's data.
MIN_SEGMENT_LAGS = 4


def twin_config(path: str | os.PathLike[str] | None = None) -> dict[str, Any]:
    """Load and check ``config/twin.yaml`` (or ``path``)."""
    cfg = load_config("twin.yaml", path)
    shown = str(path if path is not None else default_config_path("twin.yaml"))

    def get(key: str, conv: Any, section: str = "") -> Any:
        """``cfg[section][key]`` converted by ``conv`` (a list of them for a list); errors name it."""
        name = f"{section}.{key}" if section else key
        m = cfg.get(section) if section else cfg
        if not isinstance(m, Mapping):
            raise SagtwinError(f"{shown}: '{section}' must be a mapping")
        if key not in m:
            raise SagtwinError(f"{shown}: missing key '{name}'")
        value = m[key]
        try:
            if conv is list:
                if not isinstance(value, list):
                    raise TypeError
                return [whole(v) for v in value]
            return conv(value)
        except (TypeError, ValueError, OverflowError):
            raise SagtwinError(f"{shown}: '{name}': invalid value {printable(repr(value), 60)}") from None

    steps = get("steps", whole)
    n_e = get("n_e", whole)
    orders = get("orders", list, "regulatory")
    lags = get("lags", list, "narx")
    neurons = get("neurons", list, "narx")
    workers = None if cfg.get("workers") is None else get("workers", whole)
    nx = cfg["narx"]
    out = {
        "steps": steps,
        "n_e": n_e,
        "workers": workers,
        "regulatory": {"orders": orders, "alpha": get("alpha", finite, "regulatory")},
        "narx": {
            "lags": lags,
            "neurons": neurons,
            "restarts": get("restarts", whole, "narx"),
            "alpha": get("alpha", finite, "narx"),
            "seed": get("seed", whole, "narx"),
            "data": get("data", str, "narx") if "data" in nx else "pool",
            "max_instants": get("max_instants", whole, "narx")
            if "max_instants" in nx
            else DEFAULT_MAX_INSTANTS,
            "validation": get("validation", str, "narx") if "validation" in nx else "segments",
        },
    }
    nxo = out["narx"]
    if nxo["data"] not in NARX_DATA:
        raise SagtwinError(
            f"{shown}: narx.data must be one of {', '.join(NARX_DATA)}, "
            f"got {printable(repr(nxo['data']), 60)}"
        )
    if nxo["validation"] not in NARX_VALIDATION:
        raise SagtwinError(
            f"{shown}: narx.validation must be one of {', '.join(NARX_VALIDATION)}, "
            f"got {printable(repr(nxo['validation']), 60)}"
        )
    if nxo["max_instants"] < 1:
        raise SagtwinError(f"{shown}: narx.max_instants must be >= 1, got {nxo['max_instants']}")
    if steps < 1 or n_e < 2 or not orders or not lags or not neurons or min(orders + lags + neurons) < 1:
        raise SagtwinError(
            f"{shown}: need steps >= 1, n_e >= 2 and non-empty positive regulatory.orders, narx.lags and "
            "narx.neurons"
        )
    if out["workers"] is not None and out["workers"] < 1:
        raise SagtwinError(f"{shown}: workers must be >= 1 or null (default), got {out['workers']}")
    return out


def mill_model_data(
    dataset: str | os.PathLike[str], train: Segment, limits: np.ndarray, nx: dict[str, Any], dt: float
) -> tuple[Segment, np.ndarray | None, dict[str, Any]]:
    """The mill model's training data (``narx.data``, ``narx.max_instants``, ``narx.validation``):
    the segments of ``pool.csv`` (or ``train.csv``) selected by
    :func:`~sagtwin_ros.twin.dataset.training_segments`, joined; the validation mask over its
    instants (None: the tail split); the summary for ``metadata.json: training.mill_model``."""
    source = load_pool(dataset, limits) if nx["data"] == "pool" else None
    file = POOL_FILE if source else "train.csv"
    if not source:
        source = [train]
    for seg in source:
        step = seg.check_uniform() if len(seg) > 1 else dt
        if abs(step - dt) > 1e-6 * dt:
            raise SagtwinError(
                f"{seg.source}: instants {step:g} s apart, but train.csv's are {dt:g} s; "
                "run 'sagtwin prepare' again"
            )
    segs, info = training_segments(source, nx["max_instants"], MIN_SEGMENT_LAGS * max(nx["lags"]))
    fit = join_segments(segs)
    path = os.path.join(os.fspath(dataset), file)
    info = {"file": file, "data_sha256": file_sha256(path) if os.path.isfile(path) else train.sha256, **info}
    mask: np.ndarray | None = None
    if nx["validation"] == "segments":
        held = validation_segments([len(s) for s in segs], VAL_FRACTION)
        if held is not None:
            # the joined series: the segments with one separator instant (never held out) between two
            parts = [np.full(len(s) + (1 if i else 0), h) for i, (s, h) in enumerate(zip(segs, held))]
            for i in range(1, len(parts)):
                parts[i][0] = False
            mask = np.concatenate(parts)
            info["validation"] = {
                "kind": "segments",
                "fraction": VAL_FRACTION,
                "segments": int(held.sum()),
                "instants": int(mask.sum()),
            }
    elif nx["validation"] == "blocks":
        present = ~(np.isnan(fit.y).all(axis=1) & np.isnan(fit.u).all(axis=1))
        mask = lagmod.blocked_validation(present, VAL_FRACTION, VAL_BLOCKS)
        held_runs = mask[present].view(np.int8)  # the blocks are runs over the data instants
        n_blocks = int(np.count_nonzero(np.diff(np.concatenate(([0], held_runs))) == 1))
        info["validation"] = {
            "kind": "blocks",
            "fraction": VAL_FRACTION,
            "blocks": n_blocks,
            "instants": int(mask.sum()),
        }
    if mask is None:
        info["validation"] = {"kind": "tail", "fraction": VAL_FRACTION}
        if nx["validation"] == "segments":
            # a single segment (or no even share of whole segments): its last 20 % is held out, the
            # honest split inside one operating point (interleaved blocks would validate on
            # instants fitted around them, and let a tanh unit that extrapolates through)
            info["validation"]["note"] = (
                "one segment: its tail held out"
                if len(segs) < 2
                else "no whole segments make an even share: the tail held out"
            )
    return fit, mask, info


def data_text(info: dict[str, Any], dt: float) -> str:
    """One line: what the mill model was fitted on."""
    share = (
        f", each segment at most {info['share_instants']:,} instants (its middle; narx.max_instants "
        f"{info['max_instants']:,})"
        if info["share_instants"] is not None
        else ""
    )
    val = info["validation"]
    if val["kind"] == "segments":
        held = f"{val['segments']} whole segments ({val['instants']:,} instants) held out"
    elif val["kind"] == "blocks":
        held = f"{val['fraction']:.0%} held out in {val['blocks']} blocks spread over them"
    else:
        held = f"the last {val['fraction']:.0%} held out" + (f" ({val['note']})" if val.get("note") else "")
    return (
        f"{info['instants']:,} instants ({info['instants'] * dt / 3600:.1f} h) from {info['segments']} of "
        f"the {info['segments_available']} segments of {info['file']}{share}; {held}"
    )


def _kept_text(narx: Any) -> str:
    prune = narx.metrics.get("prune") or []
    kept = [k for k, p in zip(CV_NAMES, prune) if p.get("kept")]
    return ", ".join(kept) if kept else "no CV (pruned: the NARX is the ARX)"


def _check_cycle(expert: ExpertSystem, expert_path: Any, dt: float) -> None:
    """The expert model runs once per instant: its cycle must be the data's instant period."""
    if abs(expert.cycle_s - dt) > 1e-6 * dt:
        raise SagtwinError(
            f"{expert_path}: cycle_s is {expert.cycle_s:g} s but the training instants are {dt:g} s apart; "
            f"set cycle_s: {dt:g} in the expert YAML (the expert model decides once per instant), "
            "or identify with --plant-only"
        )


def _check_setpoints(usp: np.ndarray, constant_mvs: tuple[int, ...], source: str) -> None:
    """Refuse (before any fit) setpoints from which no loop can be identified."""
    for j, name in enumerate(SP_NAMES):
        if not np.isfinite(usp[:, j]).any():
            raise SagtwinError(
                f"{source}: setpoint column {name} has no value; the regulatory model needs every setpoint "
                "(identify with --plant-only to fit the mill model alone)"
            )
    varying = [
        j for j in range(3) if j not in constant_mvs and not constant_columns(usp[:, j : j + 1], ("x",))
    ]
    if not varying:
        raise SagtwinError(
            f"{source}: the setpoints are constant over the training data; no loop can be identified "
            "(identify with --plant-only to fit the mill model alone)"
        )


def run_identify(
    dataset: str | os.PathLike[str],
    out: str | os.PathLike[str],
    expert_config: str | os.PathLike[str] | None = None,
    config_path: str | os.PathLike[str] | None = None,
    progress: bool = True,
    plant_only: bool = False,
    workers: int | None = None,
    default_limits: Any = None,
) -> dict[str, Any]:
    """Identify the models on ``dataset/train.csv`` and write the model directory ``out``.

    ``plant_only``: identify the mill model alone even if the data have setpoints. ``workers``:
    worker processes of the order grids (default: the config's ``workers``, else 2). Everything a
    user can get wrong (``out``, the data, the configs) is checked before the first fit. Returns
    the metadata plus ``model_dir``, ``total_s``, ``workers``, ``notes`` and the printable ``text``.
    """
    cfg = twin_config(config_path)
    expert_path = expert_config if expert_config is not None else default_config_path("expert.yaml")
    inputs = [p for p in (dataset, expert_config, config_path) if p is not None]
    check_model_out(out, inputs)
    expert = ExpertSystem.from_yaml(expert_path)
    limits = expert.default_limits if default_limits is None else np.asarray(default_limits, dtype=float)
    if limits.shape != (2,) or not (np.isfinite(limits).all() and (limits > 0).all()):
        raise SagtwinError(f"identify: y^LIM must be two positive numbers [kPa, kW], got {default_limits!r}")
    train, _test = load_dataset(dataset, limits)
    dt = train.check_uniform()
    nx = cfg["narx"]
    max_lag = max(nx["lags"])
    need = max_lag + cfg["steps"] + 50
    if len(train) < need:
        raise SagtwinError(f"{train.source}: {len(train)} instants is too short for lags up to {max_lag}")
    fit, validation, data_info = mill_model_data(dataset, train, limits, nx, dt)
    for j, name in enumerate(MV_NAMES):
        if not np.isfinite(fit.u[:, j]).any():
            raise SagtwinError(f"{fit.source}: MV column {name} has no value; the mill model needs all three")
    const_cv = constant_columns(fit.y, CV_NAMES)
    if const_cv:
        name, value = next(iter(const_cv.items()))
        raise SagtwinError(
            f"{fit.source}: the CV {name} is constant ({value:g} {UNITS[name]}) over the training data: "
            "a dead or stuck sensor? the mill model cannot be identified"
        )
    constant = constant_columns(fit.u, MV_NAMES)
    constant_mvs = tuple(MV_NAMES.index(c) for c in constant)
    # the regulatory model is identified on train.csv: an MV constant there is dropped from it too
    reg_constant = tuple(
        sorted(set(constant_mvs) | {MV_NAMES.index(c) for c in constant_columns(train.u, MV_NAMES)})
    )
    closed_loop = not plant_only and train.usp is not None
    reason = None if closed_loop else (NO_SETPOINTS_REASON if train.usp is None else PLANT_ONLY_REASON)
    if closed_loop:
        _check_cycle(expert, expert_path, dt)
        _check_setpoints(train.usp, reg_constant, train.source)  # type: ignore[arg-type]
    n_workers = cfg["workers"] if workers is None else int(workers)
    n_workers = default_workers() if n_workers is None else max(1, n_workers)

    t0 = time.perf_counter()

    def say(msg: str) -> None:  # progress on stderr: stdout is the summary (or its JSON)
        if progress:
            print(msg, file=sys.stderr, flush=True)

    horizon_s = cfg["steps"] * dt
    say(
        f"identify: {len(train):,} instants of {dt:g} s ({len(train) * dt / 3600:.1f} h); "
        + (f"regulatory orders {cfg['regulatory']['orders']}, " if closed_loop else "plant only, ")
        + f"NARX lags {cfg['narx']['lags']} x neurons {cfg['narx']['neurons']}; {n_workers} worker(s)"
    )
    say(f"          mill model data: {data_text(data_info, dt)}")
    if not closed_loop:
        say(f"          no closed loop: {reason}")
    for name, value in constant.items():
        say(
            f"          constant input {name} = {value:g} {UNITS[name]} over the training data: dropped "
            "from the NARX/ARX regressors" + (" and the regulatory model" if closed_loop else "")
        )
    notes: list[Note] = []
    timing: dict[str, float] = {}
    bar = None
    n_jobs = (
        (len(cfg["regulatory"]["orders"]) + 2 if closed_loop else 0)
        + len(cfg["narx"]["lags"]) * len(cfg["narx"]["neurons"])
        + 1
    )
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=n_jobs, desc="identify", unit="fit", file=sys.stderr, leave=False)
    lock = threading.Lock()

    def tick(msg: str) -> None:  # called from the regulatory thread too
        if bar is not None:
            with lock:
                bar.set_postfix_str(msg[:60], refresh=False)
                bar.update(1)

    recorder = WarningRecorder("identify")
    reg = reg_table = None
    with recorder, job_pool(n_workers) as pool:
        reg_kw: dict[str, Any] = {
            "orders": cfg["regulatory"]["orders"],
            "alpha": cfg["regulatory"]["alpha"],
            "dt_s": dt,
            "constant_mvs": reg_constant,
            "executor": pool,
            "notes": notes,
            "progress": tick,
        }
        narx_kw: dict[str, Any] = {
            "lags_grid": cfg["narx"]["lags"],
            "neurons_grid": cfg["narx"]["neurons"],
            "restarts": cfg["narx"]["restarts"],
            "alpha": cfg["narx"]["alpha"],
            "seed": cfg["narx"]["seed"],
            "constant_inputs": constant_mvs,
            "validation": validation,
            "executor": pool,
            "notes": notes,
            "progress": tick,
        }

        def reg_selection() -> tuple[Any, Any, float]:
            t = time.perf_counter()
            model, table = reg_mod.select_order(train.usp, train.u, **reg_kw)
            return model, table, time.perf_counter() - t

        try:
            if closed_loop and is_parallel(pool):
                # the regulatory orders wait in a thread while the NARX grid fills the same pool
                with ThreadPoolExecutor(1, thread_name_prefix="regulatory") as th:
                    reg_future = th.submit(reg_selection)
                    # a failed regulatory selection stops the NARX grid too (its error is the news)
                    reg_future.add_done_callback(
                        lambda f: f.exception() and pool.shutdown(wait=False, cancel_futures=True)
                    )
                    t1 = time.perf_counter()
                    try:
                        narx, narx_table = narx_mod.select_order(fit.y, fit.u, **narx_kw)
                    except BaseException:  # do not wait for the queued regulatory fits
                        pool.shutdown(wait=False, cancel_futures=True)
                        if reg_future.done() and reg_future.exception() is not None:
                            raise reg_future.exception() from None
                        raise
                    timing["narx"] = round(time.perf_counter() - t1, 2)
                    reg, reg_table, t_reg = reg_future.result()
                    timing["regulatory"] = round(t_reg, 2)
            else:
                if closed_loop:
                    reg, reg_table, t_reg = reg_selection()
                    timing["regulatory"] = round(t_reg, 2)
                t1 = time.perf_counter()
                narx, narx_table = narx_mod.select_order(fit.y, fit.u, **narx_kw)
                timing["narx"] = round(time.perf_counter() - t1, 2)
        finally:
            if bar is not None:
                bar.close()
        t1 = time.perf_counter()
        arx = arx_mod.ArxModel.fit(fit.y, fit.u, narx.lags, constant_inputs=constant_mvs)
        envelope = Envelope.from_segment(fit)
        timing["arx_envelope"] = round(time.perf_counter() - t1, 2)
    notes = summarise_notes(notes + recorder.drain())
    t_fit = time.perf_counter() - t0
    timing["total"] = round(t_fit, 2)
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
            "dt_s": dt,
            "mill_model": data_info,
        },
        "twin": {"steps": cfg["steps"], "n_e": cfg["n_e"], "horizon_s": horizon_s},
        "closed_loop": (
            {"available": True, "order": reg.order}
            if reg is not None
            else {"available": False, "reason": reason}
        ),
        "regulatory": {"order": reg.order} if reg is not None else None,
        "narx": {"lags": narx.lags, "neurons": narx.neurons},
        "constant_inputs": constant,
        "limits": {"bearing_pressure_kpa": float(limits[0]), "motor_power_kw": float(limits[1])},
        "qualification": prepare_qualification(dataset),
        "envelope": envelope.to_dict(),
        "warnings": [n.to_dict() for n in notes],
        "timing_s": timing,
        "workers": n_workers,
        "config": cfg,
    }
    tables: dict[str, Any] = {"narx": narx_table}
    if reg_table is not None:
        tables["regulatory"] = reg_table
    path = save_model(out, expert_path, reg, narx, arx, meta, tables, inputs=inputs)
    total = time.perf_counter() - t0
    orders = cfg["regulatory"]["orders"]
    text = [
        f"identified on {train.source}: {len(train):,} instants of {dt:g} s ({len(train) * dt / 3600:.1f} h)",
        (
            f"  regulatory model: order {reg.order} (of {orders}), {timing['regulatory']:.1f} s"
            if reg is not None
            else f"  regulatory model: none ({reason}); closed-loop forecasts are refused"
        ),
        f"  NARX mill model:  {narx.lags} lags, {narx.neurons} neurons, {timing['narx']:.1f} s; "
        f"tanh units kept for {_kept_text(narx)}",
        f"  mill model data:  {data_text(data_info, dt)}",
        f"  horizon:          {cfg['steps']} instants x {dt:g} s = {horizon_s:g} s",
    ]
    for name, value in constant.items():
        text.append(
            f"  note: constant input {name} = {value:g} {UNITS[name]}: dropped from the regressors"
            + (" and the regulatory model" if reg is not None else "")
        )
    for n in notes:
        text.append(f"  note: {n.text()}")
    text.append(f"  model directory:  {path}  [{total:.1f} s, {n_workers} worker(s)]")
    return {
        **meta,
        "model_dir": str(path),
        "total_s": round(total, 2),
        "notes": [n.text() for n in notes],
        "text": "\n".join(text),
    }
