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
continued (``RunConfig.resume``). A rotated or truncated file (new inode, or
shorter than what was read) is read from its start (``tail.rotated``); ticks it repeats are
late. ``stop_after_idle_s`` ends the stream (``replay.end``, as the replay does) once the
file has not grown that long, for batch use and tests; otherwise it runs until stopped.

Only uncompressed UTF-8 CSV is followed (a Parquet or gzip file cannot grow line by line).
Wide files: duplicates are resolved per signal, not per line. Spike flags
(``spike_limit``) are not applied by the tail (they need the next record's quality).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.errors import ConfigError, InputError
from pipeline.historian.follow import (  # noqa: F401  (SignalBuffer, TickOut: re-exported)
    Capture,
    LineFollower,
    SignalBuffer,
    TailResampler,
    TickOut,
    parse_lines,
)
from pipeline.historian.scan import Scanner
from pipeline.historian.sources import CsvSource, Layout, resolve_layout, sniff
from pipeline.historian.tagmap import default_tagmap_for, load_tagmap, zone_for
from pipeline.historian.timestamps import Localizer
from pipeline.historian.types import Accounting, TagMap
from pipeline.messages import PlantSample, RawPoint, encode
from pipeline.signals import QUALITIES, SIGNALS
from services.runtime.config import RunConfig
from services.runtime.loader import Options, options
from services.runtime.source import SampleSource
from services.transport import keys
from services.transport.bus import Bus, Publisher
from services.transport.clock import Clock

NAME = "tail"
LATE_EVENTS_IN_FULL = 10
_QNAMES = np.array(QUALITIES, dtype=object)


class TailOptions(Options, frozen=True):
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

    def __post_init__(self) -> None:
        if self.start not in ("end", "beginning"):
            raise ValueError(f"start must be end or beginning, not {self.start!r}")
        if self.poll_s <= 0 or self.idle_grace_s < 0 or self.watermark_lag_s < 0:
            raise ValueError("poll_s > 0, idle_grace_s >= 0 and watermark_lag_s >= 0 "
                             "required")

    @classmethod
    def from_run(cls, cfg: RunConfig) -> TailOptions:
        if "file" not in cfg.services_cfg.get(NAME, {}):
            raise ConfigError("[services.tail] needs file = \"PATH\" (the growing export)",
                              file=cfg.config_file)
        return options(cfg, NAME, cls)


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


class TailService(SampleSource):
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
        self._resume_t: int | None = None
        self._seq = 0
        if self.resume is not None:
            self._resume_t = self.resume.after_t_ns
            self._seq = self.resume.next_seq
        self._raw_seq = 0
        self._follower: LineFollower | None = None
        self._scanner: Scanner | None = None
        self._captures: list[Capture] = []
        self._layout: Layout | None = None
        self._names: list[str] = []
        self._delim = ","
        self._newline = b"\n"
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
        self._newline = header.newline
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
        self._captures = [Capture() for _ in mapped]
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
        self.resampler = TailResampler(mapped, self.period_ns,
                                       [round(self.tagmap.gap_s(sig) * 1e9) for sig in mapped],
                                       round(src.stuck_after_s * 1e9), first_tick)
        self._follower = LineFollower(self.path, start_at, self._newline)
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
        n_lines = data.count(self._newline)
        chunk = parse_lines(data, self._names, self._delim, lay.needed, self._next_line)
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
        self.end_stream(t, f"tail ended after {self.stats.ticks} ticks"
                        + (" (interrupted)" if interrupted else ""), data,
                        {"ticks": self.stats.ticks, "raw_rows": self._raw_seq})


def build(cfg: RunConfig, bus: Bus, clock: Clock) -> TailService:
    """Factory of the stage (services.runtime.topology)."""
    return TailService(cfg, bus, clock)


def tagmap(cfg: RunConfig) -> TagMap | None:
    """The tag map the tail of ``cfg``'s run reads (its ``period_s`` and ``[unit] model``
    are the run's: services.runtime.topology.live_tagmap), or None when there is none or
    it cannot be read yet (the tail reports its own tag-map errors)."""
    t = cfg.services_cfg.get(NAME)
    if not isinstance(t, dict) or not t.get("file"):
        return None
    try:
        return load_tagmap(t["tags"]) if t.get("tags") else default_tagmap_for(t["file"])
    except (OSError, ValueError):
        return None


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
