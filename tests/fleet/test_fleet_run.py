"""A tiny simulated fleet end to end: Ray on a real local Ray cluster, the local pool
resuming it, a task's streams against a real ``hrsg replay`` on its slice, the fleet
report, DuckDB over the dataset, a bad unit reported.

The fleet: ``l1`` leaks from its first tick (30 min, two 15 min periods, 5 min warm-up)
and has a unit model in its tag map (``[unit] model``: a reference model with its own
valve statistics and noise, identified on the healthy ``ramp-3mw`` recording of the same
plant); ``m1``'s spray meter reads an offset (15 min, one period, the model identified
from the slice) and its SH outlet thermocouple is out for two minutes (``I/O Timeout``),
so its controller and gains hold; ``bad``'s file does not fit its tag map. Each task runs
shadow and both twins. Run once on Ray (one cluster start); the local engine then resumes
a copy with one task undone (and, in the slow test, the driver is killed mid-run and
rerun): every dataset must be identical, byte for byte."""

from __future__ import annotations

import json
import os
import re
import shutil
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
from services.storage.mcap_store import iter_messages
from tests.analysis.test_report import near, screenshot

ROOT = Path(__file__).resolve().parents[2]
L1 = SynthUnit("l1", seed=12, leak_kg_s=0.7)
M1 = SynthUnit("m1", seed=13, meter_offset_kg_s=0.45)
RUNS = ("shadow", "twin:proposed", "twin:baseline")
LABELS = ("shadow", "twin_proposed", "twin_baseline")
REFERENCE = ROOT / "recordings" / "ramp-3mw" / "ramp-3mw.csv"  # healthy, the same plant
NS = 1_000_000_000
OUTAGE = ("01:05:00", "01:07:00")  # m1's T_sh_out out (local time of its export)


def _reference_model(out: Path) -> None:
    """A unit model as ``hrsg fit`` would leave one: identified on healthy operation, with
    the ``[valve_fit]`` and ``[noise]`` of its own window."""
    from pipeline.identify.modelfile import save_model
    from services.runtime.config import ReplayOptions, RunConfig
    from services.stages.model import prepare_run_model, with_model_options

    cfg = with_model_options(RunConfig(replay=ReplayOptions(file=str(REFERENCE)),
                                       services=("replay", "estimator")),
                             fit_hours=1.0, worker=False)
    _, rm, _ = prepare_run_model(cfg)
    assert rm is not None and rm.valve_fit is not None and rm.model.valve_fit
    save_model(rm.model, out)


def _thermocouple_out(csv: Path, tag: str) -> None:
    """``tag`` reads ``I/O Timeout`` (status Bad) over OUTAGE: its records there replaced
    by one digital state at the start."""
    lines = csv.read_text().splitlines()
    a, b = OUTAGE
    keep = [ln for ln in lines if not (ln.startswith(tag + ",")
                                       and a <= ln.split(",")[1][-8:] < b)]
    stamp = lines[1].split(",")[1][:-8]
    keep.append(f"{tag},{stamp}{a},I/O Timeout,Bad")
    csv.write_text("\n".join(keep) + "\n")


