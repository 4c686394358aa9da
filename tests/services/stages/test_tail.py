"""The live tail (services/tail.py) against the historian file reader.

The reader is the trusted implementation: a file followed while it grows must give the
same ticks (values, qualities) and the same raw rows as the reader gives on the finished
file, whatever the split of the appends (partial lines included). The latency rule and the
late-row, rotation, start and resume behaviours are checked on their own.
"""

from __future__ import annotations

import itertools
import threading
import time
from pathlib import Path

import msgspec
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.historian import load_tagmap, open_historian
from pipeline.historian.resample import resample
from pipeline.historian.spill import RECORD
from pipeline.historian.types import Q_BAD, Q_GOOD, Q_STALE
from pipeline.messages import Event, PlantSample, RawPoint
from pipeline.signals import QUALITIES
from services.runtime.config import ResumePoint, RunConfig
from services.runtime.threads import run_in_threads
from services.stages.tail import LineFollower, TailOptions, TailResampler, TailService
from services.transport import keys
from services.transport.bus import InMemoryBus
from services.transport.clock import WallClock
from tests.services.export import write_export

SEC = 1_000_000_000


def _reader_ticks(csv: Path, tags: Path) -> tuple[list[int], list[dict[str, float | None]],
                                                  list[dict[str, str]], int]:
    tm = load_tagmap(tags)
    ts, vals, quals, raw = [], [], [], 0
    with open_historian(csv, tm) as r:
        for b in r.iter_batches(max_ticks=512):
            raw += len(b.raw)
            for i, t in enumerate(b.t_ns.tolist()):
                ts.append(t)
                vals.append({s: (None if np.isnan(b.values[i, j]) else float(b.values[i, j]))
                             for j, s in enumerate(b.signals)})
                quals.append({s: QUALITIES[b.quality[i, j]] for j, s in enumerate(b.signals)})
    return ts, vals, quals, raw


def _run_tail(cfg: RunConfig, writer: threading.Thread | None = None
              ) -> tuple[list[PlantSample], list[RawPoint], list[Event], dict[str, object]]:
    bus = InMemoryBus()
    samples = bus.subscribe(keys.sample(cfg.unit), capacity=1_000_000)
    raws = bus.subscribe(keys.raw(cfg.unit), capacity=1_000_000)
    events = bus.subscribe(keys.event(cfg.unit), capacity=100_000)
    svc = TailService(cfg, bus, WallClock())
    if writer is not None:
        writer.start()
    out = run_in_threads(bus, [svc], startup_timeout_s=5.0)
    if writer is not None:
        writer.join()
    assert not out.errors, out.errors

    def drain(sub: object, typ: type) -> list:  # type: ignore[type-arg]
        got = []
        while (r := sub.try_recv()) is not None:  # type: ignore[attr-defined]
            got.append(msgspec.json.decode(r.payload, type=typ))
        return got

    return (drain(samples, PlantSample), drain(raws, RawPoint), drain(events, Event),
            out.results[0])


def _cfg(live: Path, tags: Path, **opts: object) -> RunConfig:
    table = {"file": str(live), "tags": str(tags), "poll_s": 0.01, **opts}
    return RunConfig(services=("tail",), services_cfg={"tail": table})


def _appender(src: bytes, live: Path, pieces: int, pause_s: float,
              rng: np.random.Generator, delay_s: float = 0.0) -> threading.Thread:
    cuts = np.sort(rng.choice(np.arange(1, len(src)), size=pieces - 1, replace=False))
    bounds = [0, *cuts.tolist(), len(src)]

    def run() -> None:
        time.sleep(delay_s)
        for a, b in itertools.pairwise(bounds):
            with open(live, "ab") as f:
                f.write(src[a:b])  # cuts fall anywhere: partial lines are normal
            time.sleep(pause_s)

    return threading.Thread(target=run, daemon=True)


