"""Historian files as a stream of column chunks: sniffing, layout, CSV and Parquet reading.

What a file is, decided from its first bytes and header: Parquet (``PAR1``), MCAP (refused:
the replay service reads MCAP itself), gzip (read through), zip (refused), UTF-8 text (BOM
skipped; bytes that are not UTF-8 replaced) or UTF-16 text with a BOM; anything else with NUL
or control bytes is binary and refused.

CSV: the header is the first non-blank line (after an Excel ``sep=;`` line); the delimiter
(``,`` ``;`` tab ``|``) is the one that splits the header and the next lines into the same
number of fields. Quotes are
stripped from fields but do not protect delimiters or newlines: each physical line is one
row (historian exports never need more, and this keeps every line accounted for). Lines with
the wrong number of fields are rejected (``wrong_field_count``; the last line of a file that
does not end in a newline, ``truncated_last_line``).

Layout: *long* has a tag, a timestamp and a value column (names below, any case) and
optionally a status/quality column; *wide* has a timestamp column and one column per tag,
optionally ``<tag> Status``/``<tag>.Quality``... columns.

Chunks are read ``block_bytes`` at a time (CSV, via ``pyarrow.csv.read_csv`` on each block) or
one Parquet batch at a time, so memory does not depend on the file's length.
"""

from __future__ import annotations

import codecs
import difflib
import gzip
import io
import os
import re
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np
import pyarrow as pa
import pyarrow.csv as pcsv
import pyarrow.parquet as pq
from numpy.typing import NDArray

from pipeline.errors import InputError
from pipeline.historian.types import TagMap

TIME_NAMES = ("timestamp", "datetime", "date time", "time stamp", "time", "date", "ts",
              "local time", "localtime", "utc time", "time utc")
TAG_NAMES = ("tag", "tagname", "tag name", "name", "point", "pointname", "point name", "item",
             "itemid", "item id", "signal")
VALUE_NAMES = ("value", "val", "pv", "reading")
STATUS_NAMES = ("status", "quality", "dataquality", "data quality", "questionable", "flags",
                "q", "qualitystatus")
STATUS_SUFFIXES = (" status", ".status", "_status", " quality", ".quality", "_quality",
                   " q", ".q")
DELIMITERS = (",", ";", "\t", "|")
MAGIC_PARQUET = b"PAR1"
MAGIC_MCAP = b"\x89MCAP"
MAGIC_GZIP = b"\x1f\x8b"
MAGIC_ZIP = b"PK\x03\x04"
HEAD_BYTES = 1 << 16
_NON_TEXT = re.compile("[\x00-\x08\x0b\x0c\x0e-\x1f\ufffd]")


def _norm(name: str) -> str:
    return re.sub(r"[\s_]+", " ", name.strip().strip("\"'").strip().lower())


@dataclass
class Layout:
    """Which columns mean what, decided from the header (or the Parquet schema)."""

    kind: str  # "long" | "wide"
    container: str  # "csv" | "parquet"
    columns: list[str]  # every column name, in file order
    time_col: str
    tag_col: str | None = None  # long
    value_col: str | None = None  # long
    status_col: str | None = None  # long
    signal_cols: dict[str, str] = field(default_factory=dict)  # wide: signal -> column
    status_cols: dict[str, str] = field(default_factory=dict)  # wide: signal -> status column
    missing_optional: list[str] = field(default_factory=list)  # optional signals absent
    ignored: list[str] = field(default_factory=list)  # columns not read

    @property
    def needed(self) -> list[str]:
        cols = [self.time_col]
        if self.kind == "long":
            cols += [c for c in (self.tag_col, self.value_col, self.status_col) if c]
        else:
            cols += list(self.signal_cols.values()) + list(self.status_cols.values())
        return list(dict.fromkeys(cols))


@dataclass
class Chunk:
    """Rows of one block: the needed columns of the rows that split into the right fields."""

    columns: dict[str, Any]  # column name -> pyarrow array (one entry per valid row)
    line: NDArray[np.int64]  # (n,) 1-based line (CSV) or row (Parquet) of each valid row
    invalid_line: NDArray[np.int64]  # lines rejected before parsing
    invalid_reason: list[str]  # their reasons
    bytes_done: int  # input bytes consumed so far (progress)

    def __len__(self) -> int:
        return len(self.line)