@pytest.fixture(scope="module")
def fleet(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("fleet")
    (l1,) = write_unit(L1, 0.5, d, per_day=False)
    (m1,) = write_unit(M1, 0.25, d, per_day=False)
    _reference_model(d / "l1" / "l1.model.toml")
    with open(f"{l1}.tags.toml", "a") as f:
        f.write('\n[unit]\nmodel = "l1.model.toml"\n')
    tags = m1.with_name(m1.name + ".tags.toml").read_text()
    tag = re.search(r'\[signals\.T_sh_out\][^\n]*\ntag = "([^"]+)"', tags)
    assert tag is not None
    _thermocouple_out(m1, tag.group(1))
    bad = d / "bad"
    bad.mkdir()
    (bad / "bad.csv").write_text("Tag,Timestamp,Value,Status\nNOPE,2025-03-03 00:00:00,1,Good\n")
    (bad / "bad.csv.tags.toml").write_text(tags)
    text = fleet_toml([L1, M1], split="15m", warmup="5m", runs=RUNS, extra="fit_hours = 0.25")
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
    assert res.planned == 3 and res.ran == 3 and res.skipped == 0
    return out


def _table(out: Path) -> list[dict[str, object]]:
    rows: list[dict[str, object]] = pq.read_table(out / "fleet.parquet").to_pylist()
    return rows


def _result(out: Path, unit: str, period: int) -> tuple[Path, dict[str, object]]:
    task_dir = sorted((out / "tasks" / unit).iterdir())[period]
    return task_dir, json.loads((task_dir / "result.json").read_text())


def test_ray_runs_every_task_and_reports_the_bad_unit(ray_run: Path) -> None:
    rows = _table(ray_run)
    ok = [r for r in rows if r["status"] == "ok"]
    assert len(ok) == 3 and {r["unit"] for r in ok} == {"l1", "m1"}
    (bad,) = [r for r in rows if r["status"] != "ok"]
    assert bad["unit"] == "bad"
    assert "bad.csv" in str(bad["error"]) and "\n" not in str(bad["error"])
    # l1 leaks from its first tick: with its unit model the leak is seen in every period,
    # the second one's slice included (it begins with the leak present)
    assert all(r["leak_state"] == "confirmed" and r["leak_cause"] == "leak"
               for r in ok if r["unit"] == "l1")
    assert all(r["leak_cause"] == "meter_offset" and r["leak_water_kg"] == 0.0
               and abs(float(r["leak_meter_offset_kg_s"]) - 0.45) < 0.05  # type: ignore[arg-type]
               for r in ok if r["unit"] == "m1")
    # each period holds 15 min of 1 s ticks in every run
    assert all(r[f"{lab}_ticks"] == 900 for r in ok for lab in LABELS)
    for r in ok:  # held fractions: every service of the run has one, in [0, 1]
        for lab in LABELS:
            for svc in ("estimator", "leakage", "controller"):
                assert 0.0 <= float(r[f"{lab}_{svc}_held_frac"]) <= 1.0  # type: ignore[arg-type]
        assert r["twin_baseline_gains_held_frac"] is None  # no PINN for the baseline
    (m1,) = [r for r in ok if r["unit"] == "m1"]
    assert float(m1["shadow_controller_held_frac"]) > 0.05  # type: ignore[arg-type]
    assert m1["shadow_controller_held_reason"] is not None
    _, res = _result(ray_run, "l1", 1)
    assert "l1.model.toml" in str(res["model"]) and "loaded from" in str(res["model"])
    assert any("nothing learnt from" in w for w in res["model_warnings"])  # type: ignore[attr-defined]
    _, res = _result(ray_run, "m1", 0)
    assert "identified from" in str(res["model"])


def test_local_engine_resumes_to_the_same_dataset(fleet: Path, ray_run: Path) -> None:
    """The local pool on a copy of Ray's results with one task undone: it runs that one
    only, and the dataset is Ray's, byte for byte."""
    out = fleet / "out-local"
    shutil.copytree(ray_run, out)
    (out / "fleet.parquet").unlink()
    undone, _ = _result(out, "l1", 0)
    (undone / "result.json").unlink()
    done = sorted(out.glob("tasks/*/*/result.json"))
    before = {f: (f.stat().st_mtime_ns, json.loads(f.read_text())["pid"]) for f in done}
    rc = main(["-q", "fleet", "run", str(fleet / "fleet.toml"), "--out", str(out),
               "--jobs", "1", "--no-report"])
    assert rc == 1  # the bad unit failed; everything else completed
    for f, (mtime, pid) in before.items():  # done tasks were not redone
        assert f.stat().st_mtime_ns == mtime and json.loads(f.read_text())["pid"] == pid
    _, redone = _result(out, "l1", 0)
    assert redone["pid"] != _result(ray_run, "l1", 0)[1]["pid"]
    assert (out / "fleet.parquet").read_bytes() == (ray_run / "fleet.parquet").read_bytes()


@pytest.mark.slow
def test_local_engine_killed_mid_run_resumes_to_the_same_dataset(fleet: Path,
                                                                ray_run: Path) -> None:
    out = fleet / "out-killed"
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
    assert 1 <= len(done) < 3, f"killed too late: {len(done)} results ({p.returncode})"
    before = {f: (f.stat().st_mtime_ns, json.loads(f.read_text())["pid"]) for f in done}
    assert not (out / "fleet.parquet").exists()
    rc = main(["-q", "fleet", "run", str(fleet / "fleet.toml"), "--out", str(out),
               "--jobs", "2", "--no-report"])
    assert rc == 1  # the bad unit failed; everything else completed
    for f, (mtime, pid) in before.items():  # done tasks were not redone
        assert f.stat().st_mtime_ns == mtime and json.loads(f.read_text())["pid"] == pid
    assert len(list(out.glob("tasks/*/*/result.json"))) == 3
    a, b = pq.read_table(out / "fleet.parquet"), pq.read_table(ray_run / "fleet.parquet")
    assert a.equals(b)  # local == ray, resumed == uninterrupted
    assert (out / "fleet.parquet").read_bytes() == (ray_run / "fleet.parquet").read_bytes()


SERVICES = ("estimator", "leakage", "gains", "controller", "plant")


def _streams(path: Path, start_ns: int) -> dict[str, list[dict[str, object]]]:
    """Every stream of the services (their events, ``service.end`` included) from
    ``start_ns``; the replay's and recorder's own and health apart."""
    out: dict[str, list[dict[str, object]]] = {}
    for m in iter_messages(path):
        stream = m.topic.split("/", 2)[2]
        if stream.startswith("health") or stream == "raw":
            continue
        d = json.loads(m.payload)
        if d["t_ns"] < start_ns or (stream == "event" and d["source"] not in SERVICES):
            continue
        out.setdefault(stream, []).append(d)
    if "event" in out:  # several publishers: their interleaving is not part of the stream
        out["event"].sort(key=lambda e: (e["t_ns"], e["source"], e["seq"]))
    return out


@pytest.mark.parametrize(("unit", "run", "period"), [("m1", "shadow", 0),
                                                      ("l1", "twin:proposed", 1)])
def test_task_streams_equal_hrsg_replay_on_its_slice(fleet: Path, ray_run: Path,
                                                     tmp_path: Path, unit: str, run: str,
                                                     period: int) -> None:
    """m1's period starts with the data (the start-up events fall in it, the model is
    identified from the slice, the outage holds its controller); l1's warm-up lies in its
    first period (its outputs discarded, its state carried) and its model is the tag
    map's unit model, which ``hrsg replay`` takes from the same tag map."""
    task_dir, result = _result(ray_run, unit, period)
    row = result["row"]
    assert isinstance(row, dict)
    start, end = int(row["start"]), int(row["end"])
    ref = tmp_path / "ref.mcap"
    mode = ["--mode", "twin", "--controller", "proposed"] if run != "shadow" else []
    assert main(["-q", "replay", str(fleet / unit / f"{unit}.csv"), "--start",
                 iso(start - 5 * 60 * NS), "--end", iso(end - NS), "--afap", "--fit-hours",
                 "0.25", *mode, "--record", str(ref)]) == 0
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
    ends = {e["source"]: e["data"] for e in ours["event"] if e["kind"] == "service.end"}
    assert set(ends) == {"estimator", "leakage", "gains", "controller"} | (
        {"plant"} if run != "shadow" else set())
    kinds = {e["kind"] for e in ours["event"]}
    if unit == "l1":
        assert "confirmed" in {m["state"] for m in ours["leak"]}  # the detector had work
        return
    assert {"model.ready", "leak.setup", "control.frozen"} <= kinds
    # The dataset's held fractions are what the services of hrsg replay counted (no warm-up
    # tick precedes this period).
    for svc in ("estimator", "leakage", "gains", "controller"):
        data = ends[svc]
        assert isinstance(data, dict)
        held = sum(data["frozen_ticks"].values())
        assert round(float(row[f"shadow_{svc}_held_frac"]) * data["ticks"]) == held, svc
    assert sum(ends["controller"]["frozen_ticks"].values()) > 45  # type: ignore[union-attr]


def test_fleet_report_ranks_the_leak_unit_first_and_links_every_task(ray_run: Path) -> None:
    rc = main(["-q", "fleet", "report", str(ray_run)])
    assert rc == 0
    page = (ray_run / "report.html").read_text(encoding="utf-8")
    ranking = page.split("Units ranked by leak evidence", 1)[1].split("</table>", 1)[0]
    assert ranking.index("<td>l1</td>") < ranking.index("<td>m1</td>") \
        < ranking.index("<td>bad</td>")  # the leak first, the unit without results last
    assert 'href="tasks/l1/' in page and "compare.html" in page
    for link in [s.split('"', 1)[0] for s in page.split('href="')[1:]]:
        assert (ray_run / link).is_file(), link
    assert page.count("<svg") >= 2 and "#d62728" in page  # inline charts, leak colour


@pytest.mark.slow
def test_fleet_report_renders_in_headless_chromium(ray_run: Path) -> None:
    html = ray_run / "report.html"
    if not html.exists():
        assert main(["-q", "fleet", "report", str(ray_run)]) == 0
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
    assert rows[0][0] == "l1" and [r[1] for r in rows] == [2, 1]
    t = _table(ray_run)
    for unit, _, water in rows:
        assert water == pytest.approx(sum(float(r["leak_water_kg"]) for r in t  # type: ignore[arg-type]
                                          if r["unit"] == unit and r["status"] == "ok"))
    (n,), = query(ray_run, 'SELECT count(*) FROM fleet WHERE "end" > start')[1]
    assert n == 3


def test_query_errors_are_one_line(ray_run: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["fleet", "query", str(ray_run), "SELECT nope FROM fleet"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("hrsg fleet: error: query:") and "\n" not in err
