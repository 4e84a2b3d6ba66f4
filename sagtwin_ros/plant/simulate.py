"""The simulated real process: a controlled SAG mill and its 5-s historian.

Data flow of one 5-s sample ``k`` (all in :func:`simulate`)::

    disturbances[k] --> mill physics (mill.MillModel) --> true CVs/MVs --> sensors --> measured
         ^                                                                             |
         |            every 30 s: 30-s median of the last 6 measured samples           v
    DCS PI loops (dcs) <-- setpoints <-- expert system (expert.ExpertSystem) <---- instants
                                     <-- or a PI load loop (dcs.LoadController) <-- samples
                                     <-- operator (manual, restarts, ramps into planned stops)

The supervisory control is the plant's (``controller`` of its ``plant.yaml``, loaded by
:func:`sagtwin_ros.plant.load_plant`): an expert system runs at instants aligned to multiples of
``cycle_s`` on the epoch, on the median of the samples of the window that just ended, exactly as
``sagtwin prepare`` filters the historian, and a setpoint it writes holds from the next window on;
a PI load loop runs at every sample on the filtered bearing pressure and writes the feed setpoint
(the solids and speed setpoints stay at their nominal values). A fixed-speed drive
(``dcs.speed.fixed: true``) runs at the nominal speed whenever the mill runs.

Every absolute number of the operator, the restarts, the events and the sensors is a key of the
plant's ``plant.yaml``; absent keys follow the nominal point (:mod:`sagtwin_ros.plant.defaults`).
"""

from __future__ import annotations

import datetime
import math
import os
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sagtwin_ros import __version__
from sagtwin_ros.config import number_key
from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.expert import ExpertSystem
from sagtwin_ros.historian import write_csv
from sagtwin_ros.plant import disturbances as dist_mod
from sagtwin_ros.plant import sensors as sensor_mod
from sagtwin_ros.plant.critical import CriticalLimits, critical_account, critical_limits, v_pmax
from sagtwin_ros.plant.dcs import FirstOrderLag, LoadController, LoopConfig, RampLimiter, TransportDelay
from sagtwin_ros.plant.defaults import complete_config
from sagtwin_ros.plant.mill import MillModel, nominal_state, params_from_config, water_for_solids

#: The supervisory control of a simulated plant: its expert system or a PI load loop.
Supervisor = ExpertSystem | LoadController
#: ``(t_s, row, expert_online, mill_running, operator_limits) -> limits or None``: see :func:`simulate`.
LimitsHook = Callable[
    [float, tuple[float, ...], bool, bool, tuple[float, float]], "tuple[float, float] | None"
]

_NAN = float("nan")
#: Peak memory per simulated sample, bytes: the disturbance, sensor and historian arrays plus the
#: CSV text (about 1.6 kB measured on 1- and 4-day runs; rounded up).
BYTES_PER_SAMPLE = 2048


