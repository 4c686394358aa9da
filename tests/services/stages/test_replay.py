"""Replay service on the in-memory bus and a manual clock.

The expected streams come from the generated input itself (the TickBatches and their raw
rows), never from the replay's own output.
"""

from __future__ import annotations

import json
import threading
from dataclasses import replace
from typing import Any

import msgspec
import numpy as np
import pytest

from pipeline.errors import UsageError
from pipeline.messages import Event, PlantSample, RawPoint
from services.runtime.config import ReplayOptions, RunConfig
from services.stages.replay import ReplayService
from services.transport import keys
from services.transport.bus import InMemoryBus
from services.transport.clock import ManualClock
from tests.services.synth import T0_NS, SynthReader, SynthSpec, source

S = 1_000_000_000


def _cfg(**kw: Any) -> RunConfig:
    opts = ReplayOptions(file="synth.csv", afap=True, progress=False)
    return RunConfig(replay=replace(opts, **kw), services=("replay",), heartbeat_period_s=3600)


def _run(spec: SynthSpec, clock: ManualClock | None = None, **kw: Any
         ) -> tuple[ReplayService, dict[str, list[bytes]]]:
    bus = InMemoryBus()
    sub = bus.subscribe("hrsg/**", capacity=10**7)
    svc = ReplayService(_cfg(**kw), bus, clock or ManualClock(), source=source(spec))
    svc.start()
    while svc.poll(0.05):
        pass
    svc.stop()
    out: dict[str, list[bytes]] = {}
    order: list[str] = []
    while (r := sub.try_recv()) is not None:
        out.setdefault(r.key, []).append(r.payload)
        order.append(r.key)
    out["_order"] = [k.encode() for k in order]
    return svc, out


def _samples(out: dict[str, list[bytes]]) -> list[PlantSample]:
    return [msgspec.json.decode(p, type=PlantSample) for p in out.get(keys.sample(), [])]


def _raws(out: dict[str, list[bytes]]) -> list[RawPoint]:
    return [msgspec.json.decode(p, type=RawPoint) for p in out.get(keys.raw(), [])]


def _events(out: dict[str, list[bytes]]) -> list[Event]:
    return [msgspec.json.decode(p, type=Event) for p in out.get(keys.event(), [])]


def test_every_tick_exactly_once_and_every_raw_row() -> None:
    spec = SynthSpec(ticks=7200, raw_per_tick=1.7)  # 2 h at 1 s
    reader = SynthReader(spec)
    _, out = _run(spec, batch_ticks=1000)
    s = _samples(out)
    assert len(s) == len(reader.t) == 7200
    assert [x.seq for x in s] == list(range(7200))
    assert [x.t_ns for x in s] == reader.t.tolist()
    t = np.array([x.t_ns for x in s])
    assert np.all(np.diff(t) > 0)
    v = np.array([[np.nan if x.values[k] is None else x.values[k] for k in reader.signals]
                  for x in s])
    np.testing.assert_array_equal(v, reader.values)
    raws = _raws(out)
    assert [r.seq for r in raws] == list(range(len(reader.raw)))
    assert [r.t_ns for r in raws] == reader.raw.t_ns.tolist()
    assert [r.line for r in raws] == reader.raw.line.tolist()
    assert [r.signal for r in raws] == [reader.signals[i] for i in reader.raw.signal]
    # Order on the bus: a tick's raw rows, then its sample.
    last_sample_t = -1
    i_raw = i_s = 0
    for key in out["_order"]:
        if key == keys.raw().encode():
            r = raws[i_raw]
            i_raw += 1
            assert r.t_ns > last_sample_t
            assert r.t_ns <= s[i_s].t_ns
        elif key == keys.sample().encode():
            last_sample_t = s[i_s].t_ns
            i_s += 1
    ev = _events(out)
    assert ev[0].kind == "replay.start"
    end = next(e for e in ev if e.kind == "replay.end")
    assert end.data == {"last_seq": 7199, "last_t_ns": int(reader.t[-1]), "ticks": 7200,
                        "raw_rows": len(reader.raw), "passes": 1, "interrupted": False}
    assert ev[-1].kind == "service.end"


