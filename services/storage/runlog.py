"""Read a recorded run (MCAP) into per-stream tables for the analysis (pipeline.report).

Layout read (the recorder's): one channel per key expression (topic = key, e.g.
``hrsg/u1/sample``), schema name = message type (``schemas.STREAM_SCHEMAS``), JSON
messages (msgspec encoding of ``pipeline.messages``), ``log_time = t_ns``, a metadata
record ``hrsg.run`` (``services.stages.recorder.run_metadata``) and the audit manifest
``RUN.mcap.manifest.json`` beside the file.

The file is read front to back, record by record, so a run whose recorder died (no
summary, no footer, a torn last chunk) still yields what was written before the damage.
By default damage is an :class:`~pipeline.errors.InputError` (one line, exit 2 at the CLI);
with ``salvage=True`` the readable part is returned and the damage is listed in
``RunData.warnings``. A message that does not decode is counted as rejected and skipped,
never fatal. Nothing here raises anything but ``InputError`` on a bad file.
"""

from __future__ import annotations

import hashlib
import io
import itertools
import json
import logging
import operator
import struct
import zlib
from collections.abc import Callable, Collection, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import lz4.frame
import msgspec
import pandas as pd
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, Footer, Metadata, Schema

import schemas
from pipeline import messages
from pipeline.errors import InputError
from pipeline.report.run import RunData, TopicSummary

log = logging.getLogger(__name__)

# Streams ``hrsg analyze`` needs (raw and health are left out: large, not scored).
ANALYSIS_STREAMS: frozenset[str] = frozenset(
    {"sample", "command", "leak", "estimate", "gains", "event"}
)
_TYPES: dict[str, type[Any]] = {t.__name__: t for t in messages.MESSAGE_TYPES}
# Errors the mcap reader and the decompressors raise on damaged bytes.
_DAMAGE = (McapError, struct.error, ValueError, EOFError, zstandard.ZstdError, RuntimeError,
           UnicodeDecodeError, OverflowError, KeyError, IndexError, zlib.error, MemoryError)


def split_topic(topic: str) -> tuple[str | None, str]:
    """``hrsg/u1/health/estimator`` -> ``("u1", "health/estimator")``; others -> (None, topic)."""
    parts = topic.split("/")
    if len(parts) >= 3 and parts[0] == "hrsg":
        return parts[1], "/".join(parts[2:])
    return None, topic


_U64 = struct.Struct("<Q")
_HEAD = struct.Struct("<BQ")  # record opcode, length
MAGIC = b"\x89MCAP0\r\n"
_MSG = struct.Struct("<HIQQ")  # message record: channel_id, sequence, log_time, publish_time
_BATCH = 8192  # decoded messages turned into columns at a time


def _dict_columns(prefix: str, col: list[Any], out: dict[str, list[Any]]) -> None:
    """Column ``col`` into ``out``; a column of dicts becomes one column per key
    (``prefix.key``), recursively. Mixed dict / non-dict columns stay as they are."""
    if not any(type(v) is dict for v in col):
        out[prefix] = col
        return
    if any(v is not None and type(v) is not dict for v in col):
        out[prefix] = col
        return
    keys = dict.fromkeys(itertools.chain.from_iterable(v for v in col if v is not None))
    for k in keys:
        sub = [None if v is None else v.get(k) for v in col]
        _dict_columns(f"{prefix}.{k}" if prefix else str(k), sub, out)


def _may_hold_dict(t: Any) -> bool:
    mi = msgspec.inspect
    if isinstance(t, mi.AnyType | mi.DictType | mi.StructType | mi.TypedDictType):
        return True
    if isinstance(t, mi.UnionType):
        return any(_may_hold_dict(x) for x in t.types)
    return False


def _field_kinds(typ: type[Any]) -> list[tuple[str, str]]:
    """Per struct field: "scalar" (no dict), "flat" (a dict of scalars: one column per
    key) or "any" (may nest: flattened recursively, every value checked)."""
    out = []
    for f in msgspec.inspect.type_info(typ).fields:  # type: ignore[attr-defined]
        t = f.type
        if isinstance(t, msgspec.inspect.DictType):
            out.append((f.name, "any" if _may_hold_dict(t.value_type) else "flat"))
        else:
            out.append((f.name, "any" if _may_hold_dict(t) else "scalar"))
    return out


