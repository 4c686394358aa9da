"""Timestamps: text -> UTC integer nanoseconds, local time zones and daylight saving.

Parsing (:func:`parse_text`) is vectorised with pyarrow: ISO-8601 when the tag map gives no
``timestamp_format`` (``2022-03-27 14:28:30``, ``2022-03-27T14:28:30.25``, with or without an
offset ``Z``/``+08:00``), else strptime with that format (``%f`` fractions accepted). Text
that the vectorised parsers refuse is retried one by one with :mod:`datetime`, so one odd row
never spoils a chunk; what neither accepts is unparseable.

An offset written in the text wins over the tag map's zone. Text without an offset is local
wall time in the zone and is converted by :class:`Localizer`:

- spring forward: wall times in the skipped hour do not exist and are rejected
  (``nonexistent_local_time``);
- fall back: wall times in the repeated hour are ambiguous. They are resolved by file order,
  per stream (per tag in a long file, per file in a wide one): the first pass through the
  hour is daylight time (the earlier instant), and from the first row whose wall time goes
  backwards inside that hour on, standard time (the later instant). Both kinds are counted.
"""

from __future__ import annotations

import functools
import re
from dataclasses import dataclass, field
from datetime import UTC, datetime, timedelta, tzinfo
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
from numpy.typing import NDArray

KIND_WALL, KIND_UTC, KIND_BAD = 0, 1, 2  # parse_text result kinds
NS = 1_000_000_000
_EPOCH_UTC = datetime(1970, 1, 1, tzinfo=UTC)
_EPOCH_NAIVE = datetime(1970, 1, 1)
_I64_MAX = np.iinfo(np.int64).max
_NAIVE_RE = r"^\d{4}-\d{2}-\d{2}([T ]\d{2}:\d{2}(:\d{2}(\.\d{1,9})?)?)?$"
_OFFSET_RE = r"^\d{4}-\d{2}-\d{2}[T ]\d{2}:\d{2}(:\d{2}(\.\d{1,9})?)?\s?(Z|z|[+-]\d{2}(:?\d{2})?)$"
_FRACTION_FMT = re.compile(r"%S([.,])%f")


def _take(arr: Any, idx: NDArray[np.int64]) -> Any:
    ind = np.ascontiguousarray(idx, dtype=np.int64)
    return pc.take(arr, pa.Array.from_buffers(pa.int64(), len(ind), [None, pa.py_buffer(ind)]))


def _dt_ns(dt: datetime) -> int | None:
    """Nanoseconds since the epoch (UTC for aware, wall for naive); None out of int64 range."""
    delta = dt - (_EPOCH_UTC if dt.tzinfo is not None else _EPOCH_NAIVE)
    ns = (delta.days * 86_400 + delta.seconds) * NS + delta.microseconds * 1000
    return ns if -_I64_MAX <= ns <= _I64_MAX else None


def _py_parse(texts: list[Any], fmt: str | None) -> tuple[NDArray[np.int64], NDArray[np.int8]]:
    """One-by-one fallback parser: ``(ns, kind)`` arrays."""
    ns = np.zeros(len(texts), dtype=np.int64)
    kind = np.full(len(texts), KIND_BAD, dtype=np.int8)
    for i, t in enumerate(texts):
        if not isinstance(t, str):
            continue
        try:
            dt = datetime.strptime(t, fmt) if fmt is not None else datetime.fromisoformat(t)
        except (ValueError, OverflowError):
            continue
        v = _dt_ns(dt)
        if v is not None:
            ns[i] = v
            kind[i] = KIND_UTC if dt.tzinfo is not None else KIND_WALL
    return ns, kind


def _ts_to_ns(arr: Any) -> tuple[NDArray[np.int64], NDArray[np.bool_]]:
    """A pyarrow timestamp array -> (ns int64, valid mask)."""
    if not pa.types.is_timestamp(arr.type) or arr.type.unit != "ns":
        arr = pc.cast(arr, pa.timestamp("ns", arr.type.tz if pa.types.is_timestamp(arr.type)
                                        else None))
    ints = arr.cast(pa.int64())
    if ints.null_count == 0:
        return np.asarray(ints, dtype=np.int64), np.ones(len(ints), dtype=bool)
    valid = np.asarray(ints.is_valid(), dtype=bool)
    data = ints.buffers()[1]  # values under nulls are unspecified: zero them
    ns = np.frombuffer(data, dtype=np.int64, count=len(ints), offset=ints.offset * 8).copy()
    ns[~valid] = 0
    return ns, valid


def _try_cast(s: Any, typ: Any) -> Any | None:
    try:
        return pc.cast(s, typ)
    except (pa.ArrowInvalid, pa.ArrowNotImplementedError, OverflowError):
        return None


