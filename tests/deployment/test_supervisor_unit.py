"""Pure parts of the supervisor: backoff, loss accounting, restart plans, options."""

from __future__ import annotations

from datetime import datetime

import pytest
from hypothesis import given
from hypothesis import strategies as st

from pipeline.errors import ConfigError
from services.config import RecordOptions, ReplayOptions, RunConfig
from services.supervisor import (
    LossCounter,
    SupervisorOptions,
    backoff_s,
    iso_after,
    restart_config,
    supervisor_options,
)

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
    rp = restart_config(cfg, "replay", 1, (t, 41))
    assert rp.replay is not None and rp.replay.start == iso_after(t)
    assert datetime.fromisoformat(rp.replay.start).timestamp() * 1e9 == pytest.approx(t + 1000)
    assert rp.services_cfg["_resume"]["next_seq"] == 42
    assert rp.services_cfg["extra"]["replay"] == "services.supervisor:resumed_replay"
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