class _Topic:
    """One channel: counts, and the decoded messages as growing columns."""

    def __init__(self, topic: str, schema: str, decode: bool) -> None:
        self.topic = topic
        self.schema = schema
        self.decode = decode  # decode into a table, or only count
        self.seen = 0  # messages of this channel in the file
        self.rejected = 0  # messages that did not decode
        self.first: int | None = None
        self.last: int | None = None
        name = schema or schemas.STREAM_SCHEMAS.get(split_topic(topic)[1].split("/")[0], "")
        self.typ: type[Any] | None = _TYPES.get(name)
        self._kinds = _field_kinds(self.typ) if self.typ is not None else []
        self._dec: msgspec.json.Decoder[Any] = (
            msgspec.json.Decoder(self.typ) if self.typ is not None else msgspec.json.Decoder()
        )
        self._pending: list[Any] = []
        self._pending_t: list[int] = []
        self.parts: list[pd.DataFrame] = []  # decoded batches
        self.rows = 0

    def add(self, log_time: int, payload: bytes) -> None:
        self.seen += 1
        self.first = log_time if self.first is None else min(self.first, log_time)
        self.last = log_time if self.last is None else max(self.last, log_time)
        if not self.decode:
            return
        try:
            obj = self._dec.decode(payload)
        except (msgspec.DecodeError, msgspec.ValidationError, UnicodeDecodeError):
            self.rejected += 1
            return
        if self.typ is None and not isinstance(obj, dict):
            self.rejected += 1
            return
        self._pending.append(obj)
        self._pending_t.append(log_time)
        if len(self._pending) >= _BATCH:
            self.flush()

    def flush(self) -> None:
        objs, self._pending = self._pending, []
        times, self._pending_t = self._pending_t, []
        if not objs:
            return
        batch: dict[str, list[Any]] = {}
        if self.typ is not None:
            for f, kind in self._kinds:
                col = list(map(operator.attrgetter(f), objs))
                if kind == "scalar":
                    batch[f] = col
                elif kind == "flat":  # dict of scalars: one column per key, None if absent
                    for k in dict.fromkeys(itertools.chain.from_iterable(col)):
                        batch[f"{f}.{k}"] = [d.get(k) for d in col]
                else:
                    _dict_columns(f, col, batch)
        else:
            _dict_columns("", objs, batch)
        batch["log_time_ns"] = times
        self.parts.append(pd.DataFrame(batch))  # numpy-backed: 8 bytes a number, not 32
        self.rows += len(objs)

    def table(self) -> pd.DataFrame:
        """All decoded messages, one row each, in file order."""
        self.flush()
        if not self.parts:
            return pd.DataFrame()
        if len(self.parts) == 1:
            return self.parts[0]
        # A key missing from a batch is NaN there; object columns that are all numbers
        # and None (a signal absent for a whole batch) become numeric again.
        df = pd.concat(self.parts, ignore_index=True, sort=False).infer_objects()
        self.parts = [df]
        return df


@dataclass
class _Scan:
    topics: dict[int, _Topic] = field(default_factory=dict)  # channel id -> topic
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    damage: str | None = None  # first damage found, as a reason
    footer: bool = False
    messages: int = 0


def _chunk_records(chunk: Chunk) -> list[Any]:
    """A chunk's records: Schema/Channel objects and ``(channel_id, log_time, payload)``.

    Faster than ``mcap.stream_reader.breakup_chunk`` (struct on the decompressed bytes
    instead of a stream object per field), and checks sizes, bounds and the CRC.
    """
    if len(chunk.data) and chunk.uncompressed_size > max(1 << 24, 1000 * len(chunk.data)):
        raise McapError(f"chunk claims {chunk.uncompressed_size} bytes uncompressed")
    if chunk.compression == "zstd":
        data = zstandard.decompress(chunk.data, max_output_size=chunk.uncompressed_size)
    elif chunk.compression == "lz4":
        data = lz4.frame.decompress(chunk.data)
    elif chunk.compression == "":
        data = bytes(chunk.data)
    else:
        raise McapError(f"unsupported chunk compression {chunk.compression!r}")
    if len(data) != chunk.uncompressed_size:
        raise McapError("chunk size differs from its header")
    if chunk.uncompressed_crc and zlib.crc32(data) != chunk.uncompressed_crc:
        raise McapError("chunk CRC mismatch")
    out: list[Any] = []
    off, n = 0, len(data)
    while off < n:
        if off + 9 > n:
            raise McapError("chunk ends inside a record header")
        op = data[off]
        (length,) = _U64.unpack_from(data, off + 1)
        start = off + 9
        end = start + length
        if end > n:
            raise McapError("a record runs past the end of its chunk")
        if op == Opcode.MESSAGE:
            if length < _MSG.size:
                raise McapError("message record too short")
            ch, _seq, log_time, _pub = _MSG.unpack_from(data, start)
            out.append((ch, log_time, data[start + _MSG.size : end]))
        elif op in (Opcode.SCHEMA, Opcode.CHANNEL):
            rs = ReadDataStream(io.BytesIO(data[start:end]))
            out.append(Schema.read(rs) if op == Opcode.SCHEMA else Channel.read(rs))
        off = end
    return out


