"""The live tail resampler's scalar fast path against its numpy path (hypothesis).

:class:`~pipeline.historian.follow.TailResampler` takes a plain-Python path for the common
live case (one record per push arriving in order, few ticks per call) and the numpy path
otherwise. The two must give the same ticks: random record streams (in order, out of order,
late, duplicates, gaps longer than a signal's limit, step and analog signals, bad
qualities, null values, stuck runs) go through a resampler with the fast path and one
without, call by call, and every output and every piece of state must be equal.
"""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.historian.follow import TailResampler, TickOut
from pipeline.historian.spill import RECORD
from pipeline.historian.types import Q_BAD, Q_GOOD, Q_QUESTIONABLE, Q_STALE, Q_SUBSTITUTED
from pipeline.signals import SIGNALS, Resample

P = 1_000_000_000
T0 = 1_766_000_000 * P
ANALOG = [s for s in SIGNALS if SIGNALS[s].resample == Resample.LINEAR]
STEP = [s for s in SIGNALS if SIGNALS[s].resample == Resample.HOLD]
QUALS = [Q_GOOD, Q_GOOD, Q_GOOD, Q_BAD, Q_QUESTIONABLE, Q_SUBSTITUTED, Q_STALE]
VALUES = [1.0, 2.0, 2.0, 2.0, 0.0, -0.0, 3.5, float("nan"), 1e6, -7.25]


def _recs(rows: list[tuple[int, int, float, int]]) -> np.ndarray:
    r = np.zeros(len(rows), dtype=RECORD)
    for i, (t, line, v, q) in enumerate(rows):
        r[i]["t"], r[i]["line"], r[i]["value"], r[i]["raw"] = t, line, v, v
        r[i]["qual"], r[i]["sid"] = q, line % 5
    return r


def _same_floats(a: np.ndarray, b: np.ndarray) -> bool:
    return a.shape == b.shape and bool(np.array_equal(a, b, equal_nan=True)) and \
        bool(np.array_equal(np.signbit(a), np.signbit(b)))


def _same_recs(a: np.ndarray, b: np.ndarray) -> bool:
    """Field by field (the padding bytes of the aligned RECORD dtype are not data)."""
    if a.dtype != b.dtype or a.shape != b.shape:
        return False
    return all(_same_floats(a[f], b[f]) if a.dtype[f].kind == "f" else
               bool(np.array_equal(a[f], b[f])) for f in RECORD.names or ())


def _same_out(a: TickOut | None, b: TickOut | None) -> None:
    assert (a is None) == (b is None)
    if a is None or b is None:
        return
    assert np.array_equal(a.t_ns, b.t_ns) and a.t_ns.dtype == b.t_ns.dtype
    assert _same_floats(a.values, b.values), (a.values, b.values)
    assert a.quality.dtype == b.quality.dtype and np.array_equal(a.quality, b.quality), \
        (a.t_ns, a.quality, b.quality)
    assert _same_recs(a.raw, b.raw)
    assert a.raw_signal.dtype == b.raw_signal.dtype
    assert np.array_equal(a.raw_signal, b.raw_signal)
    assert a.raw_end == b.raw_end


def _same_state(a: TailResampler, b: TailResampler) -> None:
    assert (a.next_tick, a.published_upto, a.t_max, a.duplicates) == \
        (b.next_tick, b.published_upto, b.t_max, b.duplicates)
    for x, y in zip(a.bufs, b.bufs, strict=True):
        assert _same_recs(x.recs, y.recs)
        assert x.raw_from == y.raw_from and x.stuck == y.stuck


