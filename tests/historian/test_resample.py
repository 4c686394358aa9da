"""Resampling against numpy/scipy interpolation and a tick-by-tick statement of the rules."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.interpolate import interp1d

from pipeline.historian.resample import StuckState, flag_stuck, resample, resample_refs
from pipeline.historian.types import Q_BAD, Q_GOOD, Q_QUESTIONABLE, Q_STALE, Q_SUBSTITUTED

S = 1_000_000_000
RANK = {Q_GOOD: 0, Q_SUBSTITUTED: 1, Q_QUESTIONABLE: 2, Q_STALE: 3, Q_BAD: 4}


def test_linear_is_numpy_interp_without_gaps() -> None:
    rng = np.random.default_rng(1)
    t = np.cumsum(rng.integers(1, 20, 200)) * S
    v = rng.normal(500, 5, 200)
    q = np.zeros(200, np.int8)
    ticks = np.arange(t[0], t[-1] + 1, S // 2)
    out, qual = resample(t, v, q, ticks, hold=False, max_gap_ns=20 * S)
    np.testing.assert_allclose(out, np.interp(ticks, t, v), rtol=0, atol=1e-9)
    assert (qual == Q_GOOD).all()


def test_hold_is_previous_value_step() -> None:
    rng = np.random.default_rng(2)
    t = np.cumsum(rng.integers(1, 10, 100)) * S
    v = rng.uniform(0, 10, 100)
    ticks = np.arange(t[0], t[-1] + 1, S)
    out, _ = resample(t, v, np.zeros(100, np.int8), ticks, hold=True, max_gap_ns=10 * S)
    ref = interp1d(t, v, kind="previous")(ticks)
    np.testing.assert_allclose(out, ref)


def reference(t: list[int], v: list[float], q: list[int], tick: int, hold: bool,
              gap: int, end_of_data: bool) -> tuple[float, int, set[int]]:
    """The rules of pipeline.historian.resample, one tick at a time, as written there; also
    the records the tick takes its value or state from."""
    before = [i for i in range(len(t)) if t[i] <= tick]
    if not before:
        return math.nan, Q_STALE, set()
    p = before[-1]
    p_bad = q[p] == Q_BAD or math.isnan(v[p])
    if t[p] == tick:
        return (math.nan, Q_BAD, {p}) if p_bad else (v[p], q[p], {p})
    if p_bad:
        return math.nan, Q_BAD, {p}
    if hold:
        return (v[p], q[p], {p}) if tick - t[p] <= gap else (math.nan, Q_STALE, set())
    n = p + 1 if p + 1 < len(t) else None
    if n is None:
        if end_of_data and tick - t[p] <= gap:
            return v[p], q[p], {p}
        return math.nan, Q_STALE, set()
    if t[n] - t[p] > gap:
        return math.nan, Q_STALE, set()
    if q[n] == Q_BAD or math.isnan(v[n]):
        return v[p], q[p], {p}
    frac = (tick - t[p]) / (t[n] - t[p])
    worst = q[n] if RANK[q[n]] > RANK[q[p]] else q[p]
    return v[p] + (v[n] - v[p]) * frac, worst, {p, n}


records = st.lists(
    st.tuples(st.integers(1, 40), st.one_of(st.floats(-100, 100), st.just(math.nan)),
              st.sampled_from([Q_GOOD, Q_GOOD, Q_BAD, Q_QUESTIONABLE, Q_SUBSTITUTED])),
    min_size=0, max_size=30)


@settings(max_examples=300, deadline=None)
@given(recs=records, hold=st.booleans(), gap=st.integers(0, 30), step=st.integers(1, 7),
       end_of_data=st.booleans())
def test_vectorised_equals_rules(recs: list[tuple[int, float, int]], hold: bool, gap: int,
                                 step: int, end_of_data: bool) -> None:
    t = list(np.cumsum([r[0] for r in recs]).tolist())
    v = [r[1] for r in recs]
    q = [r[2] for r in recs]
    ticks = np.arange(0, (t[-1] if t else 10) + 10, step, dtype=np.int64)
    out, qual, refs = resample_refs(np.array(t, np.int64), np.array(v, float),
                                    np.array(q, np.int8), ticks, hold=hold, max_gap_ns=gap,
                                    end_of_data=end_of_data)
    out2, qual2 = resample(np.array(t, np.int64), np.array(v, float), np.array(q, np.int8),
                           ticks, hold=hold, max_gap_ns=gap, end_of_data=end_of_data)
    assert np.array_equal(out, out2, equal_nan=True) and np.array_equal(qual, qual2)
    taken: set[int] = set()
    for k, tick in enumerate(ticks.tolist()):
        rv, rq, took = reference(t, v, q, tick, hold, gap, end_of_data)
        taken |= took
        assert int(qual[k]) == rq, (tick, t, v, q)
        if math.isnan(rv):
            assert math.isnan(out[k])
        else:
            assert math.isclose(out[k], rv, rel_tol=1e-12, abs_tol=1e-9)
    assert set(np.flatnonzero(refs).tolist()) == taken


def test_stuck_flags_after_threshold_and_carries_state() -> None:
    t = np.arange(0, 20, dtype=np.int64) * 60 * S  # one record a minute
    raw = np.full(20, 538.0)
    raw[:3] = [537.0, 537.5, 537.9]  # moving, then flat from minute 3
    q = np.zeros(20, np.int8)
    state = StuckState()
    q1, n1, state = flag_stuck(t[:10], raw[:10], q[:10], state, 600 * S)
    q2, n2, state = flag_stuck(t[10:], raw[10:], q[10:], state, 600 * S)
    flagged = np.concatenate([q1, q2]) == Q_QUESTIONABLE
    # flat since minute 3: records more than 10 minutes later (minute 14 on) are flagged
    assert flagged.tolist() == [m >= 14 for m in range(20)]
    assert n1 + n2 == 6
    # a bad record ends the run
    q3 = q.copy()
    q3[12] = Q_BAD
    out, _, _ = flag_stuck(t, raw, q3, StuckState(), 600 * S)
    assert (out[13:] == Q_QUESTIONABLE).sum() == 0  # run restarted at minute 13: 7 min < 10


@settings(max_examples=200, deadline=None)
@given(vals=st.lists(st.one_of(st.floats(-50, 50), st.just(math.nan)), max_size=25),
       bad=st.lists(st.booleans(), min_size=25, max_size=25), limit=st.floats(0.5, 30))
def test_spikes_equal_a_loop(vals: list[float], bad: list[bool], limit: float) -> None:
    from pipeline.historian.resample import flag_spikes

    v = np.array(vals, float)
    q = np.array([Q_BAD if b else Q_GOOD for b in bad[: len(vals)]], np.int8)
    # split anywhere: the carried neighbours make the halves agree with the whole
    out, n = flag_spikes(v, q, (0.0, False), (0.0, False), limit)
    ok = [not math.isnan(x) and qq != Q_BAD for x, qq in zip(vals, q, strict=True)]
    want = []
    for i in range(len(vals)):
        s = 0 < i < len(vals) - 1 and ok[i - 1] and ok[i] and ok[i + 1] and \
            abs(vals[i] - vals[i - 1]) > limit and abs(vals[i] - vals[i + 1]) > limit and \
            (vals[i] - vals[i - 1] > 0) == (vals[i] - vals[i + 1] > 0)
        want.append(s)
    assert ((out == Q_QUESTIONABLE) == np.array(want, bool)).all()
    assert n == sum(want)
    if len(vals) > 2:
        k = len(vals) // 2
        a, na = flag_spikes(v[:k], q[:k], (0.0, False), (float(v[k]), ok[k]), limit)
        b, nb = flag_spikes(v[k:], q[k:], (float(v[k - 1]), ok[k - 1]), (0.0, False), limit)
        assert (np.concatenate([a, b]) == out).all() and na + nb == n
