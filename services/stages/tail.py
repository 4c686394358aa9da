"""Live tail: a historian export that grows (as a PI interface appends rows) becomes live
``raw`` and ``sample`` streams, for shadow mode beside a running DCS.

Anything that publishes PlantSample on ``hrsg/<unit>/sample`` is a source for the pipeline;
this is the one for a CSV export that an interface keeps appending to (long or wide layout,
the tag map of DESIGN section 6). It reads only complete lines, parses them with the
historian reader's pieces (layout, :class:`~pipeline.historian.scan.Scanner`: units,
statuses, digital states, time zones, row accounting; stuck-value flags;
:func:`~pipeline.historian.resample.resample`), and publishes each tick once it is
*determined*, by the same rules as the file reader. For every signal, tick ``t`` is final
when

1. the signal has a record at or after ``t`` (interpolation needs the next record), or
2. no record can still come at or before ``t`` (``t < W``, the watermark below) and the
   signal has no record yet, or its last record is bad (bad until the next good one), or
   ``W - t_last > max_gap_s`` (nothing will be interpolated across: stale).

So the latency of a tick is set by the slowest signal: an exception-reported tag that
holds still delays every tick until its next row arrives, at most ``max_gap_s`` of plant
time (then it is stale) -- plus the interface's own write delay. The watermark is the
latest row time read, minus ``watermark_lag_s`` (set it to the interface's write period
when it appends rows grouped tag by tag); when the file has not grown for
``idle_grace_s`` wall seconds, the watermark advances with the wall clock from there (a
dead feed turns stale instead of stalling the pipeline).

A row at or before a tick already published is *late*: counted (``late_rows``, Heartbeat
``dropped``), reported (``tail.late``, the first 10 then every 1000th) and not used; it
never changes a published tick. Duplicate timestamps of a signal: the last row wins, as in
the reader.

Start: ``start = "end"`` (default) publishes ticks from the end of what is in the file when
the tail starts (the rows before anchor the first ticks); ``"beginning"`` replays the file
first. A restart under the supervisor resumes after the last sample published, ``seq``
continued (``services_cfg["_resume"]``). A rotated or truncated file (new inode, or
shorter than what was read) is read from its start (``tail.rotated``); ticks it repeats are
late. ``stop_after_idle_s`` ends the stream (``replay.end``, as the replay does) once the
file has not grown that long, for batch use and tests; otherwise it runs until stopped.

Only uncompressed UTF-8 CSV is followed (a Parquet or gzip file cannot grow line by line).
Wide files: duplicates are resolved per signal, not per line. Spike flags
(``spike_limit``) are not applied by the tail (they need the next record's quality).
"""

from __future__ import annotations

import io
import os
from collections.abc import Callable
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import msgspec
import numpy as np
import pyarrow as pa
import pyarrow.csv as pcsv
from numpy.typing import NDArray

from pipeline.errors import ConfigError, InputError
from pipeline.historian.resample import StuckState, flag_stuck, resample
from pipeline.historian.scan import Scanner
from pipeline.historian.sources import Chunk, CsvSource, Layout, resolve_layout, sniff
from pipeline.historian.spill import RECORD
from pipeline.historian.tagmap import default_tagmap_for, load_tagmap, zone_for
from pipeline.historian.timestamps import Localizer
from pipeline.historian.types import Q_BAD, Accounting, TagMap
from pipeline.messages import PlantSample, RawPoint, encode
from pipeline.signals import QUALITIES, SIGNALS, Resample
from services.runtime.config import RunConfig
from services.runtime.service import REPLAY_END_KIND, Service
from services.transport import keys
from services.transport.bus import Bus, Publisher
from services.transport.clock import Clock

NAME = "tail"
LATE_EVENTS_IN_FULL = 10
_QNAMES = np.array(QUALITIES, dtype=object)


