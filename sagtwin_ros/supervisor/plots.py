"""PNG plots of ``sagtwin supervise``: the fixed-y^LIM frontier with the supervisor's point, and the
trends of one day (y^LIM, bearing pressure, motor power, feed) under the operator and the supervisor.

Headless (matplotlib Agg, :func:`sagtwin_ros.twin.plots.pyplot`); every axis names its unit.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from sagtwin_ros.supervisor.evaluation import runs_label
from sagtwin_ros.twin.plots import pyplot, save_png


def plot_frontier(report: dict[str, Any], path: Path) -> Path:
    """Mean throughput (t/h) against critical time (%) of every policy of the report."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(8, 5.5))
    fixed = report.get("fixed", [])
    if fixed:
        ax.scatter(
            [f["critical_time_pct"] for f in fixed],
            [f["mean_tph"] for f in fixed],
            s=18,
            color="0.6",
            label="fixed y^LIM",
        )
        front = report["frontier"]
        ax.step(
            [f["critical_time_pct"] for f in front], [f["mean_tph"] for f in front], where="post",
            color="0.3", lw=1,
            label="fixed-y^LIM frontier",
        )  # fmt: skip
    r = report["results"]
    for key, color, label in (
        ("operator", "tab:blue", "operator's y^LIM"),
        ("supervisor", "tab:red", "supervisor"),
        ("operator_mismatch", "tab:cyan", "operator, ore harder"),
        ("supervisor_mismatch", "tab:orange", "supervisor, mismatched twin"),
    ):
        if key in r:
            ax.scatter(
                [r[key]["critical_time_pct"]],
                [r[key]["mean_tph"]],
                s=70,
                color=color,
                marker="D",
                label=label,
                zorder=3,
            )
    ax.set_xscale("symlog", linthresh=0.01)
    ax.set_xlabel("critical time [% of running time] (symlog)")
    ax.set_ylabel("mean throughput [t/h]")
    ax.set_title(f"{report['plant']} plant, {runs_label(report)}")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    save_png(fig, path)
    plt.close(fig)
    return path


def plot_day(operator: Any, supervisor: Any, path: Path, day: float = 1.0) -> Path:
    """Trends of simulated day ``day`` (from its start, 24 h) of two policy runs."""
    plt = pyplot()
    fig, axes = plt.subplots(4, 1, figsize=(12, 11), sharex=True)
    crit = supervisor.sim.critical
    ax2 = axes[0].twinx()
    for run, color, label in (
        (operator, "tab:blue", "operator's y^LIM"),
        (supervisor, "tab:red", "supervisor"),
    ):
        sim = run.sim
        t_h = (sim.epoch_s - sim.epoch_s[0]) / 3600.0 - 24.0 * day
        sl = (t_h >= 0) & (t_h < 24.0)
        c, t = sim.columns, sim.truth
        axes[0].plot(t_h[sl], c["bp_limit_kpa"][sl], color=color, lw=1.0, label=f"{label}: pressure y^LIM")
        axes[1].plot(t_h[sl], t["bearing_pressure_kpa"][sl], color=color, lw=0.5, label=label)
        axes[2].plot(t_h[sl], t["motor_power_kw"][sl], color=color, lw=0.5, label=label)
        axes[3].plot(t_h[sl], t["feed_tph"][sl], color=color, lw=0.5, label=label)
        ax2.plot(
            t_h[sl], c["power_limit_kw"][sl], color=color, lw=1.0, ls="--", label=f"{label}: power y^LIM"
        )
    if crit is not None:
        axes[1].axhline(crit.bearing_pressure_kpa, color="k", ls=":", lw=1, label="critical (overload)")
        axes[2].axhline(crit.motor_power_kw, color="k", ls=":", lw=1, label="critical (rating)")
    ax2.set_ylabel("power y^LIM [kW] (dashed)")
    axes[0].set_ylabel("pressure y^LIM [kPa]")
    axes[1].set_ylabel("bearing pressure [kPa]")
    axes[2].set_ylabel("motor power [kW]")
    axes[3].set_ylabel("feed [t/h]")
    axes[3].set_xlabel(f"time in day {day:g} of the run [h] (true values)")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="lower left")
    fig.tight_layout()
    save_png(fig, path)
    plt.close(fig)
    return path
