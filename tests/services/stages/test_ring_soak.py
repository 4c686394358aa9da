"""Ring recorder on 24 h of plant time (a normal day with a leak starting in it), the whole
pipeline, as fast as it goes: snapshots exactly around each trigger (every paced stream,
every tick of the window, once), nothing else on disk, the ring bounded by ``before`` plus
the streams' lag (not by the run), and the process memory flat (RSS sampled through the
run). `make soak`."""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader

from pipeline.scenarios import simulate_scenario
from pipeline.scenarios.export import write_export
from services.runtime.config import RecordOptions, ReplayOptions, RunConfig
from services.runtime.pipeline_run import run_replay
from services.transport import keys

S = 1_000_000_000
MB = 1 << 20
PACED = ("sample", "estimate", "leak", "gains", "command")  # one message per tick


def _rss_bytes() -> int:
    """Resident set size of this process now (``VmRSS``)."""
    with open("/proc/self/status", encoding="ascii") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    raise RuntimeError("no VmRSS in /proc/self/status")


class RssSampler(threading.Thread):
    """RSS every ``period_s`` of wall time while the run goes: (monotonic s, bytes)."""

    def __init__(self, period_s: float = 0.5) -> None:
        super().__init__(daemon=True)
        self.period_s = period_s
        self.samples: list[tuple[float, int]] = []
        self._halt = threading.Event()

    def run(self) -> None:
        while not self._halt.is_set():
            self.samples.append((time.monotonic(), _rss_bytes()))
            self._halt.wait(self.period_s)

    def stop(self) -> None:
        self._halt.set()
        self.join()
        self.samples.append((time.monotonic(), _rss_bytes()))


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
    rss = RssSampler()
    rss.start()
    try:
        s = run_replay(cfg, quiet=True)
    finally:
        rss.stop()
    rec = next(r for r in s.results if r["name"] == "recorder")
    rp = next(r for r in s.results if r["name"] == "replay")
    first, last = int(rp["first_t_ns"]), int(rp["last_t_ns"])
    ticks = (last - first) // S + 1
    assert ticks == rp["ticks"] >= 86_400, "the whole day, every tick"
    assert rec["snapshots"], "the leak is confirmed"
    names = sorted(p.name for p in out.parent.iterdir())
    snaps = [Path(x["file"]).name for x in rec["snapshots"]]
    assert names == sorted(snaps + [n + ".manifest.json" for n in snaps]), "nothing else"
    assert rec["late"] == 0 and rec["short_snapshots"] == [], rec

    # Every snapshot: each paced stream holds every tick of [T - before, end], once, and
    # nothing lies outside the window (heartbeats filed at their service's tick).
    payload_bytes = n_messages = 0
    for snap in rec["snapshots"]:
        t0 = snap["triggers"][0][1]
        lo, hi = max(t0 - before * S, first), min(snap["end_ns"], last)
        per: dict[str, list[int]] = {k: [] for k in PACED}
        kinds = []
        with open(snap["file"], "rb") as f:
            r = make_reader(f, validate_crcs=True)
            for _, c, m in r.iter_messages(log_time_order=False):
                payload_bytes += len(m.data)
                n_messages += 1
                assert snap["start_ns"] <= m.log_time <= snap["end_ns"], (c.topic, m.log_time)
                stream = keys.stream_name(c.topic)
                if stream in per:
                    per[stream].append(json.loads(m.data)["t_ns"])
                elif stream == "event":
                    kinds.append((json.loads(m.data)["kind"], m.log_time))
            meta = {x.name: dict(x.metadata) for x in r.iter_metadata()}
        assert ("leak.confirmed", t0) in kinds
        assert "hrsg.run" in meta and meta["hrsg.snapshot"]["trigger"] == "leak.confirmed"
        for stream, ts in per.items():
            assert ts == list(range(lo, hi + 1, S)), (snap["file"], stream, ts[:2], ts[-2:])

    # Bounded: the ring holds what arrives over before + slack plus the streams' lag, not
    # the run (24 h of messages would be 86,401 ticks' worth).
    per_tick = rec["processed"] / ticks
    window_ticks = before + rec["slack_s"] + rec["max_lag_s"] + 1
    assert rec["ring_peak_messages"] <= per_tick * window_ticks * 1.2
    assert rec["ring_peak_messages"] < 0.1 * rec["processed"]

    # Memory flat: RSS from the first quarter of the run to its end grows by far less than
    # a ring that kept what passed in the rest of the run would take (its payloads alone).
    t_a, t_b = rss.samples[0][0], rss.samples[-1][0]
    quarter = [b for t, b in rss.samples if t >= t_a + 0.25 * (t_b - t_a)]
    rss_q, rss_end, rss_peak = quarter[0], quarter[-1], max(b for _, b in rss.samples)
    mean_payload = payload_bytes / n_messages
    kept_all = 0.75 * rec["processed"] * mean_payload
    growth = rss_end - rss_q
    print(f"\nring soak: {ticks:,} ticks, {rec['processed']:,} messages, "
          f"{len(rec['snapshots'])} snapshot(s); ring peak {rec['ring_peak_messages']:,} "
          f"messages (lag {rec['max_lag_s']:.0f} s); RSS at 1/4 {rss_q / MB:.0f} MB, end "
          f"{rss_end / MB:.0f} MB (growth {growth / MB:+.1f} MB), peak {rss_peak / MB:.0f} MB; "
          f"keeping everything would take >= {kept_all / MB:.0f} MB more")
    assert growth < 0.1 * kept_all
