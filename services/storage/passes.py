"""One pass of the replay over its tick source, as Python objects per tick.

A pass reads the source's TickBatches (historian reader or MCAP) and turns each batch into
plain lists once (vectorised), so that publishing a tick costs a ``dict(zip())``: its
values, qualities and the index range of its raw rows (the rows with ``t_ns`` in
``(t_{k-1}, t_k]``, time-ordered). ``lo_ns``/``hi_ns`` cut the window (``--start``,
``--end``, a forward seek); ``shift_ns`` moves every ``t_ns`` (a loop pass, a backwards seek).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.historian.types import RawBatch, TickBatch
from pipeline.signals import QUALITIES
from services.storage.sources import TickSource

_QNAMES = np.array(QUALITIES, dtype=object)  # Q_* code -> quality name


@dataclass(slots=True)
class Tick:
    t_ns: int  # published time (file time + pass shift) [UTC ns]
    file_t_ns: int  # time in the file [UTC ns]
    values: list[float | None]  # canonical units, None = null; column order of ``signals``
    quality: list[int]  # Q_* codes
    qnames: list[str]  # quality names
    signals: tuple[str, ...]
    raw_lo: int  # this tick's raw rows are rows raw_lo..raw_hi-1 of the pass's batch lists
    raw_hi: int


class Pass:
    """One pass over the source: ticks in order within [lo, hi], each with its raw rows."""

    def __init__(self, source: TickSource, shift_ns: int, batch_ticks: int,
                 lo_ns: int | None, hi_ns: int | None) -> None:
        self.source = source
        self.shift_ns = shift_ns
        self.lo_ns = lo_ns  # file time of the first tick to play, None = from the start
        self.hi_ns = hi_ns  # file time of the last tick to play, None = to the end
        self._it = source.iter_batches(batch_ticks)
        self._i = 0
        self._n = 0
        self._ts: list[int] = []
        self._vals: list[list[float | None]] = []
        self._quals: list[list[int]] = []
        self._qnames: list[list[str]] = []
        self._raw_end: list[int] = []
        self._raw_pos = 0
        self.signals: tuple[str, ...] = ()
        # The current batch's raw rows, as Python tuples in file order: (t_ns, signal,
        # value or None where NaN, raw value or None, status, line, digital text or None).
        self.raw_rows: list[tuple[int, str, float | None, float | None, str, int,
                                  str | None]] = []
        self.first_file_t_ns: int | None = None  # first tick of the file
        self.published = 0  # ticks published in this pass
        self.last_file_t_ns: int | None = None  # file time of the last tick read
        self.done = False

    def _load(self, b: TickBatch) -> None:
        """Turn a batch into Python lists once (vectorised), so a tick costs dict(zip())."""
        self.signals = tuple(b.signals)
        self._ts = b.t_ns.tolist()
        v = b.values
        nan = np.isnan(v)
        # JSON has no NaN: null. Rows without NaN stay plain floats (the common case).
        self._vals = (np.where(nan, None, v).tolist() if nan.any()  # type: ignore[call-overload]
                      else v.tolist())
        self._quals = b.quality.tolist()
        self._qnames = _QNAMES[b.quality].tolist()
        raw: RawBatch = b.raw
        self._raw_end = np.searchsorted(raw.t_ns, b.t_ns, side="right").tolist()
        names = np.array(self.signals, dtype=object)
        rv = raw.value
        rr = raw.raw_value
        text = getattr(raw, "text", None)
        self.raw_rows = list(zip(
            raw.t_ns.tolist(), names[raw.signal].tolist(),
            np.where(np.isnan(rv), None, rv).tolist(),  # type: ignore[call-overload]
            np.where(np.isnan(rr), None, rr).tolist(),  # type: ignore[call-overload]
            list(raw.status), raw.line.tolist(),
            list(text) if text is not None else [None] * len(raw.t_ns), strict=True))
        self._raw_pos = 0
        self._i = 0
        self._n = len(self._ts)
        if self.first_file_t_ns is None and self._n:
            self.first_file_t_ns = self._ts[0]

    def peek_first(self) -> int | None:
        """File time of the first tick (loads the first batch if needed)."""
        if self.first_file_t_ns is None and not self.done:
            b = next(self._it, None)
            if b is None:
                self.done = True
            else:
                self._load(b)
        return self.first_file_t_ns

    def close(self) -> None:
        """Release the source (a historian reader removes its spill files)."""
        self.done = True
        close = getattr(self.source, "close", None)
        if close is not None:
            close()

    def next(self) -> Tick | None:
        while not self.done:
            if self._i >= self._n:
                b = next(self._it, None)
                if b is None:
                    self.done = True
                    return None
                self._load(b)
                continue
            i = self._i
            self._i = i + 1
            t = self._ts[i]
            self.last_file_t_ns = t
            lo, hi = self._raw_pos, self._raw_end[i]
            self._raw_pos = hi
            if self.lo_ns is not None and t < self.lo_ns:
                continue  # before the window (or a forward seek): skipped, raw rows too
            if self.hi_ns is not None and t > self.hi_ns:
                self.done = True
                return None
            return Tick(t + self.shift_ns, t, self._vals[i], self._quals[i], self._qnames[i],
                         self.signals, lo, hi)
        return None