@st.composite
def streams(draw: st.DrawFn) -> tuple[tuple[str, ...], list[int], int, list[tuple]]:
    n_an = draw(st.integers(0, 4))
    n_st = draw(st.integers(0 if n_an else 1, 2))
    sigs = tuple(ANALOG[:n_an] + STEP[:n_st])
    gaps = [draw(st.sampled_from([P, 5 * P // 2, 5 * P])) for _ in sigs]
    stuck = draw(st.sampled_from([0, 2 * P, 3 * P]))
    ops: list[tuple] = []
    clock = draw(st.integers(0, 3)) * P // 4
    for _ in range(draw(st.integers(1, 60))):
        kind = draw(st.sampled_from(["live"] * 6 + ["batch", "late", "dup", "gap", "ready",
                                                    "anchor"]))
        if kind == "gap":
            clock += draw(st.integers(2, 8)) * P
            continue
        if kind == "ready":
            ops.append(("ready", clock - draw(st.integers(-2, 3)) * P // 2,
                        draw(st.sampled_from([1, 2, 3, 4096]))))
            continue
        s = draw(st.integers(0, len(sigs) - 1))
        if kind == "anchor":  # what the OPC UA source does after a restart
            ops.append(("anchor", s, clock - P, draw(st.sampled_from(VALUES)),
                        draw(st.sampled_from(QUALS))))
            continue
        if kind == "live":  # one record, in order, on or off the grid
            clock += draw(st.sampled_from([0, P // 4, P // 2, P, P, P, 3 * P // 2]))
            rows = [(clock + draw(st.sampled_from([0, 0, 0, 1, 333])), 0,
                     draw(st.sampled_from(VALUES)), draw(st.sampled_from(QUALS)))]
        elif kind == "batch":  # several records, any order (history, a burst)
            n = draw(st.integers(0, 5))
            rows = [(clock + draw(st.integers(-3, 6)) * P // 2, 0,
                     draw(st.sampled_from(VALUES)), draw(st.sampled_from(QUALS)))
                    for _ in range(n)]
        elif kind == "late":  # behind the ticks already published (or nearly)
            rows = [(clock - draw(st.integers(1, 6)) * P // 2, 0,
                     draw(st.sampled_from(VALUES)), draw(st.sampled_from(QUALS)))]
        else:  # "dup": the same time again
            rows = [(clock, 0, draw(st.sampled_from(VALUES)), draw(st.sampled_from(QUALS)))]
        ops.append(("push", s, rows))
        if draw(st.booleans()):
            ops.append(("ready", clock - draw(st.integers(0, 2)) * P // 2, 4096))
    ops.append(("final", 4096))
    return sigs, gaps, stuck, ops


@settings(max_examples=300, deadline=None)
@given(streams())
def test_fast_path_gives_the_numpy_paths_ticks(case: tuple) -> None:
    sigs, gaps, stuck, ops = case
    fast = TailResampler(sigs, P, gaps, stuck, fast=True)
    slow = TailResampler(sigs, P, gaps, stuck, fast=False)
    line = 0
    for op in ops:
        if op[0] == "push":
            rows = []
            for t, _, v, q in op[2]:
                rows.append((T0 + t, line, v, q))
                line += 1
            recs = _recs(rows)
            before = recs.copy()
            assert fast.push(op[1], recs) == slow.push(op[1], recs.copy())
            assert _same_recs(recs, before)  # the caller's records are left alone
        elif op[0] == "anchor":
            for rs in (fast, slow):
                b = rs.bufs[op[1]]
                if len(b.recs) == 0:
                    b.recs = _recs([(T0 + op[2], line, op[3], op[4])])
                    b.raw_from = 1
            line += 1
        elif op[0] == "ready":
            _same_out(fast.ready(T0 + op[1], max_ticks=op[2]),
                      slow.ready(T0 + op[1], max_ticks=op[2]))
        else:
            for _ in range(50):
                a, b = fast.ready(0, final=True, max_ticks=op[1]), \
                    slow.ready(0, final=True, max_ticks=op[1])
                _same_out(a, b)
                if a is None:
                    break
        _same_state(fast, slow)


def test_the_fast_path_is_taken_live() -> None:
    """One in-order record per signal per tick: the scalar path, not the numpy one (so the
    property above exercises it), and the ticks come out as linear interpolation says."""
    sigs = (ANALOG[0], STEP[0])
    rs = TailResampler(sigs, P, [5 * P, 5 * P], 0, fast=True)
    for k in range(4):
        for s in range(2):
            rs.push(s, _recs([(T0 + k * P + P // 2, 2 * k + s, float(k), Q_GOOD)]))
        out = rs.ready(T0 + k * P + P // 2)
        if k:
            assert out is not None and len(out.t_ns) == 1
            assert out.values[0, 0] == k - 0.5  # halfway between k - 1 and k
            assert out.values[0, 1] == k - 1  # the step holds
    assert rs.fast_pushes == 8 and rs.fast_ticks == 3
