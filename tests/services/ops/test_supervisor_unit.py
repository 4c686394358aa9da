"""Pure parts of the supervisor: backoff, loss accounting, restart plans, options."""

from __future__ import annotations

from datetime import datetime

import pytest
from hypothesis import given
from hypothesis import strategies as st

from pipeline.errors import ConfigError
from services.ops.supervisor import (
    LossCounter,
    RawCursor,
    SupervisorOptions,
    backoff_s,
    iso_after,
    restart_config,
    supervisor_options,
)
from services.runtime.config import RecordOptions, ReplayOptions, RunConfig

SEC = 1_000_000_000


def test_backoff_doubles_up_to_the_cap() -> None:
    o = SupervisorOptions(backoff_initial_s=0.5, backoff_factor=2.0, backoff_max_s=5.0)
    assert [backoff_s(o, n) for n in range(0, 7)] == [0.0, 0.5, 1.0, 2.0, 4.0, 5.0, 5.0]


@given(st.lists(st.integers(0, 5), min_size=1, max_size=300))
def test_loss_counter_counts_exactly_what_a_lossy_link_dropped(drops: list[int]) -> None:
    """A stream 0..n-1 from which runs of messages vanish: missing == messages dropped."""
    lc = LossCounter()
    seq = 0
    for d in drops:
        lc.observe("hrsg/u1/sample", seq, seq * SEC, is_sample=True)
        seq += 1 + d  # the next d messages are lost
    assert lc.missing == sum(drops[:-1])  # what came after the last one seen is unknown
    assert lc.losses == sum(1 for d in drops[:-1] if d)


def test_loss_counter_sees_a_restarted_publisher() -> None:
    lc = LossCounter()
    for k in range(5):
        lc.observe("hrsg/u1/sample", k, k * SEC, is_sample=True)
    for k in range(3):
        lc.observe("hrsg/u1/command", k, k * SEC)
    loss = lc.observe("hrsg/u1/command", 0, 10 * SEC)  # restarted, 7 ticks later
    assert loss is not None and loss.kind == "resumed" and loss.missing == 7
    assert lc.observe("hrsg/u1/command", 1, 11 * SEC) is None


def test_restart_plans() -> None:
    cfg = RunConfig(replay=ReplayOptions(file="x.csv", start="+1h"),
                    record=RecordOptions(out="/r/run.mcap"), services=("recorder", "replay"))
    t = 1_714_521_600_000_000_000 + 42 * SEC
    rp = restart_config(cfg, "replay", 1, (t, 41), next_raw_seq=97)
    assert rp.replay is not None and rp.replay.start == iso_after(t)
    assert datetime.fromisoformat(rp.replay.start).timestamp() * 1e9 == pytest.approx(t + 1000)
    assert (rp.replay.first_seq, rp.replay.first_raw_seq) == (42, 97)  # numbering continues
    assert rp.services_cfg["_resume"]["next_seq"] == 42
    assert "replay" not in rp.services_cfg.get("extra", {})  # the plain replay factory
    rc = restart_config(cfg, "recorder", 2, (t, 41))
    assert rc.record is not None and rc.record.out == "/r/run.r2.mcap"
    assert restart_config(cfg, "controller", 1, (t, 41)).replay == cfg.replay


def test_options_are_checked() -> None:
    cfg = RunConfig(services=("recorder", "replay"),
                    services_cfg={"supervisor": {"max_restarts": 3, "watch": ["sample"]}})
    o = supervisor_options(cfg, only=("replay",))
    assert o.max_restarts == 3 and o.watch == ("sample",) and o.only == ("replay",)
    with pytest.raises(ConfigError, match="not part of this configuration"):
        supervisor_options(cfg, only=("estimator",))
    with pytest.raises(ConfigError):
        SupervisorOptions(backoff_factor=0.5)


@given(st.lists(st.integers(0, 4), min_size=1, max_size=60), st.integers(0, 59),
       st.randoms(use_true_random=False))
def test_raw_cursor_continues_after_the_last_sample_whatever_the_arrival_order(
        rows_per_tick: list[int], cut: int, rnd: object) -> None:
    """Raw rows of tick k lie in (t_{k-1}, t_k] and come before sample k; the supervisor
    drains the two streams separately, in any interleaving. After the last sample seen,
    next_seq is the number of raw rows of the ticks up to it (their seqs 0..n-1)."""
    import random

    assert isinstance(rnd, random.Random)
    cut = min(cut, len(rows_per_tick) - 1)
    raw: list[tuple[int, int]] = []  # (t_ns, seq), in publishing order
    samples: list[int] = []
    seq = 0
    for k, n in enumerate(rows_per_tick[: cut + 2]):  # one tick past the cut: rows, no sample
        for j in range(n):
            raw.append((k * SEC - (n - j) * 1000, seq))  # within (t_{k-1}, t_k]
            seq += 1
        if k <= cut:
            samples.append(k * SEC)
    # one arrival order per stream preserved, the interleaving of the two random
    merged: list[tuple[str, tuple[int, int] | int]] = []
    ri, si = 0, 0
    while ri < len(raw) or si < len(samples):
        if si >= len(samples) or (ri < len(raw) and rnd.random() < 0.5):
            merged.append(("raw", raw[ri]))
            ri += 1
        else:
            merged.append(("sample", samples[si]))
            si += 1
    rc = RawCursor()
    for kind, item in merged:
        if kind == "raw":
            assert isinstance(item, tuple)
            rc.raw(*item)
        else:
            assert isinstance(item, int)
            rc.sample(item)
    assert rc.next_seq() == sum(rows_per_tick[: cut + 1])


