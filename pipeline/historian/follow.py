"""Following a historian export that grows: whole lines, parsed and resampled as they come.

A PI interface appends rows to an export; the live tail (``services.stages.tail``) turns
them into ticks by the reader's own rules, in three pure pieces:

- :class:`LineFollower`: the whole lines a file grew by since the last look, across
  rotation (a new inode, or a file shorter than what was read);
- :func:`parse_lines`: those lines by the reader's block parser
  (:func:`pipeline.historian.sources.parse_csv_block`: one physical line one row, the
  same field rules, the same rejections), then the reader's
  :class:`~pipeline.historian.scan.Scanner` with :class:`Capture` in place of its spill
  streams;
- :class:`TailResampler`: records and a watermark in, the ticks now determined out, by the
  reader's :func:`~pipeline.historian.resample.resample` (dedup, stuck flags, late rows).
  Tested against the reader on random splits of a file (hypothesis).
"""

from __future__ import annotations

import math
import os
from bisect import bisect_right
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, cast

import numpy as np
from numpy.typing import NDArray

from pipeline.historian.resample import _RANK, StuckState, flag_stuck, resample
from pipeline.historian.sources import Chunk, _clean_utf8, parse_csv_block
from pipeline.historian.spill import RECORD
from pipeline.historian.types import Q_BAD, Q_QUESTIONABLE, Q_STALE
from pipeline.signals import SIGNALS, Resample


def parse_lines(block: bytes, names: list[str], delim: str, needed: list[str],
                first_line: int) -> Chunk:
    """Whole lines a file grew by -> a :class:`Chunk`, by the reader's rules
    (:func:`~pipeline.historian.sources.parse_csv_block`); ``first_line`` is the 1-based
    number of the block's first line."""
    chunk, _ = parse_csv_block(_clean_utf8(block), names, delim, needed, max(first_line, 1))
    return chunk


# ---------------------------------------------------------------------------------------
# Reading complete lines of a growing file


class LineFollower:
    """Complete lines appended to a file since the last call, across rotation.

    ``read()`` returns ``(data, rotated)``: the bytes of whole lines (ending in
    ``newline``, the file's own: the reader's header says which) added since the last call,
    and whether the file was replaced or truncated first (then ``data`` is from the new
    file's start). A trailing partial line waits for its newline.
    """

    def __init__(self, path: str, start_offset: int = 0, newline: bytes = b"\n") -> None:
        self.path = path
        self.newline = newline  # line end: b"\n" (also ends "\r\n" lines) or b"\r"
        self.offset = start_offset  # bytes consumed (whole lines) of the current file
        self._ino: int | None = None
        self._partial = b""

    def read(self, max_bytes: int = 64 << 20) -> tuple[bytes, bool]:
        try:
            st = os.stat(self.path)
        except FileNotFoundError:
            return b"", False
        rotated = False
        if self._ino is not None and (st.st_ino != self._ino or
                                      st.st_size < self.offset + len(self._partial)):
            rotated = True
            self.offset = 0
            self._partial = b""
        self._ino = st.st_ino
        pos = self.offset + len(self._partial)
        if st.st_size <= pos:
            return b"", rotated
        with open(self.path, "rb") as f:
            f.seek(pos)
            more = f.read(min(st.st_size - pos, max_bytes))
        buf = self._partial + more
        cut = buf.rfind(self.newline)
        if cut < 0:
            self._partial = buf
            return b"", rotated
        end = cut + len(self.newline)
        data, self._partial = buf[:end], buf[end:]
        self.offset += len(data)
        return data, rotated

    @property
    def growing(self) -> int:
        """Bytes consumed so far, partial line included (what "growth" is measured on)."""
        return self.offset + len(self._partial)


