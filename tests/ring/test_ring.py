"""The ring's pure bookkeeping (pipeline/ring.py) on synthetic streams: every message filed
exactly once per window it falls in, overlapping triggers one snapshot, memory bounded by
``before`` plus the streams' actual lag whatever the run's length, late arrivals counted."""

from __future__ import annotations

import random

import pytest

from pipeline import ring

S = 1_000_000_000
SAMPLE, EST, EVENT = "hrsg/u1/sample", "hrsg/u1/estimate", "hrsg/u1/event"


def _stream(n: int, triggers: set[int], max_lag: int = 0, seed: int = 0,
            stop_est_at: int | None = None) -> list[ring.Msg]:
    """Samples (the clock, paced), an estimate per tick arriving ``0..max_lag`` ticks
    behind (paced; its lag wanders), the trigger event of tick ``k`` arriving with the
    estimate of ``k`` (its service's position), heartbeats stamped with a wall clock."""
    rng = random.Random(seed)
    out: list[ring.Msg] = []
    done = 0  # estimates delivered so far
    lag = 0
    for i in range(n):
        out.append(ring.Msg(SAMPLE, b"%d" % i, i * S, True, None, True, True))
        if rng.random() < 0.3:
            out.append(ring.Msg("hrsg/u1/health/replay", b"h", 9 * 10**18, False))
        lag = max(0, min(max_lag, lag + rng.choice((-1, 0, 1))))
        while done <= i - lag and (stop_est_at is None or done < stop_est_at):
            if done in triggers:
                out.append(ring.Msg(EVENT, b"e%d" % done, done * S, True, "x"))
            out.append(ring.Msg(EST, b"%d" % done, done * S, True, paced=True))
            done += 1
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


def _ticks(msgs: list[ring.Msg], key: str) -> list[int]:
    return [int(m.payload) for m in msgs if m.key == key]


def _cfg(before: int = 60, after: int = 120, grace: int = 1000) -> ring.RingConfig:
    return ring.RingConfig(before_ns=before * S, after_ns=after * S,
                           triggers=frozenset({"x"}), grace_ns=grace * S, slack_ns=1 * S)


