"""The historian reader: a file and its tag map -> TickBatches, with complete accounting.

```python
reader = open_historian(path, tagmap, required=("T_sh_out",))  # header checked here
for batch in reader.iter_batches(max_ticks=4096):               # TickBatch
    ...
reader.accounting                                               # complete after iteration
```

Two passes, memory bounded whatever the file's length (see :mod:`~pipeline.historian.spill`):

1. *scan*: the file is read in chunks; rows are parsed, converted to canonical units and
   either rejected with a reason or appended to their signal's spill stream.
2. *merge and resample*: time windows of ``max_ticks`` ticks are taken from every stream in
   order, duplicates resolved (last in file order wins), stuck values flagged, and ticks
   resampled (:mod:`~pipeline.historian.resample`). A tick is emitted once every signal's
   value at it is determined (its next record is known, or cannot matter); the window's
   records then go out in the batch's ``raw``.

The tick grid is every whole multiple of ``period_s`` (UTC) from the first used row to the
last. ``raw`` of the first batch also holds rows before its first tick, and ``raw`` of the
last batch rows after its last tick, so the batches carry every used row exactly once.
"""

from __future__ import annotations

import contextlib
import copy
from collections.abc import Callable, Iterator, Sequence
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from pipeline.errors import InputError
from pipeline.historian.resample import StuckState, flag_spikes, flag_stuck, resample_refs
from pipeline.historian.scan import Scanner
from pipeline.historian.sources import CsvSource, Layout, ParquetSource, resolve_layout, sniff
from pipeline.historian.spill import RECORD, RunMerger
from pipeline.historian.tagmap import zone_for
from pipeline.historian.timestamps import Localizer
from pipeline.historian.timing import new_tally, timing_warnings
from pipeline.historian.types import (
    Q_BAD,
    Q_STALE,
    Q_SUBSTITUTED,
    Accounting,
    IntervalSummary,
    RawBatch,
    SignalCounts,
    TagMap,
    TickBatch,
)
from pipeline.signals import QUALITIES, SIGNALS, Resample

Progress = Callable[[str, int, int], None]  # (phase "scan" | "resample", done, total)
MAX_TICKS_TOTAL = 20_000_000  # refuse a tick grid longer than this (a stray timestamp?)
SPILL_BUFFER_BYTES = 32 << 20  # read buffers of all runs together, second pass


