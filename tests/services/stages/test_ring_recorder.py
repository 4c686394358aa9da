"""Ring recorder (``[services.recorder] mode = "ring"``): snapshots from ``before`` ahead of
each trigger to ``after`` past it, one MCAP each, nothing else written. The real pipeline
on the bundled 2 h leak recording (a real leak.confirmed), checked with the mcap reader;
the options refused with the file, line and key. The ring's core: tests/ring."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from mcap.reader import make_reader

from services.runtime.config import RecordOptions, ReplayOptions, RunConfig
from services.runtime.pipeline_run import run_replay
from services.storage.mcap_store import verify
from tests.conftest import RECORDINGS

S = 1_000_000_000


@pytest.mark.zenoh
def test_ring_recorder_on_the_leak_recording(tmp_path: Path) -> None:
    """2 h of plant time, the whole pipeline; the leak detector's confirmation triggers."""
    src = RECORDINGS / "demo" / "demo-leak-ramp6.csv"
    out = tmp_path / "snaps" / "ring.mcap"
    before, after = 300, 600
    cfg = RunConfig(
        replay=ReplayOptions(file=str(src), afap=True, progress=False),
        record=RecordOptions(out=str(out)),
        services_cfg={"recorder": {"mode": "ring", "snapshot_on": ["leak.confirmed"],
                                   "before": f"{before}s", "after": f"{after}s"},
                      "gains": {"enabled": False}, "controller": {"enabled": False}})
    summary = run_replay(cfg, quiet=True)
    rec = next(r for r in summary.results if r["name"] == "recorder")
    triggers = rec["triggers"]
    assert triggers and rec["snapshots"], "the leak is confirmed at least once"
    files = sorted(p.name for p in out.parent.iterdir())
    snaps = [s["file"] for s in rec["snapshots"]]
    assert files == sorted([Path(f).name for f in snaps]
                           + [Path(f).name + ".manifest.json" for f in snaps]), \
        "nothing but the snapshots and their manifests"
    assert not out.exists()
    assert rec["late"] == 0 and rec["short_snapshots"] == [], \
        f"every stream within the ring's allowance (lag {rec['max_lag_s']} s)"
    for snap in rec["snapshots"]:
        p = Path(snap["file"])
        assert verify(p).ok
        samples, kinds, meta = [], [], {}
        with open(p, "rb") as f:
            r = make_reader(f, validate_crcs=True)
            for _, ch, m in r.iter_messages(log_time_order=False):
                assert snap["start_ns"] <= m.log_time <= snap["end_ns"], ch.topic
                if ch.topic == "hrsg/u1/sample":
                    samples.append(json.loads(m.data)["t_ns"])
                elif ch.topic == "hrsg/u1/event":
                    kinds.append((json.loads(m.data)["kind"], m.log_time))
            meta = {x.name: dict(x.metadata) for x in r.iter_metadata()}
        assert "hrsg.run" in meta and meta["hrsg.snapshot"]["trigger"] == "leak.confirmed"
        t0 = snap["triggers"][0][1]
        assert ("leak.confirmed", t0) in kinds
        lo = max(t0 - before * S, summary_first(summary))
        hi = min(snap["end_ns"], summary_last(summary))
        assert samples[0] == lo and samples[-1] == hi, "exactly the window"
        assert samples == list(range(lo, hi + 1, S)), "every tick of it, once"
        for topic in ("hrsg/u1/estimate", "hrsg/u1/leak", "hrsg/u1/raw"):  # lagging streams
            st = verify(p).scan.topics[topic]
            assert st.first_t_ns is not None and st.last_t_ns is not None
            assert lo <= st.first_t_ns and st.last_t_ns <= hi


def summary_first(summary: object) -> int:
    rp = next(r for r in summary.results if r["name"] == "replay")  # type: ignore[attr-defined]
    return int(rp["first_t_ns"])


def summary_last(summary: object) -> int:
    rp = next(r for r in summary.results if r["name"] == "replay")  # type: ignore[attr-defined]
    return int(rp["last_t_ns"])


def test_ring_options_are_checked_before_the_run(tmp_path: Path) -> None:
    """[services.recorder] is typed: a bad mode, duration or trigger list names the file,
    line and key (check_run, before any service starts)."""
    from pipeline.errors import ConfigError
    from services.runtime.config import load_site_config
    from services.runtime.loader import check_run
    from services.stages.recorder import RecorderOptions

    site = tmp_path / "site.toml"
    head = '[replay]\nfile = "x.csv"\n[record]\nout = "o.mcap"\n[services.recorder]\n'
    cases = {
        'mode = "rign"\n': r"site.toml:6: \[services.recorder\] mode: expected file or ring",
        'mode = "ring"\nbefore = "ten minutes"\n':
            r"site.toml:7: \[services.recorder\] before: 'ten minutes' is not a duration",
        'mode = "ring"\nsnapshot_on = []\n':
            r"site.toml:7: \[services.recorder\] snapshot_on: name at least one",
        'mode = "ring"\nsnapshot = ["leak.confirmed"]\n':
            r"site.toml:7: \[services.recorder\] snapshot: unknown option",
    }
    for text, match in cases.items():
        site.write_text(head + text)
        with pytest.raises(ConfigError, match=match):
            check_run(load_site_config(str(site)))
    opts = RecorderOptions(mode="ring", before="90s", after=600)
    rc = opts.ring_config(period_s=30.0)
    assert rc is not None and rc.before_ns == 90 * S and rc.after_ns == 600 * S
    assert rc.grace_ns >= 8192 * 30 * S  # sized on the run's own tick
    assert RecorderOptions().ring_config(1.0) is None  # mode = "file"
