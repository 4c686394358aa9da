"""Types of the historian reader: tag map, raw-row batches, tick batches, accounting.

These are the contract between the reader (this package) and its users: ``hrsg inspect``,
the replay service, ``hrsg fit``. Arrays, not Python objects per row, so a 120 h export reads
at hundreds of thousands of rows per second.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from pipeline.signals import SIGNALS, Resample

if TYPE_CHECKING:
    from pipeline.opcua.config import OpcuaSourceOptions

# Quality codes in TickBatch.quality, indexing pipeline.signals.QUALITIES.
Q_GOOD, Q_BAD, Q_QUESTIONABLE, Q_SUBSTITUTED, Q_STALE = 0, 1, 2, 3, 4


@dataclass(frozen=True)
class SourceOptions:
    """``[source]`` table of a tag map (DESIGN section 6)."""

    format: str | None = None  # long | wide | parquet | mcap | opcua; None = detect from content
    timezone: str = "UTC"  # IANA zone for timestamps without an offset
    timestamp_format: str | None = None  # strptime format; None = ISO-8601
    period_s: float = 1.0  # resampling tick [s]
    max_gap_s: float = 30.0  # no interpolation across longer gaps [s]; then null + "stale"
    delimiter: str | None = None  # CSV delimiter; None = detect among , ; tab
    timestamp_column: str | None = None  # wide/long: timestamp column name; None = detect
    stuck_after_s: float = 600.0  # a value unchanged this long is flagged questionable [s]
    decimal: str | None = None  # decimal mark "." or ","; None = detect (comma only with ; or tab)
    # Extensions (issue 14):
    hold_max_s: float = 28800.0  # step signals (commands, setpoints) hold their last record
    # this long at most, to the end of the file too [s]; PI's CompMax default, 8 h
    header_line: int | None = None  # CSV: 1-based line of the header; None = detect (the
    # first line whose fields match the data lines after it; preamble lines are skipped)
    # Extensions (issue 17):
    opcua: OpcuaSourceOptions | None = None  # format = "opcua": endpoint, security, ...


@dataclass(frozen=True)
class SignalMap:
    """``[signals.NAME]`` table: one plant tag mapped to one canonical signal."""

    signal: str  # canonical name (pipeline.signals.SIGNALS)
    tag: str  # plant tag (long: Tag column value; wide: column name)
    unit: str  # unit as exported: degC, degF, K, kg/s, t/h, klb/h, %, MW, bar, MPa
    scale: float = 1.0  # applied after unit conversion: value * scale + offset
    offset: float = 0.0
    full_scale_kg_s: float | None = None  # for unit "%": kg/s at 100 %
    status_column: str | None = None  # wide CSV: column holding this tag's status
    deadband: float | None = None  # exception deadband, for information (canonical units)
    optional: bool = False  # True: a tag absent from the data drops the signal (a warning)
    spike_limit: float | None = None  # isolated jump and return larger than this (canonical
    # units) -> questionable; None = no spike check
    value: float | None = None  # a fixed value (canonical units) for a signal the export
    # lacks, e.g. a setpoint the DCS never archives; then ``tag`` is empty and every tick
    # carries it with quality "substituted"
    max_gap_s: float | None = None  # this signal's own limit [s]: analog, no interpolation
    # across a longer gap; step signal, the longest hold. None = the [source] default
    # (max_gap_s for analog signals, hold_max_s for step signals)
    node: str | None = None  # format = "opcua": NodeId or browse path (``tag`` then holds it too)


@dataclass(frozen=True)
class TagMap:
    """A parsed tag map. Built by :func:`pipeline.historian.tagmap.parse_tagmap`."""

    source: SourceOptions
    signals: dict[str, SignalMap]  # canonical signal -> mapping
    path: str | None = None  # where it was read from, for messages
    text: str | None = None  # the TOML text, for the audit record
    unit_model: str | None = None  # [unit] model: the unit's reference model file (from
    #                                hrsg fit on healthy data), resolved against the tag map

    def by_tag(self) -> dict[str, SignalMap]:
        return {m.tag: m for m in self.signals.values()}

    @property
    def fixed(self) -> dict[str, float]:
        """Signals given a fixed value instead of a tag (``[signals.NAME] value = ...``)."""
        return {name: m.value for name, m in self.signals.items() if m.value is not None}

    def measured(self) -> TagMap:
        """The tag map without its fixed-value signals: what is read from the export."""
        if not self.fixed:
            return self
        return TagMap(source=self.source, path=self.path, text=self.text,
                      signals={k: m for k, m in self.signals.items() if m.value is None},
                      unit_model=self.unit_model)

    def gap_s(self, signal: str) -> float:
        """The signal's resampling limit [s]: its own ``max_gap_s`` when the tag map gives
        one, else ``[source] hold_max_s`` for a step signal (command, setpoint: the longest
        hold of its last record) and ``[source] max_gap_s`` for an analog one (the longest
        gap interpolated across)."""
        m = self.signals.get(signal)
        if m is not None and m.max_gap_s is not None:
            return m.max_gap_s
        if SIGNALS[signal].resample == Resample.HOLD:
            return self.source.hold_max_s
        return self.source.max_gap_s


@dataclass
class RawBatch:
    """Raw historian rows, time-ordered, canonical units. Row i is one input row.

    For a wide file, row i is one value (one cell) of an input line; ``line`` says which.
    """

    t_ns: NDArray[np.int64]  # UTC ns
    signal: NDArray[np.int16]  # index into TickBatch.signals / Reader.signals
    value: NDArray[np.float64]  # canonical units; NaN where the row had no number
    raw_value: NDArray[np.float64]  # as exported, before unit conversion; NaN if none
    status: list[str]  # status text as exported ("Good", "I/O Timeout", ...)
    line: NDArray[np.int64]  # 1-based input line (CSV) or row (Parquet)
    # Extensions (defaults keep older constructors working):
    quality: NDArray[np.int8] | None = None  # (n,) Q_* of the row after status mapping/flags
    text: list[str | None] | None = None  # digital-state text when the value was not a number

    def __len__(self) -> int:
        return len(self.t_ns)


@dataclass
class TickBatch:
    """A run of consecutive resampled ticks and the raw rows that arrived with them.

    ``raw`` holds every used input row with ``t_prev < t_ns <= t_ns[-1]`` where ``t_prev`` is
    the previous batch's last tick, so publishing ``raw`` rows of a tick before its sample
    gives a stream in time order that contains every used row exactly once.
    """

    signals: tuple[str, ...]  # canonical names, column order of values/quality
    t_ns: NDArray[np.int64]  # (n,) tick times, UTC ns, strictly increasing
    values: NDArray[np.float64]  # (n, k) canonical units; NaN = null
    quality: NDArray[np.int8]  # (n, k) Q_* codes
    raw: RawBatch
    first_seq: int = 0  # seq of the first tick of this batch

    def __len__(self) -> int:
        return len(self.t_ns)


@dataclass(frozen=True)
class IntervalSummary:
    """Time between consecutive records of one signal (distinct times, file-wide)."""

    count: int  # intervals measured (records - 1)
    median_s: float  # quantiles to 3 significant digits [s]
    p99_s: float
    max_s: float  # exact [s]
    gap_s: float  # the signal's own max_gap_s (analog) or longest hold (step signals) [s]
    stale_fraction: float  # share of the tick grid's span this signal leaves stale: gaps
    # beyond gap_s (analog: whole gaps; step: past the hold), and before its first record


@dataclass
class SignalCounts:
    tag: str
    unit: str
    rows: int = 0  # input rows of this tag (wide: data lines, i.e. cells of its column)
    by_quality: dict[str, int] = field(default_factory=dict)  # ticks per quality
    # Extensions:
    used: int = 0  # rows (cells) of this tag used
    rejected: dict[str, int] = field(default_factory=dict)  # reason -> rows (cells)
    records_by_quality: dict[str, int] = field(default_factory=dict)  # used rows per quality
    stuck: int = 0  # used rows flagged questionable because the value did not change
    spikes: int = 0  # used rows flagged questionable as isolated spikes (spike_limit)
    digital_states: int = 0  # used rows whose value was digital-state text (value null)
    value_min: float | None = None  # over ticks with a value, canonical units
    value_max: float | None = None
    value_sum: float = 0.0  # sum over ticks with a value (mean = value_sum / value_ticks)
    value_ticks: int = 0
    first_ns: int | None = None  # first and last used row, UTC ns
    last_ns: int | None = None
    intervals: IntervalSummary | None = None  # time between records (after the first pass)

    @property
    def value_mean(self) -> float | None:
        return self.value_sum / self.value_ticks if self.value_ticks else None


@dataclass
class Accounting:
    """Every input row is either used or rejected with a reason."""

    file: str
    rows_read: int = 0
    rows_used: int = 0
    rows_rejected: dict[str, int] = field(default_factory=dict)  # reason -> count
    signals: dict[str, SignalCounts] = field(default_factory=dict)
    start_ns: int | None = None
    end_ns: int | None = None
    ticks: int = 0
    warnings: list[str] = field(default_factory=list)
    # Extensions. A "row" is one data line of the file after the header (CSV) or one row
    # (Parquet); blank lines are rows too (rejected "blank_line"). In a long file a row holds
    # one value; in a wide file a row holds one value (cell) per mapped column, and the
    # values_* counters count those cells (values_read = rows_read * mapped columns).
    format: str | None = None  # long | wide (+ "-parquet" for Parquet input)
    delimiter: str | None = None  # CSV delimiter used
    decimal: str | None = None  # decimal mark used
    encoding: str | None = None  # text encoding read (utf-8, utf-16, ...)
    values_read: int = 0
    values_used: int = 0
    values_rejected: dict[str, int] = field(default_factory=dict)  # reason -> count
    notes: dict[str, int] = field(default_factory=dict)  # used rows altered/flagged, by kind
    examples: dict[str, list[int]] = field(default_factory=dict)  # reason -> first lines
    first_tick_ns: int | None = None
    last_tick_ns: int | None = None
    period_s: float | None = None
    columns_ignored: list[str] = field(default_factory=list)  # wide: unmapped columns
    unmapped_tags: dict[str, int] = field(default_factory=dict)  # long: tag -> rows (capped)

    def reject(self, reason: str, n: int = 1) -> None:
        if n:
            self.rows_rejected[reason] = self.rows_rejected.get(reason, 0) + n

    def reject_values(self, reason: str, n: int = 1) -> None:
        if n:
            self.values_rejected[reason] = self.values_rejected.get(reason, 0) + n

    def note(self, kind: str, n: int = 1) -> None:
        if n:
            self.notes[kind] = self.notes.get(kind, 0) + n

    def example(self, reason: str, lines: list[int], keep: int = 5) -> None:
        have = self.examples.setdefault(reason, [])
        if len(have) < keep:
            have.extend(lines[: keep - len(have)])

    @property
    def balanced(self) -> bool:
        rows_ok = self.rows_read == self.rows_used + sum(self.rows_rejected.values())
        values_ok = self.values_read == self.values_used + sum(self.values_rejected.values())
        return rows_ok and values_ok
