"""The HTML report: self-contained, deterministic, and rendered by headless Chromium into a
screenshot that is not blank (the plots drew, with no network)."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from PIL import Image

from pipeline.report.analysis import Analysis, analyze
from pipeline.report.decimate import minmax_indices
from pipeline.report.html import COLOURS, ROWS, build_figure, render_report
from services.storage import runlog
from tests.analysis.runs import KEY, closed_loop_run, write_mcap

WINDOW = (1400, 2200)


def chromium() -> str:
    exe = shutil.which("chromium") or shutil.which("chromium-browser") or \
        shutil.which("google-chrome")
    if exe is None:
        pytest.fail("headless Chromium is required for the report test: install it with "
                    "`make system-deps` (apt-get install chromium)")
    return exe


def screenshot(html: Path, png: Path, profile: Path) -> Image.Image:
    """Render ``html`` offline (a proxy that refuses every connection) into ``png``."""
    cmd = [
        chromium(), "--headless", "--no-sandbox", "--disable-gpu",
        "--disable-background-networking", "--no-first-run", "--hide-scrollbars",
        f"--user-data-dir={profile}", f"--window-size={WINDOW[0]},{WINDOW[1]}",
        "--proxy-server=127.0.0.1:9", "--proxy-bypass-list=<-loopback>",
        "--virtual-time-budget=15000", f"--screenshot={png}", html.as_uri(),
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0 and png.exists(), proc.stderr[-2000:]
    return Image.open(png).convert("RGB")


def near(img: np.ndarray, hex_colour: str, tol: int = 12) -> int:
    rgb = np.array([int(hex_colour[i : i + 2], 16) for i in (1, 3, 5)])
    return int(np.count_nonzero(np.abs(img.astype(int) - rgb).max(axis=2) <= tol))


@pytest.fixture(scope="module")
def loop(tmp_path_factory: pytest.TempPathFactory) -> tuple[Analysis, Path]:
    d = tmp_path_factory.mktemp("report")
    run = closed_loop_run(hours=0.5, leak_at_s=1200.0, ramp_at_s=300.0)
    path = run.write(d / "proposed.mcap")
    return analyze(runlog.read_run(path), truth=run.truth, label="proposed"), d


def test_report_is_self_contained_and_deterministic(loop: tuple[Analysis, Path]) -> None:
    a, _ = loop
    page = render_report([a])
    assert page == render_report([a])
    assert not re.search(r"<script[^>]+\bsrc=", page)
    assert not re.search(r"<link[^>]+\bhref=", page)
    assert not re.search(r"<img[^>]+\bsrc=[\"']?https?:", page)
    assert "Plotly.newPlot" in page
    for text in ("RMSE of e", "leak detection delay", "hrsg/u1/sample", "loop-proposed",
                 "leak.confirmed"):
        assert text in page


def test_report_renders_in_headless_chromium(loop: tuple[Analysis, Path]) -> None:
    a, d = loop
    html = d / "report.html"
    html.write_text(render_report([a]), encoding="utf-8")
    img = np.asarray(screenshot(html, d / "report.png", d / "profile"))
    assert img.shape[:2] == (WINDOW[1], WINDOW[0])
    white = np.all(img >= 245, axis=2)
    assert 0.05 < 1.0 - white.mean() < 0.9  # neither blank nor a solid fill
    quantised = {tuple(c) for c in (img[::4, ::4] // 16).reshape(-1, 3).tolist()}
    assert len(quantised) > 40  # many distinct colours: text, tables, traces
    # The page's own styling, and the plot traces drawn by plotly.js (offline).
    assert near(img, "#17324d") > 20_000  # header bar
    assert near(img, COLOURS["T_sh_out"]) > 2_000  # measured temperature trace
    assert near(img, COLOURS["hh"], tol=20) > 300  # high-high line, red alarm blocks


def test_comparison_report_renders(loop: tuple[Analysis, Path]) -> None:
    a, d = loop
    run_b = closed_loop_run(hours=0.5, controller="baseline", kp=0.3, ki=0.005,
                            leak_at_s=1200.0, ramp_at_s=300.0)
    b = analyze(runlog.read_run(run_b.write(d / "baseline.mcap")), truth=run_b.truth,
                label="baseline")
    html = d / "compare.html"
    html.write_text(render_report([b, a]), encoding="utf-8")
    page = html.read_text(encoding="utf-8")
    assert "baseline vs proposed" in page and "proposed − baseline" in page
    img = np.asarray(screenshot(html, d / "compare.png", d / "profile2"))
    assert near(img, "#1f77b4") > 1_000 and near(img, "#ff7f0e") > 1_000  # run A, run B


def test_report_of_a_replay_only_run_says_what_is_missing(tmp_path: Path) -> None:
    run = closed_loop_run(hours=0.2)
    msgs = [(t, x) for t, x in run.msgs if t == KEY + "sample"]
    a = analyze(runlog.read_run(write_mcap(tmp_path / "r.mcap", msgs)))
    # Every row holds a trace (an invisible one when empty): plotly draws a subplot only
    # then, and a note placed in an undrawn subplot lands at the epoch on the time axis.
    fig = build_figure([a])
    used = {tr.xaxis or "x" for tr in fig.data}
    assert used == {"x"} | {f"x{r}" for r in range(2, len(ROWS) + 1)}
    xs = [x for tr in fig.data for x in tr.x if x is not None]
    first = a.series["T_sh_out"].t_ns
    assert min(xs) >= first[0] / 1e6 - 1 and max(xs) <= first[-1] / 1e6 + 1
    page = render_report([a])
    assert "not in this run: no gains stream recorded" in page
    assert "not in this run: no leak stream recorded" in page
    assert "no leak stream: leak KPIs are null" in page


@settings(max_examples=80, deadline=None)
@given(
    st.lists(st.one_of(st.floats(-1e6, 1e6), st.just(float("nan"))), min_size=1, max_size=400),
    st.integers(2, 60),
)
def test_decimation_keeps_extremes_and_gaps(ys: list[float], max_points: int) -> None:
    y = np.array(ys)
    idx = minmax_indices(y, max_points)
    assert np.all(np.diff(idx) > 0) and idx[0] >= 0 and idx[-1] < len(y)
    assert len(idx) <= max(len(y) if len(y) <= max_points else 0, 3 * (max_points // 2))
    kept = y[idx]
    fin = y[np.isfinite(y)]
    if len(fin):
        assert np.nanmax(kept) == fin.max() and np.nanmin(kept) == fin.min()
    assert bool(np.isnan(kept).any()) == bool(np.isnan(y).any())