@dataclass(frozen=True)
class TailOptions:
    """``[services.tail]`` of a site TOML."""

    file: str  # the growing export (long or wide CSV, UTF-8)
    tags: str | None = None  # tag map TOML; None = FILE.tags.toml beside FILE, or the default
    start: str = "end"  # "end": ticks from the end of the existing rows; "beginning": all
    poll_s: float = 0.2  # how often the file is looked at [s, wall]
    idle_grace_s: float = 10.0  # no growth this long: the watermark follows the wall clock [s]
    watermark_lag_s: float = 0.0  # rows may arrive this much out of time order [s, plant]
    stop_after_idle_s: float | None = None  # end the stream after this long without growth [s]
    raw: bool = True  # publish the raw stream
    max_ticks_per_poll: int = 4096  # ticks published per poll() at most
    lookback_bytes: int = 8 << 20  # start = "end": read at most this much history [bytes]

    @classmethod
    def from_run(cls, cfg: RunConfig) -> TailOptions:
        t = dict(cfg.services_cfg.get(NAME, {}))
        known = {f.name for f in fields(cls)} | {"enabled"}
        unknown = sorted(set(t) - known)
        if unknown:
            raise ConfigError(f"[services.tail]: unknown option(s) {', '.join(unknown)}")
        if "file" not in t:
            raise ConfigError("[services.tail] needs file = \"PATH\" (the growing export)")
        t.pop("enabled", None)
        try:
            opts = msgspec.convert(t, type=cls, strict=False)
        except msgspec.ValidationError as exc:
            raise ConfigError(f"[services.tail]: {exc}") from None
        if opts.start not in ("end", "beginning"):
            raise ConfigError(f"[services.tail] start must be end or beginning, not "
                              f"{opts.start!r}")
        if opts.poll_s <= 0 or opts.idle_grace_s < 0 or opts.watermark_lag_s < 0:
            raise ConfigError("[services.tail]: poll_s > 0, idle_grace_s >= 0 and "
                              "watermark_lag_s >= 0 required")
        return opts


# ---------------------------------------------------------------------------------------
# Reading complete lines of a growing file


class LineFollower:
    """Complete lines appended to a file since the last call, across rotation.

    ``read()`` returns ``(data, rotated)``: the bytes of whole lines (ending in ``\\n``)
    added since the last call, and whether the file was replaced or truncated first (then
    ``data`` is from the new file's start). A trailing partial line waits for its newline.
    """

    def __init__(self, path: str, start_offset: int = 0) -> None:
        self.path = path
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
        cut = buf.rfind(b"\n")
        if cut < 0:
            self._partial = buf
            return b"", rotated
        data, self._partial = buf[:cut + 1], buf[cut + 1:]
        self.offset += len(data)
        return data, rotated

    @property
    def growing(self) -> int:
        """Bytes consumed so far, partial line included (what "growth" is measured on)."""
        return self.offset + len(self._partial)


def parse_block(block: bytes, names: list[str], delim: str, needed: list[str],
                first_line: int) -> Chunk:
    """Whole lines -> a :class:`Chunk`, by the reader's CSV rules (no quoting; a line with
    the wrong number of fields is rejected ``wrong_field_count``). ``first_line`` is the
    1-based line number of the block's first line."""
    text = block.decode("utf-8", errors="replace")
    lines = text.split("\n")
    if lines and lines[-1] == "":
        lines.pop()
    idx = [names.index(c) for c in needed]
    cols: list[list[str]] = [[] for _ in needed]
    good: list[int] = []
    bad: list[int] = []
    n_names = len(names)
    for i, row in enumerate(lines):
        row = row.rstrip("\r")
        fields_ = row.split(delim) if row else [""] * n_names
        if len(fields_) != n_names:
            bad.append(first_line + i)
            continue
        good.append(first_line + i)
        for j, k in enumerate(idx):
            cols[j].append(fields_[k].strip().strip("\"'").strip())
    return Chunk({c: pa.array(v, type=pa.string()) for c, v in zip(needed, cols, strict=True)},
                 np.asarray(good, dtype=np.int64), np.asarray(bad, dtype=np.int64),
                 ["wrong_field_count"] * len(bad), 0)


