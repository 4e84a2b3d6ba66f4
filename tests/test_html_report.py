"""The self-contained HTML report: the min/max thinning, and a real bag's report opened from a file
in headless Chromium (Debian's package; ``make test`` installs it when root)."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest

from sagtwin_ros import scenarios as sc
from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.html_report import minmax_downsample

CHROMIUM = os.environ.get("CHROMIUM", "/usr/bin/chromium")
#: flags for a headless Chromium on a machine without a network or a display (no sandbox: root)
CHROMIUM_FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--virtual-time-budget=10000",
]


def test_minmax_thinning_keeps_every_extreme_in_time_order() -> None:
    rng = np.random.default_rng(3)
    x = np.arange(10_000, dtype=float)
    y = np.column_stack([rng.normal(size=x.size), np.cumsum(rng.normal(size=x.size))])
    y[1234, 0], y[8765, 0] = 50.0, -50.0  # two spikes that a stride would miss
    y[2000:2600, 1] = np.nan  # a gap: whole buckets without a value stay empty
    xs, ys = minmax_downsample(x, y, 400)
    assert len(xs) == 400 and ys.shape == (400, 2)
    assert np.all(np.diff(xs) >= 0)
    for j in range(2):
        assert np.nanmax(ys[:, j]) == np.nanmax(y[:, j]) and np.nanmin(ys[:, j]) == np.nanmin(y[:, j])
    # each bucket: its own min and max, in the order they came
    b = int(np.searchsorted(xs, 1234.0, side="right") - 1) // 2
    lo, hi = int(xs[2 * b]), int(xs[2 * b + 1]) + 1
    assert set(ys[2 * b : 2 * b + 2, 0]) == {y[lo:hi, 0].min(), y[lo:hi, 0].max()}
    assert np.isnan(ys[(xs > 2100) & (xs < 2500), 1]).all()
    same_x, same_y = minmax_downsample(x[:300], y[:300], 400)  # short: unchanged
    assert np.array_equal(same_x, x[:300]) and np.array_equal(same_y, y[:300], equal_nan=True)
    with pytest.raises(SagtwinError, match="max_points"):
        minmax_downsample(x, y, 1)


@pytest.fixture(scope="module")
def tracking_bag(small_model, small_dataset, tmp_path_factory) -> Path:
    """A 3-h tracking run of the graph (``sagtwin launch``), its bag."""
    sc.run_calibrate(small_model, small_dataset, progress=False)
    bag_dir = tmp_path_factory.mktemp("html") / "bags"
    cmd = [
        sys.executable, "-m", "sagtwin_ros", "launch", "--model", str(small_model),
        "--dataset", str(small_dataset), "--bag-dir", str(bag_dir), "--mode", "tracking",
        "--scenario", "ore_hardness_10", "--hours", "3",
    ]  # fmt: skip
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=os.environ.copy())
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    (bag,) = sorted(bag_dir.glob("*.mcap"))
    return bag


@pytest.fixture(scope="module")
def report(tracking_bag, tmp_path_factory) -> tuple[Path, str]:
    """``sagtwin report BAG --html run.html --plots DIR`` (the CLI, a real process)."""
    out = tmp_path_factory.mktemp("report")
    html = out / "run.html"
    bag = tracking_bag
    cmd = [sys.executable, "-m", "sagtwin_ros", "report", str(bag), "--html", str(html), "--plots", str(out)]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=os.environ.copy())
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    assert f"interactive report: {html}" in res.stdout
    return html, html.read_text(encoding="utf-8")


def test_the_report_is_one_file_with_its_data_scripts_and_figures_inside(report) -> None:
    html, page = report
    # nothing to fetch: no external script, style sheet or image
    assert not re.search(r"""(src|href)\s*=\s*["']?(https?:)?//""", page)
    assert "<script src" not in page and "<link" not in page
    assert page.count('src="data:image/png;base64,') == 2  # the run's two figures
    data = json.loads(re.search(r'<script id="data" type="application/json">(.*?)</script>', page, re.S)[1])
    titles = [tr["title"] for tr in data["trends"]]
    assert titles[:3] == [
        "Bearing pressure, kPa",
        "Motor power, kW",
        "One-step prediction error, % of measured",
    ]
    assert len(data["trends"]) == 5
    n = len(data["trends"][2]["x"])
    assert n == 360  # 3 h of 30-s instants, below the thinning threshold: every instant
    pressure = data["trends"][0]
    measured = [v for v in pressure["y"][0] if v is not None]
    assert len(measured) == 360 and all(5000 < v < 8000 for v in measured)
    assert sum(v is not None for v in pressure["y"][1]) > 200  # forecasts +30 s, at the instant they aim at
    assert "graph run: 360 instants tracked" in page  # the text report
    assert "Forecast errors per horizon" in page and "<table>" in page
    # written atomically: no temporary file left beside it
    assert sorted(p.name for p in html.parent.iterdir() if p.suffix not in (".png",)) == ["run.html"]