def test_growing_file_gives_the_readers_ticks(tmp_path: Path) -> None:
    ex = write_export(tmp_path / "src.csv", hours=0.25, seed=11)
    src = ex.csv.read_bytes()
    live = tmp_path / "live.csv"
    live.write_bytes(b"")
    writer = _appender(src, live, pieces=25, pause_s=0.02, rng=np.random.default_rng(3))
    cfg = _cfg(live, ex.tags, start="beginning", idle_grace_s=1000.0, stop_after_idle_s=0.4)
    samples, raws, events, res = _run_tail(cfg, writer)
    ts, vals, quals, n_raw = _reader_ticks(ex.csv, ex.tags)
    assert [s.t_ns for s in samples] == ts
    assert [s.seq for s in samples] == list(range(len(ts)))
    assert [s.values for s in samples] == vals
    assert [s.quality for s in samples] == quals
    assert all(s.source == "tail" for s in samples)
    assert len(raws) == n_raw == ex.rows  # every row of the file once (none rejected here)
    assert [r.seq for r in raws] == list(range(len(raws)))
    assert [r.t_ns for r in raws] == sorted(r.t_ns for r in raws)
    end = [e for e in events if e.kind == "replay.end"]
    assert len(end) == 1 and end[0].data["last_seq"] == len(ts) - 1
    assert not end[0].data["interrupted"] and res["late_rows"] == 0


def test_start_at_end_skips_history_and_follows(tmp_path: Path) -> None:
    ex = write_export(tmp_path / "src.csv", hours=0.1, seed=2)
    lines = ex.csv.read_bytes().splitlines(keepends=True)
    half = len(lines) // 2
    live = tmp_path / "live.csv"
    live.write_bytes(b"".join(lines[:half]))
    rest = b"".join(lines[half:])
    writer = _appender(rest, live, pieces=5, pause_s=0.05, rng=np.random.default_rng(1),
                       delay_s=0.3)  # after the tail has read the history
    cfg = _cfg(live, ex.tags, idle_grace_s=1000.0, stop_after_idle_s=0.8)
    samples, raws, _, _ = _run_tail(cfg, writer)
    ts, vals, quals, _ = _reader_ticks(ex.csv, ex.tags)
    hist_last = max(int(np.datetime64(ln.split(b",")[1].decode().replace(" ", "T"), "s")
                        .astype(np.int64)) * SEC for ln in lines[1:half])
    first = next(i for i, t in enumerate(ts) if t >= hist_last)
    assert samples[0].t_ns == ts[first] and samples[0].seq == 0
    assert [s.values for s in samples] == vals[first:]
    assert [s.quality for s in samples] == quals[first:]
    assert min(r.t_ns for r in raws) >= hist_last  # older history is not republished


def test_resume_continues_seq_after_the_last_tick(tmp_path: Path) -> None:
    ex = write_export(tmp_path / "src.csv", hours=0.05, seed=4)
    ts, vals, _, _ = _reader_ticks(ex.csv, ex.tags)
    k = 50
    cfg = _cfg(ex.csv, ex.tags, start="beginning", idle_grace_s=1000.0, stop_after_idle_s=0.2)
    cfg = RunConfig(services=("tail",), services_cfg=cfg.services_cfg,
                    resume=ResumePoint(service="tail", after_t_ns=ts[k], next_seq=1000))
    samples, raws, _, _ = _run_tail(cfg)
    assert samples[0].t_ns == ts[k + 1] and samples[0].seq == 1000
    assert [s.values for s in samples] == vals[k + 1:]
    assert min(r.t_ns for r in raws) > ts[k]


def test_late_rows_are_counted_not_used(tmp_path: Path) -> None:
    ex = write_export(tmp_path / "src.csv", hours=0.05, seed=6)
    live = tmp_path / "live.csv"
    live.write_bytes(ex.csv.read_bytes())
    late_row = b"10HAH50CT001,2024-05-01 00:00:05,900.0,Good\n"

    def write_late() -> None:
        time.sleep(0.3)
        with open(live, "ab") as f:
            f.write(late_row)

    cfg = _cfg(live, ex.tags, start="beginning", idle_grace_s=1000.0, stop_after_idle_s=0.6)
    samples, _, events, res = _run_tail(cfg, threading.Thread(target=write_late))
    _ts, vals, _, _ = _reader_ticks(ex.csv, ex.tags)
    assert res["late_rows"] == 1
    assert [s.values for s in samples] == vals  # the late row changed nothing published
    late = [e for e in events if e.kind == "tail.late"]
    assert late and late[0].data["late_rows"] == 1 and late[0].severity == "warning"


