"""Resampling recorded values onto the tick grid, and stuck-value flagging. Pure functions.

For a tick at ``t`` and one signal, let ``p`` be its last record at or before ``t`` and ``n``
its first record after ``t`` (records sorted, duplicates resolved); ``G`` is the signal's
limit (:meth:`~pipeline.historian.types.TagMap.gap_s`). Then, in this order:

1. no ``p``                          -> null, stale (no data yet)
2. ``t == t_p``                      -> p's value and quality (an exact hit)
3. p is bad (digital state, bad status) -> null, bad: bad until the next good value
4. step signal (command, setpoint)   -> p's value and quality while ``t - t_p <= G``, then
                                        null, stale: an exception-reporting historian
                                        archives a step value when it changes, so it holds
                                        until the next record, to the end of the file too;
                                        not inside a collector outage (``outage``: the
                                        ticks where no analog signal has a value, stale
                                        or bad: the plant was not recorded): stale there
5. analog, ``t_n - t_p > G``         -> null, stale: never across a long gap
6. analog, no ``n`` (end of data)    -> p's value and quality while ``t - t_p <= G`` (the
                                        caller says the data has ended: ``end_of_data``),
                                        else null, stale
7. analog, n is bad                  -> p's value and quality (exception reporting: the value
                                        stayed within the deadband of p until n)
8. analog                            -> ``v_p + (v_n - v_p) (t - t_p) / (t_n - t_p)``,
                                        quality the worse of p and n

A record *reaches* the tick stream when some tick takes its value or its bad state from it:
as ``p`` (rules 2-4, 6, 7, 8) or as ``n`` (rule 8). ``resample(..., refs=True)`` also
returns which records the given ticks referenced, so the reader counts a record that never
reaches a tick under its own reason instead of as used.

Stuck values: a run of records of an analog signal with exactly the same exported value
that has lasted longer than ``stuck_after`` makes its later records questionable.

Spikes (when the tag map gives ``spike_limit``): a good record that lies more than the limit
away from both its neighbours, on the same side of both, is questionable: an isolated
excursion that comes straight back, not a step.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from pipeline.historian.types import Q_BAD, Q_GOOD, Q_QUESTIONABLE, Q_STALE, Q_SUBSTITUTED

# Severity rank by quality code (good, bad, questionable, substituted, stale).
_RANK = np.zeros(8, dtype=np.int8)
_RANK[[Q_GOOD, Q_SUBSTITUTED, Q_QUESTIONABLE, Q_STALE, Q_BAD]] = [0, 1, 2, 3, 4]


def resample(
    rec_t: NDArray[np.int64],
    rec_v: NDArray[np.float64],
    rec_q: NDArray[np.int8],
    ticks: NDArray[np.int64],
    *,
    hold: bool,
    max_gap_ns: int,
    end_of_data: bool = False,
    outage: NDArray[np.bool_] | None = None,
) -> tuple[NDArray[np.float64], NDArray[np.int8]]:
    """Values and qualities at ``ticks`` (UTC ns) from sorted records (the rules above).

    rec_t (m,) strictly increasing UTC ns; rec_v (m,) canonical units (NaN for a null
    value); rec_q (m,) Q_* codes; ticks (n,) increasing. ``max_gap_ns`` is the signal's
    ``G``; ``end_of_data``: no record follows the last one given (rule 6); ``outage`` (n,)
    ticks a step signal does not hold across (rule 4). Returns (n,) float64 and (n,) int8.
    """
    v, q, _ = resample_refs(rec_t, rec_v, rec_q, ticks, hold=hold, max_gap_ns=max_gap_ns,
                            end_of_data=end_of_data, outage=outage)
    return v, q


def resample_refs(
    rec_t: NDArray[np.int64],
    rec_v: NDArray[np.float64],
    rec_q: NDArray[np.int8],
    ticks: NDArray[np.int64],
    *,
    hold: bool,
    max_gap_ns: int,
    end_of_data: bool = False,
    outage: NDArray[np.bool_] | None = None,
) -> tuple[NDArray[np.float64], NDArray[np.int8], NDArray[np.bool_]]:
    """:func:`resample`, plus (m,) bool: the records these ticks referenced."""
    n = len(ticks)
    m = len(rec_t)
    out_v = np.full(n, np.nan)
    out_q = np.full(n, Q_STALE, dtype=np.int8)
    refs = np.zeros(m, dtype=bool)
    if m == 0 or n == 0:
        return out_v, out_q, refs
    i = np.searchsorted(rec_t, ticks, side="right") - 1  # p index, -1 = none
    has_p = i >= 0
    ic = np.clip(i, 0, m - 1)
    tp, vp, qp = rec_t[ic], rec_v[ic], rec_q[ic]
    jn = i + 1
    has_n = jn < m
    jc = np.clip(jn, 0, m - 1)
    tn, vn, qn = rec_t[jc], rec_v[jc], rec_q[jc]
    p_bad = (qp == Q_BAD) | np.isnan(vp)
    n_bad = (qn == Q_BAD) | np.isnan(vn)
    exact = has_p & (tp == ticks)
    # 2. exact hits
    sel = exact
    out_v[sel] = np.where(p_bad[sel], np.nan, vp[sel])
    out_q[sel] = np.where(p_bad[sel], Q_BAD, qp[sel])
    # 3. bad until the next good value
    bad = has_p & ~exact & p_bad
    out_q[bad] = Q_BAD
    from_p = exact | bad
    if hold:  # 4. step signals hold for G, not across a collector outage
        live = has_p & ~exact & ~p_bad & ((ticks - tp) <= max_gap_ns)
        if outage is not None:
            live &= ~outage
        out_v[live] = vp[live]
        out_q[live] = qp[live]
        refs[i[from_p | live]] = True
        return out_v, out_q, refs
    # 5. gaps stay stale (the default); 6. the end of the data holds for G
    rest = has_p & ~exact & ~p_bad
    tail = rest & ~has_n & end_of_data & ((ticks - tp) <= max_gap_ns)
    live = rest & has_n & ((tn - tp) <= max_gap_ns)
    held = tail | (live & n_bad)  # 7. the next record is bad: p held
    out_v[held] = vp[held]
    out_q[held] = qp[held]
    lin = live & ~n_bad  # 8. linear
    if lin.any():
        frac = (ticks[lin] - tp[lin]) / (tn[lin] - tp[lin]).astype(np.float64)
        out_v[lin] = vp[lin] + (vn[lin] - vp[lin]) * frac
        worse_n = _RANK[qn[lin]] > _RANK[qp[lin]]
        out_q[lin] = np.where(worse_n, qn[lin], qp[lin])
        refs[jn[lin]] = True
    refs[i[from_p | held | lin]] = True
    return out_v, out_q, refs


@dataclass
class StuckState:
    """Carry of :func:`flag_stuck` between windows."""

    active: bool = False  # the last record was a valid value (a run may continue)
    raw: float = 0.0  # its exported value
    start_ns: int = 0  # when the run of equal values began


def flag_stuck(
    t: NDArray[np.int64],
    raw: NDArray[np.float64],
    qual: NDArray[np.int8],
    state: StuckState,
    stuck_after_ns: int,
) -> tuple[NDArray[np.int8], int, StuckState]:
    """Flag records of runs of equal values longer than ``stuck_after_ns`` as questionable.

    Records (time-ordered) continue the run of ``state``. A record that is bad or has no
    number ends a run. Returns (new qualities, records flagged, new state).
    """
    n = len(t)
    if n == 0 or stuck_after_ns <= 0:
        return qual, 0, state
    valid = np.isfinite(raw) & (qual != Q_BAD)
    prev_raw = np.concatenate([[state.raw], raw[:-1]])
    prev_valid = np.concatenate([[state.active], valid[:-1]])
    new_run = ~valid | ~prev_valid | (raw != prev_raw)
    # Start time of each record's run: the last new-run record at or before it, or the
    # carried run start for records that continue it.
    idx = np.where(new_run, np.arange(n), -1)
    idx = np.maximum.accumulate(idx)
    start = np.where(idx >= 0, t[np.maximum(idx, 0)], state.start_ns)
    flag = valid & ((t - start) > stuck_after_ns) & (qual != Q_QUESTIONABLE)
    new_q = qual.copy()
    new_q[flag] = Q_QUESTIONABLE
    last = n - 1
    new_state = StuckState(bool(valid[last]), float(raw[last]) if valid[last] else 0.0,
                           int(start[last]))
    return new_q, int(np.count_nonzero(flag)), new_state


def flag_spikes(
    value: NDArray[np.float64],
    qual: NDArray[np.int8],
    prev: tuple[float, bool],
    next_: tuple[float, bool],
    limit: float,
) -> tuple[NDArray[np.int8], int]:
    """Flag isolated spikes questionable: ``|v_i - v_(i-1)| > limit``, ``|v_i - v_(i+1)| >
    limit`` and both differences of the same sign, all three records good.

    value, qual (m,) time-ordered records; ``prev``/``next_`` are (value, usable) of the records
    just before and after them (usable False when there is none). Returns (qualities, count).
    """
    m = len(value)
    if m == 0:
        return qual, 0
    ok = np.isfinite(value) & (qual != Q_BAD)
    pv = np.concatenate([[prev[0] if prev[1] else np.nan], value[:-1]])
    pok = np.concatenate([[prev[1]], ok[:-1]])
    nv = np.concatenate([value[1:], [next_[0] if next_[1] else np.nan]])
    nok = np.concatenate([ok[1:], [next_[1]]])
    with np.errstate(invalid="ignore"):
        d_prev = value - pv
        d_next = value - nv
        spike = ok & pok & nok & (np.abs(d_prev) > limit) & (np.abs(d_next) > limit) & (
            np.sign(d_prev) == np.sign(d_next))
    spike &= qual != Q_QUESTIONABLE
    out = qual.copy()
    out[spike] = Q_QUESTIONABLE
    return out, int(np.count_nonzero(spike))