def _strptime(s: Any, fmt: str) -> tuple[NDArray[np.int64], NDArray[np.int8]]:
    """Vectorised strptime with fallback; ``%S.%f`` fractions split off and added back."""
    n = len(s)
    orig = s
    frac_ns = np.zeros(n, dtype=np.int64)
    fmt_v = fmt
    m = _FRACTION_FMT.search(fmt)
    if m is not None:
        sep = re.escape(m.group(1))
        digits = pc.extract_regex(s, pattern=rf":\d\d{sep}(?P<f>\d{{1,9}})")
        have = np.asarray(digits.is_valid(), dtype=bool)
        if have.any():
            padded = pc.utf8_rpad(digits.field("f").fill_null("0"), width=9, padding="0")
            frac_ns = np.where(have, np.asarray(pc.cast(padded, pa.int64()), dtype=np.int64), 0)
        s = pc.replace_substring_regex(s, pattern=rf"(:\d\d){sep}\d{{1,9}}", replacement=r"\1",
                                       max_replacements=1)
        fmt_v = _FRACTION_FMT.sub("%S", fmt)
    try:
        ts = pc.strptime(s, format=fmt_v, unit="ns", error_is_null=True)
        ns, valid = _ts_to_ns(ts)
        aware = ts.type.tz is not None
    except (pa.ArrowInvalid, pa.ArrowNotImplementedError):
        ns, valid, aware = np.zeros(n, dtype=np.int64), np.zeros(n, dtype=bool), False
    kind = np.where(valid, KIND_UTC if aware else KIND_WALL, KIND_BAD).astype(np.int8)
    ns = ns + frac_ns
    bad = np.flatnonzero(~valid)
    if len(bad):
        pns, pkind = _py_parse(_take(orig, bad).to_pylist(), fmt)
        ns[bad] = pns
        kind[bad] = pkind
    return ns, kind


def parse_text(arr: Any, fmt: str | None) -> tuple[NDArray[np.int64], NDArray[np.int8]]:
    """Parse a pyarrow string array of timestamps.

    Returns ``(ns, kind)``: ``kind`` is KIND_WALL (no offset in the text: ``ns`` is wall time
    read as if UTC), KIND_UTC (offset in the text: ``ns`` is UTC) or KIND_BAD.
    """
    n = len(arr)
    if n == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int8)
    s = pc.utf8_trim(arr, characters=" \t\r\"'")
    if fmt is not None:
        return _strptime(s, fmt)
    for typ, k in ((pa.timestamp("ns"), KIND_WALL), (pa.timestamp("ns", "UTC"), KIND_UTC)):
        ts = _try_cast(s, typ)
        if ts is not None:
            ns, valid = _ts_to_ns(ts)
            return ns, np.where(valid, k, KIND_BAD).astype(np.int8)
    ns = np.zeros(n, dtype=np.int64)
    kind = np.full(n, KIND_BAD, dtype=np.int8)
    done = np.zeros(n, dtype=bool)
    for pattern, typ, k in ((_NAIVE_RE, pa.timestamp("ns"), KIND_WALL),
                            (_OFFSET_RE, pa.timestamp("ns", "UTC"), KIND_UTC)):
        mask = np.asarray(pc.match_substring_regex(s, pattern=pattern), dtype=bool)
        idx = np.flatnonzero(mask & ~done)
        if not len(idx):
            continue
        sub = _take(s, idx)
        if k == KIND_UTC:  # "2022-01-01 00:00:00 +01:00": arrow wants no space before the offset
            sub = pc.replace_substring_regex(sub, pattern=r"\s(Z|z|[+-]\d)", replacement=r"\1")
        ts = _try_cast(sub, typ)
        if ts is not None:
            sns, valid = _ts_to_ns(ts)
            ns[idx] = sns
            kind[idx] = np.where(valid, k, KIND_BAD)
            done[idx] = True
    rest = np.flatnonzero(~done)
    if len(rest):
        pns, pkind = _py_parse(_take(s, rest).to_pylist(), None)
        ns[rest] = pns
        kind[rest] = pkind
    return ns, kind


def timestamps_from_arrow(arr: Any, fmt: str | None) -> tuple[NDArray[np.int64], NDArray[np.int8]]:
    """Any pyarrow timestamp-like or text array -> ``(ns, kind)`` as :func:`parse_text`.

    Typed timestamps (Parquet) with a zone are UTC; without one they are local wall time.
    Dates are midnight wall time. Nulls are unparseable.
    """
    t = arr.type
    if pa.types.is_dictionary(t):
        arr = arr.cast(t.value_type)
        t = arr.type
    if pa.types.is_date(t):
        arr = pc.cast(arr, pa.timestamp("ns"))
        t = arr.type
    if pa.types.is_timestamp(t):
        ns, valid = _ts_to_ns(arr)
        k = KIND_UTC if t.tz is not None else KIND_WALL
        return ns, np.where(valid, k, KIND_BAD).astype(np.int8)
    if pa.types.is_string(t) or pa.types.is_large_string(t):
        return parse_text(arr if arr.null_count == 0 else arr.fill_null(""), fmt)
    if pa.types.is_binary(t) or pa.types.is_large_binary(t):
        arr = arr.cast(pa.string())
        return parse_text(arr if arr.null_count == 0 else arr.fill_null(""), fmt)
    raise TypeError(f"timestamp column of type {t} (expected a timestamp or text)")


# ---------------------------------------------------------------- time zones