def test_dead_feed_turns_stale_by_the_wall_clock(tmp_path: Path) -> None:
    """The file stops growing: after idle_grace_s the watermark follows the wall clock,
    so ticks keep coming, stale, instead of the pipeline stalling on a dead feed."""
    ex = write_export(tmp_path / "src.csv", hours=0.02, seed=8)
    gap_s = load_tagmap(ex.tags).source.max_gap_s
    tags2 = tmp_path / "fast.tags.toml"  # max_gap 0.3 s: stale within the test's time
    tags2.write_text(ex.tags.read_text().replace(f"max_gap_s = {gap_s}", "max_gap_s = 0.3"))
    cfg = _cfg(ex.csv, tags2, start="beginning", idle_grace_s=0.1, stop_after_idle_s=1.5)
    samples, _, _, _ = _run_tail(cfg)
    ts, vals, _, _ = _reader_ticks(ex.csv, tags2)
    assert [s.t_ns for s in samples[: len(ts)]] == ts  # the file's ticks, unchanged
    assert [s.values for s in samples[: len(ts)]] == vals
    after = samples[len(ts):]
    # about 1.5 - 0.1 s of plant time extrapolated at 1x, less the max_gap wait
    assert 1 <= len(after) <= 3
    assert [s.t_ns for s in after] == [ts[-1] + (i + 1) * SEC for i in range(len(after))]
    for s in after:  # step signals too: a dead feed is an outage, nothing is held across it
        assert set(s.quality.values()) <= {"stale", "bad"}
        assert all(v is None for v in s.values.values())


def test_rotation_reads_the_new_file(tmp_path: Path) -> None:
    ex = write_export(tmp_path / "src.csv", hours=0.05, seed=9)
    lines = ex.csv.read_bytes().splitlines(keepends=True)
    live = tmp_path / "live.csv"
    first = len(lines) // 2
    live.write_bytes(b"".join(lines[:first]))

    def rotate() -> None:
        time.sleep(0.3)
        tmp = tmp_path / "new.csv"
        tmp.write_bytes(lines[0] + b"".join(lines[first - 3:]))  # header, 3 repeated rows
        tmp.replace(live)

    cfg = _cfg(live, ex.tags, start="beginning", idle_grace_s=1000.0, stop_after_idle_s=0.6)
    samples, _, events, res = _run_tail(cfg, threading.Thread(target=rotate))
    assert res["rotations"] == 1 and any(e.kind == "tail.rotated" for e in events)
    assert [s.seq for s in samples] == list(range(len(samples)))
    t = [s.t_ns for s in samples]
    assert t == sorted(set(t))
    ts, _, _, _ = _reader_ticks(ex.csv, ex.tags)
    assert t[-1] == ts[-1]


def test_follower_holds_partial_lines(tmp_path: Path) -> None:
    p = tmp_path / "f.csv"
    p.write_bytes(b"a,b\n1,")
    f = LineFollower(str(p))
    assert f.read() == (b"a,b\n", False)
    assert f.read() == (b"", False)
    with open(p, "ab") as fh:
        fh.write(b"2\n3,4")
    assert f.read() == (b"1,2\n", False)
    p.write_bytes(b"x\n")  # truncated: read from the start
    assert f.read() == (b"x\n", True)


def test_options_are_checked(tmp_path: Path) -> None:
    from pipeline.errors import ConfigError

    with pytest.raises(ConfigError, match="needs file"):
        TailOptions.from_run(RunConfig(services_cfg={"tail": {"start": "end"}}))
    with pytest.raises(ConfigError, match="unknown option"):
        TailOptions.from_run(RunConfig(services_cfg={"tail": {"file": "x", "colour": 1}}))
    with pytest.raises(ConfigError, match="start must be"):
        TailOptions.from_run(RunConfig(services_cfg={"tail": {"file": "x", "start": "now"}}))


# --- the incremental resampler against the reader's rule, record by record -------------


def _recs(t_s: list[int], v: list[float], bad: list[bool]) -> np.ndarray:
    r = np.zeros(len(t_s), dtype=RECORD)
    r["t"] = np.asarray(t_s, dtype=np.int64) * SEC
    r["line"] = np.arange(len(t_s)) + 2
    r["value"] = np.where(bad, np.nan, v)
    r["raw"] = r["value"]
    r["qual"] = np.where(bad, Q_BAD, Q_GOOD)
    return r


