"""PNG plots of a twin evaluation, laid out like the paper's Fig. 2 (A-H), plus a baseline chart.

Written with matplotlib's Agg backend (headless). Every axis names its unit.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from sagtwin_ros.signals import CV_NAMES

_LABEL = {"bearing_pressure_kpa": "bearing pressure [kPa]", "motor_power_kw": "motor power [kW]"}
_TITLE = {"bearing_pressure_kpa": "bearing pressure", "motor_power_kw": "motor power"}
_TARGET = {"bearing_pressure_kpa": 1.0, "motor_power_kw": 5.0}


def pyplot():  # noqa: ANN202 - the pyplot module
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_png(fig: Any, path: Path) -> None:
    """Save a figure as PNG atomically (written beside the target, then renamed)."""
    part = path.with_name(path.name + ".part.png")
    fig.savefig(part, dpi=110)
    os.replace(part, path)


def figure2(
    forecasts: Any, epoch_s: np.ndarray, report: dict[str, Any], out_dir: Path, mode: str = "closed_loop"
) -> Path:
    """Fig. 2 A-H for one mode: data vs predictions, errors, histograms, error intervals."""
    plt = pyplot()
    fc = forecasts[mode]
    err = fc.errors_pct()
    steps = err.shape[1]
    dt = float(report["step_s"])  # the instant period, s
    t_h = (epoch_s[fc.ks] - epoch_s[0]) / 3600.0
    fig, axes = plt.subplots(4, 2, figsize=(13, 14))
    for j, cv in enumerate(CV_NAMES):
        ax = axes[0, j]
        ax.plot(t_h, fc.truth[:, 0, j], lw=0.6, color="k", label="test data")
        ax.plot(t_h, fc.pred[:, 0, j], lw=0.5, color="tab:blue", label=f"{dt:g} s ahead")
        ax.plot(
            t_h + (steps - 1) * dt / 3600.0,
            fc.pred[:, -1, j],
            lw=0.5,
            color="tab:orange",
            label=f"{steps * dt:g} s ahead",
        )
        ax.set_ylabel(_LABEL[cv])
        ax.set_xlabel("time in test set [h]")
        ax.legend(loc="upper right", fontsize=8)
        ax = axes[1, j]
        ax.plot(t_h, err[:, 0, j], lw=0.4, color="tab:blue", label=f"{dt:g} s")
        ax.plot(t_h, err[:, -1, j], lw=0.4, color="tab:orange", alpha=0.7, label=f"{steps * dt:g} s")
        ax.axhline(0, color="k", lw=0.5)
        ax.set_ylabel("prediction error [%]")
        ax.set_xlabel("time in test set [h]")
        ax.legend(loc="upper right", fontsize=8)
        ax = axes[2, j]
        lim = np.nanpercentile(np.abs(err[:, :, j]), 99.9) if err.size else 1.0
        bins = np.linspace(-lim, lim, 80)
        for h in range(steps):
            ax.hist(err[:, h, j], bins=bins, histtype="step", lw=1.0, label=f"{(h + 1) * dt:g} s")
        ax.set_xlabel("prediction error [%]")
        ax.set_ylabel("count")
        ax.legend(fontsize=8)
        ax = axes[3, j]
        stats = report[mode][cv]
        hs = np.arange(1, steps + 1) * dt
        lo = [stats[str(h)]["p005"] for h in range(1, steps + 1)]
        hi = [stats[str(h)]["p995"] for h in range(1, steps + 1)]
        mean = [stats[str(h)]["mean"] for h in range(1, steps + 1)]
        std = [stats[str(h)]["std"] for h in range(1, steps + 1)]
        ax.vlines(hs, lo, hi, color="tab:blue", lw=6, alpha=0.35, label="99 % interval (p0.5..p99.5)")
        ax.errorbar(hs, mean, yerr=std, fmt="o", color="tab:blue", capsize=4, label="mean +- std")
        for sgn in (-1, 1):
            ax.axhline(sgn * _TARGET[cv], color="tab:red", ls="--", lw=0.8)
        ax.axhline(0, color="k", lw=0.5)
        ax.set_xlabel("prediction horizon [s]")
        ax.set_ylabel("prediction error [%]")
        ax.legend(fontsize=8)
    for row, letter_pair in enumerate(("AB", "CD", "EF", "GH")):
        for j in range(2):
            axes[row, j].set_title(f"({letter_pair[j]}) {_TITLE[CV_NAMES[j]]}")
    fig.suptitle(f"Digital twin on the test set ({mode.replace('_', ' ')})")
    fig.tight_layout()
    path = out_dir / f"fig2_{mode}.png"
    save_png(fig, path)
    plt.close(fig)
    return path


def baselines_chart(report: dict[str, Any], out_dir: Path, steps: int) -> Path:
    """RMSE per horizon of the twin and its peers, per CV."""
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
    series: dict[str, Any] = {}
    if report.get("closed_loop") is not None:
        series["twin (closed loop)"] = report["closed_loop"]
    series["NARX plant only"] = report["plant_only"]
    for name, table in report.get("baselines", {}).items():
        series[name.replace("_", " ")] = table
    hs = np.arange(1, steps + 1) * float(report["step_s"])
    for j, cv in enumerate(CV_NAMES):
        ax = axes[j]
        curves = {
            name: np.array([_num(table[cv][str(h)]["rmse"]) for h in range(1, steps + 1)])
            for name, table in series.items()
        }
        # the scale follows the useful curves: the twin's and persistence; a peer far above them
        # (e.g. a refused or broken closed loop) is drawn clipped and named, not allowed to
        # flatten the others
        useful = [
            c for n, c in curves.items() if n in ("twin (closed loop)", "NARX plant only", "persistence")
        ]
        top = (
            1.5 * np.nanmax(np.concatenate(useful))
            if useful and np.isfinite(np.concatenate(useful)).any()
            else None
        )
        for name, c in curves.items():
            label = name
            if top is not None and np.nanmax(c) > top:
                label = f"{name} (off scale, max {np.nanmax(c):.3g} %)"
                c = np.minimum(c, top)
            ax.plot(hs, c, marker="o", label=label)
        if top is not None:
            ax.set_ylim(0.0, top)
        ax.set_title(_TITLE[cv])
        ax.set_xlabel("prediction horizon [s]")
        ax.set_ylabel("RMSE of the error [%]")
        ax.legend(fontsize=8)
    fig.tight_layout()
    path = out_dir / "baselines.png"
    save_png(fig, path)
    plt.close(fig)
    return path


def _num(v: Any) -> float:
    return float("nan") if v is None else float(v)


def write_plots(
    forecasts: Any, epoch_s: np.ndarray, report: dict[str, Any], out_dir: str | os.PathLike[str], steps: int
) -> list[Path]:
    """All evaluation plots into ``out_dir`` (created); returns their paths."""
    d = Path(out_dir)
    d.mkdir(parents=True, exist_ok=True)
    paths = [
        figure2(forecasts, epoch_s, report, d, m) for m in ("closed_loop", "plant_only") if m in forecasts
    ]
    paths.append(baselines_chart(report, d, steps))
    return paths


def figure3(run: Any, onset_s: float, scenario: str, out_dir: Path) -> Path:
    """Like the paper's Fig. 3: proportional errors and the detection indicator over time."""
    plt = pyplot()
    out_dir.mkdir(parents=True, exist_ok=True)
    t_h = run.t_s / 3600.0
    fig, axes = plt.subplots(3, 1, figsize=(12, 9), sharex=True)
    for j, cv in enumerate(CV_NAMES):
        ax = axes[j]
        ax.plot(t_h, run.err[:, j], lw=0.4, color="tab:blue")
        ax.axhline(0, color="k", lw=0.5)
        ax.axvline(onset_s / 3600.0, color="tab:red", ls="--", lw=1.0, label="onset")
        for ev in run.events:
            if ev["cv"] == cv:
                ax.axvline(
                    ev["t_s"] / 3600.0, color="tab:green" if ev.get("accepted") else "tab:orange", lw=1.2
                )
        ax.set_ylabel(f"{_TITLE[cv]} error [%]")
        ax.legend(loc="upper left", fontsize=8)
    ax = axes[2]
    for j, cv in enumerate(CV_NAMES):
        ax.plot(t_h, run.m[:, j] / max(int(run.m_d[j]), 1), lw=0.8, label=f"M / M_D, {_TITLE[cv]}")
    ax.axhline(1.0, color="k", ls=":", lw=0.8, label="retrain threshold (M = M_D)")
    ax.axvline(onset_s / 3600.0, color="tab:red", ls="--", lw=1.0)
    ax.set_ylabel("detection indicator M / M_D [-]")
    ax.set_xlabel("time [h]  (green: retrain accepted, orange: refused)")
    ax.legend(loc="upper left", fontsize=8)
    fig.suptitle(f"Scenario {scenario}: proportional prediction errors and automatic detection")
    fig.tight_layout()
    path = out_dir / f"fig3_{scenario}.png"
    save_png(fig, path)
    plt.close(fig)
    return path
