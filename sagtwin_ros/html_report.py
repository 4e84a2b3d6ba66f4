"""A self-contained HTML report of a tracking run: interactive trends, the report's tables, the plots.

One file that opens without a network: the chart library (uPlot, vendored in
``sagtwin_ros/report_assets``, MIT licence), the data (JSON) and the figures (PNG, base64) are
inside it. The trends share one time axis (drag to zoom, double-click to reset, the legend reads the
values under the cursor, the cursors are synchronised):

- bearing pressure and motor power: measured, and the forecasts 30 s and ``N`` steps ahead drawn at
  the instant they forecast (so a forecast and the measurement it aimed at line up);
- the one-step prediction errors, % of measured;
- the detector's counter M against M_D, per CV;
- the retrain events as vertical lines (green accepted, red refused) on every trend.

Long runs are thinned for display by :func:`minmax_downsample` (per bucket of instants, its
minimum and its maximum, in time order), so that no extreme is lost however long the run. The text
report (:func:`sagtwin_ros.graph_report.report_text`) and the forecast-error table follow, then the
figures of the run (the graph report's PNGs: the errors and counters, and the forecast errors per
horizon, the paper's Fig. 2 and Fig. 3).

The page sets ``data-charts`` (the trends drawn with data) and ``data-errors`` (script errors) on
its ``<body>``: a headless browser test reads both.
"""

from __future__ import annotations

import base64
import html
import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.files import write_text_atomic
from sagtwin_ros.signals import CV_NAMES

ASSETS = Path(__file__).with_name("report_assets")
#: points per trend at most (two per bucket); a screen is ~2,000 pixels wide
MAX_POINTS = 4000
CV_LABELS = {"bearing_pressure_kpa": "Bearing pressure, kPa", "motor_power_kw": "Motor power, kW"}