def parse_block_fast(block: bytes, names: list[str], delim: str, needed: list[str],
                     first_line: int) -> Chunk:
    """:func:`parse_block` through pyarrow for big blocks (the initial catch-up)."""
    bad_rel: list[int] = []
    failed = [False]

    def on_invalid(row: Any) -> str:
        if row.number is None:
            failed[0] = True
        else:
            bad_rel.append(int(row.number))
        return "skip"

    try:
        table = pcsv.read_csv(
            io.BytesIO(block),
            read_options=pcsv.ReadOptions(use_threads=False, column_names=names,
                                          block_size=max(len(block) + 1, 1 << 16)),
            parse_options=pcsv.ParseOptions(delimiter=delim, quote_char=False,
                                            escape_char=False, newlines_in_values=False,
                                            ignore_empty_lines=False,
                                            invalid_row_handler=on_invalid),
            convert_options=pcsv.ConvertOptions(
                include_columns=needed, column_types={c: pa.string() for c in needed},
                strings_can_be_null=False, quoted_strings_can_be_null=False, null_values=[],
                check_utf8=False))
    except (pa.ArrowInvalid, ValueError, UnicodeDecodeError):
        return parse_block(block, names, delim, needed, first_line)
    if failed[0]:
        return parse_block(block, names, delim, needed, first_line)
    total = table.num_rows + len(bad_rel)
    ok = np.ones(total, dtype=bool)
    rel = np.asarray(sorted(bad_rel), dtype=np.int64)
    if len(rel):
        ok[rel - 1] = False
    columns = {c: pc_strip(table.column(c).combine_chunks()) for c in needed}
    return Chunk(columns, np.flatnonzero(ok).astype(np.int64) + first_line, rel - 1 + first_line,
                 ["wrong_field_count"] * len(rel), 0)


def pc_strip(arr: Any) -> Any:
    import pyarrow.compute as pc

    return pc.utf8_trim(arr, characters=" \t\"'")


class _Capture:
    """Stands in for a spill stream inside :class:`Scanner`: keeps the records in memory."""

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

    def __init__(self, signals: tuple[str, ...], period_ns: int, max_gap_ns: int,
                 stuck_after_ns: int, first_tick_ns: int | None = None) -> None:
        self.signals = signals
        self.P = period_ns
        self.G = max_gap_ns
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
        for b in self.bufs:
            if len(b.recs) == 0:
                hs = watermark_ns - 1
            else:
                tl = int(b.recs["t"][-1])
                bad = int(b.recs["qual"][-1]) == Q_BAD or bool(np.isnan(b.recs["value"][-1]))
                hs = max(tl, watermark_ns - 1) if (bad or watermark_ns - tl > self.G) else tl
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
        for s, b in enumerate(self.bufs):
            r = b.recs
            v, q = resample(r["t"], r["value"], r["qual"], ticks, hold=b.hold,
                            max_gap_ns=self.G)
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
            order = np.lexsort((raw["line"], raw["t"]))
            raw, rs = raw[order], rs[order]
        else:
            raw, rs = np.zeros(0, dtype=RECORD), np.zeros(0, dtype=np.int16)
        raw_end = np.searchsorted(raw["t"], ticks, side="right").tolist()
        raw_end[-1] = len(raw)  # rows before the first tick go with it
        self.next_tick = last + self.P
        self.published_upto = last
        return TickOut(ticks, values, quality, raw, rs, raw_end)


# ---------------------------------------------------------------------------------------
# The service


@dataclass
class TailStats:
    ticks: int = 0
    raw_rows: int = 0
    late_rows: int = 0
    rotations: int = 0
    bytes_read: int = 0
    reads: int = 0