_SKIP = frozenset({Opcode.MESSAGE_INDEX, Opcode.CHUNK_INDEX, Opcode.ATTACHMENT,
                   Opcode.ATTACHMENT_INDEX, Opcode.STATISTICS, Opcode.SUMMARY_OFFSET,
                   Opcode.METADATA_INDEX, Opcode.DATA_END})
_READ = {Opcode.SCHEMA: Schema, Opcode.CHANNEL: Channel, Opcode.METADATA: Metadata,
         Opcode.FOOTER: Footer}
_CHUNK_HEAD = struct.Struct("<QQQI")  # message start, message end, uncompressed size, crc


def _parse_chunk(body: bytes) -> Chunk:
    start, end, size, crc = _CHUNK_HEAD.unpack_from(body, 0)
    off = _CHUNK_HEAD.size
    (n,) = struct.unpack_from("<I", body, off)
    compression = body[off + 4 : off + 4 + n].decode("utf-8")
    off += 4 + n
    (m,) = _U64.unpack_from(body, off)
    off += 8
    if off + m > len(body):
        raise McapError("chunk records run past the chunk")
    return Chunk(compression=compression, data=body[off : off + m], message_end_time=end,
                 message_start_time=start, uncompressed_crc=crc, uncompressed_size=size)


def _records(f: IO[bytes], size: int, scan: _Scan) -> Iterator[Any]:
    """Records front to back: Schema, Channel, Metadata, Footer objects and messages as
    ``(channel_id, log_time, payload)``. Index and summary records are skipped unread; a
    damaged chunk is skipped and noted; damage at the top level ends the read (noted)."""
    if f.read(8) != MAGIC:
        scan.damage = "not an MCAP file (bad magic bytes)"
        return
    pos = 8
    while True:
        head = f.read(9)
        if not head:
            return  # end of file without a footer
        if len(head) < 9:
            scan.damage = scan.damage or f"truncated at byte {pos} (inside a record header)"
            return
        op, length = _HEAD.unpack(head)
        if length > size - pos - 9:
            scan.damage = scan.damage or (
                f"truncated at byte {pos} (a record runs past the end of the file)")
            return
        pos += 9 + length
        if op in _SKIP:
            f.seek(length, io.SEEK_CUR)
            continue
        body = f.read(length)
        try:
            if op == Opcode.CHUNK:
                try:
                    inner = _chunk_records(_parse_chunk(body))
                except _DAMAGE as exc:
                    scan.damage = scan.damage or (
                        f"a damaged chunk was skipped at byte {pos - length - 9} "
                        f"({_reason(exc)})")
                    continue
                yield from inner
            elif op == Opcode.MESSAGE:
                if length < _MSG.size:
                    raise McapError("message record too short")
                ch, _seq, log_time, _pub = _MSG.unpack_from(body, 0)
                yield (ch, log_time, body[_MSG.size :])
            elif op in _READ:
                rec = _READ[op].read(ReadDataStream(io.BytesIO(body)))  # type: ignore[attr-defined]
                yield rec
                if op == Opcode.FOOTER:
                    if f.read(8) != MAGIC:
                        scan.damage = scan.damage or "damaged: no closing magic after the footer"
                    return
            elif op == 0:  # reserved: zeroed or overwritten bytes
                raise McapError("record with the reserved opcode 0")
        except _DAMAGE as exc:
            scan.damage = scan.damage or _reason(exc, f)
            return


