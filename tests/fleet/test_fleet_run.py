"""A tiny simulated fleet end to end: Ray on a real local cluster, the local pool killed
mid-run and resumed, a task's streams against a real ``hrsg replay`` on its slice, the
fleet report in headless Chromium, DuckDB over the dataset, a bad unit reported.

One fleet (a leaking unit and one whose spray meter reads an offset, 30 min each, 15 min
periods, 5 min warm-up, the three runs; and a unit whose file does not fit its tag map),
run twice:
once on Ray (one cluster start), once on the local pool killed after its first results and
rerun; both datasets must be identical."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from hrsg.cli import main
from pipeline.fleet.spec import load_fleet
from pipeline.fleet.synth import SynthUnit, fleet_toml, write_unit
from pipeline.fleet.tasks import iso
from services.fleet.dataset import query
from services.fleet.driver import run_fleet
from services.fleet.engines import RayEngine
from services.mcap_store import iter_messages
from tests.analysis.test_report import near, screenshot

ROOT = Path(__file__).resolve().parents[2]
UNITS = (SynthUnit("l1", seed=12, leak_kg_s=0.7),
         SynthUnit("m1", seed=13, meter_offset_kg_s=0.45))
RUNS = ("shadow", "twin:proposed", "twin:baseline")
NS = 1_000_000_000


@pytest.fixture(scope="module")
def fleet(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("fleet")
    for u in UNITS:
        write_unit(u, 0.5, d, per_day=False)
    bad = d / "bad"
    bad.mkdir()
    (bad / "bad.csv").write_text("Tag,Timestamp,Value,Status\nNOPE,2025-03-03 00:00:00,1,Good\n")
    (bad / "bad.csv.tags.toml").write_text((d / "m1" / "m1.csv.tags.toml").read_text())
    text = fleet_toml(list(UNITS), split="15m", warmup="5m", runs=RUNS,
                      extra="fit_hours = 0.25")
    text += '\n[[units]]\nname = "bad"\nfiles = ["bad/*.csv"]\n'
    (d / "fleet.toml").write_text(text)
    return d


@pytest.fixture(scope="module")
def ray_run(fleet: Path) -> Path:
    out = fleet / "out-ray"
    engine = RayEngine(jobs=2, retries=1)
    try:
        res = run_fleet(load_fleet(fleet / "fleet.toml"), out, engine, quiet=True)
    finally:
        engine.close()
    assert res.planned == 4 and res.ran == 4 and res.skipped == 0
    return out


def _table(out: Path) -> list[dict[str, object]]:
    rows: list[dict[str, object]] = pq.read_table(out / "fleet.parquet").to_pylist()
    return rows


def test_ray_runs_every_task_and_reports_the_bad_unit(ray_run: Path) -> None:
    rows = _table(ray_run)
    ok = [r for r in rows if r["status"] == "ok"]
    assert len(ok) == 4 and {r["unit"] for r in ok} == {"l1", "m1"}
    (bad,) = [r for r in rows if r["status"] != "ok"]
    assert bad["unit"] == "bad"
    assert "bad.csv" in str(bad["error"]) and "\n" not in str(bad["error"])
    assert all(r["leak_state"] == "confirmed" and r["leak_cause"] == "leak"
                        for r in ok if r["unit"] == "l1")
    assert all(r["leak_cause"] == "meter_offset" and r["leak_water_kg"] == 0.0
               and abs(float(r["leak_meter_offset_kg_s"]) - 0.45) < 0.05  # type: ignore[arg-type]
               for r in ok if r["unit"] == "m1")
    # each period holds 15 min of 1 s ticks in every run
    assert all(r[f"{lab}_ticks"] == 900 for r in ok
               for lab in ("shadow", "twin_proposed", "twin_baseline"))


def test_local_engine_killed_mid_run_resumes_to_the_same_dataset(fleet: Path,
                                                                ray_run: Path) -> None:
    out = fleet / "out-local"
    cmd = [sys.executable, "-m", "hrsg.cli", "-q", "fleet", "run", str(fleet / "fleet.toml"),
           "--out", str(out), "--engine", "local", "--jobs", "2", "--no-report"]
    p = subprocess.Popen(cmd, cwd=ROOT, start_new_session=True, stdout=subprocess.DEVNULL,
                         stderr=subprocess.PIPE)
    deadline = time.monotonic() + 120
    done: list[Path] = []
    try:
        while time.monotonic() < deadline and p.poll() is None:
            done = sorted(out.glob("tasks/*/*/result.json"))
            if done:
                break
            time.sleep(0.05)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)  # the driver and its pool workers
        p.wait(timeout=30)
    assert 1 <= len(done) < 4, f"killed too late: {len(done)} results ({p.returncode})"
    before = {f: (f.stat().st_mtime_ns, json.loads(f.read_text())["pid"]) for f in done}
    assert not (out / "fleet.parquet").exists()
    rc = main(["-q", "fleet", "run", str(fleet / "fleet.toml"), "--out", str(out),
               "--jobs", "2", "--no-report"])
    assert rc == 1  # the bad unit failed; everything else completed
    for f, (mtime, pid) in before.items():  # done tasks were not redone
        assert f.stat().st_mtime_ns == mtime and json.loads(f.read_text())["pid"] == pid
    assert len(list(out.glob("tasks/*/*/result.json"))) == 4
    a, b = pq.read_table(out / "fleet.parquet"), pq.read_table(ray_run / "fleet.parquet")
    assert a.equals(b)  # local == ray, resumed == uninterrupted
    assert (out / "fleet.parquet").read_bytes() == (ray_run / "fleet.parquet").read_bytes()


def _streams(path: Path, start_ns: int) -> dict[str, list[dict[str, object]]]:
    out: dict[str, list[dict[str, object]]] = {}
    for m in iter_messages(path):
        stream = m.topic.split("/", 2)[2]
        if stream.startswith("health") or stream == "raw":
            continue
        d = json.loads(m.payload)
        if d["t_ns"] < start_ns:
            continue
        if stream == "event" and (d["source"] not in ("estimator", "leakage", "gains",
                                                       "controller")
                                  or d["kind"] == "service.end"):
            continue
        out.setdefault(stream, []).append(d)
    if "event" in out:  # several publishers: their interleaving is not part of the stream
        out["event"].sort(key=lambda e: (e["t_ns"], e["source"], e["seq"]))
    return out


@pytest.mark.parametrize(("run", "period"), [("shadow", 0), ("twin:proposed", 1)])
def test_task_streams_equal_hrsg_replay_on_its_slice(fleet: Path, ray_run: Path,
                                                     tmp_path: Path, run: str,
                                                     period: int) -> None:
    """Period 0 starts with the data (the detector's events fall in it); period 1's
    warm-up lies in period 0 (its outputs discarded, its state carried)."""
    task_dir = sorted((ray_run / "tasks" / "l1").iterdir())[period]
    result = json.loads((task_dir / "result.json").read_text())
    start, end = int(result["row"]["start"]), int(result["row"]["end"])
    ref = tmp_path / "ref.mcap"
    mode = ["--mode", "twin", "--controller", "proposed"] if run != "shadow" else []
    p = subprocess.run([sys.executable, "-m", "hrsg.cli", "-q", "replay",
                        str(fleet / "l1" / "l1.csv"), "--start", iso(start - 5 * 60 * NS),
                        "--end", iso(end - NS), "--afap", "--fit-hours", "0.25", *mode,
                        "--record", str(ref)], cwd=ROOT, capture_output=True, text=True,
                       timeout=300)
    assert p.returncode == 0, p.stderr
    label = "shadow" if run == "shadow" else "twin_proposed"
    ours, theirs = _streams(task_dir / f"{label}.mcap", start), _streams(ref, start)
    want = {"sample", "estimate", "leak", "gains", "command"}
    if run != "shadow":
        want.add("disturbance")
    assert set(ours) == set(theirs) and want <= set(ours)
    for stream in want:
        assert len(ours[stream]) == 900, stream
    for stream in sorted(ours):
        assert ours[stream] == theirs[stream], stream  # same decisions, same values
    assert "confirmed" in {m["state"] for m in ours["leak"]}  # the detector had work
    if period == 0:
        assert {"leak.suspected", "leak.confirmed"} <= {e["kind"] for e in ours["event"]}


def test_fleet_report_ranks_the_leak_unit_first_and_renders(ray_run: Path) -> None:
    rc = main(["-q", "fleet", "report", str(ray_run)])
    assert rc == 0
    html = ray_run / "report.html"
    page = html.read_text(encoding="utf-8")
    ranking = page.split("Units ranked by leak evidence", 1)[1].split("</table>", 1)[0]
    assert ranking.index("<td>l1</td>") < ranking.index("<td>m1</td>") \
        < ranking.index("<td>bad</td>")  # the leak first, the unit without results last
    assert 'href="tasks/l1/' in page and "compare.html" in page
    for link in [s.split('"', 1)[0] for s in page.split('href="')[1:]]:
        assert (ray_run / link).is_file(), link
    img = np.asarray(screenshot(html, ray_run / "report.png", ray_run / "profile"))
    white = np.all(img >= 245, axis=2)
    assert 0.03 < 1.0 - white.mean() < 0.9
    assert near(img, "#17324d") > 20_000  # header bar
    assert near(img, "#d62728") > 500  # the leak unit's evidence bar and row marker
    assert near(img, "#1f77b4", tol=30) > 300  # the proposed twin's boxes and bars


def test_duckdb_query_agrees_with_pyarrow(ray_run: Path) -> None:
    names, rows = query(ray_run, "SELECT unit, count(*) AS n, sum(leak_water_kg) AS water "
                        "FROM fleet WHERE status = 'ok' GROUP BY unit ORDER BY water DESC")
    assert names == ["unit", "n", "water"]
    assert rows[0][0] == "l1" and [r[1] for r in rows] == [2, 2]
    t = _table(ray_run)
    for unit, _, water in rows:
        assert water == pytest.approx(sum(float(r["leak_water_kg"]) for r in t  # type: ignore[arg-type]
                                          if r["unit"] == unit and r["status"] == "ok"))
    (n,), = query(ray_run, 'SELECT count(*) FROM fleet WHERE "end" > start')[1]
    assert n == 4


def test_query_errors_are_one_line(ray_run: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["fleet", "query", str(ray_run), "SELECT nope FROM fleet"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("hrsg fleet: error: query:") and "\n" not in err