def test_undecodable_messages_on_a_watched_stream_are_counted_and_reported() -> None:
    # A message without a readable seq head cannot be checked for loss: it is counted and
    # reported, never skipped silently; good messages around it are still accounted.
    import msgspec

    from pipeline.messages import Event
    from services.ops.supervisor import Supervisor
    from services.transport import keys
    from services.transport.bus import InMemoryBus
    from services.transport.clock import ManualClock

    cfg = RunConfig(replay=ReplayOptions(file="x.csv"), services=("replay", "controller"))
    sup = Supervisor(cfg, supervisor_options(cfg), ManualClock())
    bus = InMemoryBus()
    events = bus.subscribe(keys.event(), capacity=100)
    sup.open(bus)
    try:
        pub = bus.publisher(keys.sample())
        for payload in (b'{"t_ns": 1, "seq": 0}', b"{garbage", b'{"t_ns": "x", "seq": 1}',
                        b'{"t_ns": 4, "seq": 3}'):
            pub.put(payload)
        sup._drain()
        assert sup.undecodable == 2
        assert sup.loss.missing == 2  # seq 1 and 2 never arrived readable
        got = []
        while (r := events.try_recv()) is not None:
            got.append(msgspec.json.decode(r.payload, type=Event))
        bad = [e for e in got if e.kind == "supervisor.undecodable"]
        assert [e.data["undecodable"] for e in bad] == [1, 2]
        assert all(e.data["key"] == keys.sample() for e in bad)
    finally:
        sup.close()


def test_a_child_held_in_a_put_is_backpressure_until_stall_timeout_then_hung() -> None:
    # Its loop silent past heartbeat_timeout_s but its pulse beating "stalled": reported
    # once as supervisor.backpressure, not killed; past stall_timeout_s it is hung. A
    # child silent without stalled beats is hung at heartbeat_timeout_s as before.
    import os

    import msgspec

    from pipeline.messages import Event, Heartbeat, encode
    from services.ops.supervisor import Supervisor
    from services.transport import keys
    from services.transport.bus import InMemoryBus
    from services.transport.clock import ManualClock

    cfg = RunConfig(replay=ReplayOptions(file="x.csv"), services=("replay", "controller"))
    opts = supervisor_options(cfg)
    sup = Supervisor(cfg, opts, ManualClock())
    bus = InMemoryBus()
    events = bus.subscribe(keys.event(), capacity=100)
    sup.open(bus)
    killed: list[str] = []
    sup._kill = lambda c, why: killed.append(f"{c.name}:{why}")  # type: ignore[method-assign]
    try:
        c = sup.children["controller"]
        c.state, c.pid, c.heartbeats = "running", os.getpid(), 2
        hb = bus.publisher(keys.health(cfg.unit, "controller"))

        def beat(status: str) -> None:
            hb.put(encode(Heartbeat(service="controller", status=status, processed=1,
                                    dropped=0, pid=os.getpid())))
            sup._drain()

        beat("running")
        t0 = c.last_hb_mono
        assert t0 is not None
        beat("stalled")
        assert c.stalled_since_mono is not None and c.stalled_beats == 1
        assert c.last_hb_mono == t0  # a stalled beat is not progress
        sup._last_sample_mono = t0 + 1e9  # samples keep moving: not a whole-pipeline stall
        held = t0 + opts.heartbeat_timeout_s + 1.0
        c.last_alive_mono = held - 0.5
        sup._check(c, held)
        sup._check(c, held + 1.0)
        assert killed == []
        got = []
        while (r := events.try_recv()) is not None:
            got.append(msgspec.json.decode(r.payload, type=Event))
        back = [e for e in got if e.kind == "supervisor.backpressure"]
        assert len(back) == 1 and back[0].data["service"] == "controller"
        late = t0 + opts.stall_timeout_s + 1.0
        c.last_alive_mono = late - 0.5
        sup._check(c, late)
        assert killed == ["controller:hung"]
        # a loop heartbeat ends the stall; silence without stalled beats is a hang
        killed.clear()
        sup._hung_grace_until = 0.0  # (a kill gives the others a full timeout)
        beat("running")
        assert c.stalled_since_mono is None
        t1 = c.last_hb_mono
        assert t1 is not None
        sup._check(c, t1 + opts.heartbeat_timeout_s + 1.0)
        assert killed == ["controller:hung"]
    finally:
        sup.close()