@settings(max_examples=60, deadline=None)
@given(st.data())
def test_incremental_ticks_equal_batch_resampling(data: st.DataObject) -> None:
    """Fed in any split, with any watermark schedule, the ticks published equal the
    reader's resampling of all records at once (no record is late: appends in order)."""
    gap = data.draw(st.integers(2, 20))
    sigs = ("T_sh_out", "u_cmd")  # linear and hold
    per: list[np.ndarray] = []
    for _ in sigs:
        ts = sorted(data.draw(st.sets(st.integers(0, 120), min_size=1, max_size=40)))
        vals = [float(x) for x in data.draw(st.lists(st.integers(-50, 50), min_size=len(ts),
                                                     max_size=len(ts)))]
        bad = data.draw(st.lists(st.booleans(), min_size=len(ts), max_size=len(ts)))
        per.append(_recs(ts, vals, bad))
    rs = TailResampler(sigs, SEC, gap * SEC, 10**15)
    times = sorted({int(t) for r in per for t in r["t"]})
    cuts = sorted(data.draw(st.sets(st.sampled_from(times), max_size=6)))
    got_t: list[int] = []
    got_v: list[np.ndarray] = []
    got_q: list[np.ndarray] = []

    def collect(out: object) -> None:
        if out is not None:
            got_t.extend(out.t_ns.tolist())  # type: ignore[attr-defined]
            got_v.append(out.values)  # type: ignore[attr-defined]
            got_q.append(out.quality)  # type: ignore[attr-defined]

    lo = -1
    for c in [*cuts, times[-1]]:
        for s, r in enumerate(per):  # everything with lo < t <= c arrives now
            assert rs.push(s, r[(r["t"] > lo) & (r["t"] <= c)]) == 0
        collect(rs.ready(c))  # watermark = latest row read
        lo = c
    while (out := rs.ready(times[-1], final=True)) is not None:
        collect(out)
    first = -(-min(int(r["t"][0]) for r in per) // SEC) * SEC
    ticks = np.arange(first, (times[-1] // SEC) * SEC + 1, SEC, dtype=np.int64)
    assert got_t == ticks.tolist()
    v = np.concatenate(got_v)
    q = np.concatenate(got_q)
    outage = None  # T_sh_out (linear) first: where it has no value, u_cmd does not hold
    for s, r in enumerate(per):
        ev, eq = resample(r["t"], r["value"], r["qual"], ticks, hold=s == 1, max_gap_ns=gap * SEC,
                          outage=outage)
        outage = (eq == Q_STALE) | (eq == Q_BAD)
        np.testing.assert_array_equal(v[:, s], ev)
        np.testing.assert_array_equal(q[:, s], eq)


def test_a_tick_waits_for_the_next_row_or_max_gap() -> None:
    """The latency rule: tick t of a linear signal is published once a row at or after t
    has been read, or once the watermark is more than max_gap past the last row."""
    rs = TailResampler(("T_sh_out",), SEC, 10 * SEC, 10**15)
    rs.push(0, _recs([0], [1.0], [False]))
    out = rs.ready(0)
    assert out is not None and out.t_ns.tolist() == [0]  # an exact hit is final at once
    assert rs.ready(5 * SEC) is None  # ticks 1..: need the next row (interpolation)
    rs.push(0, _recs([4], [5.0], [False]))
    out = rs.ready(4 * SEC)
    assert out is not None and out.t_ns.tolist() == [1 * SEC, 2 * SEC, 3 * SEC, 4 * SEC]
    np.testing.assert_allclose(out.values[:, 0], [2.0, 3.0, 4.0, 5.0])
    assert rs.ready(14 * SEC) is None  # 10 s after the last row: not yet past max_gap
    out = rs.ready(15 * SEC)  # W - t_last = 11 s > max_gap: whatever comes, stale
    assert out is not None and out.t_ns[-1] == 14 * SEC
    assert set(out.quality[:, 0].tolist()) == {Q_STALE}
    assert rs.push(0, _recs([9], [0.0], [False])) == 1  # behind the published ticks: late
