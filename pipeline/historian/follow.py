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

import os
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from pipeline.historian.resample import StuckState, flag_stuck, resample
from pipeline.historian.sources import Chunk, _clean_utf8, parse_csv_block
from pipeline.historian.spill import RECORD
from pipeline.historian.types import Q_BAD, Q_STALE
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


@dataclass
class SignalBuffer:
    """Records of one signal not yet behind the published ticks, plus the last one before."""

    hold: bool  # zero-order hold (commands, setpoints) or linear
    recs: NDArray[np.void] = field(default_factory=lambda: np.zeros(0, dtype=RECORD))
    stuck: StuckState = field(default_factory=StuckState)
    raw_from: int = 0  # recs[raw_from:] not yet published on the raw stream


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
    """

    def __init__(self, signals: tuple[str, ...], period_ns: int,
                 max_gap_ns: int | Sequence[int], stuck_after_ns: int,
                 first_tick_ns: int | None = None) -> None:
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

    def push(self, s: int, recs: NDArray[np.void]) -> int:
        """Add records of signal ``s``; returns how many were late (and dropped)."""
        if len(recs) == 0:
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
        ticks = np.arange(self.next_tick, last + 1, self.P, dtype=np.int64)
        k = len(self.bufs)
        values = np.full((len(ticks), k), np.nan)
        quality = np.zeros((len(ticks), k), dtype=np.int8)
        parts: list[NDArray[np.void]] = []
        sigs: list[NDArray[np.int16]] = []
        outage: NDArray[np.bool_] | None = None  # no analog signal has a value: no holds
        for s in sorted(range(k), key=lambda j: self.bufs[j].hold):  # analog signals first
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