def _ceil_div(a: int, b: int) -> int:
    return -(-a // b)


def iso_utc(t_ns: int | None) -> str | None:
    """ISO-8601 UTC text of integer ns, e.g. ``2022-03-27T06:28:30Z`` (fraction if any)."""
    if t_ns is None:
        return None
    s, ns = divmod(int(t_ns), 1_000_000_000)
    dt = datetime(1970, 1, 1, tzinfo=UTC) + timedelta(seconds=s)
    text = dt.strftime("%Y-%m-%dT%H:%M:%S")
    if ns:
        text += f".{ns:09d}".rstrip("0")
    return text + "Z"


class _LineTally:
    """Wide files: a line is used once any of its cells reaches a tick, rejected ``no_tick``
    when none does. Counts the lost cells of lines that still have cells in play."""

    def __init__(self) -> None:
        self._lost: dict[int, list[int]] = {}  # line -> [cells lost, cells of the line, t_ns]

    def lost(self, recs: NDArray[np.void]) -> None:
        for line, nval, t in zip(recs["line"].tolist(), recs["nval"].tolist(),
                                 recs["t"].tolist(), strict=True):
            e = self._lost.setdefault(line, [0, nval, t])
            e[0] += 1

    def settle(self, open_from_ns: int, acc: Accounting) -> None:
        """Lines whose every cell was lost are rejected; lines older than the oldest cell
        still in play (``open_from_ns``) had a cell that reached a tick: forgotten."""
        gone: list[int] = []
        for line, (n_lost, nval, t) in self._lost.items():
            if n_lost >= nval:
                gone.append(line)
                acc.rows_used -= 1
                acc.reject("no_tick")
            elif t < open_from_ns:
                gone.append(line)
        if gone:
            acc.example("no_tick", sorted(ln for ln in gone if ln in self._lost
                                          and self._lost[ln][0] >= self._lost[ln][1])[:5])
            for ln in gone:
                del self._lost[ln]


class HistorianReader:
    """A historian export opened with its tag map. Use :func:`open_historian`."""

    def __init__(self, path: str | Path, tagmap: TagMap, *, required: Sequence[str] = (),
                 block_bytes: int = 8 << 20, progress: Progress | None = None) -> None:
        self.path = str(path)
        self.tagmap = tagmap
        self.fixed = tagmap.fixed  # signals given a value in the tag map, not read
        measured = tagmap.measured()
        self.required = tuple(required)
        self._progress = progress
        for r in self.required:
            if r not in SIGNALS:
                raise InputError(f"required signal {r!r} is not a canonical signal")
            if r not in tagmap.signals:
                raise InputError(f"required signal {r} is not in the tag map",
                                 file=tagmap.path or self.path)
        if tagmap.source.format == "opcua":
            raise InputError("an OPC UA tag map (format = \"opcua\") is for the live OPC UA "
                             "source ([services.opcua] of a site file), not for a file",
                             file=tagmap.path or self.path)
        if tagmap.source.format == "mcap":
            raise InputError("an MCAP recording: replay it with `hrsg replay` (the historian "
                             "reader reads CSV and Parquet exports)", file=self.path)
        sn = sniff(self.path)
        self._source: CsvSource | ParquetSource
        if sn.container == "parquet":
            self._source = ParquetSource(self.path)
            columns = self._source.columns
            delimiter = None
        else:
            self._source = CsvSource(self.path, sn, tagmap.source.delimiter, block_bytes,
                                     header_line=tagmap.source.header_line)
            columns = self._source.header.columns
            delimiter = self._source.header.delimiter
        try:
            self.layout: Layout = resolve_layout(columns, measured, sn.container, self.path)
        except InputError:
            self._source.close()
            raise
        self.acc = Accounting(file=self.path)
        self.acc.format = self.layout.kind + ("-parquet" if sn.container == "parquet" else "")
        self.acc.delimiter = delimiter
        self.acc.encoding = sn.encoding + ("+gzip" if sn.compression else "")
        self.acc.period_s = tagmap.source.period_s
        self.acc.columns_ignored = list(self.layout.ignored)
        for s in self.layout.missing_optional:
            self.acc.warnings.append(f"optional signal {s}: tag {tagmap.signals[s].tag!r} is not "
                                     f"in the file; signal dropped")
            if s in self.required:
                self._source.close()
                raise InputError(f"required signal {s}: its tag {tagmap.signals[s].tag!r} is "
                                 f"not in the data", file=self.path, tag=tagmap.signals[s].tag)
        if self.layout.kind == "wide":
            self._mapped = tuple(s for s in SIGNALS if s in self.layout.signal_cols)
        else:
            self._mapped = tuple(s for s in SIGNALS if s in measured.signals)
        self._signals: tuple[str, ...] | None = self._mapped if self.layout.kind == "wide" \
            else None
        self._scanner: Scanner | None = None
        self._scanned = False
        self._closed = False
        self._intervals: dict[str, IntervalSummary] | None = None

    # -------------------------------------------------------------- pass 1

    def scan(self) -> None:
        """Run the first pass (idempotent). Raises InputError for fatal content problems."""
        if self._scanned:
            return
        src = self._source
        if self._closed:
            raise InputError("reader is closed", file=self.path)
        loc = Localizer(zone_for(self.tagmap.source.timezone))
        sc = Scanner(self.tagmap, self.layout, self._mapped, self.acc, loc,
                     self.tagmap.source.decimal)
        self._scanner = sc
        total = src.size
        try:
            for chunk in src.chunks(self.layout.needed):
                sc.feed(chunk)
                if self._progress is not None:
                    self._progress("scan", chunk.bytes_done, total)
        finally:
            src.close()
        sc.finish()
        self._scanned = True
        self._check_after_scan(sc)
        self._scan_acc = copy.deepcopy(self.acc)

    def _check_after_scan(self, sc: Scanner) -> None:
        acc = self.acc
        header_line = self._source.header.header_line if isinstance(self._source, CsvSource) \
            else None
        if acc.rows_read == 0:
            self.close()
            raise InputError("no data rows after the header", file=self.path, line=header_line)
        if sc.timestamps_seen == 0 and sc.first_bad_timestamp is not None:
            line, text = sc.first_bad_timestamp
            fmt = self.tagmap.source.timestamp_format
            how = f"format {fmt!r}" if fmt else "ISO-8601 (set [source] timestamp_format)"
            self.close()
            raise InputError(f"no timestamp could be read as {how}, e.g. {text[:40]!r}",
                             file=self.path, line=line)
        if self.layout.kind == "long":
            present = []
            for s in self._mapped:
                m = self.tagmap.signals[s]
                if acc.signals[s].rows > 0:
                    present.append(s)
                elif m.optional and s not in self.required:
                    acc.warnings.append(f"optional signal {s}: tag {m.tag!r} is not in the data; "
                                        f"signal dropped")
                    del acc.signals[s]
                else:
                    hint = ""
                    if acc.unmapped_tags:
                        import difflib

                        close = difflib.get_close_matches(m.tag, list(acc.unmapped_tags), n=1)
                        hint = f" (the file has {close[0]!r})" if close else ""
                    self.close()
                    what = "required signal" if s in self.required else "signal"
                    raise InputError(f"{what} {s}: its tag {m.tag!r} is not in the data{hint}",
                                     file=self.path, tag=m.tag)
            self._signals = tuple(present)
        if not self._signals:
            self.close()
            raise InputError("none of the tag map's signals is in the data", file=self.path)

    @property
    def signals(self) -> tuple[str, ...]:
        """Canonical signals mapped and present, and those the tag map fixes, in
        :data:`pipeline.signals.SIGNALS` order (a long file is scanned first to know which
        tags it holds)."""
        have = set(self.measured_signals) | set(self.fixed)
        return tuple(s for s in SIGNALS if s in have)

    @property
    def measured_signals(self) -> tuple[str, ...]:
        """Canonical signals mapped to tags and present in the file."""
        if self._signals is None:
            self.scan()
        assert self._signals is not None
        return self._signals

    @property
    def accounting(self) -> Accounting:
        """Row accounting: complete (``balanced``) once :meth:`iter_batches` has finished."""
        return self.acc

    def tag_of(self, signal: str) -> str:
        return self.tagmap.signals[signal].tag

    def intervals(self) -> dict[str, IntervalSummary]:
        """Per signal present: the time between its records and the share of the tick grid
        it leaves stale (:mod:`pipeline.historian.timing`). Known after the first pass, so
        before any tick: ``hrsg replay`` warns with it before streaming."""
        if self._intervals is None:
            self.scan()
            sc = self._scanner
            assert sc is not None
            streams = {s: sc.streams[self._mapped.index(s)] for s in self.measured_signals}
            t_mins = [st.t_min for st in streams.values() if st.t_min is not None]
            t_maxs = [st.t_max for st in streams.values() if st.t_max is not None]
            out: dict[str, IntervalSummary] = {}
            if t_mins:
                g0, g1 = min(t_mins), max(t_maxs)
                for name, st in streams.items():
                    tally = new_tally(self.tagmap, name)
                    m = st.merger(1 << 16)
                    bound = g0
                    while not m.exhausted:
                        bound += 86_400 * 10**9  # a plant day at a time: memory stays flat
                        tally.add(m.take_before(bound)["t"])
                    out[name] = tally.summary(g0, g1)
            self._intervals = out
        return self._intervals

    def timing_warnings(self) -> list[str]:
        """:func:`pipeline.historian.timing.timing_warnings` for this file and tag map."""
        return timing_warnings(self.tagmap, self.intervals(), present=self.signals)

    def status_text(self, sid: int) -> tuple[str, str | None]:
        assert self._scanner is not None
        return self._scanner.status.pairs[sid]

    # -------------------------------------------------------------- pass 2

    def iter_batches(self, max_ticks: int = 4096) -> Iterator[TickBatch]:
        """Resampled ticks in batches of at most ``max_ticks``, in time order."""
        if max_ticks < 1:
            raise ValueError("max_ticks must be >= 1")
        self.scan()
        sc = self._scanner
        assert sc is not None
        acc = self.acc = copy.deepcopy(self._scan_acc)  # pass-1 counts; pass 2 adds to a copy
        signals = self.measured_signals
        k = len(signals)
        stream_of = [self._mapped.index(s) for s in signals]
        streams = [sc.streams[i] for i in stream_of]
        runs = sum(len(st.runs) for st in streams) + (len(sc.rows.runs) if sc.rows else 0)
        block = max(256, SPILL_BUFFER_BYTES // max(runs, 1) // RECORD.itemsize)
        mergers = [st.merger(block) for st in streams]
        row_merger = sc.rows.merger(block) if sc.rows is not None else None
        P = round(self.tagmap.source.period_s * 1e9)
        Gs = [round(self.tagmap.gap_s(s) * 1e9) for s in signals]  # per signal (TagMap.gap_s)
        stuck_ns = round(self.tagmap.source.stuck_after_s * 1e9)
        holds = [SIGNALS[s].resample == Resample.HOLD for s in signals]
        t_mins = [st.t_min for st in streams if st.t_min is not None]
        t_maxs = [st.t_max for st in streams if st.t_max is not None]
        intervals = self.intervals()
        for name, value in self.fixed.items():
            m = self.tagmap.signals[name]
            acc.signals[name] = SignalCounts(tag="", unit=m.unit, value_min=value,
                                             value_max=value)
            acc.signals[name].by_quality = {q: 0 for q in QUALITIES}
        for name in signals:
            acc.signals[name].by_quality = {q: 0 for q in QUALITIES}
            acc.signals[name].records_by_quality = {q: 0 for q in QUALITIES}
            acc.signals[name].intervals = intervals.get(name)
        for w in self.timing_warnings():
            if w not in acc.warnings:
                acc.warnings.append(w)
        if not t_mins:
            self._finish(acc)
            return
        t_min, t_max = min(t_mins), max(t_maxs)
        start = _ceil_div(t_min, P) * P
        end = (t_max // P) * P
        n_total = (end - start) // P + 1 if end >= start else 0
        if n_total > MAX_TICKS_TOTAL:
            raise InputError(f"the tick grid would have {n_total:,} ticks ({iso_utc(t_min)} to "
                             f"{iso_utc(t_max)} at {self.tagmap.source.period_s} s): check for "
                             f"stray timestamps, or raise [source] period_s", file=self.path)
        if n_total:
            acc.first_tick_ns, acc.last_tick_ns = start, end
        buf: list[NDArray[np.void]] = [np.zeros(0, dtype=RECORD) for _ in range(k)]
        reached = [np.zeros(0, dtype=bool) for _ in range(k)]  # buf[s] records a tick took
        pub = [0] * k  # first record of buf[s] not yet published or rejected
        lines = _LineTally() if self.layout.kind == "wide" else None
        stuck = [StuckState() for _ in range(k)]
        limits = [self.tagmap.signals[s].spike_limit for s in signals]
        held = [np.zeros(0, dtype=RECORD) for _ in range(k)]  # spike check waits for a next
        before: list[tuple[float, bool]] = [(0.0, False)] * k  # record before the checked ones
        next_tick, seq = start, 0
        bound = start + max_ticks * P
        while True:
            final = bound > t_max
            b_eff = t_max + 1 if final else bound
            superseded = self._take_rows(row_merger, b_eff, acc)
            for s in range(k):
                recs = self._take(mergers[s], b_eff, superseded, signals[s], acc)
                lim = limits[s]
                if lim is not None:  # hold back the last record until its successor is known
                    recs = np.concatenate([held[s], recs]) if len(held[s]) else recs
                    held[s] = recs[-1:] if not final else recs[:0]
                    check = recs if final else recs[:-1]
                    if len(check):
                        nxt = held[s]
                        after = (float(nxt["value"][0]), bool(np.isfinite(nxt["value"][0]) and
                                                              nxt["qual"][0] != Q_BAD)) \
                            if len(nxt) else (0.0, False)
                        q, nsp = flag_spikes(check["value"], check["qual"], before[s], after,
                                             lim)
                        check["qual"] = q
                        acc.signals[signals[s]].spikes += nsp
                        acc.note("spike", nsp)
                        lastv = float(check["value"][-1])
                        before[s] = (lastv, bool(np.isfinite(lastv) and
                                                 check["qual"][-1] != Q_BAD))
                    recs = check
                if len(recs) and not holds[s]:
                    q, nflag, stuck[s] = flag_stuck(recs["t"], recs["raw"], recs["qual"],
                                                    stuck[s], stuck_ns)
                    recs["qual"] = q
                    acc.signals[signals[s]].stuck += nflag
                    acc.note("stuck", nflag)
                if len(recs):
                    buf[s] = recs if len(buf[s]) == 0 else np.concatenate([buf[s], recs])
                    reached[s] = np.concatenate([reached[s], np.zeros(len(recs), dtype=bool)])
            if final:
                horizon = end
            else:
                horizon = min(self._horizon(buf[s], mergers[s].exhausted, bound, Gs[s],
                                            held[s], holds[s]) for s in range(k))
                horizon = min(horizon, end - P)  # the last tick waits for the final window
            if horizon >= start:  # on the grid: ticks are whole multiples of the period
                horizon = start + (horizon - start) // P * P
            ended = [mergers[s].exhausted and len(held[s]) == 0 for s in range(k)]
            while next_tick <= horizon:
                last = min(horizon, next_tick + (max_ticks - 1) * P)
                ticks = np.arange(next_tick, last + 1, P, dtype=np.int64)
                is_last = final and last == end
                yield self._with_fixed(self._batch(ticks, buf, reached, pub, holds, signals,
                                                   Gs, ended, seq, acc, is_last, lines), acc)
                seq += len(ticks)
                next_tick = last + P
                if self._progress is not None:
                    self._progress("resample", seq, n_total)
            if final:
                break
            bound += max_ticks * P
        if n_total == 0 and any(len(b) for b in buf):
            yield self._with_fixed(self._batch(np.zeros(0, dtype=np.int64), buf, reached, pub,
                                               holds, signals, Gs, [True] * k, 0, acc, True,
                                               lines), acc)
        self._finish(acc)

    @staticmethod
    def _horizon(recs: NDArray[np.void], exhausted: bool, bound: int, G: int,
                 held: NDArray[np.void], hold: bool) -> int:
        """Last instant up to which this signal's ticks are determined (records < bound;
        ``held``: a record taken but not yet final, so the ticks before it must wait). A
        step signal's ticks need no next record (it holds), an analog one's do."""
        if len(held):
            return int(recs["t"][-1]) if len(recs) else int(held["t"][0]) - 1
        if exhausted:
            return np.iinfo(np.int64).max
        if hold or len(recs) == 0:
            return bound - 1
        t_last = int(recs["t"][-1])
        bad = int(recs["qual"][-1]) == Q_BAD or bool(np.isnan(recs["value"][-1]))
        if bad or bound - t_last > G:
            return bound - 1
        return t_last

    def _take_rows(self, merger: RunMerger | None, b: int, acc: Accounting
                   ) -> NDArray[np.int64] | None:
        """Wide: resolve duplicate lines (same timestamp: the later line wins)."""
        if merger is None:
            return None
        rows = merger.take_before(b)
        if len(rows) == 0:
            return np.zeros(0, dtype=np.int64)
        t = rows["t"]
        dup = np.zeros(len(rows), dtype=bool)
        dup[:-1] = t[:-1] == t[1:]  # sorted by (t, line): all but the last of a group lose
        n_dup = int(np.count_nonzero(dup))
        acc.rows_used += len(rows) - n_dup
        if n_dup:
            lines = rows["line"][dup]
            acc.reject("duplicate", n_dup)
            acc.example("duplicate", lines[:5].tolist())
            return np.sort(lines)
        return np.zeros(0, dtype=np.int64)

    @staticmethod
    def _take(merger: RunMerger, b: int, superseded: NDArray[np.int64] | None, signal: str,
              acc: Accounting) -> NDArray[np.void]:
        recs = merger.take_before(b)
        if len(recs) == 0:
            return recs
        sc = acc.signals[signal]
        if superseded is not None:  # wide: drop the cells of superseded lines
            if len(superseded):
                gone = np.isin(recs["line"], superseded)
                n = int(np.count_nonzero(gone))
                if n:
                    acc.reject_values("duplicate", n)
                    sc.rejected["duplicate"] = sc.rejected.get("duplicate", 0) + n
                    recs = recs[~gone]
            return recs
        t = recs["t"]
        dup = np.zeros(len(recs), dtype=bool)
        dup[:-1] = t[:-1] == t[1:]
        n = int(np.count_nonzero(dup))
        if n:
            acc.reject("duplicate", n)
            acc.reject_values("duplicate", n)
            acc.example("duplicate", recs["line"][dup][:5].tolist())
            sc.rejected["duplicate"] = sc.rejected.get("duplicate", 0) + n
            recs = recs[~dup]
        return recs

    @staticmethod
    def _count_used(recs: NDArray[np.void], signal: str, acc: Accounting, long_rows: bool
                    ) -> None:
        sc = acc.signals[signal]
        n = len(recs)
        if long_rows:  # a long file's row is one value (wide rows: _take_rows, _LineTally)
            acc.rows_used += n
        acc.values_used += n
        sc.used += n
        qc = np.bincount(recs["qual"].astype(np.int64), minlength=len(QUALITIES))
        for i, q in enumerate(QUALITIES):
            sc.records_by_quality[q] += int(qc[i])
        t0, t1 = int(recs["t"][0]), int(recs["t"][-1])
        sc.first_ns = t0 if sc.first_ns is None else min(sc.first_ns, t0)
        sc.last_ns = t1 if sc.last_ns is None else max(sc.last_ns, t1)
        acc.start_ns = t0 if acc.start_ns is None else min(acc.start_ns, t0)
        acc.end_ns = t1 if acc.end_ns is None else max(acc.end_ns, t1)

    def _batch(self, ticks: NDArray[np.int64], buf: list[NDArray[np.void]],
               reached: list[NDArray[np.bool_]], pub: list[int], holds: list[bool],
               signals: tuple[str, ...], Gs: list[int], ended: list[bool], seq: int,
               acc: Accounting, is_last: bool, lines: _LineTally | None) -> TickBatch:
        """Resample ``ticks`` and settle the records behind them: a record a tick took goes
        out in ``raw`` (used); one no tick can take any more is rejected ``no_tick``. The
        newest record at or before the last tick stays as the anchor of later ticks; while
        no tick has taken it yet, it waits (``raw`` of a later batch, or ``no_tick``)."""
        n, k = len(ticks), len(signals)
        values = np.full((n, k), np.nan)
        quality = np.zeros((n, k), dtype=np.int8)
        parts: list[NDArray[np.void]] = []
        part_sig: list[NDArray[np.int16]] = []
        t_last = int(ticks[-1]) if n else np.iinfo(np.int64).max
        # Analog signals first: where none of them has a value (stale across a gap, or bad),
        # the plant is not being recorded (a collector outage): step signals do not hold
        # across it.
        outage: NDArray[np.bool_] | None = None
        for s in sorted(range(k), key=lambda j: holds[j]):
            r = buf[s]
            ref = reached[s]
            if n:
                v, q, took = resample_refs(r["t"], r["value"], r["qual"], ticks, hold=holds[s],
                                           max_gap_ns=Gs[s], end_of_data=ended[s],
                                           outage=outage if holds[s] else None)
                if not holds[s]:
                    none = (q == Q_STALE) | (q == Q_BAD)
                    outage = none if outage is None else outage & none
                values[:, s] = v
                quality[:, s] = q
                ref = ref | took
                self._count_ticks(v, q, signals[s], acc)
            upto = len(r) if is_last else int(np.searchsorted(r["t"], t_last, side="right"))
            settled = upto if is_last or upto == 0 or ref[upto - 1] else upto - 1
            settled = max(settled, pub[s])
            seg, seg_ref = r[pub[s]:settled], ref[pub[s]:settled]
            used, lost = seg[seg_ref], seg[~seg_ref]
            if len(used):
                parts.append(used)
                part_sig.append(np.full(len(used), s, dtype=np.int16))
                self._count_used(used, signals[s], acc, long_rows=lines is None)
            if len(lost):
                self._count_no_tick(lost, signals[s], acc, lines)
            keep_from = max(upto - 1, 0)  # the last record at or before t_last: the anchor
            buf[s] = r[keep_from:]
            reached[s] = ref[keep_from:]
            pub[s] = settled - keep_from
        if lines is not None:
            open_from = min((int(b["t"][p]) for b, p in zip(buf, pub, strict=True) if p < len(b)),
                            default=np.iinfo(np.int64).max)
            lines.settle(open_from, acc)
        acc.ticks += n
        raw = self._raw(parts, part_sig)
        return TickBatch(signals=signals, t_ns=ticks, values=values, quality=quality, raw=raw,
                         first_seq=seq)

    def _with_fixed(self, b: TickBatch, acc: Accounting) -> TickBatch:
        """The batch with the tag map's fixed-value signals as columns (quality
        substituted: set by hand, not measured)."""
        if not self.fixed:
            return b
        out = self.signals
        n = len(b.t_ns)
        values = np.full((n, len(out)), np.nan)
        quality = np.full((n, len(out)), Q_SUBSTITUTED, dtype=np.int8)
        for j, name in enumerate(out):
            if name in self.fixed:
                values[:, j] = self.fixed[name]
                sc = acc.signals[name]
                sc.by_quality["substituted"] += n
                sc.value_sum += self.fixed[name] * n
                sc.value_ticks += n
            else:
                i = b.signals.index(name)
                values[:, j] = b.values[:, i]
                quality[:, j] = b.quality[:, i]
        col = {name: j for j, name in enumerate(out)}
        raw = b.raw
        raw.signal = np.array([col[b.signals[i]] for i in raw.signal.tolist()], dtype=np.int16) \
            if len(raw.signal) else raw.signal
        return TickBatch(signals=out, t_ns=b.t_ns, values=values, quality=quality, raw=raw,
                         first_seq=b.first_seq)

    @staticmethod
    def _count_no_tick(lost: NDArray[np.void], signal: str, acc: Accounting,
                       lines: _LineTally | None) -> None:
        """Records no tick took: the row (long) or the cell (wide) is rejected ``no_tick``;
        a wide line only once none of its cells reached a tick."""
        n = len(lost)
        sc = acc.signals[signal]
        sc.rejected["no_tick"] = sc.rejected.get("no_tick", 0) + n
        acc.reject_values("no_tick", n)
        if lines is None:
            acc.reject("no_tick", n)
            acc.example("no_tick", lost["line"][:5].tolist())
        else:
            lines.lost(lost)

    @staticmethod
    def _count_ticks(v: NDArray[np.float64], q: NDArray[np.int8], signal: str,
                     acc: Accounting) -> None:
        sc = acc.signals[signal]
        qc = np.bincount(q.astype(np.int64), minlength=len(QUALITIES))
        for i, name in enumerate(QUALITIES):
            sc.by_quality[name] += int(qc[i])
        fin = v[np.isfinite(v)]
        if len(fin):
            lo, hi = float(fin.min()), float(fin.max())
            sc.value_min = lo if sc.value_min is None else min(sc.value_min, lo)
            sc.value_max = hi if sc.value_max is None else max(sc.value_max, hi)
            sc.value_sum += float(fin.sum())
            sc.value_ticks += len(fin)

    def _raw(self, parts: list[NDArray[np.void]], part_sig: list[NDArray[np.int16]]) -> RawBatch:
        assert self._scanner is not None
        if parts:
            recs = np.concatenate(parts)
            sig = np.concatenate(part_sig)
            order = np.lexsort((sig, recs["line"], recs["t"]))  # a wide line's cells in
            recs, sig = recs[order], sig[order]                 # signal order
        else:
            recs, sig = np.zeros(0, dtype=RECORD), np.zeros(0, dtype=np.int16)
        pairs = self._scanner.status.pairs
        status_of = np.empty(len(pairs), dtype=object)
        status_of[:] = [p[0] for p in pairs]
        text_of = np.empty(len(pairs), dtype=object)
        text_of[:] = [p[1] for p in pairs]
        sids = recs["sid"]
        return RawBatch(
            t_ns=np.ascontiguousarray(recs["t"]), signal=sig,
            value=np.ascontiguousarray(recs["value"]),
            raw_value=np.ascontiguousarray(recs["raw"]), status=status_of[sids].tolist(),
            line=np.ascontiguousarray(recs["line"]), quality=np.ascontiguousarray(recs["qual"]),
            text=text_of[sids].tolist(),
        )

    def _finish(self, acc: Accounting) -> None:
        if not acc.balanced:  # a bug if it ever happens: say so rather than hide it
            acc.warnings.append("internal: row accounting does not balance")

    # -------------------------------------------------------------- lifetime

    def close(self) -> None:
        """Close the file and remove the spill files."""
        if self._closed:
            return
        self._closed = True
        self._source.close()
        if self._scanner is not None:
            self._scanner.close()

    def __enter__(self) -> HistorianReader:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def __del__(self) -> None:
        with contextlib.suppress(Exception):  # never raise from a finaliser
            self.close()


def open_historian(path: str | Path, tagmap: TagMap, *, required: Sequence[str] = (),
                   block_bytes: int = 8 << 20, progress: Progress | None = None
                   ) -> HistorianReader:
    """Open a historian export (long/wide CSV, Parquet) with its tag map.

    Checks the header now (format, delimiter, columns, mapped tags, ``required`` signals);
    raises :class:`~pipeline.errors.InputError` naming file, line and tag. ``progress`` is
    called as ``progress(phase, done, total)`` (phase ``scan``: bytes; ``resample``: ticks).
    """
    return HistorianReader(path, tagmap, required=required, block_bytes=block_bytes,
                           progress=progress)


def inspect_file(path: str | Path, tagmap: TagMap, *, required: Sequence[str] = (),
                 progress: Progress | None = None, max_ticks: int = 4096) -> Accounting:
    """Read and account for a whole file without replaying it."""
    with open_historian(path, tagmap, required=required, progress=progress) as reader:
        for _ in reader.iter_batches(max_ticks=max_ticks):
            pass
        return reader.accounting


def _finite(x: float) -> float | None:
    return x if np.isfinite(x) else None


def accounting_to_json(acc: Accounting) -> dict[str, Any]:
    """A JSON-ready dict: rows_read, rows_used, rows_rejected, signals, start, end, ticks..."""
    signals: dict[str, Any] = {}
    for name, sc in acc.signals.items():
        signals[name] = {
            "tag": sc.tag,
            "unit": sc.unit,
            "canonical_unit": SIGNALS[name].unit,
            "rows": sc.rows,
            "used": sc.used,
            "rejected": dict(sorted(sc.rejected.items())),
            "by_quality": dict(sc.by_quality),
            "records_by_quality": dict(sc.records_by_quality),
            "stuck": sc.stuck,
            "spikes": sc.spikes,
            "digital_states": sc.digital_states,
            "min": sc.value_min,
            "max": sc.value_max,
            "mean": sc.value_mean,
            "first": iso_utc(sc.first_ns),
            "last": iso_utc(sc.last_ns),
            "intervals": None if sc.intervals is None else {
                "count": sc.intervals.count, "median_s": _finite(sc.intervals.median_s),
                "p99_s": _finite(sc.intervals.p99_s), "max_s": sc.intervals.max_s,
                "gap_s": sc.intervals.gap_s, "stale_fraction": sc.intervals.stale_fraction},
        }
    return {
        "file": acc.file,
        "format": acc.format,
        "delimiter": acc.delimiter,
        "decimal": acc.decimal,
        "encoding": acc.encoding,
        "rows_read": acc.rows_read,
        "rows_used": acc.rows_used,
        "rows_rejected": dict(sorted(acc.rows_rejected.items())),
        "values_read": acc.values_read,
        "values_used": acc.values_used,
        "values_rejected": dict(sorted(acc.values_rejected.items())),
        "balanced": acc.balanced,
        "signals": signals,
        "start": iso_utc(acc.start_ns),
        "end": iso_utc(acc.end_ns),
        "first_tick": iso_utc(acc.first_tick_ns),
        "last_tick": iso_utc(acc.last_tick_ns),
        "ticks": acc.ticks,
        "period_s": acc.period_s,
        "notes": dict(sorted(acc.notes.items())),
        "examples": {k: v for k, v in sorted(acc.examples.items())},
        "columns_ignored": list(acc.columns_ignored),
        "unmapped_tags": dict(sorted(acc.unmapped_tags.items(), key=lambda kv: -kv[1])[:50]),
        "warnings": list(acc.warnings),
    }