class Capture:
    """Stands in for a spill stream inside :class:`~pipeline.historian.scan.Scanner`: keeps
    the records in memory, for the caller to take."""

    def __init__(self) -> None:
        self.parts: list[NDArray[np.void]] = []
        self.out_of_order = 0

    def append(self, recs: NDArray[np.void]) -> None:
        if len(recs):
            self.parts.append(recs)

    def take(self) -> NDArray[np.void]:
        if not self.parts:
            return np.zeros(0, dtype=RECORD)
        out = self.parts[0] if len(self.parts) == 1 else np.concatenate(self.parts)
        self.parts = []
        return out

    def finish(self) -> None:
        pass

    def close(self) -> None:
        self.parts = []


# ---------------------------------------------------------------------------------------
# Incremental resampling (pure: records and a watermark in, ticks out)


class SignalBuffer:
    """Records of one signal not yet behind the published ticks, plus the last one before.

    ``recs`` may be assigned from outside (a restart's anchor record, a rotation's trim): the
    time and badness of its last record are kept beside it, for the horizon and the fast
    path."""

    def __init__(self, hold: bool, recs: NDArray[np.void] | None = None,
                 stuck: StuckState | None = None, raw_from: int = 0) -> None:
        self.hold = hold  # zero-order hold (commands, setpoints) or linear
        self.stuck = stuck if stuck is not None else StuckState()
        self.raw_from = raw_from  # recs[raw_from:] not yet published on the raw stream
        self.t_last: int | None = None  # recs["t"][-1] (None when empty)
        self.last_bad = False  # the last record is bad or has no value
        self.recs = recs if recs is not None else np.zeros(0, dtype=RECORD)

    @property
    def recs(self) -> NDArray[np.void]:
        return self._recs

    @recs.setter
    def recs(self, r: NDArray[np.void]) -> None:
        self._recs = r
        if len(r):
            last = r[-1]
            self.t_last = int(last["t"])
            self.last_bad = int(last["qual"]) == Q_BAD or math.isnan(float(last["value"]))
        else:
            self.t_last, self.last_bad = None, False


@dataclass
class TickOut:
    """Ticks ready to publish and the raw rows that go before each."""

    t_ns: NDArray[np.int64]  # (n,)
    values: NDArray[np.float64]  # (n, k) NaN = null
    quality: NDArray[np.int8]  # (n, k)
    raw: NDArray[np.void]  # RECORD rows, time-ordered
    raw_signal: NDArray[np.int16]  # signal index of each raw row
    raw_end: list[int]  # raw[:raw_end[i]] go out before tick i