def _find(columns: list[str], names: tuple[str, ...]) -> str | None:
    normed = [_norm(c) for c in columns]
    for want in names:
        for c, n in zip(columns, normed, strict=True):
            if n == want:
                return c
    return None


def _match_column(columns: list[str], name: str) -> str | None:
    if name in columns:
        return name
    low = name.strip().lower()
    for c in columns:
        if c.strip().strip("\"'").strip().lower() == low:
            return c
    return None


def resolve_layout(columns: list[str], tagmap: TagMap, container: str, file: str) -> Layout:
    """Decide long or wide and the role of each column; raise InputError when neither fits."""
    fmt = tagmap.source.format
    if tagmap.source.timestamp_column is not None:
        time_col = _match_column(columns, tagmap.source.timestamp_column)
        if time_col is None:
            raise InputError(f"timestamp column {tagmap.source.timestamp_column!r} (tag map "
                             f"[source] timestamp_column) is not in the header: "
                             f"{_show(columns)}", file=file, line=1 if container == "csv" else None)
    else:
        time_col = _find(columns, TIME_NAMES)
    tag_col = _find(columns, TAG_NAMES)
    value_col = _find(columns, VALUE_NAMES)
    status_col = _find(columns, STATUS_NAMES)
    by_tag = {m.tag: m for m in tagmap.signals.values()}
    wide_cols = {m.signal: c for m in tagmap.signals.values()
                 if (c := _match_column(columns, m.tag)) is not None}
    long_ok = time_col is not None and tag_col is not None and value_col is not None
    wide_ok = time_col is not None and bool(wide_cols)
    line = 1 if container == "csv" else None
    if fmt == "long" and not long_ok:
        raise InputError(f"not a long export: need tag, timestamp and value columns (e.g. Tag, "
                         f"Timestamp, Value), the header has {_show(columns)}", file=file,
                         line=line)
    if fmt == "wide" and time_col is None:
        raise InputError(f"not a wide export: no timestamp column (e.g. Timestamp, Date; or set "
                         f"[source] timestamp_column), the header has {_show(columns)}",
                         file=file, line=line)
    kind = fmt if fmt in ("long", "wide") else ("long" if long_ok else "wide" if wide_ok else None)
    if kind is None:
        raise InputError(
            f"cannot tell the layout: the header has {_show(columns)}; expected a long export "
            f"(Tag, Timestamp, Value[, Status]) or a wide one (a timestamp column and the tag "
            f"map's tags as columns, e.g. {next(iter(by_tag))!r})", file=file, line=line)
    assert time_col is not None
    if kind == "long":
        used = {time_col, tag_col, value_col, status_col}
        return Layout("long", container, columns, time_col, tag_col, value_col, status_col,
                      ignored=[c for c in columns if c not in used])
    signal_cols: dict[str, str] = {}
    status_cols: dict[str, str] = {}
    missing_optional: list[str] = []
    for m in tagmap.signals.values():
        col = wide_cols.get(m.signal)
        if col is None:
            if m.optional:
                missing_optional.append(m.signal)
                continue
            close = difflib.get_close_matches(m.tag, columns, n=1, cutoff=0.6)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise InputError(f"signal {m.signal}: its tag {m.tag!r} is not a column of the "
                             f"file{hint}", file=file, line=line, tag=m.tag)
        signal_cols[m.signal] = col
        if m.status_column is not None:
            sc = _match_column(columns, m.status_column)
            if sc is None:
                raise InputError(f"signal {m.signal}: status column {m.status_column!r} is not "
                                 f"in the header", file=file, line=line, tag=m.tag)
            status_cols[m.signal] = sc
        else:
            for suffix in STATUS_SUFFIXES:
                sc = _match_column(columns, col + suffix)
                if sc is not None:
                    status_cols[m.signal] = sc
                    break
    used = {time_col, *signal_cols.values(), *status_cols.values()}
    return Layout("wide", container, columns, time_col, signal_cols=signal_cols,
                  status_cols=status_cols, missing_optional=missing_optional,
                  ignored=[c for c in columns if c not in used])


