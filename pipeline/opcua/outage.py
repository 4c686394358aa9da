"""Outages of a live OPC UA feed, in plant time: what they cost, and how they are filled.

An outage begins when the source loses the server (transport lost, a subscription that
died, a request that hangs) and ends when values arrive again on a fresh session. In plant
time it spans ``(after_t_ns, until_t_ns)``: from the latest value received before it to the
first value received after it. While it is open no tick after ``after_t_ns`` can be
determined (the watermark stands still: ticks are never published stale merely because the
link is down).

On reconnection, where the server keeps history, the source reads each node's raw history
over its own hole ``(last value of that node, first live value of that node)``
(:func:`history_window`, :func:`keep_history`, paged by :class:`HistoryPages`) and feeds it
to the resampler *before* the live values, so the ticks of the outage are published with
data and the recording has no missing tick. Ticks that still have no data for any signal
(no history, or history that does not reach back far enough) are *skipped*, and counted
exactly: :meth:`OutageBook.filter` drops each tick inside a closed outage whose every
signal is stale, and the sample ``seq`` (the tick number) jumps by as many, so every
downstream service counts the same ticks in its ``input.gap``. A hole shorter than the
tag map's ``max_gap_s`` is interpolated across as the reader does (no tick is lost).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import NDArray

from pipeline.historian.types import Q_STALE


@dataclass(frozen=True)
class Outage:
    """One outage (module docstring). Plant times are UTC ns."""

    index: int  # 0, 1, ... in the order they happened
    reason: str  # why the source took the server for lost (one line)
    after_t_ns: int | None  # latest value received before it; None: none received yet
    until_t_ns: int | None = None  # first value received after it; None: still open
    history: str = "not_tried"  # not_tried | off | unavailable | read | failed
    backfilled: int = 0  # values read from history for it
    missing_ticks: int = 0  # ticks inside it published without any data: skipped
    wall_s: float = 0.0  # how long the server was away, by the wall clock [s]

    @property
    def closed(self) -> bool:
        return self.until_t_ns is not None


@dataclass
class OutageBook:
    """Every outage of a run; the filter that skips the ticks they leave without data."""

    period_ns: int  # the tick [ns]
    outages: list[Outage] = field(default_factory=list)

    @property
    def open(self) -> Outage | None:
        """The outage in progress, if any."""
        if self.outages and not self.outages[-1].closed:
            return self.outages[-1]
        return None

    @property
    def missing_ticks(self) -> int:
        return sum(o.missing_ticks for o in self.outages)

    def begin(self, after_t_ns: int | None, reason: str) -> Outage:
        """An outage starts (no-op returning the open one when one is open already)."""
        cur = self.open
        if cur is not None:
            return cur
        o = Outage(len(self.outages), reason, after_t_ns)
        self.outages.append(o)
        return o

    def end(self, until_t_ns: int, history: str, backfilled: int, wall_s: float) -> Outage:
        """The open outage ends at the first value received after it."""
        cur = self.open
        if cur is None:
            raise ValueError("no outage is open")
        o = replace(cur, until_t_ns=until_t_ns, history=history, backfilled=backfilled,
                    wall_s=wall_s)
        self.outages[-1] = o
        return o

    def filter(self, t_ns: NDArray[np.int64], quality: NDArray[np.int8]
               ) -> NDArray[np.bool_]:
        """Which of these ticks (n,) to publish, with ``quality`` (n, k): False for a tick
        inside a closed outage (strictly between its two values) whose every signal is
        stale; each one skipped is counted on its outage."""
        keep = np.ones(len(t_ns), dtype=bool)
        if not self.outages or len(t_ns) == 0:
            return keep
        all_stale = np.all(quality == Q_STALE, axis=1) if quality.shape[1] else \
            np.ones(len(t_ns), dtype=bool)
        for i, o in enumerate(self.outages):
            if o.until_t_ns is None:
                continue
            lo = o.after_t_ns if o.after_t_ns is not None else np.iinfo(np.int64).min
            inside = (t_ns > lo) & (t_ns < o.until_t_ns) & all_stale
            n = int(np.count_nonzero(inside & keep))
            if n:
                keep &= ~inside
                self.outages[i] = replace(o, missing_ticks=o.missing_ticks + n)
        return keep


def history_window(last_t_ns: int | None, first_live_t_ns: int | None,
                   fallback_end_ns: int | None) -> tuple[int, int] | None:
    """The plant-time range ``(start, end)`` of one node's hole to read from history:
    after its last value before the outage, up to (not including) its first live value
    after it (or ``fallback_end_ns``, the latest first live value of any node, when this
    node has sent none yet). None when there is nothing to read."""
    end = first_live_t_ns if first_live_t_ns is not None else fallback_end_ns
    if last_t_ns is None or end is None or end <= last_t_ns:
        return None
    return last_t_ns, end


def keep_history(t_ns: NDArray[np.int64], start_ns: int, end_ns: int) -> NDArray[np.bool_]:
    """Values of a history page strictly inside the hole (the bounds are values the source
    already has: the last before, the first live after)."""
    return (t_ns > start_ns) & (t_ns < end_ns)


@dataclass
class HistoryPages:
    """Paging of one node's raw HistoryRead over ``(start_ns, end_ns)``.

    Each request asks for at most ``page`` values from ``cursor_ns``; a server answers with
    a continuation point (then the next request passes it on) or, as some do, with a full
    page and none: the next request then starts after the last timestamp received. Done
    when a page comes back short without a continuation point, or reaches ``end_ns``.
    """

    start_ns: int
    end_ns: int
    page: int
    cursor_ns: int = 0
    requests: int = 0
    values: int = 0
    done: bool = False

    def __post_init__(self) -> None:
        self.cursor_ns = self.start_ns

    def received(self, t_ns: NDArray[np.int64], has_continuation: bool) -> None:
        """A page came back: its timestamps, and whether it carried a continuation point."""
        self.requests += 1
        self.values += len(t_ns)
        last = int(t_ns.max()) if len(t_ns) else None
        if has_continuation:
            if last is not None:
                self.cursor_ns = max(self.cursor_ns, last)
            return
        if len(t_ns) < self.page or last is None or last >= self.end_ns \
                or (last <= self.cursor_ns and self.requests > 1):
            self.done = True
            return
        self.cursor_ns = last + 1000  # a full page, no continuation point: on after it
        #                                (1 us: the finest time a client datetime holds)
