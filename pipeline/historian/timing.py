"""How often each signal was recorded, and what that means for the tick stream.

Real exports are sampled every 10 s to 10 min, or archived by exception (a steady setpoint
may appear once an hour). Before anything is replayed, the records of each signal tell:

* the time between consecutive records (median, 99th percentile, maximum), and
* the share of the tick grid the signal will leave *stale* under the resampling rules of
  :mod:`pipeline.historian.resample` with its limit ``G`` (:meth:`TagMap.gap_s`): an analog
  signal is stale across every gap longer than ``G`` (and after its last record, beyond
  ``G``); a step signal once its last record is older than ``G``; every signal before its
  first record.

:func:`timing_warnings` turns that into one line per problem, naming the signal, what was
measured and the tag-map line that fixes it (``hrsg inspect`` and ``hrsg replay`` print
them). Pure: no files, no clock.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from pipeline.historian.tagmap import key_line
from pipeline.historian.types import IntervalSummary, TagMap
from pipeline.signals import ESTIMATED_BY, SIGNALS, USED_BY, Resample

STALE_WARN_FRACTION = 0.05  # a needed signal stale on more of the grid than this: a warning
NO_TICK_WARN_FRACTION = 0.05  # rows that reach no tick, of the rows used: a warning


def _round3(x_ns: NDArray[np.int64]) -> NDArray[np.int64]:
    """Intervals rounded to 3 significant digits (a bounded set of distinct values)."""
    x = x_ns.astype(np.float64)
    mag = np.floor(np.log10(np.maximum(x, 1.0)))
    q = 10.0 ** np.maximum(mag - 2, 0)
    out: NDArray[np.int64] = (np.round(x / q) * q).astype(np.int64)
    return out


@dataclass
class IntervalTally:
    """Intervals between the distinct record times of one signal, fed in time order."""

    counts: dict[int, int] = field(default_factory=dict)  # rounded interval [ns] -> count
    n: int = 0
    max_ns: int = 0
    first_ns: int | None = None
    last_ns: int | None = None
    gap_ns: int = 0  # the signal's limit G [ns]
    hold: bool = False  # step signal (G is the longest hold) or analog (the longest gap)
    stale_ns: int = 0  # time inside the records' span left stale [ns]

    def add(self, t_ns: NDArray[np.int64]) -> None:
        """Record times (sorted; duplicates allowed) following those already added."""
        if len(t_ns) == 0:
            return
        t = t_ns if self.last_ns is None else np.concatenate([[self.last_ns], t_ns])
        d = np.diff(t)
        d = d[d > 0]
        if self.first_ns is None:
            self.first_ns = int(t_ns[0])
        self.last_ns = int(t_ns[-1])
        if len(d) == 0:
            return
        self.n += len(d)
        self.max_ns = max(self.max_ns, int(d.max()))
        if self.hold:
            self.stale_ns += int(np.maximum(d - self.gap_ns, 0).sum())
        else:
            self.stale_ns += int(d[d > self.gap_ns].sum())
        keys, cnt = np.unique(_round3(d), return_counts=True)
        for k, c in zip(keys.tolist(), cnt.tolist(), strict=True):
            self.counts[k] = self.counts.get(k, 0) + c

    def quantile_s(self, q: float) -> float:
        if not self.counts:
            return math.nan
        keys = sorted(self.counts)
        cum = np.cumsum([self.counts[k] for k in keys])
        i = int(np.searchsorted(cum, q * cum[-1], side="left"))
        return keys[min(i, len(keys) - 1)] / 1e9

    def summary(self, grid_start_ns: int, grid_end_ns: int) -> IntervalSummary:
        """The interval statistics and the stale share of the grid [start, end]."""
        span = max(grid_end_ns - grid_start_ns, 1)
        stale = self.stale_ns
        if self.first_ns is None or self.last_ns is None:
            stale = span
        else:
            stale += max(self.first_ns - grid_start_ns, 0)  # before the first record
            stale += max(grid_end_ns - self.last_ns - self.gap_ns, 0)  # after the last, past G
        return IntervalSummary(
            count=self.n, median_s=self.quantile_s(0.5), p99_s=self.quantile_s(0.99),
            max_s=self.max_ns / 1e9, gap_s=self.gap_ns / 1e9,
            stale_fraction=min(stale / span, 1.0))


def new_tally(tagmap: TagMap, signal: str) -> IntervalTally:
    return IntervalTally(gap_ns=round(tagmap.gap_s(signal) * 1e9),
                         hold=SIGNALS[signal].resample == Resample.HOLD)


def _nice_ceil(x: float) -> float:
    """A round number >= x (1, 2, 5 x 10^k), for suggested limits."""
    if x <= 0:
        return 1.0
    mag = 10.0 ** math.floor(math.log10(x))
    for m in (1.0, 2.0, 5.0, 10.0):
        if m * mag >= x - 1e-9:
            return m * mag
    return 10.0 * mag


def _fmt_s(x: float) -> str:
    if not math.isfinite(x):
        return "-"
    if x >= 100:
        return f"{x:,.0f} s"
    return f"{x:.3g} s"


def _where(tagmap: TagMap, table: str, key: str | None) -> str:
    name = tagmap.path or "the tag map"
    line = key_line(tagmap.text, table, key)
    return f"{name}:{line}" if line is not None else name


def timing_warnings(tagmap: TagMap, intervals: Mapping[str, IntervalSummary],
                    present: Sequence[str] | None = None) -> list[str]:
    """One warning per signal a service needs that is not there at all (``present``: the
    signals read or fixed; None = do not check) or would be stale on more than 5 % of the
    grid, with the measured intervals and the tag-map line that fixes it; one when the
    records are much denser than the ticks (most of them would reach no tick)."""
    out: list[str] = []
    period = tagmap.source.period_s
    if present is not None:
        for sig, users in USED_BY.items():
            if sig in present:
                continue
            how = ("its tag is not in the export" if sig in tagmap.signals
                   else "the tag map does not map it")
            also = f" ({ESTIMATED_BY[sig]})" if sig in ESTIMATED_BY else ""
            out.append(f"{sig} is missing ({how}); {', '.join(users)} cannot use it{also}. "
                       f"Fix: map "
                       f"it under [signals.{sig}] with its tag"
                       + (", or give a fixed value = ..." if sig == "T_sp" else "")
                       + f" ({tagmap.path or 'the tag map'})")
    for sig, iv in intervals.items():
        needed_by = USED_BY.get(sig)
        if not needed_by or iv.stale_fraction <= STALE_WARN_FRACTION:
            continue
        hold = SIGNALS[sig].resample == Resample.HOLD
        measured = (f"records every {_fmt_s(iv.median_s)} (median; p99 {_fmt_s(iv.p99_s)}, "
                    f"max {_fmt_s(iv.max_s)})" if iv.count else "fewer than two records")
        what = f"{sig} is stale on {100 * iv.stale_fraction:.0f} % of the ticks: {measured}"
        limit = "its longest hold" if hold else "its max_gap_s"
        regular = iv.count > 0 and iv.p99_s <= 1.5 * iv.median_s
        if regular and not hold and iv.median_s > max(iv.gap_s, 1.5 * period):
            # a sampled export, coarser than the tick: the period itself is the fix
            p_new = float(round(iv.median_s)) if iv.median_s >= 1 else iv.median_s
            fix = (f"the export is sampled every {_fmt_s(iv.median_s)}: set period_s = "
                   f"{p_new:g} and max_gap_s = {3 * p_new:g} under [source] "
                   f"({_where(tagmap, 'source', 'period_s')})")
        elif not iv.count:
            fix = (f"check its tag in the export, or map it to another "
                   f"({_where(tagmap, f'signals.{sig}', 'tag')})")
        else:
            need = _nice_ceil(max(iv.max_s, iv.p99_s) * (1.0 if hold else 1.5))
            fix = (f"{limit} {iv.gap_s:g} s is shorter than its intervals: add max_gap_s = "
                   f"{need:g} under [signals.{sig}] ({_where(tagmap, f'signals.{sig}', None)})")
        out.append(f"{what}; {', '.join(needed_by)} cannot use it there. Fix: {fix}")
    meds = [iv.median_s for iv in intervals.values() if iv.count]
    if meds and max(meds) < period / 2:
        med = max(meds)
        out.append(
            f"records every {_fmt_s(med)} or more often but ticks every {period:g} s: most "
            f"rows fall between ticks and reach none (counted no_tick). Fix: set period_s = "
            f"{med:g} under [source] ({_where(tagmap, 'source', 'period_s')}) to use them")
    return out