def check_memory(n_samples: int, dt_s: float, days: float) -> None:
    """Refuse, before anything is allocated, a simulation whose arrays cannot fit in this machine's
    physical memory (``sagtwin simulate --days 1e9`` asked for 126 TiB and died in numpy)."""
    need = float(n_samples) * BYTES_PER_SAMPLE
    try:
        have = float(os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
    except (AttributeError, ValueError, OSError):  # not a POSIX system: no bound known
        return
    if need > have:
        raise SagtwinError(
            f"--days {days:g}: {n_samples:.3g} samples of {dt_s:g} s (with the warm-up) need about "
            f"{need / 2**30:.3g} GiB of memory, more than this machine's {have / 2**30:.3g} GiB; "
            "simulate fewer days"
        )


@dataclass
class SimulationResult:
    """A simulated historian (``columns``, measured, per 5-s row) and the hidden truth.

    Attributes:
        epoch_s: time of every row, s since 1970 UTC.
        columns: historian columns (see :mod:`sagtwin_ros.historian`).
        logged: False for rows lost in a historian communication outage (not written).
        truth: hidden states per row: ``hardness``, ``rock_fraction``, ``liner_wear``,
            ``filling`` (J_T), ``bearing_pressure_kpa``, ``motor_power_kw``, ``feed_tph``,
            ``water_m3h``, ``speed_rpm``, ``solids_pct`` (true values), ``peak_filling`` (J_T of
            maximum power at the true speed: past it the mill is overloaded).
        expert_states: state index chosen at every controller cycle (-1 hold, -2 offline; a load
            loop: 0 in auto), names in the controller's ``state_names``.
        events: ``(kind, start_epoch_s, end_epoch_s)``.
        critical: the plant's physical critical limits (``plant.yaml: critical``).
        dt_s: the sample period, s.
    """

    epoch_s: np.ndarray
    columns: dict[str, np.ndarray]
    logged: np.ndarray
    truth: dict[str, np.ndarray]
    expert_states: np.ndarray
    events: list[tuple[str, float, float]]
    critical: CriticalLimits | None = None
    dt_s: float = 5.0

    def critical_account(self) -> dict[str, float]:
        """Critical time and overload episodes of the run (true values, running samples)."""
        if self.critical is None:
            raise SagtwinError("this simulation result has no critical limits")
        t = self.truth
        return critical_account(
            self.columns["mill_running"] > 0.5,
            t["bearing_pressure_kpa"],
            t["motor_power_kw"],
            self.critical,
            self.dt_s,
            t["filling"],
            t["peak_filling"],
        )


def _median(buf: list[float], min_count: int) -> float:
    v = sorted([x for x in buf if x == x])
    m = len(v)
    if m < min_count:
        return _NAN
    h = m // 2
    return v[h] if m % 2 else 0.5 * (v[h - 1] + v[h])


def _parse_start(text: Any) -> float:
    if isinstance(text, datetime.datetime):  # YAML reads an unquoted ISO time as a datetime
        if text.tzinfo is not None:
            text = text.astimezone(datetime.UTC).replace(tzinfo=None)
        text = text.isoformat()
    if not isinstance(text, str):
        raise SagtwinError(f"plant.start_time: expected an ISO 8601 time (UTC), got {text!r}")
    try:
        t = np.datetime64(str(text).rstrip("Z"), "s")
    except ValueError:
        raise SagtwinError(f"plant.start_time: not an ISO 8601 time: {text!r}") from None
    return float(t.astype("int64"))


def simulate(
    cfg: Mapping[str, Any],
    controller: Supervisor,
    days: float,
    seed: int,
    progress: bool = False,
    modify: Callable[[dist_mod.Disturbances, float, int], None] | None = None,
    limits_hook: LimitsHook | None = None,
) -> SimulationResult:
    """Run the closed loop for ``days`` days (after a discarded warm-up) and return the historian.

    ``cfg`` is the plant's simulation config (``plant.yaml``) and ``controller`` its supervisory
    control (:attr:`sagtwin_ros.plant.PlantSpec.controller`): an :class:`ExpertSystem` or a
    :class:`LoadController`. ``modify(disturbances, dt_s, n_warmup)``, if given, edits the
    generated disturbance arrays in place before the run (the physics scenarios change the mill
    itself this way: harder ore or faster liner wear from an onset; sample ``n_warmup`` is the
    first recorded one).

    ``limits_hook(t_s, row, expert_online, mill_running, operator_limits)``, if given, is called
    after every recorded sample with what the DCS sees (``row``: the 10 values of
    :data:`sagtwin_ros.signals.FIELDS`, the limits in force included; ``operator_limits``: the
    operators' y^LIM of that sample, kPa and kW) and returns the y^LIM to put in force from the
    next sample on, or None for the operators' (a supervisory layer in closed loop with the plant;
    the historian records the limits in force).
    """
    expert = controller if isinstance(controller, ExpertSystem) else None
    load = controller if isinstance(controller, LoadController) else None
    if expert is None and load is None:
        raise TypeError(
            f"controller must be an ExpertSystem or a LoadController, got {type(controller).__name__}"
        )
    dt = number_key(cfg, "sample_s", "plant", 5.0)
    cycle = controller.cycle_s
    per_cycle = int(round(cycle / dt))
    if dt <= 0 or abs(per_cycle * dt - cycle) > 1e-9:
        raise SagtwinError(f"plant.sample_s={dt} must divide the controller cycle ({cycle} s)")
    start = _parse_start(cfg.get("start_time", "2026-01-01T00:00:00Z"))
    if start % cycle:
        raise SagtwinError(f"plant.start_time must be aligned to {cycle:g} s")
    n_warm = int(round(number_key(cfg, "warmup_h", "plant", 6.0, minimum=0.0) * 3600.0 / dt / per_cycle))
    n_warm *= per_cycle
    n_rec = int(round(days * 86400.0 / dt))
    if n_rec < per_cycle:
        raise SagtwinError(f"--days {days} is shorter than one expert cycle")
    n = n_warm + n_rec
    check_memory(n, dt, days)
    t0 = start - n_warm * dt

    rng = np.random.default_rng(seed)
    p, nom = params_from_config(cfg.get("mill"), cfg.get("nominal"))
    cfg = complete_config(cfg, nom)
    mill = MillModel(p)
    d = dist_mod.generate(cfg, n, dt, rng)
    sn = sensor_mod.generate(cfg.get("sensors", {}), n, dt, rng, first=n_warm)
    # Warm-up: nominal ore, no events.
    for arr in (d.running, d.expert_online, d.logged):
        arr[:n_warm] = True
    d.available_tph[:n_warm] = np.inf
    d.valve_fault[:n_warm] = False
    d.stuck[:n_warm] = False
    d.hardness[:n_warm] = d.hardness[n_warm]
    d.rock_fraction[:n_warm] = d.rock_fraction[n_warm]
    d.stop_in_s[:n_warm] = np.nan
    if modify is not None:
        modify(d, dt, n_warm)

    dcs = cfg.get("dcs", {})
    lf = LoopConfig.from_mapping(dcs.get("feed", {}), "plant.dcs.feed", ("feeder_lag_s", "transport_delay_s"))
    lw = LoopConfig.from_mapping(dcs.get("water", {}), "plant.dcs.water", ("valve_lag_s",))
    speed_cfg = dcs.get("speed", {})
    fixed_speed = isinstance(speed_cfg, Mapping) and speed_cfg.get("fixed") is True
    if fixed_speed:  # a fixed-speed drive: nominal speed while running, coasting when stopped
        coast_s = number_key(speed_cfg, "coast_s", "plant.dcs.speed", minimum=1e-9)
    else:
        ls = LoopConfig.from_mapping(
            speed_cfg, "plant.dcs.speed", ("ramp_rpm_per_min", "motor_lag_s", "coast_s")
        )
        coast_s = ls.extra["coast_s"]
    ev = cfg["events"]
    restart_feed = number_key(ev, "operator_feed_sp_tph", "plant.events")
    op = cfg["operator"]
    try:
        op_every = max(1, int(round(number_key(op, "period_min", "plant.operator", 5.0) * 60.0 / dt)))
        op_min, op_max = (float(v) for v in op["feed_sp_range_tph"])
    except (TypeError, ValueError):
        raise SagtwinError("plant.operator.feed_sp_range_tph: expected [low, high] in t/h") from None
    op_cut = number_key(op, "cut_tph", "plant.operator")
    op_raise = number_key(op, "raise_tph", "plant.operator")
    op_margin = number_key(op, "raise_below_kpa", "plant.operator")
    op_follow = number_key(op, "follow_tph", "plant.operator")
    rs_feed = number_key(op, "restart_feed_tph", "plant.operator")
    rs_ramp = number_key(op, "restart_ramp_tph_per_min", "plant.operator")
    rs_solids = number_key(op, "restart_solids_pct", "plant.operator")
    rs_speed = nom.speed_rpm if fixed_speed else number_key(op, "restart_speed_rpm", "plant.operator")
    rd_feed = number_key(op, "ramp_down_to_tph", "plant.operator")
    min_flow = number_key(cfg["sensors"], "solids_min_flow_tph", "plant.sensors")
    min_rot = p.min_rotating_rpm
    op_every = int(math.ceil(op_every / per_cycle)) * per_cycle  # on expert-cycle boundaries

    feed_sp, solids_sp, speed_sp = nom.feed_tph, nom.solids_pct, nom.speed_rpm
    water0 = water_for_solids(nom.feed_tph, nom.solids_pct)
    pi_feed = lf.controller(dt, nom.feed_tph)
    feeder = FirstOrderLag(lf.extra["feeder_lag_s"], dt, nom.feed_tph)
    belt = TransportDelay(lf.extra["transport_delay_s"], dt, nom.feed_tph)
    pi_water = lw.controller(dt, water0)
    valve = FirstOrderLag(lw.extra["valve_lag_s"], dt, water0)
    if not fixed_speed:
        ramp = RampLimiter(ls.extra["ramp_rpm_per_min"] / 60.0, dt, nom.speed_rpm)
        pi_speed = ls.controller(dt, nom.speed_rpm)
        motor = FirstOrderLag(ls.extra["motor_lag_s"], dt, nom.speed_rpm)
    coast = math.exp(-dt / coast_s)
    if load is not None:
        pi_load = load.controller(dt, nom.feed_tph)
        pv_filter = load.pv_filter(dt, nom.bearing_pressure_kpa)
        n_med = load.pv_median_samples
        pv_last: deque[float] = deque([nom.bearing_pressure_kpa] * n_med, maxlen=n_med)
        load_sp = load.setpoint_kpa
        load_auto = True
    x = nominal_state(p, nom)
    feed_mill, water, speed = nom.feed_tph, water0, nom.speed_rpm
    ball_feed = nom.ball_feed_tph
    dt_h = dt / 3600.0

    # Per-sample inputs as Python lists (fast scalar indexing).
    hard = d.hardness.tolist()
    rock = d.rock_fraction.tolist()
    wear = d.wear.tolist()
    running = d.running.tolist()
    online = d.expert_online.tolist()
    avail = d.available_tph.tolist()
    vfault = d.valve_fault.tolist()
    stuck_all = d.stuck.T | sn.frozen if sn.frozen is not None else d.stuck.T
    stuck = [stuck_all[j].tolist() for j in range(5)]
    gain = [sn.gain[j].tolist() for j in range(5)]
    noise = [sn.noise[j].tolist() for j in range(5)]
    bp_lim = d.bp_limit_kpa.tolist()  # the limits in force (the operators' unless a hook advises)
    pw_lim = d.power_limit_kw.tolist()
    op_bp, op_pw = list(bp_lim), list(pw_lim)  # the operators'
    stop_in = d.stop_in_s.tolist()

    out_bp = [0.0] * n
    out_pw = [0.0] * n
    out_feed = [0.0] * n
    out_solids = [0.0] * n
    out_speed = [0.0] * n
    out_fsp = [0.0] * n
    out_ssp = [0.0] * n
    out_nsp = [0.0] * n
    tr_bp = [0.0] * n
    tr_pw = [0.0] * n
    tr_jt = [0.0] * n
    tr_water = [0.0] * n
    tr_feed = [0.0] * n
    tr_speed = [0.0] * n
    states: list[int] = []

    last = [0.0, 0.0, nom.feed_tph, water0, nom.speed_rpm]  # last readings (for stuck sensors)
    win = [[_NAN] * per_cycle for _ in range(5)]  # bp, pw, feed, solids, speed (measured)
    hist: deque[list[float]] = deque(maxlen=(expert.slope_instants if expert is not None else 0) + 1)
    min_count = (per_cycle + 1) // 2
    was_running = True
    restart_t = -1.0
    bar = _progress(n, progress)

    for k in range(n):
        run = running[k]
        hk = hard[k]
        wk = wear[k]
        if fixed_speed and run:  # a direct-on-line start reaches full speed within one sample
            speed = rs_speed
        power, brg, jt, phi = mill.evaluate(x, speed, hk, wk)

        # --- sensors ---------------------------------------------------------------------
        meas = (brg, power, feed_mill, water, speed)
        mv = [0.0] * 5
        for j in range(5):
            if stuck[j][k]:
                mv[j] = last[j]
            else:
                v = meas[j] * gain[j][k] + noise[j][k]
                mv[j] = v if v > 0.0 or v != v else 0.0
                last[j] = mv[j]
        m_bp, m_pw, m_feed, m_water, m_speed = mv
        tot = m_feed + m_water
        m_solids = 100.0 * m_feed / tot if tot > min_flow else (0.0 if tot == tot else _NAN)

        # --- expert / operator, every cycle ------------------------------------------------
        slot = k % per_cycle
        if slot == 0:
            inst = [_median(win[j], min_count) for j in range(5)]
            hist.append(inst)
            if run and online[k] and expert is None:
                states.append(0)  # the load loop in auto (it runs at every sample, below)
            elif run and online[k]:
                if len(hist) > expert.slope_instants:
                    sl = expert.slopes(np.array(hist)).tolist()
                else:
                    sl = [0.0] * 5
                z = np.array(
                    [
                        inst[0], inst[1], sl[0], sl[1],
                        inst[2], inst[3], inst[4], sl[2], sl[3], sl[4],
                        feed_sp, solids_sp, speed_sp, bp_lim[k], pw_lim[k],
                    ]
                )  # fmt: skip
                dec = expert.decide_raw(z)
                feed_sp, solids_sp, speed_sp = dec.setpoints.tolist()
                states.append(int(dec.state))
            else:
                states.append(-2)
                left = stop_in[k]
                if run and left == left:  # operator ramps the feed down into a planned stop
                    if feed_sp > rd_feed:
                        feed_sp -= (feed_sp - rd_feed) / max(1.0, left / cycle)
                elif run and restart_t >= 0.0:  # operator ramps the feed up after a restart
                    minutes = (k * dt - restart_t) / 60.0
                    feed_sp = min(restart_feed, rs_feed + rs_ramp * minutes)
                elif run and k % op_every == 0 and inst[0] == inst[0]:
                    # operator in manual: coarse feed moves on the pressure, every few minutes
                    if inst[0] > bp_lim[k]:
                        feed_sp = max(op_min, feed_sp - op_cut)
                    elif inst[0] < bp_lim[k] - op_margin and inst[2] > feed_sp - op_follow:
                        feed_sp = min(op_max, feed_sp + op_raise)
        for j, val in enumerate((m_bp, m_pw, m_feed, m_solids, m_speed)):
            win[j][slot] = val

        # --- PI load loop (a plant without an expert), every sample ----------------------------
        if load is not None:
            if m_bp == m_bp:  # spike rejection (median of the last readings), then the PV filter
                pv_last.append(m_bp)
                bp_f = pv_filter.update(sorted(pv_last)[n_med // 2])
            else:
                bp_f = pv_filter.y
            if run and online[k]:
                if not load_auto:  # bumpless transfer from manual; solids and speed back to nominal
                    pi_load.reset(feed_sp)
                    load_auto = True
                    solids_sp, speed_sp = nom.solids_pct, nom.speed_rpm
                feed_sp = pi_load.update(load_sp, bp_f)
            else:
                load_auto = False

        # --- mill stop / restart -------------------------------------------------------------
        if run and not was_running:
            restart_t = k * dt
            feed_sp, solids_sp, speed_sp = rs_feed, rs_solids, rs_speed
        elif run and restart_t >= 0.0 and online[k]:
            restart_t = -1.0
        was_running = run

        # --- DCS loops ---------------------------------------------------------------------
        if run:
            cmd = pi_feed.update(feed_sp, m_feed)
            a_k = avail[k]
            out = feeder.update(cmd if cmd < a_k else a_k)
            feed_mill = belt.update(out)
            if vfault[k]:
                wcmd = lw.out_max
                pi_water.reset(wcmd)
            else:
                wcmd = pi_water.update(solids_sp, m_solids)
            water = valve.update(wcmd)
            if fixed_speed:
                speed = speed_sp
            else:
                ref = ramp.update(speed_sp)
                speed = motor.update(pi_speed.update(ref, m_speed))
        else:
            feed_sp = 0.0
            pi_feed.reset(0.0)
            feeder.y = 0.0
            feed_mill = 0.0
            pi_water.reset(lw.out_min)
            valve.y = 0.0
            water = 0.0
            speed *= coast
            if not fixed_speed:
                ramp.y = speed
                pi_speed.reset(speed)
                motor.y = speed
            speed_sp = 0.0

        # --- record ------------------------------------------------------------------------
        out_bp[k] = m_bp
        out_pw[k] = m_pw
        out_feed[k] = m_feed
        out_solids[k] = m_solids
        out_speed[k] = m_speed
        out_fsp[k] = feed_sp
        out_ssp[k] = solids_sp
        out_nsp[k] = speed_sp
        tr_bp[k] = brg
        tr_pw[k] = power
        tr_jt[k] = jt
        tr_water[k] = water
        tr_feed[k] = feed_mill
        tr_speed[k] = speed
        if limits_hook is not None and k >= n_warm:
            row = (m_bp, m_pw, m_feed, m_solids, m_speed, feed_sp, solids_sp, speed_sp, bp_lim[k], pw_lim[k])
            advice = limits_hook(t0 + k * dt, row, online[k], run, (op_bp[k], op_pw[k]))
            if k + 1 < n:
                if advice is None:
                    bp_lim[k + 1], pw_lim[k + 1] = op_bp[k + 1], op_pw[k + 1]
                else:
                    bp_lim[k + 1], pw_lim[k + 1] = float(advice[0]), float(advice[1])

        # --- mill physics (explicit Euler over one sample) ---------------------------------
        if speed > min_rot:
            dx = mill.derivatives(
                x, feed_mill, water, ball_feed if run else 0.0, rock[k], power, phi, jt, hk, wk, True
            )
            x = [xi + dt_h * di if xi + dt_h * di > 0.0 else 0.0 for xi, di in zip(x, dx, strict=True)]
        if bar is not None and k % 17280 == 17279:
            bar.update(17280)
    if bar is not None:
        bar.close()

    sl = slice(n_warm, n)
    f = lambda a: np.asarray(a[n_warm:], dtype=np.float64)  # noqa: E731
    running_arr = d.running[sl].astype(np.float64)
    columns = {
        "bearing_pressure_kpa": f(out_bp),
        "motor_power_kw": f(out_pw),
        "feed_tph": f(out_feed),
        "solids_pct": f(out_solids),
        "speed_rpm": f(out_speed),
        "feed_sp_tph": f(out_fsp),
        "solids_sp_pct": f(out_ssp),
        "speed_sp_rpm": f(out_nsp),
        "expert_online": d.expert_online[sl].astype(np.float64),
        "mill_running": running_arr,
        "bp_limit_kpa": f(bp_lim),
        "power_limit_kw": f(pw_lim),
    }
    tw = f(tr_water)
    tf = f(tr_feed)
    with np.errstate(invalid="ignore", divide="ignore"):
        solids_true = np.where(tf + tw > min_flow, 100.0 * tf / (tf + tw), 0.0)
    truth = {
        "hardness": d.hardness[sl].copy(),
        "rock_fraction": d.rock_fraction[sl].copy(),
        "liner_wear": d.wear[sl].copy(),
        "filling": f(tr_jt),
        "bearing_pressure_kpa": f(tr_bp),
        "motor_power_kw": f(tr_pw),
        "feed_tph": tf,
        "water_m3h": tw,
        "speed_rpm": f(tr_speed),
        "solids_pct": solids_true,
        "peak_filling": np.asarray(v_pmax(p, f(tr_speed)), dtype=np.float64),
    }
    warm_cycles = n_warm // per_cycle
    epoch = start + np.arange(n_rec) * dt
    events = [(kind, t0 + a, t0 + b) for kind, a, b in d.events if t0 + b > start]
    return SimulationResult(
        epoch_s=epoch,
        columns=columns,
        logged=d.logged[sl].copy(),
        truth=truth,
        expert_states=np.array(states[warm_cycles:], dtype=np.int16),
        events=events,
        critical=critical_limits(cfg, p, nom),
        dt_s=dt,
    )


def _progress(total: int, enabled: bool) -> Any:
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, unit="sample", unit_scale=True, desc="simulate", mininterval=1.0, leave=False)


def operating_ranges(result: SimulationResult) -> dict[str, dict[str, float]]:
    """Median and 1-99 % of each measured variable while the mill runs under its supervisory
    control (the expert or the load loop online)."""
    c = result.columns
    sel = (c["mill_running"] > 0.5) & (c["expert_online"] > 0.5) & result.logged
    out: dict[str, dict[str, float]] = {}
    for name in ("bearing_pressure_kpa", "motor_power_kw", "feed_tph", "solids_pct", "speed_rpm"):
        v = c[name][sel]
        v = v[np.isfinite(v)]
        if v.size == 0:
            continue
        p1, med, p99 = np.percentile(v, [1, 50, 99])
        out[name] = {"p01": float(p1), "median": float(med), "p99": float(p99)}
    return out


def run_simulate(
    days: float,
    seed: int,
    out: str | os.PathLike[str],
    plant_config: str | os.PathLike[str] | None = None,
    expert_config: str | os.PathLike[str] | None = None,
    truth: str | os.PathLike[str] | None = None,
    progress: bool = True,
    plant: str | os.PathLike[str] | None = None,
    export: bool = False,
) -> dict[str, Any]:
    """``sagtwin simulate``: simulate a plant and write its historian CSV (and optionally the truth).

    ``plant`` is a shipped plant's name (default ``reference``) or a plant directory
    (:func:`sagtwin_ros.plant.load_plant`); ``plant_config`` / ``expert_config`` override its
    ``plant.yaml`` / rule base. Without ``export`` the CSV has the schema's names and units (every
    column); with it, the plant historian's own (its ``export.yaml``: its column names and units,
    only the columns it logs).
    """
    from sagtwin_ros.plant.spec import load_plant

    if not math.isfinite(days) or days <= 0:
        raise SagtwinError(f"--days must be a positive number, got {days}")
    out_p = Path(out)
    if out_p.parent and not out_p.parent.exists():
        raise SagtwinError(f"{out_p.parent}: output directory does not exist")
    spec = load_plant(plant, plant_config=plant_config, expert_config=expert_config)
    tags = spec.export_tag_map() if export else None
    t_start = time.perf_counter()
    res = spec.simulate(days, seed, progress=progress)
    t_sim = time.perf_counter() - t_start
    keep = res.logged
    cols = {k: v[keep] for k, v in res.columns.items()}
    write_csv(out_p, res.epoch_s[keep], cols, tags=tags)
    t_total = time.perf_counter() - t_start
    if truth is not None:
        tp = Path(truth)
        part = tp.with_name(tp.name + ".part.npz")
        np.savez_compressed(
            part,
            epoch_s=res.epoch_s,
            logged=res.logged,
            expert_states=res.expert_states,
            expert_state_names=np.array(spec.controller.state_names),
            **{f"truth_{k}": v.astype(np.float32) for k, v in res.truth.items()},
        )
        os.replace(part, tp)
    ranges = operating_ranges(res)
    counts: dict[str, int] = {}
    for kind, _, _ in res.events:
        key = "stuck_sensor" if kind.startswith("stuck_") else kind
        counts[key] = counts.get(key, 0) + 1
    rows = int(keep.sum())
    summary: dict[str, Any] = {
        "out": str(out_p),
        "plant": spec.name,
        "plant_dir": str(spec.directory),
        "plant_config": str(spec.config_path),
        "controller": spec.controller_source,
        "export": str(spec.export_tags) if export else None,
        "days": days,
        "seed": seed,
        "rows": rows,
        "rows_lost_comm_outage": int((~keep).sum()),
        "simulate_s": round(t_sim, 2),
        "total_s": round(t_total, 2),
        "rows_per_s": round(len(res.epoch_s) / t_total, 1),
        "events": counts,
        "operating_ranges": ranges,
        "version": __version__,
    }
    if tags is not None:
        summary["export_columns"] = [tags.time_column, *(m.column for m in tags.columns.values())]
    lines = [
        f"simulated {days:g} days of plant '{spec.name}' (seed {seed}): {rows:,} rows -> {out_p}  "
        f"[{t_total:.1f} s, {summary['rows_per_s']:,.0f} rows/s]",
        f"controller: {spec.controller_source}",
    ]
    if tags is not None:
        lines.append(
            f"export: the plant historian's {len(tags.columns)} columns and units ({spec.export_tags})"
        )
    lines += [
        "events: " + ", ".join(f"{k} {v}" for k, v in sorted(counts.items())),
        "operating ranges (mill running, supervisory control online; schema units):  p01 / median / p99",
    ]
    for name, r in ranges.items():
        lines.append(f"  {name:22s} {r['p01']:10.1f} {r['median']:10.1f} {r['p99']:10.1f}")
    summary["text"] = "\n".join(lines)
    return summary
