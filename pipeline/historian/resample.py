"""Resampling recorded values onto the tick grid, and stuck-value flagging. Pure functions.

For a tick at ``t`` and one signal, let ``p`` be its last record at or before ``t`` and ``n``
its first record after ``t`` (records sorted, duplicates resolved). Then, in this order:

1. no ``p``                          -> null, stale (no data yet)
2. ``t == t_p``                      -> p's value and quality (an exact hit)
3. p is bad (digital state, bad status) -> null, bad: bad until the next good value
4. no ``n``, or ``t_n - t_p > max_gap``  -> null, stale: never across a long gap
5. hold signal (command, setpoint)   -> p's value and quality (zero-order hold)
6. linear signal, n is bad           -> p's value and quality (exception reporting: the value
                                        stayed within the deadband of p until n)
7. linear signal                     -> ``v_p + (v_n - v_p) (t - t_p) / (t_n - t_p)``,
                                        quality the worse of p and n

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
) -> tuple[NDArray[np.float64], NDArray[np.int8]]:
    """Values and qualities at ``ticks`` (UTC ns) from sorted records (the rules above).

    rec_t (m,) strictly increasing UTC ns; rec_v (m,) canonical units (NaN for a null
    value); rec_q (m,) Q_* codes; ticks (n,) increasing. Returns (n,) float64 and (n,) int8.
    """
    n = len(ticks)
    out_v = np.full(n, np.nan)
    out_q = np.full(n, Q_STALE, dtype=np.int8)
    m = len(rec_t)
    if m == 0 or n == 0:
        return out_v, out_q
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
    gap = ~has_n | ((tn - tp) > max_gap_ns)
    # 2. exact hits
    sel = exact
    out_v[sel] = np.where(p_bad[sel], np.nan, vp[sel])
    out_q[sel] = np.where(p_bad[sel], Q_BAD, qp[sel])
    # 3. bad until the next good value
    sel = has_p & ~exact & p_bad
    out_q[sel] = Q_BAD
    # 4. gaps stay stale (the default); 5.-7. the rest
    live = has_p & ~exact & ~p_bad & ~gap
    if hold:
        out_v[live] = vp[live]
        out_q[live] = qp[live]
        return out_v, out_q
    held = live & n_bad
    out_v[held] = vp[held]
    out_q[held] = qp[held]
    lin = live & ~n_bad
    if lin.any():
        frac = (ticks[lin] - tp[lin]) / (tn[lin] - tp[lin]).astype(np.float64)
        out_v[lin] = vp[lin] + (vn[lin] - vp[lin]) * frac
        worse_n = _RANK[qn[lin]] > _RANK[qp[lin]]
        out_q[lin] = np.where(worse_n, qn[lin], qp[lin])
    return out_v, out_q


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