def test_pacing_follows_the_player_clock_equation() -> None:
    clock = ManualClock()
    spec = SynthSpec(ticks=301, period_s=1.0)
    svc, out = _run(spec, clock, afap=False, speed=10.0)
    assert len(_samples(out)) == 301
    # 300 s of plant time at 10x: 30 s of (manual) steady time asleep, every tick on time.
    assert sum(x for x in clock.sleeps if x > 0) == pytest.approx(30.0, abs=1e-6)
    r = svc.result()
    assert r["paced_ticks"] == 300 and r["jitter_max_ms"] == pytest.approx(0.0, abs=1e-6)


def test_start_end_window() -> None:
    spec = SynthSpec(ticks=3600)
    _, out = _run(spec, start="+10m", end="2024-05-01T00:20:00Z")
    s = _samples(out)
    assert s[0].t_ns == T0_NS + 600 * S and s[-1].t_ns == T0_NS + 1200 * S
    assert [x.seq for x in s] == list(range(601))
    raws = _raws(out)
    assert raws and all(T0_NS + 599 * S < r.t_ns <= T0_NS + 1200 * S for r in raws)


def test_resumed_replay_continues_both_seq_streams() -> None:
    """A replay restarted after tick k (start just after it, first_seq = k + 1,
    first_raw_seq = the raw rows of ticks 0..k, as the supervisor plans it) gives the rest
    of the uninterrupted stream, message for message."""
    from services.runtime.source import iso_after

    spec = SynthSpec(ticks=600, raw_per_tick=1.7)
    reader = SynthReader(spec)
    _, full = _run(spec)
    k = 299
    t_k = int(reader.t[k])
    n_raw = int(np.searchsorted(reader.raw.t_ns, t_k, side="right"))  # rows of ticks 0..k
    svc, rest = _run(spec, start=iso_after(t_k), first_seq=k + 1, first_raw_seq=n_raw)
    assert rest[keys.sample()] == full[keys.sample()][k + 1:]
    assert rest[keys.raw()] == full[keys.raw()][n_raw:]
    assert [r.seq for r in _raws(rest)] == list(range(n_raw, len(reader.raw)))
    end = next(e for e in _events(rest) if e.kind == "replay.end")
    assert end.data["last_seq"] == 599 and end.data["ticks"] == 600 - (k + 1)
    assert end.data["first_seq"] == k + 1 and end.data["raw_rows"] == len(reader.raw) - n_raw
    assert svc.result()["first_raw_seq"] == n_raw



def test_a_replay_restarted_after_the_last_tick_ends_the_stream() -> None:
    """Killed after it published the file's last tick, a replay the supervisor restarts
    (start just after that tick) has nothing left: it ends the stream where it stood
    (replay.end with the last seq and t_ns), not with a usage error."""
    from services.runtime.config import ResumePoint
    from services.runtime.source import iso_after

    spec = SynthSpec(ticks=120, raw_per_tick=1.7)
    reader = SynthReader(spec)
    t_last = int(reader.t[-1])
    bus = InMemoryBus()
    sub = bus.subscribe("hrsg/**", capacity=10**6)
    cfg = replace(_cfg(), resume=ResumePoint(service="replay", after_t_ns=t_last,
                                             next_seq=120, next_raw_seq=len(reader.raw)))
    svc = ReplayService(cfg, bus, ManualClock(), source=source(spec))
    assert svc.opts.start == iso_after(t_last)
    svc.start()
    while svc.poll(0.05):
        pass
    svc.stop()
    out: dict[str, list[bytes]] = {}
    while (r := sub.try_recv()) is not None:
        out.setdefault(r.key, []).append(r.payload)
    assert not _samples(out) and not _raws(out)
    end = next(e for e in _events(out) if e.kind == "replay.end")
    assert end.data["last_seq"] == 119 and end.data["ticks"] == 0
    assert end.data["last_t_ns"] == t_last and not end.data["interrupted"]
    # a window the user chose that holds no tick is still a usage error
    with pytest.raises(UsageError, match="holds no tick"):
        _run(spec, start=iso_after(t_last))