def _reason(exc: BaseException, f: IO[bytes] | None = None) -> str:
    where = ""
    if f is not None:
        try:
            where = f" at byte {f.tell()}"
        except OSError:
            where = ""
    name = type(exc).__name__
    text = str(exc).strip()
    if name == "EndOfFile" or isinstance(exc, EOFError | struct.error):
        return f"truncated{where} (the recording ends inside a record; no footer)"
    if name == "RecordLengthLimitExceeded":
        return f"truncated{where} (a record runs past the end of the file)"
    if name == "InvalidMagic":
        return "not an MCAP file (bad magic bytes)"
    return f"damaged{where}: {name}{': ' + text if text else ''}"


def _scan(path: Path, want: Callable[[str], bool]) -> _Scan:
    scan = _Scan()
    channels: dict[int, Channel] = {}
    schema_names: dict[int, str] = {}
    size = path.stat().st_size
    if size == 0:
        raise InputError("empty file, not an MCAP recording", file=str(path))
    topics = scan.topics
    with path.open("rb") as f:
        for rec in _records(f, size, scan):
            if type(rec) is tuple:
                ch_id, log_time, payload = rec
                scan.messages += 1
                top = topics.get(ch_id)
                if top is None:
                    ch = channels.get(ch_id)
                    if ch is None:
                        scan.damage = scan.damage or "a message refers to an unknown channel"
                        continue
                    top = topics[ch_id] = _Topic(ch.topic, schema_names.get(ch.schema_id, ""),
                                                 want(ch.topic))
                top.add(log_time, payload)
            elif isinstance(rec, Schema):
                schema_names[rec.id] = rec.name
            elif isinstance(rec, Channel):
                channels[rec.id] = rec
            elif isinstance(rec, Metadata):
                scan.metadata[rec.name] = dict(rec.metadata)
            elif isinstance(rec, Footer):
                scan.footer = True
    if not scan.footer and scan.damage is None:
        scan.damage = "truncated (no footer: the recording did not finish)"
    return scan


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _manifest(path: Path, warnings: list[str]) -> dict[str, Any] | None:
    for cand in (path.with_name(path.name + ".manifest.json"),
                 path.with_suffix(".manifest.json"), path.with_suffix(".json")):
        if cand.is_file():
            try:
                data = json.loads(cand.read_text(encoding="utf-8"))
            except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
                warnings.append(f"manifest {cand.name} unreadable: {exc}")
                return None
            return data if isinstance(data, dict) else None
    return None


def _open(path: str | Path, want: Callable[[str], bool], salvage: bool) -> tuple[Path, _Scan,
                                                                               list[str]]:
    p = Path(path)
    if not p.exists():
        raise InputError("no such file", file=str(p))
    if p.is_dir():
        raise InputError("is a directory, not an MCAP file", file=str(p))
    try:
        scan = _scan(p, want)
    except OSError as exc:
        raise InputError(f"cannot read: {exc.strerror or exc}", file=str(p)) from exc
    warnings: list[str] = []
    if scan.damage is not None:
        if scan.messages == 0 and not scan.topics and not scan.metadata:
            raise InputError(f"no readable MCAP content: {scan.damage}", file=str(p))
        if not salvage:
            raise InputError(
                f"{scan.damage}; {scan.messages} messages are readable before it "
                "(use --salvage to analyse them)", file=str(p),
            )
        warnings.append(f"{p.name}: {scan.damage}; using the {scan.messages} messages "
                        "read before it")
    for top in scan.topics.values():
        if top.rejected:
            warnings.append(f"{top.topic}: {top.rejected} undecodable messages skipped")
    return p, scan, warnings


def _summaries(scan: _Scan) -> list[TopicSummary]:
    out = []
    for top in scan.topics.values():
        u, s = split_topic(top.topic)
        out.append(TopicSummary(top.topic, s, u, top.schema, top.seen - top.rejected,
                                top.rejected, top.first, top.last))
    return sorted(out, key=lambda t: t.topic)


def _choose_unit(scan: _Scan, unit: str | None, warnings: list[str]) -> str | None:
    units = sorted({u for t in scan.topics.values() if (u := split_topic(t.topic)[0])})
    if unit is not None:
        return unit
    if len(units) > 1:
        chosen = "u1" if "u1" in units else units[0]
        warnings.append(f"several units recorded ({', '.join(units)}); using {chosen}")
        return chosen
    return units[0] if units else None


