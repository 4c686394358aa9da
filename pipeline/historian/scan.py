"""First pass: chunks of a historian file -> per-signal spill streams and row accounting.

Each input row is either rejected here, with a reason, or becomes *pending* records in the
spill store; the second pass (:mod:`pipeline.historian.reader`) turns every pending record
into a used one or a duplicate. Rejection reasons, first match wins:

| reason | row |
|---|---|
| ``wrong_field_count`` | splits into more or fewer fields than the header |
| ``truncated_last_line`` | the same, on the last line of a file that does not end in a newline |
| ``blank_row`` | every field the reader uses is empty (a blank line, ``,,,``) |
| ``unmapped_tag`` | long: a tag the tag map does not map |
| ``bad_timestamp`` | the timestamp does not parse |
| ``nonexistent_local_time`` | a local time skipped by a spring-forward change |
| ``empty_value`` | long: no value; wide: the cell is empty |
| ``non_finite`` | NaN or infinite value |
| ``no_usable_value`` | wide: the line has a timestamp but none of its cells is usable |
| ``duplicate`` | (second pass) same signal and time as a later row, which wins |
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
from numpy.typing import NDArray

from pipeline.historian.cells import (
    STRIP,
    V_EMPTY,
    V_NONFINITE,
    V_NUMBER,
    V_TEXT,
    is_empty,
    known_state,
    parse_statuses,
    parse_values,
    take,
    text_no_nulls,
)
from pipeline.historian.sources import Chunk, Layout
from pipeline.historian.spill import RECORD, ROW, SpillStream
from pipeline.historian.timestamps import (
    KIND_BAD,
    KIND_UTC,
    KIND_WALL,
    Localizer,
    timestamps_from_arrow,
)
from pipeline.historian.types import Q_BAD, Accounting, SignalCounts, SignalMap, TagMap
from pipeline.historian.units import affine_for, lookup

MAX_STATUS_TEXTS = 4096  # distinct (status, text) pairs kept for RawBatch
MAX_UNMAPPED_TAGS = 200  # distinct unmapped tags counted by name
_COMMA_DECIMAL = r"^[+-]?\d+,\d+$"
_DOT_DECIMAL = r"^[+-]?\d*\.\d+$"


@dataclass
class StatusTable:
    """Interned (status text, digital-state text) pairs: RECORD.sid indexes ``pairs``."""

    pairs: list[tuple[str, str | None]] = field(default_factory=lambda: [("Good", None)])
    _ids: dict[tuple[str, str | None], int] = field(default_factory=dict)

    def intern(self, status: str, text: str | None) -> int:
        key = (status, text)
        sid = self._ids.get(key)
        if sid is None:
            if len(self.pairs) >= MAX_STATUS_TEXTS:
                return 0 if text is None else self.intern("Bad", "(digital state)")
            sid = len(self.pairs)
            self.pairs.append(key)
            self._ids[key] = sid
        return sid


def _empty(arr: Any) -> NDArray[np.bool_]:
    t = arr.type
    if pa.types.is_string(t) or pa.types.is_large_string(t):
        return is_empty(pc.utf8_trim(text_no_nulls(arr), characters=STRIP))
    return np.asarray(arr.is_null(), dtype=bool)


def detect_decimal(arrays: list[Any]) -> str:
    """``","`` when sample values use a decimal comma and none a decimal point."""
    comma = dot = 0
    for arr in arrays:
        if not (pa.types.is_string(arr.type) or pa.types.is_large_string(arr.type)):
            continue
        s = pc.utf8_trim(arr.slice(0, 2000), characters=STRIP)
        comma += int(pc.sum(pc.match_substring_regex(s, pattern=_COMMA_DECIMAL)).as_py() or 0)
        dot += int(pc.sum(pc.match_substring_regex(s, pattern=_DOT_DECIMAL)).as_py() or 0)
    return "," if comma and not dot else "."


class Scanner:
    """Feeds chunks into spill streams (one per mapped signal) and counts rows."""

    def __init__(self, tagmap: TagMap, layout: Layout, signals: tuple[str, ...],
                 acc: Accounting, localizer: Localizer, decimal: str | None) -> None:
        self.tagmap = tagmap
        self.layout = layout
        self.signals = signals  # streams, in this order
        self.maps: list[SignalMap] = [tagmap.signals[s] for s in signals]
        self.affine = [affine_for(_unit(m), scale=m.scale, offset=m.offset,
                                  full_scale_kg_s=m.full_scale_kg_s) for m in self.maps]
        self.streams = [SpillStream(RECORD) for _ in signals]
        self.rows = SpillStream(ROW) if layout.kind == "wide" else None
        self.acc = acc
        self.localizer = localizer
        self.decimal = decimal
        self.status = StatusTable()
        self.fmt = tagmap.source.timestamp_format
        self.tag_index = {m.tag: i for i, m in enumerate(self.maps)}
        self.tag_index_ci = {m.tag.strip().lower(): i for i, m in enumerate(self.maps)}
        self.timestamps_seen = 0  # rows whose timestamp parsed
        self.first_bad_timestamp: tuple[int, str] | None = None
        for m in self.maps:
            acc.signals.setdefault(m.signal, SignalCounts(tag=m.tag, unit=m.unit))

    # -------------------------------------------------------------- helpers

    def _reject(self, reason: str, lines: NDArray[np.int64], per_value: int = 1) -> None:
        n = len(lines)
        if n == 0:
            return
        self.acc.reject(reason, n)
        self.acc.reject_values(reason, n * per_value)
        self.acc.example(reason, lines[:5].tolist())

    def _sig_reject(self, s: int, reason: str, n: int) -> None:
        if n:
            c = self.acc.signals[self.signals[s]].rejected
            c[reason] = c.get(reason, 0) + n

    def _times(self, arr: Any, keys: NDArray[np.int64], lines: NDArray[np.int64]
               ) -> tuple[NDArray[np.int64], NDArray[np.int8]]:
        """(utc ns, code) with code 0 ok, 1 bad_timestamp, 2 nonexistent_local_time."""
        try:
            ns, kind = timestamps_from_arrow(arr, self.fmt)
        except TypeError as exc:
            from pipeline.errors import InputError

            raise InputError(f"column {self.layout.time_col!r}: {exc}",
                             file=self.acc.file) from None
        code = np.where(kind == KIND_BAD, 1, 0).astype(np.int8)
        wall = kind == KIND_WALL
        utc = ns.copy()
        if wall.any():
            idx = np.flatnonzero(wall)
            loc = self.localizer.localize(ns[idx], keys[idx])
            utc[idx] = loc.utc_ns
            code[idx[~loc.ok]] = 2
            self.acc.note("dst_ambiguous", int(np.count_nonzero(loc.ambiguous)))
            self.acc.note("dst_second_pass", int(np.count_nonzero(loc.second)))
        self.acc.note("timestamp_with_offset", int(np.count_nonzero(kind == KIND_UTC)))
        good = int(np.count_nonzero(code != 1))
        self.timestamps_seen += good
        if self.first_bad_timestamp is None and good < len(code):
            j = int(np.flatnonzero(code == 1)[0])
            text = arr.slice(j, 1).to_pylist()[0]
            self.first_bad_timestamp = (int(lines[j]), str(text))
        return utc, code

    def _records(self, s: int, t: NDArray[np.int64], lines: NDArray[np.int64],
                 raw: NDArray[np.float64], kind: NDArray[np.int8], texts: dict[int, str],
                 rows: NDArray[np.int64], q_status: NDArray[np.int8],
                 st_index: NDArray[np.int32], st_text: list[str],
                 nval: NDArray[np.uint8] | None = None) -> None:
        """Append the records of signal ``s``: ``rows`` index the chunk's arrays; ``nval``
        (wide) the number of values of each line that go on to the second pass."""
        n = len(rows)
        if n == 0:
            return
        a, b = self.affine[s]
        rec = np.zeros(n, dtype=RECORD)
        rec["t"] = t[rows]
        rec["line"] = lines[rows]
        rec["nval"] = 1 if nval is None else nval[rows]
        rr = raw[rows]
        rec["raw"] = rr
        rec["value"] = a * rr + b
        k = kind[rows]
        q = q_status[rows].copy()
        is_text = k == V_TEXT
        q[is_text] = Q_BAD
        rec["qual"] = q
        # status id per row: from the distinct status texts, digital states one by one
        base = np.array([self.status.intern(txt or "Good", None) for txt in st_text],
                        dtype=np.int32)
        sid = base[st_index[rows]]
        if is_text.any():
            unknown = 0
            for j in np.flatnonzero(is_text).tolist():
                text = texts[int(rows[j])]
                st = st_text[int(st_index[rows[j]])]
                sid[j] = self.status.intern(st or text, text)
                unknown += 0 if known_state(text) else 1
            self.acc.note("digital_state", int(np.count_nonzero(is_text)))
            self.acc.note("unknown_digital_state", unknown)
            self.acc.signals[self.signals[s]].digital_states += int(np.count_nonzero(is_text))
        rec["sid"] = sid
        self.streams[s].append(rec)

    # -------------------------------------------------------------- chunks

    def feed(self, chunk: Chunk) -> None:
        n_inv = len(chunk.invalid_line)
        if self.decimal is None:
            vc = self.layout.value_col
            cols = [chunk.columns[vc]] if vc is not None else \
                [chunk.columns[c] for c in self.layout.signal_cols.values()]
            self.decimal = self.tagmap.source.decimal or detect_decimal(cols)
            self.acc.decimal = self.decimal
        k = len(self.signals) if self.layout.kind == "wide" else 1
        self.acc.rows_read += len(chunk) + n_inv
        self.acc.values_read += (len(chunk) + n_inv) * k
        for reason in ("wrong_field_count", "truncated_last_line"):
            sel = np.asarray([r == reason for r in chunk.invalid_reason], dtype=bool)
            if n_inv and sel.any():
                self._reject(reason, chunk.invalid_line[sel], per_value=k)
                if self.layout.kind == "wide":
                    for s in range(len(self.signals)):
                        self.acc.signals[self.signals[s]].rows += int(sel.sum())
                        self._sig_reject(s, reason, int(sel.sum()))
        if len(chunk) == 0:
            return
        if self.layout.kind == "long":
            self._feed_long(chunk)
        else:
            self._feed_wide(chunk)

    def _feed_long(self, chunk: Chunk) -> None:
        lay = self.layout
        assert lay.tag_col is not None and lay.value_col is not None
        n = len(chunk)
        lines = chunk.line
        tag_arr = chunk.columns[lay.tag_col]
        if not (pa.types.is_string(tag_arr.type) or pa.types.is_large_string(tag_arr.type)):
            tag_arr = pc.cast(tag_arr.cast(tag_arr.type.value_type) if pa.types.is_dictionary(
                tag_arr.type) else tag_arr, pa.string())
        tag_arr = pc.utf8_trim(text_no_nulls(tag_arr), characters=STRIP)
        enc = pc.dictionary_encode(tag_arr)
        dict_tags = [str(x) for x in enc.dictionary.to_pylist()]
        lut = np.array([self.tag_index.get(tg, self.tag_index_ci.get(tg.lower(), -1))
                        for tg in dict_tags] or [-1], dtype=np.int64)
        tag_idx = np.asarray(enc.indices, dtype=np.int64)
        sig = lut[tag_idx]
        time_arr = chunk.columns[lay.time_col]
        val_arr = chunk.columns[lay.value_col]
        st_arr = chunk.columns[lay.status_col] if lay.status_col else None
        blank = _empty(tag_arr)
        if blank.any():  # rare: look at the other fields only then
            blank &= _empty(time_arr) & _empty(val_arr)
            if st_arr is not None:
                blank &= _empty(st_arr)
        reason = np.zeros(n, dtype=np.int8)  # 0 pending
        reason[blank] = 1
        unm = (sig < 0) & ~blank
        reason[unm] = 2
        if unm.any():
            counts = np.bincount(tag_idx[unm], minlength=len(dict_tags))
            for j in np.flatnonzero(counts).tolist():
                name = dict_tags[j]
                if name in self.acc.unmapped_tags or len(self.acc.unmapped_tags) < \
                        MAX_UNMAPPED_TAGS:
                    self.acc.unmapped_tags[name] = self.acc.unmapped_tags.get(name, 0) + \
                        int(counts[j])
        mapped = np.flatnonzero(reason == 0)
        if len(mapped):
            whole = len(mapped) == n
            t_sub, code = self._times(time_arr if whole else take(time_arr, mapped),
                                      sig[mapped], lines[mapped])
            vals = parse_values(val_arr if whole else take(val_arr, mapped),
                                self.decimal or ".")
            st_sub = None if st_arr is None else st_arr if whole else take(st_arr, mapped)
            sts = parse_statuses(st_sub, len(mapped))
            r = np.zeros(len(mapped), dtype=np.int8)
            r[code == 1] = 3
            r[(r == 0) & (code == 2)] = 4
            r[(r == 0) & (vals.kind == V_EMPTY)] = 5
            r[(r == 0) & (vals.kind == V_NONFINITE)] = 6
            reason[mapped] = r
            s_sub = sig[mapped]
            for s in range(len(self.signals)):
                mine = s_sub == s
                cnt = int(np.count_nonzero(mine))
                if not cnt:
                    continue
                self.acc.signals[self.signals[s]].rows += cnt
                for code_r, name in ((3, "bad_timestamp"), (4, "nonexistent_local_time"),
                                     (5, "empty_value"), (6, "non_finite")):
                    self._sig_reject(s, name, int(np.count_nonzero(mine & (r == code_r))))
                ok = np.flatnonzero(mine & (r == 0))
                self.acc.note("unknown_status", int(np.count_nonzero(~sts.known[ok])))
                self._records(s, t_sub, lines[mapped], vals.raw, vals.kind, vals.texts, ok,
                              sts.quality, sts.index, sts.text)
        for code_r, name in ((1, "blank_row"), (2, "unmapped_tag"), (3, "bad_timestamp"),
                             (4, "nonexistent_local_time"), (5, "empty_value"),
                             (6, "non_finite")):
            self._reject(name, lines[reason == code_r])

    def _feed_wide(self, chunk: Chunk) -> None:
        lay = self.layout
        n = len(chunk)
        k = len(self.signals)
        lines = chunk.line
        time_arr = chunk.columns[lay.time_col]
        cells = [chunk.columns[lay.signal_cols[s]] for s in self.signals]
        blank = _empty(time_arr)
        for c in cells:
            if not blank.any():
                break
            blank &= _empty(c)
        t, code = self._times(time_arr, np.zeros(n, dtype=np.int64), lines)
        row_reason = np.zeros(n, dtype=np.int8)
        row_reason[blank] = 1
        row_reason[(row_reason == 0) & (code == 1)] = 3
        row_reason[(row_reason == 0) & (code == 2)] = 4
        ok_row = row_reason == 0
        n_ok = np.zeros(n, dtype=np.int64)
        row_names = {1: "blank_row", 3: "bad_timestamp", 4: "nonexistent_local_time"}
        parsed = []
        for s, signame in enumerate(self.signals):
            sc = self.acc.signals[signame]
            sc.rows += n
            for code_r, name in row_names.items():
                self._sig_reject(s, name, int(np.count_nonzero(row_reason == code_r)))
            vals = parse_values(cells[s], self.decimal or ".")
            st_col = lay.status_cols.get(signame)
            sts = parse_statuses(chunk.columns[st_col] if st_col else None, n)
            empty = ok_row & (vals.kind == V_EMPTY)
            nonfin = ok_row & (vals.kind == V_NONFINITE)
            self.acc.reject_values("empty_value", int(np.count_nonzero(empty)))
            self.acc.reject_values("non_finite", int(np.count_nonzero(nonfin)))
            self._sig_reject(s, "empty_value", int(np.count_nonzero(empty)))
            self._sig_reject(s, "non_finite", int(np.count_nonzero(nonfin)))
            good = ok_row & ((vals.kind == V_NUMBER) | (vals.kind == V_TEXT))
            n_ok += good
            self.acc.note("unknown_status", int(np.count_nonzero(good & ~sts.known)))
            parsed.append((vals, sts, good))
        nval = np.minimum(n_ok, 255).astype(np.uint8)  # values of each line that go on
        for s, (vals, sts, good) in enumerate(parsed):
            self._records(s, t, lines, vals.raw, vals.kind, vals.texts, np.flatnonzero(good),
                          sts.quality, sts.index, sts.text, nval)
        for code_r, name in row_names.items():
            self._reject(name, lines[row_reason == code_r], per_value=k)
        none = ok_row & (n_ok == 0)
        nl = lines[none]
        if len(nl):
            self.acc.reject("no_usable_value", len(nl))
            self.acc.example("no_usable_value", nl[:5].tolist())
        keep = np.flatnonzero(ok_row & (n_ok > 0))
        if len(keep) and self.rows is not None:
            rows = np.zeros(len(keep), dtype=ROW)
            rows["t"] = t[keep]
            rows["line"] = lines[keep]
            self.rows.append(rows)

    def finish(self) -> None:
        for st in self.streams:
            st.finish()
        if self.rows is not None:
            self.rows.finish()
            self.acc.note("out_of_order", self.rows.out_of_order)
        else:
            self.acc.note("out_of_order", sum(st.out_of_order for st in self.streams))

    def close(self) -> None:
        for st in self.streams:
            st.close()
        if self.rows is not None:
            self.rows.close()


def _unit(m: SignalMap) -> Any:
    u = lookup(m.unit)
    assert u is not None  # the tag map checked it
    return u