def test_loop_keeps_seq_counting_and_time_increasing() -> None:
    spec = SynthSpec(ticks=100)
    bus = InMemoryBus()
    sub = bus.subscribe(keys.sample(), capacity=10**6)
    svc = ReplayService(_cfg(loop=True), bus, ManualClock(), source=source(spec))
    svc.start()
    while len(bus.alive("**")) and svc.result()["ticks"] < 350:
        assert svc.poll(0.05)
    svc.request_stop()
    while svc.poll(0.05):
        pass
    svc.stop()
    s = []
    while (r := sub.try_recv()) is not None:
        s.append(msgspec.json.decode(r.payload, type=PlantSample))
    assert [x.seq for x in s] == list(range(len(s))) and len(s) >= 350
    t = np.array([x.t_ns for x in s])
    assert np.all(np.diff(t) == S)  # a pass is shifted by the span: the grid continues
    assert s[100].values == s[0].values and s[250].values == s[50].values


def test_gap_stale_and_rejected_events_are_summaries() -> None:
    spec = SynthSpec(ticks=1000, stale=((0, 100, 199), (1, 100, 199), (2, 500, 509)),
                     gaps=((700, 30),), rejected={"duplicate": 3, "nan": 2})
    _, out = _run(spec)
    ev = _events(out)
    stale = [e for e in ev if e.kind == "replay.stale"]
    assert [(e.data["signals"], e.data["ticks"]) for e in stale] == [
        (["T_sh_out", "T_dsh_out"], 100), (["m_steam"], 10)]
    gaps = [e for e in ev if e.kind == "replay.gap"]
    assert len(gaps) == 1 and gaps[0].data["missing_ticks"] == 30
    rej = [e for e in ev if e.kind == "replay.rejected"]
    assert len(rej) == 1 and rej[0].data["rejected"] == {"duplicate": 3, "nan": 2}
    # Same input, same events, whatever the pacing.
    _, out2 = _run(spec, afap=False, speed=50.0)
    assert out2[keys.event()] == out[keys.event()]


def _control(bus: InMemoryBus, **req: Any) -> dict[str, Any]:
    replies = bus.get(keys.replay_control(), payload=json.dumps(req).encode(), timeout_s=5.0)
    assert len(replies) == 1, req
    body: dict[str, Any] = json.loads(replies[0].payload)
    assert replies[0].ok == body.get("ok", False), body
    return body


def test_control_pause_step_seek_rate_resume() -> None:
    spec = SynthSpec(ticks=600)
    bus = InMemoryBus()
    sub = bus.subscribe(keys.sample(), capacity=10**6)
    svc = ReplayService(_cfg(paused=True, afap=False, speed=1.0), bus, ManualClock(),
                        source=source(spec))
    svc.start()

    def loop() -> None:
        while svc.poll(0.05):
            pass

    th = threading.Thread(target=loop)
    th.start()
    try:
        assert _control(bus, op="status")["paused"] is True
        st = _control(bus, op="step", n=3)
        assert st["paused"] is True
        got = [sub.recv(5.0) for _ in range(3)]
        assert all(g is not None for g in got)
        _control(bus, op="seek", t="+5m")
        _control(bus, op="step")
        r = sub.recv(5.0)
        assert r is not None
        assert msgspec.json.decode(r.payload, type=PlantSample).t_ns == T0_NS + 300 * S
        assert _control(bus, op="nope").get("ok") is False
        assert _control(bus, op="rate", speed=1e6)["speed"] == 1e6
        _control(bus, op="resume")
    finally:
        th.join(10)
    s = [msgspec.json.decode(x.payload, type=PlantSample) for x in [*got, r]]
    while (x := sub.try_recv()) is not None:
        s.append(msgspec.json.decode(x.payload, type=PlantSample))
    assert [x.seq for x in s] == list(range(len(s)))
    assert [x.t_ns for x in s[:4]] == [T0_NS, T0_NS + S, T0_NS + 2 * S, T0_NS + 300 * S]
    assert s[-1].t_ns == T0_NS + 599 * S and len(s) == 3 + 300


