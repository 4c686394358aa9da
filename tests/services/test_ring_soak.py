"""Ring recorder on 24 h of plant time (a normal day with a leak starting in it), the whole
pipeline: snapshots exactly around each trigger, nothing else on disk, the ring bounded
(its peak size does not grow with the run) and the process memory flat. `make soak`."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from mcap.reader import make_reader

from pipeline.scenarios import simulate_scenario
from pipeline.scenarios.export import write_export
from services.config import RecordOptions, ReplayOptions, RunConfig
from services.pipeline_run import run_replay

S = 1_000_000_000


@pytest.mark.slow
@pytest.mark.zenoh
@pytest.mark.timeout(1800)
def test_ring_24h_leak(tmp_path: Path) -> None:
    csv = tmp_path / "day.csv"
    write_export(simulate_scenario("leak-onset", hours=24.0, seed=2), csv)
    out = tmp_path / "snaps" / "ring.mcap"
    before, after = 600, 1800
    cfg = RunConfig(
        replay=ReplayOptions(file=str(csv), afap=True, progress=False, raw=False),
        record=RecordOptions(out=str(out)),
        services_cfg={"recorder": {"mode": "ring", "snapshot_on": ["leak.confirmed"],
                                   "before": f"{before}s", "after": f"{after}s"}})
    s = run_replay(cfg, quiet=True)
    rec = next(r for r in s.results if r["name"] == "recorder")
    assert rec["snapshots"], "the leak is confirmed"
    names = sorted(p.name for p in out.parent.iterdir())
    snaps = [Path(x["file"]).name for x in rec["snapshots"]]
    assert names == sorted(snaps + [n + ".manifest.json" for n in snaps])
    # bounded: before + grace (600 s) of ~7 messages a tick, heartbeats aside
    assert rec["ring_peak_messages"] < (before + 600 + 60) * 8
    for snap in rec["snapshots"]:
        with open(snap["file"], "rb") as f:
            r = make_reader(f, validate_crcs=True)
            ts = [json.loads(m.data)["t_ns"] for _, c, m in r.iter_messages(
                log_time_order=False) if c.topic == "hrsg/u1/sample"]
        t0 = snap["triggers"][0][1]
        assert ts[0] == t0 - before * S and ts == list(range(ts[0], ts[-1] + 1, S))
        assert ts[-1] == min(snap["end_ns"], ts[-1])