def _offset_s(zone: tzinfo, t_s: int) -> int:
    off = datetime.fromtimestamp(t_s, tz=UTC).astimezone(zone).utcoffset()
    return int(off.total_seconds()) if off is not None else 0


@dataclass
class _ZoneTable:
    """Offsets of a zone over a range of years: segment i holds for UTC in [T[i-1], T[i])."""

    year_lo: int
    year_hi: int
    trans_ns: NDArray[np.int64]  # (m,) UTC instants of transitions
    offset_ns: NDArray[np.int64]  # (m + 1,) offset before the first, then after each


@functools.lru_cache(maxsize=64)
def _zone_table(zone: tzinfo, year_lo: int, year_hi: int) -> _ZoneTable:
    """Transitions of ``zone`` in [year_lo, year_hi] (memoised: a pure function)."""
    t0 = int(datetime(year_lo, 1, 1, tzinfo=UTC).timestamp()) - 2 * 86_400
    t1 = int(datetime(year_hi + 1, 1, 1, tzinfo=UTC).timestamp()) + 2 * 86_400
    step = 6 * 3600
    trans: list[int] = []
    offs = [_offset_s(zone, t0)]
    prev = offs[0]
    for t in range(t0 + step, t1 + step, step):
        o = _offset_s(zone, t)
        if o == prev:
            continue
        lo, hi = t - step, t  # offset(lo) == prev, offset(hi) == o: find the first second of o
        while hi - lo > 1:
            mid = (lo + hi) // 2
            if _offset_s(zone, mid) == prev:
                lo = mid
            else:
                hi = mid
        trans.append(hi)
        offs.append(o)
        prev = o
    return _ZoneTable(year_lo, year_hi, np.asarray(trans, dtype=np.int64) * NS,
                      np.asarray(offs, dtype=np.int64) * NS)


@dataclass
class Localized:
    utc_ns: NDArray[np.int64]  # UTC ns (meaningful where ok)
    ok: NDArray[np.bool_]  # False: the wall time does not exist (spring forward)
    ambiguous: NDArray[np.bool_]  # in the repeated fall-back hour
    second: NDArray[np.bool_]  # ambiguous and assigned to the second pass (standard time)


@dataclass
class Localizer:
    """Converts local wall times to UTC in one zone, carrying fall-back state across chunks."""

    zone: tzinfo
    _table: _ZoneTable | None = None
    # (stream key, transition index) -> (last ambiguous wall ns, second pass reached)
    _fold: dict[tuple[int, int], tuple[int, bool]] = field(default_factory=dict)

    def _ensure(self, wall_lo: int, wall_hi: int) -> _ZoneTable:
        y_lo = datetime(1970, 1, 1) + timedelta(microseconds=wall_lo // 1000)
        y_hi = datetime(1970, 1, 1) + timedelta(microseconds=wall_hi // 1000)
        tb = self._table
        if tb is None or y_lo.year < tb.year_lo or y_hi.year > tb.year_hi:
            lo = y_lo.year if tb is None else min(y_lo.year, tb.year_lo)
            hi = y_hi.year if tb is None else max(y_hi.year, tb.year_hi)
            tb = self._table = _zone_table(self.zone, max(lo, 1), min(hi, 9998))
        return tb

    def localize(self, wall_ns: NDArray[np.int64], keys: NDArray[np.int64]) -> Localized:
        """Convert wall times (rows in file order) to UTC; ``keys`` names each row's stream."""
        n = len(wall_ns)
        false = np.zeros(n, dtype=bool)
        if n == 0:
            return Localized(wall_ns.copy(), np.ones(0, dtype=bool), false, false)
        if self.zone is UTC:
            return Localized(wall_ns.copy(), np.ones(n, dtype=bool), false, false.copy())
        lo, hi = int(wall_ns.min()), int(wall_ns.max())
        # datetime covers years 1..9999; int64 ns covers 1677..2262, so this cannot overflow.
        tb = self._ensure(lo, hi)
        T, o = tb.trans_ns, tb.offset_ns
        m = len(T)
        if m == 0:
            return Localized(wall_ns - o[0], np.ones(n, dtype=bool), false, false.copy())
        wall_start = T + o[1:]  # wall time at which segment i (1..m) begins
        wall_end = np.concatenate([T + o[:-1], [np.iinfo(np.int64).max]])  # segment i ends
        seg = np.searchsorted(wall_start, wall_ns, side="right")  # 0..m
        ok = wall_ns < wall_end[seg]
        prev = np.maximum(seg - 1, 0)
        ambiguous = (seg >= 1) & (wall_ns < wall_end[prev]) & ok
        utc = wall_ns - o[seg]
        second = np.zeros(n, dtype=bool)
        if ambiguous.any():
            idx = np.flatnonzero(ambiguous)
            for j in idx:  # few rows (one hour a year per stream): a plain loop is fine
                key = (int(keys[j]), int(seg[j]))
                w = int(wall_ns[j])
                last, seen = self._fold.get(key, (w, False))
                seen = seen or w < last
                self._fold[key] = (w, seen)
                second[j] = seen
            first = ambiguous & ~second
            utc = np.where(first, wall_ns - o[prev], utc)
        return Localized(utc, ok, ambiguous, second)