def _show(columns: list[str], n: int = 8) -> str:
    shown = ", ".join(repr(c) for c in columns[:n])
    more = f" and {len(columns) - n} more" if len(columns) > n else ""
    return f"{len(columns)} column{'s' if len(columns) != 1 else ''} ({shown}{more})"


# ---------------------------------------------------------------- sniffing


@dataclass
class Sniffed:
    container: str  # "csv" | "parquet"
    compression: str | None  # "gzip" | None
    encoding: str  # "utf-8" | "utf-16"
    bom: int  # bytes of BOM to skip (utf-8)


def sniff(path: str) -> Sniffed:
    """Look at the first bytes; refuse what cannot be a historian export."""
    with open(path, "rb") as f:
        head = f.read(HEAD_BYTES)
    if not head:
        raise InputError("empty file", file=path)
    if head.startswith(MAGIC_PARQUET):
        return Sniffed("parquet", None, "utf-8", 0)
    if head.startswith(MAGIC_MCAP):
        raise InputError("an MCAP recording: replay it with `hrsg replay` (the historian reader "
                         "reads CSV and Parquet exports)", file=path)
    if head.startswith(MAGIC_ZIP):
        raise InputError("a zip archive: extract the export first", file=path)
    compression = None
    if head.startswith(MAGIC_GZIP):
        compression = "gzip"
        try:
            with gzip.open(path, "rb") as g:
                head = g.read(HEAD_BYTES)
        except (OSError, EOFError) as exc:
            raise InputError(f"not a readable gzip file ({exc})", file=path) from None
        if not head:
            raise InputError("empty file (after gzip decompression)", file=path)
    if head.startswith((codecs.BOM_UTF16_LE, codecs.BOM_UTF16_BE)):
        return Sniffed("csv", compression, "utf-16", 0)
    bom = 3 if head.startswith(codecs.BOM_UTF8) else 0
    body = head[bom:]
    text = body.decode("utf-8", errors="replace")
    if len(body) == HEAD_BYTES - bom:
        text = text[:-4]  # a multi-byte character may be cut at the end of the head
    bad = [m.start() for m in _NON_TEXT.finditer(text)]
    # A stray control byte in a text export is a bad row, not a binary file.
    if len(bad) > max(8, len(text) // 100):
        raise InputError(f"binary data ({len(bad)} non-text bytes in the first {len(body)}, "
                         f"the first at byte {bad[0] + bom}), not a CSV or Parquet export",
                         file=path)
    return Sniffed("csv", compression, "utf-8", bom)


class _TextBytes:
    """The file's text as UTF-8 bytes, decompressed and transcoded as needed."""

    def __init__(self, path: str, sn: Sniffed) -> None:
        self._raw: IO[bytes] = open(path, "rb")  # noqa: SIM115 - closed in close()
        self._size = os.fstat(self._raw.fileno()).st_size
        src: IO[bytes] = self._raw
        if sn.compression == "gzip":
            src = gzip.GzipFile(fileobj=self._raw, mode="rb")  # type: ignore[assignment]
        self._src = src
        self._decoder = codecs.getincrementaldecoder("utf-16")() if sn.encoding == "utf-16" \
            else None
        if sn.bom:
            src.read(sn.bom)

    @property
    def size(self) -> int:
        return self._size

    def tell(self) -> int:
        return self._raw.tell()

    def read(self, n: int) -> bytes:
        data = self._src.read(n)
        if self._decoder is not None:
            return self._decoder.decode(data, final=not data).encode("utf-8")
        return data

    def close(self) -> None:
        if self._src is not self._raw:
            self._src.close()
        self._raw.close()


def _clean_utf8(block: bytes) -> bytes:
    try:
        block.decode("utf-8")
        return block
    except UnicodeDecodeError:
        return block.decode("utf-8", errors="replace").encode("utf-8")


def _split_fields(line: str, delim: str) -> list[str]:
    return [f.strip().strip("\"'").strip() for f in line.split(delim)]


def detect_delimiter(lines: list[str]) -> str | None:
    """The delimiter that splits the header into most fields, consistently in the next lines."""
    header, rest = lines[0], [ln for ln in lines[1:] if ln.strip()]
    best: tuple[int, int, str] | None = None
    for i, d in enumerate(DELIMITERS):
        n = header.count(d)
        if n == 0:
            continue
        agree = sum(1 for ln in rest if ln.count(d) == n)
        score = (agree * 2 >= len(rest), n)
        key = (int(score[0]), score[1], DELIMITERS[i])
        if best is None or key[:2] > best[:2]:
            best = key
    return best[2] if best else None


@dataclass
class CsvHeader:
    columns: list[str]
    delimiter: str
    header_line: int  # 1-based line of the header
    sample: list[str]  # a few data lines after the header
    newline: bytes


class CsvSource:
    """Reads a CSV export block by block (``block_bytes``), with line numbers."""

    def __init__(self, path: str, sn: Sniffed, delimiter: str | None,
                 block_bytes: int = 8 << 20, header_line: int | None = None) -> None:
        self.path = path
        self.sniffed = sn
        self.block_bytes = max(block_bytes, 1 << 10)
        self.threads = True  # let pyarrow parse big blocks on several cores
        self._stream = _TextBytes(path, sn)
        self._head = b""
        self.preamble_lines = 0
        self.header = self._read_header(delimiter, header_line)

    def _read_header(self, delimiter: str | None, header_line: int | None) -> CsvHeader:
        buf = b""
        need = 60 + (header_line or 0)
        while True:
            more = self._stream.read(HEAD_BYTES)
            buf += more
            if not more or buf.count(b"\n") > need or len(buf) > 4 * HEAD_BYTES + need * 256:
                break
        newline = b"\n" if b"\n" in buf or b"\r" not in buf else b"\r"
        # The head's lines with their end offsets in bytes.
        lines: list[tuple[str, int]] = []
        pos = 0
        while pos < len(buf):
            end = buf.find(newline, pos)
            stop = len(buf) if end < 0 else end + 1
            lines.append((_clean_utf8(buf[pos:stop]).decode("utf-8").rstrip("\r\n"), stop))
            pos = stop
        for i, (text, _) in enumerate(lines):  # Excel's "sep=;" line names the delimiter
            m = re.fullmatch(r"\s*\"?sep=(.)\"?\s*", text)
            if m and delimiter is None:
                delimiter = m.group(1)
                lines[i] = ("", lines[i][1])
            if m or text.strip():
                break
        if header_line is not None:
            if header_line > len(lines):
                raise InputError(f"[source] header_line = {header_line}, but the file has "
                                 f"{len(lines)} lines", file=self.path)
            idx = header_line - 1
            if not lines[idx][0].strip():
                raise InputError(f"[source] header_line = {header_line} is a blank line",
                                 file=self.path, line=header_line)
        else:
            idx = self._find_header(lines, delimiter)
        header_text, stop = lines[idx]
        line_no = idx + 1
        self.preamble_lines = idx  # lines before the header (blank, preamble): not rows
        self._head = buf[stop:]
        sample = [ln for ln, _ in lines[idx + 1:idx + 51] if ln.strip()]
        if delimiter is None:
            delimiter = detect_delimiter([header_text, *sample])
            if delimiter is None:
                raise InputError(
                    f"cannot find the delimiter: the header line {header_text[:80]!r} has none "
                    f"of , ; tab | (a preamble before the header? set [source] header_line)",
                    file=self.path, line=line_no)
        cols = _split_fields(header_text, delimiter)
        if len(cols) < 2:
            other = detect_delimiter([header_text, *sample])
            hint = f"; the file looks {_name(other)}-delimited" if other else ""
            raise InputError(f"the header has one column with delimiter {_name(delimiter)}"
                             f"{hint} (tag map [source] delimiter, or header_line for a "
                             f"preamble)", file=self.path, line=line_no)
        columns: list[str] = []
        for i, c in enumerate(cols):
            c = c.lstrip("\ufeff") or f"column_{i + 1}"  # a blank header cell: column_N
            while c in columns:
                c += "_dup"
            columns.append(c)
        return CsvHeader(columns, delimiter, line_no, sample, newline)

    def _find_header(self, lines: list[tuple[str, int]], delimiter: str | None) -> int:
        """Index of the header: the first non-blank line, unless it cannot be one (a single
        field: the first line of a DCS export's ``PROCESSDATA`` preamble); then the first
        line with as many fields as most lines after it, and the line after it too."""
        nonblank = [i for i, (t, _) in enumerate(lines) if t.strip()]
        if not nonblank:
            raise InputError("no header line (the file holds only blank lines)", file=self.path)
        first = nonblank[0]
        rest = [lines[i][0] for i in nonblank[1:]]
        d = delimiter or (detect_delimiter(rest[-30:]) if len(rest) > 1 else None)
        if d is None or len(_split_fields(lines[first][0], d)) >= 2:
            return first
        counts = [len(_split_fields(lines[i][0], d)) for i in nonblank]
        later = counts[1:]
        data_count = max(set(later), key=later.count)
        if data_count < 2 or 2 * later.count(data_count) < len(later):
            return first
        for k, i in enumerate(nonblank[:-1]):
            if counts[k] == data_count and counts[k + 1] == data_count:
                return i
        return first

    @property
    def size(self) -> int:
        return self._stream.size

    def chunks(self, needed: list[str]) -> Iterator[Chunk]:
        names = self.header.columns
        delim = self.header.delimiter
        nl = self.header.newline
        next_line = self.header.header_line + 1
        pending = self._head
        self._head = b""
        eof = False
        while True:
            while not eof and len(pending) < self.block_bytes:
                more = self._stream.read(self.block_bytes)
                if more:
                    pending += more
                else:
                    eof = True
            if not pending:
                return
            if eof and len(pending) <= self.block_bytes:
                block, pending = pending, b""
            else:
                cut = pending.rfind(nl, 0, self.block_bytes)
                if cut < 0:  # one line longer than the block
                    cut = pending.find(nl, self.block_bytes)
                if cut < 0:
                    if eof:
                        block, pending = pending, b""
                    else:  # read on until the line ends
                        more = self._stream.read(self.block_bytes)
                        if more:
                            pending += more
                        else:
                            eof = True
                        continue
                else:
                    block, pending = pending[: cut + 1], pending[cut + 1:]
            last = eof and not pending
            chunk, total = self._parse_block(
                _clean_utf8(block), names, delim, needed, next_line,
                last_unterminated=last and not block.endswith((b"\n", b"\r")))
            next_line += total
            yield chunk
            if last:
                return

    def _parse_block(self, block: bytes, names: list[str], delim: str, needed: list[str],
                     first_line: int, last_unterminated: bool) -> tuple[Chunk, int]:
        return parse_csv_block(block, names, delim, needed, first_line,
                               last_unterminated=last_unterminated,
                               threads=self.threads and len(block) > (2 << 20),
                               offset=self._stream.tell())

    def close(self) -> None:
        self._stream.close()


def parse_csv_block(block: bytes, names: list[str], delim: str, needed: list[str],
                    first_line: int, *, last_unterminated: bool = False, threads: bool = False,
                    offset: int = 0) -> tuple[Chunk, int]:
    """Whole lines of a CSV (``block``, UTF-8) -> (a :class:`Chunk` of the ``needed``
    columns, the number of lines): one physical line is one row, no quoting, a line with
    the wrong number of fields rejected (``wrong_field_count``; ``truncated_last_line`` for
    an unterminated last line of the file). ``first_line``: the 1-based number of the
    block's first line; ``offset``: the byte offset after the block (progress). The
    reader's rule for every block of a file, and the live tail's for what a file grew by.
    """
    bad: list[int] = []
    unnumbered: list[int] = []

    def on_invalid(row: Any) -> str:
        if row.number is None:
            unnumbered.append(1)
        else:
            bad.append(int(row.number))
        return "skip"

    def parse(threads: bool) -> Any:
        return pcsv.read_csv(
            io.BytesIO(block),
            read_options=pcsv.ReadOptions(
                use_threads=threads, column_names=names,
                block_size=(1 << 20) if threads else max(len(block) + 1, 1 << 16)),
            parse_options=pcsv.ParseOptions(delimiter=delim, quote_char=False,
                                            escape_char=False, newlines_in_values=False,
                                            ignore_empty_lines=False,
                                            invalid_row_handler=on_invalid),
            convert_options=pcsv.ConvertOptions(
                include_columns=needed, column_types={c: pa.string() for c in needed},
                strings_can_be_null=False, quoted_strings_can_be_null=False,
                null_values=[], check_utf8=False),
        )

    try:
        # Threaded first; pyarrow numbers invalid rows only when single-threaded, so a
        # block with invalid rows is parsed again without threads.
        table = parse(threads=threads)
        if unnumbered:
            bad, unnumbered = [], []
            table = parse(threads=False)
            if unnumbered:
                raise ValueError("invalid row without a number")
        columns = {c: table.column(c).combine_chunks() for c in needed}
        n_valid = table.num_rows
    except (pa.ArrowInvalid, ValueError, UnicodeDecodeError):
        columns, n_valid, bad = _parse_block_slow(block, names, delim, needed)
    total = n_valid + len(bad)
    bad_rel = np.asarray(sorted(bad), dtype=np.int64)  # 1-based within the block
    is_good = np.ones(total, dtype=bool)
    if len(bad_rel):
        is_good[bad_rel - 1] = False
    lines = np.flatnonzero(is_good).astype(np.int64) + first_line
    invalid = bad_rel - 1 + first_line
    reasons = ["wrong_field_count"] * len(invalid)
    if last_unterminated and len(bad_rel) and bad_rel[-1] == total:
        reasons[-1] = "truncated_last_line"
    return Chunk(columns, lines, invalid, reasons, offset), total


def _parse_block_slow(block: bytes, names: list[str], delim: str,
                      needed: list[str]) -> tuple[dict[str, Any], int, list[int]]:
    """Pure-Python split with the same rules, for blocks pyarrow refuses."""
    text = block.decode("utf-8", errors="replace")
    rows = re.split(r"\r\n|\n|\r", text)
    if rows and rows[-1] == "":
        rows.pop()
    idx = [names.index(c) for c in needed]
    cols: list[list[str]] = [[] for _ in needed]
    bad: list[int] = []
    for i, row in enumerate(rows, start=1):
        fields = row.split(delim)
        if row == "":
            fields = [""] * len(names)
        if len(fields) != len(names):
            bad.append(i)
            continue
        for j, k in enumerate(idx):
            cols[j].append(fields[k])
    return ({c: pa.array(v, type=pa.string()) for c, v in zip(needed, cols, strict=True)},
            len(rows) - len(bad), bad)


def _name(d: str | None) -> str:
    return {"\t": "tab", None: "?"}.get(d, repr(d))


class ParquetSource:
    """Reads a Parquet export one record batch at a time."""

    def __init__(self, path: str, batch_rows: int = 1 << 18) -> None:
        self.path = path
        try:
            self._pf = pq.ParquetFile(path)
        except (pa.ArrowInvalid, OSError) as exc:
            raise InputError(f"not a readable Parquet file ({exc})", file=path) from None
        self.columns = [str(n) for n in self._pf.schema_arrow.names]
        self.rows = int(self._pf.metadata.num_rows)
        self.size = Path(path).stat().st_size
        self.batch_rows = batch_rows

    def chunks(self, needed: list[str]) -> Iterator[Chunk]:
        done = 0
        try:
            for rb in self._pf.iter_batches(batch_size=self.batch_rows, columns=needed):
                n = rb.num_rows
                cols = {c: rb.column(c) for c in needed}
                lines = np.arange(done + 1, done + n + 1, dtype=np.int64)
                done += n
                frac = done / self.rows if self.rows else 1.0
                yield Chunk(cols, lines, np.zeros(0, dtype=np.int64), [], int(self.size * frac))
        except (pa.ArrowInvalid, OSError) as exc:
            raise InputError(f"Parquet file unreadable after row {done} ({exc})",
                             file=self.path) from None

    def close(self) -> None:
        self._pf.close()
