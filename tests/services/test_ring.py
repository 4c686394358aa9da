"""Ring recorder: snapshots from ``before`` ahead of each trigger to ``after`` past it, one
MCAP each, nothing else written, memory bounded by the ring. The core on synthetic streams
(every message filed exactly once per window it falls in); the real pipeline on the bundled
2 h leak recording (a real leak.confirmed), checked with the mcap reader."""

from __future__ import annotations

import json
import random
from pathlib import Path

import pytest
from mcap.reader import make_reader

from pipeline import ring
from services.config import RecordOptions, ReplayOptions, RunConfig
from services.mcap_store import verify
from services.pipeline_run import run_replay
from tests.conftest import RECORDINGS

S = 1_000_000_000


def _stream(n: int, triggers: set[int], seed: int = 0) -> list[ring.Msg]:
    rng = random.Random(seed)
    out = []
    for i in range(n):
        t = i * S
        out.append(ring.Msg("hrsg/u1/sample", b"%d" % i, t, True, None, True))
        if rng.random() < 0.3:  # a heartbeat stamped with a wall clock far away
            out.append(ring.Msg("hrsg/u1/health/replay", b"h", 9 * 10**18, False))
        if i in triggers:
            out.append(ring.Msg("hrsg/u1/event", b"e%d" % i, t, True, "leak.confirmed"))
    return out


def _run(cfg: ring.RingConfig, msgs: list[ring.Msg]) -> tuple[dict[int, list[ring.Msg]],
                                                             list[ring.Action], ring.RingState]:
    st = ring.init()
    files: dict[int, list[ring.Msg]] = {}
    acts: list[ring.Action] = []
    for m in msgs:
        st, a = ring.step(cfg, st, m)
        acts += a
    st, a = ring.finish(st)
    acts += a
    for x in acts:
        if isinstance(x, ring.Write):
            files.setdefault(x.snapshot, []).append(x.msg)
    return files, acts, st


def test_core_snapshots_are_the_windows() -> None:
    cfg = ring.RingConfig(before_ns=60 * S, after_ns=120 * S, triggers=frozenset({"x"}),
                          grace_ns=30 * S)
    triggers = {500, 550, 1500, 3000}  # 550 falls inside 500's window: one snapshot
    msgs = _stream(4000, triggers)
    files, acts, st = _run(cfg, msgs)
    assert sorted(files) == [0, 1, 2]
    windows = [(500 - 60, 550 + 120), (1500 - 60, 1500 + 120), (3000 - 60, 3000 + 120)]
    for sid, (lo, hi) in enumerate(windows):
        samples = [int(m.payload) for m in files[sid] if m.key.endswith("sample")]
        assert samples == list(range(lo, hi + 1))  # exactly the window, in order, once
        ev = [m.payload for m in files[sid] if m.trigger]
        assert ev == [b"e%d" % t for t in sorted(triggers) if lo <= t <= hi]
    opens = [a for a in acts if isinstance(a, ring.Open)]
    assert [(a.start_ns // S, a.end_ns // S) for a in opens] == [
        (440, 620), (1440, 1620), (2940, 3120)]
    assert sum(isinstance(a, ring.Extend) for a in acts) == 1
    # bounded: the ring never held more than before + grace of plant time
    per_s = len(msgs) / 4000
    assert st.peak_len <= 91 * per_s * 1.5


def test_core_nothing_without_a_trigger() -> None:
    cfg = ring.RingConfig(before_ns=30 * S, after_ns=30 * S, triggers=frozenset({"x"}),
                          grace_ns=10 * S)
    files, acts, st = _run(cfg, _stream(2000, set()))
    assert not files and not acts and st.peak_len < 41 * 2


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
    for snap in rec["snapshots"]:
        p = Path(snap["file"])
        assert verify(p).ok
        samples, kinds, meta = [], [], {}
        with open(p, "rb") as f:
            r = make_reader(f, validate_crcs=True)
            for _, ch, m in r.iter_messages(log_time_order=False):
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