def test_seek_backwards_starts_a_new_pass_with_increasing_time() -> None:
    spec = SynthSpec(ticks=100)
    bus = InMemoryBus()
    sub = bus.subscribe(keys.sample(), capacity=10**6)
    svc = ReplayService(_cfg(paused=True), bus, ManualClock(), source=source(spec))
    svc.start()
    th = threading.Thread(target=lambda: [None for _ in iter(lambda: svc.poll(0.05), False)])
    th.start()
    _control(bus, op="step", n=50)
    for _ in range(50):
        assert sub.recv(5.0) is not None
    _control(bus, op="seek", t="+10s")
    _control(bus, op="resume")
    th.join(10)
    s = []
    while (x := sub.try_recv()) is not None:
        s.append(msgspec.json.decode(x.payload, type=PlantSample))
    assert len(s) == 90 and s[0].t_ns == T0_NS + 50 * S  # ticks 10..99 replayed as new time
    assert np.all(np.diff([x.t_ns for x in s]) > 0)


def test_progress_bar_draws_simulated_time_rate_and_eta() -> None:
    import io

    from rich.console import Console

    from services.stages.progress import ReplayProgress

    buf = io.StringIO()
    prog = ReplayProgress(True, refresh_hz=1e9,
                          console=Console(file=buf, force_terminal=True, width=150))
    prog.start(T0_NS, T0_NS + 3600 * S)
    prog.update(T0_NS + 1800 * S, force=True)
    prog.close()
    text = buf.getvalue()
    assert "2024-05-01T00:30:00Z" in text and "real time" in text and "ETA" in text
    # Disabled: nothing drawn, nothing kept.
    off = ReplayProgress(False)
    off.start(T0_NS, None)
    off.update(T0_NS)
    assert off._progress is None


def test_twin_replay_stays_within_half_the_plants_read_ahead() -> None:
    """Twin mode: the replay waits for the plant's samples, so the plant never has more
    than half its read-ahead queued (a full queue would block its link; module docstring
    of services.stages.replay)."""
    spec = SynthSpec(ticks=100)
    bus = InMemoryBus()
    dist = bus.subscribe(keys.disturbance(), capacity=10**6)
    cfg = replace(_cfg(), mode="twin", services=("replay", "plant"),
                  services_cfg={"plant": {"max_pending_ticks": 16}})
    svc = ReplayService(cfg, bus, ManualClock(), source=source(spec))
    assert svc.twin_ahead == 8
    svc.start()
    plant = bus.publisher(keys.sample())
    got: list[PlantSample] = []
    done = -1  # seq of the last sample the "plant" published
    while svc.poll(0.001):
        while (r := dist.try_recv()) is not None:
            got.append(msgspec.json.decode(r.payload, type=PlantSample))
        assert got[-1].seq - done <= svc.twin_ahead  # never further ahead
        if got[-1].seq - done == svc.twin_ahead:  # held back: the plant simulates a tick
            done += 1
            d = got[done]
            plant.put(msgspec.json.encode(msgspec.structs.replace(d, source="plant")))
    svc.stop()
    while (r := dist.try_recv()) is not None:
        got.append(msgspec.json.decode(r.payload, type=PlantSample))
    assert [d.seq for d in got] == list(range(100))  # every tick, once, in order