def read_run(
    path: str | Path,
    *,
    streams: Collection[str] | None = ANALYSIS_STREAMS,
    unit: str | None = None,
    salvage: bool = False,
) -> RunData:
    """Read a recorded run into one table per stream (``RunData.tables[stream]``).

    ``streams``: stream names to decode, e.g. ``{"sample", "command"}`` (``health`` means
    every ``health/<service>``); None decodes all. ``unit``: whose streams go into
    ``tables`` (default: the only unit recorded, else ``u1``, else the first). Every channel
    is listed in ``RunData.topics`` with its message count, decoded or not.

    Raises :class:`InputError` for a missing, empty or non-MCAP file, and (unless
    ``salvage``) for a truncated or damaged one.
    """

    def want(topic: str) -> bool:
        u, s = split_topic(topic)
        if unit is not None and u is not None and u != unit:
            return False
        return streams is None or s in streams or s.split("/")[0] in streams

    p, scan, warnings = _open(path, want, salvage)
    chosen = _choose_unit(scan, unit, warnings)
    tables: dict[str, pd.DataFrame] = {}
    for top in scan.topics.values():
        u, s = split_topic(top.topic)
        if want(top.topic) and u == chosen:
            tables[s] = top.table()
    return RunData(
        path=str(p), tables=tables, topics=_summaries(scan), metadata=scan.metadata,
        manifest=_manifest(p, warnings), warnings=warnings, complete=scan.damage is None,
        sha256=_sha256(p), unit=chosen,
    )


def read_topic(
    path: str | Path, topic: str, *, unit: str | None = None, salvage: bool = False
) -> tuple[str, pd.DataFrame]:
    """One topic as a table (for ``hrsg export``): ``(topic, table)``.

    ``topic`` is a key (``hrsg/u1/sample``) or a stream name (``sample``) of the run's unit.
    Raises InputError listing the recorded topics when there is no such topic.
    """
    def want(t: str) -> bool:
        return t == topic or split_topic(t)[1] == topic

    p, scan, warnings = _open(path, want, salvage)
    for w in warnings:
        log.warning("%s", w)
    found = [t for t in scan.topics.values() if t.topic == topic]
    if not found:
        chosen = _choose_unit(scan, unit, [])
        found = [t for t in scan.topics.values()
                 if split_topic(t.topic) == (chosen, topic)]
    if not found:
        names = ", ".join(sorted(t.topic for t in scan.topics.values())) or "none"
        raise InputError(f"no topic {topic!r} in the recording; topics: {names}", file=str(p))
    return found[0].topic, found[0].table()


def read_truth(path: str | Path) -> pd.DataFrame:
    """A simulation truth table (``FILE.truth.csv``): needs ``t_ns`` and ``leak_kg_s``."""
    p = Path(path)
    try:
        df = pd.read_csv(p)
    except FileNotFoundError as exc:
        raise InputError("no such file", file=str(p)) from exc
    except (OSError, ValueError, UnicodeDecodeError, pd.errors.ParserError) as exc:
        raise InputError(f"not a readable CSV: {exc}", file=str(p)) from exc
    for col in ("t_ns", "leak_kg_s"):
        if col not in df.columns:
            raise InputError(f"truth file has no column {col!r}", file=str(p))
    t = pd.to_numeric(df["t_ns"], errors="coerce")
    bad = t.isna()
    if bad.any():
        line = int(bad.to_numpy().nonzero()[0][0]) + 2
        raise InputError("t_ns is not an integer", file=str(p), line=line)
    df["t_ns"] = t.astype("int64")
    df["leak_kg_s"] = pd.to_numeric(df["leak_kg_s"], errors="coerce")
    return df


def find_truth(run: RunData) -> Path | None:
    """The truth file of the run's input, if one lies beside it (``hrsg simulate`` output).

    The input path comes from the run metadata (``input_file``, as the recorder writes it;
    also ``input``, ``input_path``, ``file``), tried as recorded and beside the MCAP; the truth is
    ``INPUT.truth.csv`` or ``INPUT-without-suffix.truth.csv``.
    """
    info = run.run_info
    raw = next((info[k] for k in ("input_file", "input", "input_path", "file") if info.get(k)),
               None)
    if raw is None:
        return None
    inp = Path(raw)
    base = Path(run.path).parent
    for cand_in in (inp, base / inp, base / inp.name):
        for cand in (cand_in.with_name(cand_in.name + ".truth.csv"),
                     cand_in.with_suffix(".truth.csv")):
            if cand.is_file():
                return cand
    return None
