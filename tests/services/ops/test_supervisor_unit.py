"""Pure parts of the supervisor (services.ops.losses, services.ops.restart): backoff, loss
accounting, restart plans, options."""

from __future__ import annotations

from datetime import datetime

import pytest
from hypothesis import given
from hypothesis import strategies as st

from pipeline.errors import ConfigError
from services.ops.losses import LossCounter, RawCursor
from services.ops.restart import (
    SupervisorOptions,
    backoff_s,
    restart_config,
    supervisor_options,
)
from services.runtime.config import RecordOptions, ReplayOptions, ResumePoint, RunConfig
from services.runtime.source import iso_after, resumed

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
    sources = {"replay", "tail"}
    rp = restart_config(cfg, "replay", 1, (t, 41), next_raw_seq=97, sources=sources)
    assert rp.resume == ResumePoint(service="replay", after_t_ns=t, next_seq=42,
                                    next_raw_seq=97)  # numbering continues
    assert rp.replay == cfg.replay  # the options as given; the replay applies the resume
    opts = resumed(rp.replay, rp.resume, "replay")
    assert opts.start == iso_after(t) and not opts.paused
    assert datetime.fromisoformat(opts.start).timestamp() * 1e9 == pytest.approx(t + 1000)
    assert (opts.first_seq, opts.first_raw_seq) == (42, 97)
    assert resumed(cfg.replay, rp.resume, "tail") == cfg.replay  # not for another source
    rc = restart_config(cfg, "recorder", 2, (t, 41), sources=sources)
    assert rc.record is not None and rc.record.out == "/r/run.r2.mcap" and rc.resume is None
    assert restart_config(cfg, "controller", 1, (t, 41), sources=sources) == cfg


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