class TailResampler:
    """The reader's resampling rules, applied as records arrive (module docstring).

    ``push(s, recs)`` adds records of signal ``s`` (canonical units, RECORD dtype);
    ``ready(watermark_ns, final)`` returns the ticks now determined (all remaining ones up
    to the last record when ``final``). Records at or before the last published tick are
    late: returned by ``push`` as a count, never used.

    The live case (one record per push, after the signal's last one; a few ticks per
    ``ready``, a few records per signal) takes a path in plain Python scalars that gives
    exactly what the numpy path gives (``tests/historian/test_follow_fast.py`` compares
    them on random streams); anything else takes the numpy path. ``fast=False`` always
    takes the numpy path. ``fast_pushes`` / ``fast_ticks`` count the fast path's uses.
    """

    FAST_MAX_TICKS = 8  # a ready() of at most this many ticks ...
    FAST_MAX_RECS = 32  # ... with at most this many records per signal: the scalar path

    def __init__(self, signals: tuple[str, ...], period_ns: int,
                 max_gap_ns: int | Sequence[int], stuck_after_ns: int,
                 first_tick_ns: int | None = None, *, fast: bool = True) -> None:
        self.signals = signals
        self.P = period_ns
        # per signal (TagMap.gap_s): analog, the longest gap interpolated; step, the longest hold
        self.G = [max_gap_ns] * len(signals) if isinstance(max_gap_ns, int) else list(max_gap_ns)
        self.stuck_after_ns = stuck_after_ns
        self.bufs = [SignalBuffer(SIGNALS[s].resample == Resample.HOLD) for s in signals]
        self.next_tick: int | None = first_tick_ns  # next tick to publish [UTC ns]
        self.published_upto: int | None = None  # last tick published [UTC ns]
        self.t_max: int | None = None  # latest record time [UTC ns]
        self.duplicates = 0
        self.fast = fast
        self.fast_pushes = 0
        self.fast_ticks = 0
        self._order = sorted(range(len(signals)), key=lambda j: self.bufs[j].hold)

    def push(self, s: int, recs: NDArray[np.void]) -> int:
        """Add records of signal ``s``; returns how many were late (and dropped)."""
        n = len(recs)
        if n == 0:
            return 0
        if n == 1 and self.fast:
            row = cast(tuple[Any, ...], recs.item(0))  # a structured row: a tuple of scalars
            t = row[0]
            if self.published_upto is not None and t <= self.published_upto:
                return 1
            b = self.bufs[s]
            if b.t_last is None or t > b.t_last:
                self._push_one(b, row)
                return 0
        late = 0
        if self.published_upto is not None:
            keep = recs["t"] > self.published_upto
            late = int(len(recs) - np.count_nonzero(keep))
            recs = recs[keep]
            if len(recs) == 0:
                return late
        b = self.bufs[s]
        recs = recs[np.lexsort((recs["line"], recs["t"]))]
        if not b.hold and len(recs):
            after = len(b.recs) == 0 or recs["t"][0] > b.recs["t"][-1]
            if after:  # in order: continue the stuck-value run
                q, _, b.stuck = flag_stuck(recs["t"], recs["raw"], recs["qual"], b.stuck,
                                           self.stuck_after_ns)
                recs["qual"] = q
        merged = recs if len(b.recs) == 0 else np.concatenate([b.recs, recs])
        if len(b.recs) and recs["t"][0] <= b.recs["t"][-1]:
            order = np.lexsort((merged["line"], merged["t"]))
            merged = merged[order]
        t = merged["t"]
        dup = np.zeros(len(merged), dtype=bool)
        dup[:-1] = t[:-1] == t[1:]  # the later row (higher line) wins
        n_dup = int(np.count_nonzero(dup))
        if n_dup:
            pub_pos = b.raw_from
            # a duplicate of an already-published raw row keeps the published one's place
            kept_before = int(np.count_nonzero(~dup[:pub_pos]))
            merged = merged[~dup]
            b.raw_from = kept_before
            self.duplicates += n_dup
        b.recs = merged
        tl = int(merged["t"][-1])
        self.t_max = tl if self.t_max is None else max(self.t_max, tl)
        return late

    def horizon(self, watermark_ns: int) -> int:
        """Latest time up to which every signal's ticks are determined [UTC ns]."""
        if self.fast:
            return self._horizon_fast(watermark_ns)
        h = None
        for b, G in zip(self.bufs, self.G, strict=True):
            if len(b.recs) == 0 or b.hold:  # a step signal holds: needs no next record
                hs = watermark_ns - 1 if len(b.recs) == 0 else max(int(b.recs["t"][-1]),
                                                                    watermark_ns - 1)
            else:
                tl = int(b.recs["t"][-1])
                bad = int(b.recs["qual"][-1]) == Q_BAD or bool(np.isnan(b.recs["value"][-1]))
                hs = max(tl, watermark_ns - 1) if (bad or watermark_ns - tl > G) else tl
            h = hs if h is None else min(h, hs)
        return watermark_ns - 1 if h is None else h

    def ready(self, watermark_ns: int, final: bool = False, max_ticks: int = 4096
              ) -> TickOut | None:
        """The ticks determined now, at most ``max_ticks`` (None when there are none).

        The grid starts at the first whole period at or after the earliest record."""
        if self.next_tick is None:
            firsts = [int(b.recs["t"][0]) for b in self.bufs if len(b.recs)]
            if not firsts:
                return None
            self.next_tick = -(-min(firsts) // self.P) * self.P
        if final:
            if self.t_max is None:
                return None
            hz = self.t_max
        else:
            hz = self.horizon(watermark_ns)
        last = (hz // self.P) * self.P
        if last < self.next_tick:
            return None
        end_of_data = final and last == (hz // self.P) * self.P
        last = min(last, self.next_tick + (max_ticks - 1) * self.P)
        end_of_data = end_of_data and last == (hz // self.P) * self.P
        if self.fast and (last - self.next_tick) // self.P < self.FAST_MAX_TICKS and \
                all(len(b.recs) <= self.FAST_MAX_RECS for b in self.bufs):
            return self._ready_fast(last, end_of_data)
        ticks = np.arange(self.next_tick, last + 1, self.P, dtype=np.int64)
        k = len(self.bufs)
        values = np.full((len(ticks), k), np.nan)
        quality = np.zeros((len(ticks), k), dtype=np.int8)
        parts: list[NDArray[np.void]] = []
        sigs: list[NDArray[np.int16]] = []
        outage: NDArray[np.bool_] | None = None  # no analog signal has a value: no holds
        for s in self._order:  # analog signals first
            b = self.bufs[s]
            r = b.recs
            v, q = resample(r["t"], r["value"], r["qual"], ticks, hold=b.hold,
                            max_gap_ns=self.G[s], outage=outage if b.hold else None)
            if not b.hold:
                none = (q == Q_STALE) | (q == Q_BAD)
                outage = none if outage is None else outage & none
            values[:, s] = v
            quality[:, s] = q
            upto = len(r) if end_of_data else int(np.searchsorted(r["t"], last, side="right"))
            if upto > b.raw_from:
                parts.append(r[b.raw_from:upto])
                sigs.append(np.full(upto - b.raw_from, s, dtype=np.int16))
            keep = max(upto - 1, 0)  # the last record at or before `last` anchors later ticks
            b.recs = r[keep:]
            b.raw_from = max(upto - keep, 0)
        if parts:
            raw = np.concatenate(parts)
            rs = np.concatenate(sigs)
            order = np.lexsort((rs, raw["line"], raw["t"]))  # a line's cells in signal order
            raw, rs = raw[order], rs[order]
        else:
            raw, rs = np.zeros(0, dtype=RECORD), np.zeros(0, dtype=np.int16)
        raw_end = np.searchsorted(raw["t"], ticks, side="right").tolist()
        raw_end[-1] = len(raw)  # rows before the first tick go with it
        self.next_tick = last + self.P
        self.published_upto = last
        return TickOut(ticks, values, quality, raw, rs, raw_end)

    # -- the live case in plain Python scalars (the same rules, the same results) --------

    def _push_one(self, b: SignalBuffer, row: tuple[Any, ...]) -> None:
        """One record after the buffer's last (not late): stuck flag, append."""
        t, line, value, raw, sid, qual, nval = row
        if not b.hold and self.stuck_after_ns > 0:  # flag_stuck on one record
            st = b.stuck
            valid = math.isfinite(raw) and qual != Q_BAD
            start = st.start_ns if valid and st.active and raw == st.raw else t
            if valid and t - start > self.stuck_after_ns and qual != Q_QUESTIONABLE:
                qual = Q_QUESTIONABLE
            b.stuck = StuckState(valid, float(raw) if valid else 0.0, start)
        old = b.recs
        m = len(old)
        new = np.zeros(m + 1, dtype=RECORD)
        new[:m] = old
        new[m] = (t, line, value, raw, sid, qual, nval)
        b._recs = new
        b.t_last = t
        b.last_bad = qual == Q_BAD or value != value
        self.t_max = t if self.t_max is None else max(self.t_max, t)
        self.fast_pushes += 1

    def _horizon_fast(self, watermark_ns: int) -> int:
        """:meth:`horizon` from each buffer's last record time and badness."""
        h = None
        w1 = watermark_ns - 1
        for b, G in zip(self.bufs, self.G, strict=True):
            tl = b.t_last
            if tl is None:
                hs = w1
            elif b.hold or b.last_bad or watermark_ns - tl > G:
                hs = max(tl, w1)
            else:
                hs = tl
            h = hs if h is None else min(h, hs)
        return w1 if h is None else h

    def _ready_fast(self, last: int, end_of_data: bool) -> TickOut:
        """The tail of :meth:`ready` for a few ticks and few records, in scalars."""
        assert self.next_tick is not None
        ticks = list(range(self.next_tick, last + 1, self.P))
        n, k = len(ticks), len(self.bufs)
        values = [[math.nan] * k for _ in range(n)]
        quality = [[0] * k for _ in range(n)]
        rows_out: list[tuple[Any, ...]] = []
        sigs: list[int] = []
        outage: list[bool] | None = None  # no analog signal has a value: no holds
        rank = _RANK_L
        for s in self._order:  # analog signals first
            b = self.bufs[s]
            r = b.recs
            rows = r.tolist()
            ts = [row[0] for row in rows]
            m = len(rows)
            hold, G = b.hold, self.G[s]
            none: list[bool] = []
            for x, T in enumerate(ticks):
                i = bisect_right(ts, T) - 1
                v, q = math.nan, Q_STALE  # 1. no record yet; 5. a long gap; the end
                if i >= 0:
                    row = rows[i]
                    tp, vp, qp = row[0], row[2], row[5]
                    p_bad = qp == Q_BAD or vp != vp
                    if tp == T:  # 2. an exact hit
                        if p_bad:
                            q = Q_BAD
                        else:
                            v, q = vp, qp
                    elif p_bad:  # 3. bad until the next good value
                        q = Q_BAD
                    elif hold:  # 4. a step holds for G, not across an outage
                        if T - tp <= G and not (outage is not None and outage[x]):
                            v, q = vp, qp
                    elif i + 1 < m:
                        nx = rows[i + 1]
                        tn, vn, qn = nx[0], nx[2], nx[5]
                        if tn - tp <= G:
                            if qn == Q_BAD or vn != vn:  # 7. the next is bad: p held
                                v, q = vp, qp
                            else:  # 8. linear, the worse quality
                                v = vp + (vn - vp) * ((T - tp) / float(tn - tp))
                                q = qn if rank[qn] > rank[qp] else qp
                values[x][s] = v
                quality[x][s] = q
                if not hold:
                    none.append(q in (Q_STALE, Q_BAD))
            if not hold:
                outage = none if outage is None else [a and c for a, c in zip(outage, none,
                                                                              strict=True)]
            upto = m if end_of_data else bisect_right(ts, last)
            if upto > b.raw_from:
                rows_out.extend(rows[b.raw_from:upto])
                sigs.extend([s] * (upto - b.raw_from))
            keep = max(upto - 1, 0)  # the last record at or before `last` anchors later ticks
            if keep:
                b._recs = r[keep:]  # the same last record: t_last, last_bad stay
            b.raw_from = max(upto - keep, 0)
        if rows_out:
            order = sorted(range(len(rows_out)),
                           key=lambda j: (rows_out[j][0], rows_out[j][1], sigs[j]))
            raw = np.array([rows_out[j] for j in order], dtype=RECORD)
            rs = np.array([sigs[j] for j in order], dtype=np.int16)
            raw_t = [rows_out[j][0] for j in order]
        else:
            raw, rs, raw_t = np.zeros(0, dtype=RECORD), np.zeros(0, dtype=np.int16), []
        raw_end = [bisect_right(raw_t, T) for T in ticks]
        raw_end[-1] = len(raw)  # rows before the first tick go with it
        self.next_tick = last + self.P
        self.published_upto = last
        self.fast_ticks += n
        return TickOut(np.array(ticks, dtype=np.int64), np.array(values, dtype=np.float64),
                       np.array(quality, dtype=np.int8), raw, rs, raw_end)


_RANK_L: list[int] = _RANK.tolist()  # severity rank by quality code, as Python ints
# the fast path reads and writes RECORD rows as tuples in this field order
assert RECORD.names == ("t", "line", "value", "raw", "sid", "qual", "nval"), RECORD.names