def test_a_bag_without_a_tracking_run_is_a_one_line_error(tmp_path) -> None:
    sample = Path(__file__).resolve().parents[1] / "bags" / "sample_nominal.mcap"  # measurements only
    out = tmp_path / "r.html"
    res = subprocess.run(
        [sys.executable, "-m", "sagtwin_ros", "report", str(sample), "--html", str(out)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert res.returncode == 2 and "Traceback" not in res.stderr
    assert res.stderr.strip().splitlines() == [
        f"sagtwin: error: {sample}: no prediction errors in it, so no tracking run to report (a measurement "
        f"bag? run the twin on it: sagtwin replay {sample})"
    ]
    assert not out.exists()


def test_headless_chromium_renders_every_trend_with_data_and_no_script_error(report, tmp_path) -> None:
    if not (os.path.isfile(CHROMIUM) and os.access(CHROMIUM, os.X_OK)):
        if os.environ.get("CI"):
            pytest.fail(f"{CHROMIUM} is missing in CI ('make test' installs Debian's chromium as root)")
        pytest.skip(f"no {CHROMIUM}: install Debian's chromium ('make test' does it when root)")
    html, _ = report
    url = html.resolve().as_uri()
    profile = tempfile.mkdtemp(prefix="chromium_")
    try:
        dom = subprocess.run(
            [
                CHROMIUM,
                *CHROMIUM_FLAGS,
                f"--user-data-dir={profile}",
                "--enable-logging=stderr",
                "--dump-dom",
                url,
            ],
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert dom.returncode == 0, dom.stderr[-2000:]
        body = re.search(r"<body[^>]*>", dom.stdout)
        assert body, dom.stdout[:2000]
        assert 'data-charts="5"' in body[0] and 'data-errors="0"' in body[0], (body[0], dom.stderr[-2000:])
        assert "Uncaught" not in dom.stderr, dom.stderr[-2000:]  # the console's script errors
        assert dom.stdout.count('class="uplot') >= 5  # uPlot built its charts in the DOM
        shot = tmp_path / "shot.png"
        res = subprocess.run(
            [CHROMIUM, *CHROMIUM_FLAGS, f"--user-data-dir={profile}", "--window-size=1400,1800",
             f"--screenshot={shot}", url],
            capture_output=True,
            text=True,
            timeout=120,
        )  # fmt: skip
        assert res.returncode == 0 and shot.is_file(), res.stderr[-2000:]
    finally:
        shutil.rmtree(profile, ignore_errors=True)
    from matplotlib.image import imread

    img = imread(shot)[..., :3]
    assert img.shape[:2] == (1800, 1400)
    # not a blank page: a fair share of pixels is ink, and the trends' colours are there
    ink = (img.sum(axis=2) < 2.4).mean()
    assert ink > 0.02, ink
    blue = ((img[..., 2] > 0.6) & (img[..., 0] < 0.3)).sum()  # the measured series (#1f77b4)
    assert blue > 500, blue