class TailService(Service):
    """Follows ``[services.tail] file`` and publishes ``raw`` and ``sample`` (``source="tail"``)."""

    name = NAME

    def __init__(self, cfg: RunConfig, bus: Bus, clock: Clock,
                 opts: TailOptions | None = None) -> None:
        super().__init__(cfg, bus, clock)
        self.opts = opts or TailOptions.from_run(cfg)
        self.path = self.opts.file
        if self.opts.tags:
            self.tagmap: TagMap = load_tagmap(self.opts.tags)
        else:
            self.tagmap = default_tagmap_for(self.path)
        src = self.tagmap.source
        if src.format not in (None, "long", "wide"):
            raise InputError(f"the tail follows long or wide CSV, not {src.format}",
                             file=self.path)
        self.period_ns = round(src.period_s * 1e9)
        self.acc = Accounting(file=self.path)
        self.stats = TailStats()
        resume = cfg.services_cfg.get("_resume", {})
        self._resume_t: int | None = None
        self._seq = 0
        if resume.get("service") == NAME:
            self._resume_t = int(resume["after_t_ns"])
            self._seq = int(resume.get("next_seq", 0))
        self._raw_seq = 0
        self._follower: LineFollower | None = None
        self._scanner: Scanner | None = None
        self._captures: list[_Capture] = []
        self._layout: Layout | None = None
        self._names: list[str] = []
        self._delim = ","
        self._next_line = 1
        self.resampler: TailResampler | None = None
        self.signals: tuple[str, ...] = ()
        self._tag_of = {s: m.tag for s, m in self.tagmap.signals.items()}
        self._last_growth_ns = clock.monotonic_ns()
        self._next_read_ns = 0
        self._sample_pub: Publisher | None = None
        self._raw_pub: Publisher | None = None
        self._last_t_ns: int | None = None
        self._first_t_ns: int | None = None
        self._started = False
        self._finished = False
        self._status_of: Callable[[int], tuple[str, str | None]] = lambda sid: ("Good", None)

    # --- lifecycle --------------------------------------------------------------------
    def setup(self) -> None:
        self._raw_pub = self.bus.publisher(keys.raw(self.unit)) if self.opts.raw else None
        self._sample_pub = self.bus.publisher(keys.sample(self.unit))

    def teardown(self) -> None:
        for p in (self._raw_pub, self._sample_pub):
            if p is not None:
                p.close()
        if self._scanner is not None:
            self._scanner.close()

    def result(self) -> dict[str, Any]:
        r = super().result()
        r.update(ticks=self.stats.ticks, raw_rows=self.stats.raw_rows,
                 late_rows=self.stats.late_rows, rotations=self.stats.rotations,
                 rows_read=self.acc.rows_read, rows_rejected=dict(self.acc.rows_rejected),
                 duplicates=0 if self.resampler is None else self.resampler.duplicates,
                 first_t_ns=self._first_t_ns, last_t_ns=self._last_t_ns,
                 next_seq=self._seq, signals=list(self.signals))
        return r

    # --- opening the file -------------------------------------------------------------
    def _open(self) -> bool:
        """Read the header once it is complete; False while the file is not there yet."""
        if not os.path.exists(self.path) or os.path.getsize(self.path) == 0:
            return False
        with open(self.path, "rb") as f:
            head = f.read(1 << 16)
        if b"\n" not in head:
            return False
        sn = sniff(self.path)
        if sn.container != "csv" or sn.compression or sn.encoding != "utf-8":
            raise InputError("the tail follows plain UTF-8 CSV (not Parquet, gzip or UTF-16)",
                             file=self.path)
        csv = CsvSource(self.path, sn, self.tagmap.source.delimiter)
        try:
            header = csv.header
        finally:
            csv.close()
        self._names = header.columns
        self._delim = header.delimiter
        self._layout = resolve_layout(header.columns, self.tagmap, "csv", self.path)
        lay = self._layout
        if lay.kind == "wide":
            mapped = tuple(s for s in SIGNALS if s in lay.signal_cols)
        else:
            mapped = tuple(s for s in SIGNALS if s in self.tagmap.signals)
        self.signals = mapped
        loc = Localizer(zone_for(self.tagmap.source.timezone))
        sc = Scanner(self.tagmap, lay, mapped, self.acc, loc, self.tagmap.source.decimal)
        for st in sc.streams:
            st.close()
        self._captures = [_Capture() for _ in mapped]
        sc.streams = self._captures  # type: ignore[assignment]
        if sc.rows is not None:
            sc.rows.close()
            sc.rows = None
        self._scanner = sc
        pairs = sc.status.pairs
        self._status_of = lambda sid: pairs[sid] if 0 <= sid < len(pairs) else ("Good", None)
        # Byte offset of the first data line: after the header line (sniff skipped a BOM).
        with open(self.path, "rb") as f:
            data = f.read(1 << 20)
        pos, line = (3 if data.startswith(b"\xef\xbb\xbf") else 0), 0
        while line < header.header_line:
            nl = data.find(b"\n", pos)
            if nl < 0:
                return False
            pos, line = nl + 1, line + 1
        self._next_line = header.header_line + 1
        src = self.tagmap.source
        first_tick = None
        start_at = pos
        if self._resume_t is not None:
            first_tick = (self._resume_t // self.period_ns + 1) * self.period_ns
        elif self.opts.start == "end":
            size = os.path.getsize(self.path)
            if size - pos > self.opts.lookback_bytes:  # history beyond the lookback: skipped
                with open(self.path, "rb") as f:
                    f.seek(size - self.opts.lookback_bytes)
                    chunk = f.read(self.opts.lookback_bytes)
                cut = chunk.find(b"\n")
                start_at = size - self.opts.lookback_bytes + cut + 1
                self._next_line = 0  # line numbers unknown from here on
        self.resampler = TailResampler(mapped, self.period_ns, round(src.max_gap_s * 1e9),
                                       round(src.stuck_after_s * 1e9), first_tick)
        self._follower = LineFollower(self.path, start_at)
        if self._resume_t is not None or self.opts.start == "end":
            self._catch_up(self._resume_t)
        self.publish_event("tail.start", f"tail: following {self.path} ({lay.kind}, "
                           f"{', '.join(mapped)}), from the "
                           f"{'resume point' if self._resume_t is not None else self.opts.start}",
                           self._resume_t or 0, "info",
                           {"file": self.path, "layout": lay.kind, "signals": list(mapped),
                            "start": self.opts.start, "resume_t_ns": self._resume_t,
                            "first_seq": self._seq})
        return True

    def _catch_up(self, until_ns: int | None) -> None:
        """Read what the file holds now as history: ticks begin after ``until_ns`` (a
        resume point) or, when None, at the time of the last row (start = "end"; rows of
        that instant may still be coming)."""
        assert self._follower is not None and self.resampler is not None
        while True:
            data, _ = self._follower.read()
            if not data:
                break
            self._feed(data)
        rs = self.resampler
        if until_ns is not None:
            u = until_ns
        elif rs.t_max is not None:  # rows of the last instant may still be coming
            u = rs.t_max - 1 - round(self.opts.watermark_lag_s * 1e9)
        else:
            return
        rs.next_tick = (u // self.period_ns + 1) * self.period_ns
        rs.published_upto = u
        for b in rs.bufs:  # keep one anchor at or before u; rows after it are still news
            i = int(np.searchsorted(b.recs["t"], u, side="right"))
            keep = max(i - 1, 0)
            b.recs = b.recs[keep:]
            b.raw_from = i - keep

    # --- the loop ---------------------------------------------------------------------
    def poll(self, timeout_s: float) -> bool:
        if self._finished:
            return False
        if self.stop_requested:
            self._end(interrupted=True)
            return False
        now = self.clock.monotonic_ns()
        if not self._started:
            if now < self._next_read_ns:
                self.clock.sleep(min(timeout_s, (self._next_read_ns - now) / 1e9))
                return True
            self._next_read_ns = now + round(self.opts.poll_s * 1e9)
            self._started = self._open()
            if not self._started:
                return True
        assert self._follower is not None and self.resampler is not None
        if now >= self._next_read_ns:
            self._next_read_ns = now + round(self.opts.poll_s * 1e9)
            data, rotated = self._follower.read()
            if rotated:
                self._rotated()
            if data:
                self._last_growth_ns = now
                self.stats.bytes_read += len(data)
                self.stats.reads += 1
                self._feed(data)
        idle_s = (now - self._last_growth_ns) / 1e9
        final = self.opts.stop_after_idle_s is not None and idle_s >= self.opts.stop_after_idle_s
        published = self._publish_ready(self._watermark(idle_s), final)
        if final and not published:
            self._end(interrupted=False)
            return False
        if not published:
            left = (self._next_read_ns - self.clock.monotonic_ns()) / 1e9
            self.clock.sleep(max(0.0, min(timeout_s, left)))
        return True

    def _watermark(self, idle_s: float) -> int:
        rs = self.resampler
        assert rs is not None
        if rs.t_max is None:
            return np.iinfo(np.int64).min // 2
        w = rs.t_max - round(self.opts.watermark_lag_s * 1e9)
        if idle_s > self.opts.idle_grace_s:
            w = max(w, rs.t_max + round((idle_s - self.opts.idle_grace_s) * 1e9))
        return int(w)

    def _rotated(self) -> None:
        self.stats.rotations += 1
        self._next_line = 1
        self.publish_event("tail.rotated", f"tail: {self.path} was replaced or truncated; "
                           "reading it from the start (rows at or before the last published "
                           "tick are late)", self._last_t_ns or 0, "warning",
                           {"file": self.path, "rotations": self.stats.rotations})
        # the new file starts with its header line: skip it
        assert self._follower is not None
        self._skip_header = True

    _skip_header = False

    def _feed(self, data: bytes) -> None:
        assert self._scanner is not None and self.resampler is not None
        lay = self._layout
        assert lay is not None
        if self._skip_header:
            nl = data.find(b"\n")
            data = data[nl + 1:]
            self._next_line = 2
            self._skip_header = False
            if not data:
                return
        n_lines = data.count(b"\n")
        parse = parse_block_fast if len(data) > (256 << 10) else parse_block
        chunk = parse(data, self._names, self._delim, lay.needed, max(self._next_line, 1))
        self._next_line = self._next_line + n_lines if self._next_line else 0
        self._scanner.feed(chunk)
        for s, cap in enumerate(self._captures):
            recs = cap.take()
            if len(recs):
                self.acc.rows_used += len(recs) if lay.kind == "long" else 0
                late = self.resampler.push(s, recs)
                if late:
                    self._late(late)
        if lay.kind == "wide":
            self.acc.rows_used += len(chunk)

    def _late(self, n: int) -> None:
        before = self.stats.late_rows
        self.stats.late_rows += n
        self.dropped += n
        self.acc.reject("late_row", n)
        if before < LATE_EVENTS_IN_FULL or before // 1000 != self.stats.late_rows // 1000:
            self.publish_event("tail.late", f"tail: {n} row(s) at or before the last published "
                               f"tick ({self.stats.late_rows} late so far), not used",
                               self._last_t_ns or 0, "warning",
                               {"rows": n, "late_rows": self.stats.late_rows})

    def _publish_ready(self, watermark: int, final: bool) -> bool:
        rs = self.resampler
        assert rs is not None and self._sample_pub is not None
        out = rs.ready(watermark, final=final, max_ticks=self.opts.max_ticks_per_poll)
        if out is None:
            return False
        sig_names = self.signals
        vals = np.where(np.isnan(out.values), None, out.values).tolist()  # type: ignore[call-overload]
        qn = _QNAMES[out.quality].tolist()
        raw = out.raw
        r_t = raw["t"].tolist()
        r_v = np.where(np.isnan(raw["value"]), None, raw["value"]).tolist()  # type: ignore[call-overload]
        r_rv = np.where(np.isnan(raw["raw"]), None, raw["raw"]).tolist()  # type: ignore[call-overload]
        r_sid = raw["sid"].tolist()
        r_line = raw["line"].tolist()
        r_sig = out.raw_signal.tolist()
        j = 0
        pub_raw = self._raw_pub
        for i, t in enumerate(out.t_ns.tolist()):
            end = out.raw_end[i]
            if pub_raw is not None:
                while j < end:
                    sig = sig_names[r_sig[j]]
                    status, text = self._status_of(r_sid[j])
                    pub_raw.put(encode(RawPoint(
                        t_ns=r_t[j], tag=self._tag_of.get(sig, sig), signal=sig, value=r_v[j],
                        status=status, seq=self._raw_seq, line=r_line[j], raw_value=r_rv[j],
                        text=text)))
                    self._raw_seq += 1
                    j += 1
                self.stats.raw_rows = self._raw_seq
            j = end
            self._sample_pub.put(encode(PlantSample(
                t_ns=t, seq=self._seq, values=dict(zip(sig_names, vals[i], strict=True)),
                quality=dict(zip(sig_names, qn[i], strict=True)), source="tail")))
            self._seq += 1
            self.stats.ticks += 1
            self.processed += 1
            self.last_t_ns = t
            self._last_t_ns = t
            if self._first_t_ns is None:
                self._first_t_ns = t
        self.maybe_heartbeat()
        return True

    def _end(self, interrupted: bool) -> None:
        if self._finished:
            return
        self._finished = True
        t = self._last_t_ns or 0
        data = {"last_seq": self._seq - 1, "last_t_ns": t, "ticks": self.stats.ticks,
                "raw_rows": self._raw_seq, "interrupted": interrupted,
                "late_rows": self.stats.late_rows, "source": NAME}
        self.publish_event(REPLAY_END_KIND, f"tail ended after {self.stats.ticks} ticks"
                           + (" (interrupted)" if interrupted else ""), t, "info", data)
        self.finish(t, {"ticks": self.stats.ticks, "raw_rows": self._raw_seq})


def build(cfg: RunConfig, bus: Bus, clock: Clock) -> TailService:
    """Registry factory (services.runtime.registry)."""
    return TailService(cfg, bus, clock)


def resolve_site_paths(cfg: RunConfig, site_file: str) -> RunConfig:
    """``[services.tail]`` file and tags relative to the site TOML, made absolute."""
    t = cfg.services_cfg.get(NAME)
    if not t:
        return cfg
    base = Path(site_file).resolve().parent
    t = dict(t)
    for k in ("file", "tags"):
        if t.get(k):
            p = Path(str(t[k]))
            t[k] = str(p if p.is_absolute() else base / p)
    sc = dict(cfg.services_cfg)
    sc[NAME] = t
    return replace(cfg, services_cfg=sc)