@pytest.mark.parametrize("max_lag", [0, 7, 300])
def test_core_snapshots_are_the_windows(max_lag: int) -> None:
    triggers = {500, 550, 1500, 3000}  # 550 falls inside 500's window: one snapshot
    msgs = _stream(4000, triggers, max_lag=max_lag)
    files, acts, st = _run(_cfg(), msgs)
    assert sorted(files) == [0, 1, 2]
    windows = [(500 - 60, 550 + 120), (1500 - 60, 1500 + 120), (3000 - 60, 3000 + 120)]
    for sid, (lo, hi) in enumerate(windows):
        for key in (SAMPLE, EST):  # exactly the window, in order, once: the lagging one too
            assert _ticks(files[sid], key) == list(range(lo, hi + 1)), (sid, key)
        ev = [m.payload for m in files[sid] if m.trigger]
        assert ev == [b"e%d" % t for t in sorted(triggers) if lo <= t <= hi]
        assert not any(m.key.endswith("replay") and m.payload != b"h" for m in files[sid])
    opens = [a for a in acts if isinstance(a, ring.Open)]
    assert [(a.start_ns // S, a.end_ns // S) for a in opens] == [
        (440, 620), (1440, 1620), (2940, 3120)]
    assert sum(isinstance(a, ring.Extend) for a in acts) == 1
    assert st.late == 0 and st.short == [] and st.max_lag_ns <= max_lag * S


@pytest.mark.parametrize("max_lag", [0, 50])
def test_core_memory_is_bounded_by_before_and_the_lag_not_the_run(max_lag: int) -> None:
    """The ring holds what arrives over ``before + slack`` plus the lag at most, on a run
    of 3,000 ticks as on one of 12,000 (heartbeats stamped far ahead pin nothing)."""
    cfg = _cfg(before=30, after=30)
    peaks = []
    for n in (3000, 12000):
        msgs = _stream(n, set(), max_lag=max_lag, seed=n)
        files, acts, st = _run(cfg, msgs)
        assert not files and not acts
        per_tick = len(msgs) / n
        assert st.peak_len <= (30 + 1 + max_lag + 2) * per_tick * 1.5
        peaks.append(st.peak_len)
    assert peaks[1] <= peaks[0] * 1.3


def test_core_counts_what_comes_too_late() -> None:
    """A stream more than ``grace`` behind the clock is taken for stopped: it holds
    neither the ring nor a snapshot, and what it brings too late for its window is counted
    (``late``), a snapshot whose start was evicted marked ``short``; nothing silently."""
    cfg = _cfg(before=20, after=20, grace=10)
    msgs = [m for i in range(400) for m in (
        ring.Msg(SAMPLE, b"%d" % i, i * S, True, None, True, True),
        *([ring.Msg(EVENT, b"t", 200 * S, True, "x")] if i - 45 == 200 else []),
        *([ring.Msg(EST, b"%d" % (i - 45), (i - 45) * S, True, paced=True)]
          if i >= 45 else []))]
    files, _, st = _run(cfg, msgs)
    # The trigger of tick 200 comes with the sample of 245: the ring keeps from
    # 245 - before - slack = 224 on, the estimate (45 s behind, grace 10 s) holds nothing,
    # so the snapshot [180, 220] opens short and closes at the next message; the estimates
    # 200..220 that come after it are late.
    assert st.short == [0] and st.max_lag_ns == 45 * S
    assert _ticks(files[0], SAMPLE) == [] and _ticks(files[0], EST) == list(range(180, 200))
    assert st.late == 21


def test_core_closes_once_every_paced_stream_has_passed_the_end() -> None:
    """A snapshot closes when the slowest paced stream passes its end, not a grace later;
    a stream that stops holds it only until it is ``grace`` behind the clock."""
    cfg = _cfg(before=10, after=10, grace=100)
    msgs = _stream(400, {50, 160}, max_lag=3, stop_est_at=150)
    st = ring.init()
    closed_at: list[int] = []
    clock = 0
    for m in msgs:
        if m.key == SAMPLE:
            clock = int(m.payload)
        st, acts = ring.step(cfg, st, m)
        closed_at += [clock for a in acts if isinstance(a, ring.Close)]
    assert len(closed_at) == 1 and 61 <= closed_at[0] <= 61 + 3, "by the estimate passing 60"
    assert list(st.open) == [], "the second: once the stopped estimate is 100 s behind"
    assert st.late == 0


def test_core_files_what_came_before_the_clock_when_it_starts() -> None:
    """Messages before the first sample (start-up events, heartbeats with wall time) wait
    and are filed when the clock starts: a wall-clock stamp pins nothing."""
    cfg = _cfg(before=5, after=5)
    pre = [ring.Msg("hrsg/u1/health/replay", b"h", 9 * 10**18, False),
           ring.Msg(EVENT, b"model", 9 * 10**18, True),  # a plant stamp from a wall clock
           ring.Msg(EVENT, b"start", 100 * S, True)]
    msgs = pre + [ring.Msg(SAMPLE, b"%d" % i, i * S, True, None, True, True)
                  for i in range(100, 200)]
    msgs.insert(len(pre) + 3, ring.Msg(EVENT, b"e", 103 * S, True, "x"))
    files, _, st = _run(cfg, msgs)
    assert [m.payload for m in files[0][:3]] == [b"h", b"model", b"start"]
    assert _ticks(files[0], SAMPLE) == list(range(100, 109))
    # at most: the 3 early messages, the trigger and before + slack (+1) of samples
    assert st.peak_len <= len(pre) + 1 + (5 + 1 + 1)


def test_config_refuses_negative_windows_and_no_trigger() -> None:
    with pytest.raises(ValueError):
        ring.RingConfig(before_ns=-1, after_ns=0, triggers=frozenset({"x"}))
    with pytest.raises(ValueError):
        ring.RingConfig(before_ns=0, after_ns=0, triggers=frozenset())


def test_core_an_expected_stream_that_starts_late_keeps_the_first_minutes() -> None:
    """A service whose first output comes 400 ticks after the clock started (start-up under
    a fast replay) and then triggers on tick 20: without ``expected`` the ring has already
    evicted the trigger's ``before`` (a short snapshot); with it, the window is whole."""
    def msgs() -> list[ring.Msg]:
        out = [ring.Msg(SAMPLE, b"%d" % i, i * S, True, None, True, True) for i in range(400)]
        out.append(ring.Msg(EVENT, b"e20", 20 * S, True, "x"))
        for i in range(400, 1000):
            out.append(ring.Msg(SAMPLE, b"%d" % i, i * S, True, None, True, True))
            out.append(ring.Msg(EST, b"%d" % (i - 400), (i - 400) * S, True, paced=True))
        return out

    def cfg(expected: frozenset[str]) -> ring.RingConfig:
        return ring.RingConfig(before_ns=10 * S, after_ns=30 * S, triggers=frozenset({"x"}),
                               grace_ns=1000 * S, slack_ns=1 * S, expected=expected)

    _, _, st = _run(cfg(frozenset()), msgs())
    assert st.short == [0]  # the ring did not wait for a stream it did not know of
    files, _, st = _run(cfg(frozenset({SAMPLE, EST})), msgs())
    assert st.short == [] and st.late == 0
    assert _ticks(files[0], SAMPLE) == list(range(10, 51))
    assert _ticks(files[0], EST) == list(range(10, 51))