def minmax_downsample(
    x: np.ndarray, ys: np.ndarray, max_points: int = MAX_POINTS
) -> tuple[np.ndarray, np.ndarray]:
    """``(x, ys)`` thinned to at most ``max_points`` rows, keeping each bucket's extremes.

    ``x`` (n,) increasing, ``ys`` (n, k). Below ``max_points`` rows nothing changes. Otherwise the
    rows are cut into ``max_points // 2`` buckets of consecutive rows; each gives two rows, at its
    first and last ``x``, holding per column the bucket's minimum and maximum in the order they
    occur (NaN where a column has no value in the bucket). Every column's global minimum and maximum
    survive.
    """
    x = np.asarray(x, dtype=float)
    ys = np.asarray(ys, dtype=float).reshape(len(x), -1)
    n = len(x)
    if max_points < 2:
        raise SagtwinError(f"max_points must be >= 2, got {max_points}")
    if n <= max_points:
        return x, ys
    edges = np.linspace(0, n, max_points // 2 + 1).astype(int)
    out_x = np.empty(2 * (len(edges) - 1))
    out_y = np.full((len(out_x), ys.shape[1]), np.nan)
    for b, (lo, hi) in enumerate(zip(edges[:-1], edges[1:], strict=True)):
        out_x[2 * b], out_x[2 * b + 1] = x[lo], x[hi - 1]
        seg = ys[lo:hi]
        for j in range(ys.shape[1]):
            col = seg[:, j]
            ok = np.isfinite(col)
            if not ok.any():
                continue
            i_min = int(np.nanargmin(col))
            i_max = int(np.nanargmax(col))
            first, second = sorted((i_min, i_max))
            out_y[2 * b, j], out_y[2 * b + 1, j] = col[first], col[second]
    return out_x, out_y


def trend(
    title: str, unit: str, x: np.ndarray, ys: np.ndarray, names: list[str], max_points: int = MAX_POINTS
) -> dict[str, Any]:
    """One trend of the page: ``x`` epoch s (n,), ``ys`` (n, k) in ``unit``, one name per column."""
    return {
        "title": title,
        "unit": unit,
        **_series(np.asarray(x, float), np.asarray(ys, float), names, max_points),
    }


def _series(x: np.ndarray, ys: np.ndarray, names: list[str], max_points: int) -> dict[str, Any]:
    xs, yd = minmax_downsample(x, ys, max_points)
    cols = [
        [None if not math.isfinite(v) else round(float(v), 6) for v in yd[:, j]] for j in range(yd.shape[1])
    ]
    return {"x": [round(float(v), 3) for v in xs], "names": names, "y": cols}


def trends(d: dict[str, Any], max_points: int = MAX_POINTS) -> list[dict[str, Any]]:
    """The trends of a decoded bag (:func:`sagtwin_ros.graph_report.read_bag`), ready for the page."""
    out: list[dict[str, Any]] = []
    e = d["errors"]
    if not len(e):
        return out
    t = e[:, 0]
    dt = float(d["instant_s"]) if math.isfinite(d["instant_s"]) else 30.0
    meas = d["measured"]
    key = np.round(t / dt).astype(np.int64)
    index = {int(k): i for i, k in enumerate(key)}
    n_steps = max((len(y) for _, y in d["forecasts"]), default=0)
    for j, cv in enumerate(CV_NAMES):
        cols = np.full((len(t), 3), np.nan)
        cols[:, 0] = [meas.get(float(tt), (np.nan, np.nan))[j] if meas else np.nan for tt in t]
        for tf, y in d["forecasts"]:  # y[h] forecasts the instant tf + (h + 1) dt
            k0 = int(round(tf / dt))
            for c, h in ((1, 0), (2, len(y) - 1)):
                i = index.get(k0 + h + 1)
                if i is not None and h < len(y):
                    cols[i, c] = y[h, j]
        names = ["measured", "forecast +30 s", f"forecast +{n_steps * dt:.0f} s"]
        out.append(trend(CV_LABELS[cv], CV_LABELS[cv].split(", ")[-1], t, cols, names, max_points))
    out += error_and_counter_trends(t, e[:, 1:3], d["status"], max_points)
    return out + advice_trends(d.get("advice", []), max_points)


def advice_trends(advice: list[dict[str, Any]], max_points: int = MAX_POINTS) -> list[dict[str, Any]]:
    """Per CV, the y^LIM the supervisor put in force after each instant (its advice, or the
    operator's while it holds) and the operator's (``advice``: :func:`graph_report.read_bag`'s)."""
    if not advice:
        return []
    t = np.array([a["t_s"] for a in advice], dtype=float)
    lim = np.array([a["limits"] for a in advice], dtype=float)
    op = np.array([a["operator_limits"] for a in advice], dtype=float)
    names = ["put in force (advised, or the operator's while holding)", "operator's"]
    out = []
    for j, cv in enumerate(CV_NAMES):
        name, unit = CV_LABELS[cv].split(", ")
        title = f"Supervisor, {name.lower()}: y^LIM"
        out.append(trend(title, unit, t, np.column_stack([lim[:, j], op[:, j]]), names, max_points))
    return out


ERROR_TITLE = "One-step prediction error, % of measured"


def error_and_counter_trends(
    t: np.ndarray, err: np.ndarray, status: dict[str, Any], max_points: int = MAX_POINTS
) -> list[dict[str, Any]]:
    """The one-step errors (``t`` epoch s, ``err`` (n, 2) %) and, per CV, M against M_D
    (``status[cv]``: rows of (epoch s, M, M_D))."""
    out = [trend(ERROR_TITLE, "%", t, err, ["bearing pressure", "motor power"], max_points)]
    for cv in CV_NAMES:
        st = np.array(status[cv], dtype=float).reshape(-1, 3)
        if len(st):
            name = CV_LABELS[cv].split(",")[0].lower()
            title = f"Detector, {name}: counter M and threshold M_D"
            out.append(trend(title, "instants", st[:, 0], st[:, 1:3], ["M", "M_D"], max_points))
    return out


def _table(rows: list[list[str]], head: list[str]) -> str:
    th = "".join(f"<th>{html.escape(h)}</th>" for h in head)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table><thead><tr>{th}</tr></thead><tbody>{body}</tbody></table>"


def _fmt(v: Any) -> str:
    return "-" if v is None else (f"{v:.4g}" if isinstance(v, float) else str(v))


def forecast_table(rep: dict[str, Any], dt: float) -> str:
    """The forecast errors per CV and horizon step (the report's ``forecast_errors``), as HTML."""
    keys = ["n", "mean", "std", "p005", "p995", "max_abs", "rmse"]
    rows = []
    for cv, per_h in rep.get("forecast_errors", {}).items():
        for h, s in per_h.items():
            rows.append([cv, f"{int(h) * dt:.0f} s", *(_fmt(s.get(k)) for k in keys)])
    return _table(rows, ["CV", "horizon", *(k if k == "n" else f"{k}, %" for k in keys)])


_SCRIPT = r"""
(function () {
  const body = document.body;
  let errors = 0;
  window.addEventListener("error", function () { errors += 1; body.dataset.errors = String(errors); });
  const DATA = JSON.parse(document.getElementById("data").textContent);
  const colours = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd"];
  const events = DATA.events;
  const eventLines = {
    hooks: {
      draw: [function (u) {
        const ctx = u.ctx;
        ctx.save();
        for (const ev of events) {
          const x = u.valToPos(ev.t, "x", true);
          if (x < u.bbox.left || x > u.bbox.left + u.bbox.width) continue;
          ctx.strokeStyle = ev.accepted ? "#2ca02c" : "#d62728";
          ctx.lineWidth = 1.5;
          ctx.beginPath(); ctx.moveTo(x, u.bbox.top); ctx.lineTo(x, u.bbox.top + u.bbox.height); ctx.stroke();
        }
        ctx.restore();
      }],
    },
  };
  const sync = uPlot.sync("twin");
  let drawn = 0;
  const width = Math.max(600, Math.min(1400, document.documentElement.clientWidth - 40));
  for (const tr of DATA.trends) {
    const div = document.createElement("div");
    div.className = "chart";
    document.getElementById("charts").appendChild(div);
    const series = [{}].concat(tr.names.map(function (n, i) {
      return { label: n, stroke: colours[i % colours.length], width: 1, spanGaps: false };
    }));
    const opts = {
      title: tr.title, width: width, height: 240, series: series, plugins: [eventLines],
      cursor: { sync: { key: sync.key } }, scales: { x: { time: true } },
      axes: [{}, { label: tr.unit }],
    };
    new uPlot(opts, [tr.x].concat(tr.y), div);
    if (tr.x.length > 0) drawn += 1;
  }
  body.dataset.charts = String(drawn);
  body.dataset.errors = String(errors);
})();
"""

_STYLE = """
body { font-family: sans-serif; margin: 20px; color: #222; }
h1 { font-size: 1.4em; } h2 { font-size: 1.15em; margin-top: 1.6em; }
.chart { margin-bottom: 14px; }
pre { background: #f6f6f6; padding: 10px; overflow-x: auto; font-size: 12px; }
table { border-collapse: collapse; font-size: 12px; }
td, th { border: 1px solid #ccc; padding: 2px 6px; text-align: right; }
img { max-width: 100%; border: 1px solid #ddd; margin-bottom: 10px; }
.note { color: #555; font-size: 0.9em; }
"""


def write_html_page(
    out: str | os.PathLike[str],
    title: str,
    note: str = "",
    trends_: list[dict[str, Any]] | None = None,
    events: list[dict[str, Any]] | None = None,
    text: str = "",
    tables: str = "",
    figures: list[str] | None = None,
) -> Path:
    """Write one self-contained page (atomically): ``trends_`` (:func:`trend`), retrain ``events``
    (``{"t": epoch s, "accepted": bool}``), a report ``text``, HTML ``tables`` and PNG ``figures``
    (paths, embedded). Returns the path."""
    out = Path(out)
    try:
        js = (ASSETS / "uPlot.iife.min.js").read_text(encoding="utf-8")
        css = (ASSETS / "uPlot.min.css").read_text(encoding="utf-8")
    except OSError as exc:
        raise SagtwinError(
            f"html report: the chart library is missing ({exc}); reinstall the package"
        ) from None
    data = {"trends": trends_ or [], "events": events or []}
    imgs = []
    for p in figures or []:
        try:
            b64 = base64.b64encode(Path(p).read_bytes()).decode("ascii")
        except OSError:
            continue
        imgs.append(f'<img alt="{html.escape(Path(p).name)}" src="data:image/png;base64,{b64}">')
    payload = json.dumps(data, allow_nan=False).replace("</", "<\\/")  # no "</script>" inside
    help_ = (
        "Drag across a trend to zoom, double-click to reset; the legend reads the values under the cursor. "
        "Vertical lines: retrains (green accepted, red refused)."
        if data["trends"]
        else ""
    )
    page = f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>{html.escape(title)}</title>
<style>{css}{_STYLE}</style></head>
<body data-charts="0" data-errors="0">
<h1>{html.escape(title)}</h1>
<p class="note">{html.escape(note)} {help_}</p>
<div id="charts"></div>
<h2>Report</h2>
<pre>{html.escape(text)}</pre>
{tables}
<h2>Figures</h2>
{"".join(imgs) or '<p class="note">no figures (made without plots)</p>'}
<script id="data" type="application/json">{payload}</script>
<script>{js}</script>
<script>{_SCRIPT}</script>
</body></html>
"""
    write_text_atomic(out, page)
    return out


def write_html_report(
    d: dict[str, Any],
    rep: dict[str, Any],
    out: str | os.PathLike[str],
    title: str = "sagtwin_ros: tracking run",
    max_points: int = MAX_POINTS,
) -> Path:
    """Write the report of a decoded bag ``d`` and its ``rep`` (:func:`graph_report`) to ``out``
    (atomically: a half-written file never looks complete). Returns the path."""
    t0 = float(rep.get("start_s") or 0.0)
    events = [
        {"t": float(ev["t_s"]) + t0, "accepted": bool(ev.get("accepted"))}
        for ev in rep.get("retrain_events", [])
    ]
    trs = trends(d, max_points)
    dt = float(d["instant_s"]) if math.isfinite(d["instant_s"]) else 30.0
    n_points = sum(len(tr["x"]) for tr in trs)
    note = (
        f"{rep.get('instants', 0):,} instants, {rep.get('forecasts', 0):,} forecasts, "
        f"bag {rep.get('bag', '')}. "
        f"Long runs are thinned to {max_points:,} points per trend keeping every bucket's minimum and "
        f"maximum ({n_points:,} points drawn)."
    )
    tables = f"<h2>Forecast errors per horizon (% of measured)</h2>\n{forecast_table(rep, dt)}"
    return write_html_page(
        out, title, note, trs, events, str(rep.get("text", "")), tables, list(rep.get("plots", []))
    )
