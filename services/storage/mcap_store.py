"""MCAP storage behind a narrow port: write a recording, read one back, verify, summarise.

Write side: :class:`McapSink` wraps ``mcap.writer.Writer`` on any binary stream (a file or a
``BytesIO`` in tests): a channel per topic (key expression) with its JSON Schema
(``jsonschema`` schema encoding, ``json`` messages; a topic with no known schema is recorded
schemaless), zstd chunks, payloads written as given. :class:`Recording` adds what the
recorder needs: metadata and attachments at the start of each file, timed chunk closing,
splitting by size or recorded duration, and the audit manifest beside each file.

Read side: :func:`scan` walks a file with the stream reader and CRC validation and accounts
for everything (per-topic counts and first/last ``log_time``, schemas, metadata,
attachments, whether the file ends properly); :func:`verify` compares that with the
manifest; :func:`iter_messages` yields messages, also from a partial (killed) file;
:func:`topic_digests` gives an order-independent payload digest per topic,
:func:`stream_digests` an ordered one per publisher stream.
"""

from __future__ import annotations

import hashlib
import json
import os
import struct
from collections.abc import Callable, Iterable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import IO, Any

import mcap
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import (
    Attachment,
    Channel,
    DataEnd,
    Footer,
    Header,
    Message,
    MessageIndex,
    Metadata,
    Schema,
)
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

import schemas
from pipeline import __version__
from pipeline.errors import InputError
from services.transport import keys

MANIFEST_FORMAT = "hrsg-mcap-manifest/1"
MAGIC = b"\x89MCAP0\r\n"
LIBRARY = f"hrsg {__version__} (mcap-python {getattr(mcap, '__version__', '1.x')})"
_COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
                "none": CompressionType.NONE}


def is_mcap(path: str | os.PathLike[str]) -> bool:
    """True when the file starts with the MCAP magic."""
    try:
        with open(path, "rb") as f:
            return f.read(len(MAGIC)) == MAGIC
    except (IsADirectoryError, FileNotFoundError):
        return False


def manifest_path(path: str | os.PathLike[str]) -> Path:
    """``RUN.mcap`` -> ``RUN.mcap.manifest.json``."""
    return Path(f"{os.fspath(path)}.manifest.json")


def sha256_file(path: str | os.PathLike[str]) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


@dataclass
class TopicStats:
    """Messages of one topic (channel) in a file."""

    count: int = 0
    first_t_ns: int | None = None  # log_time of the first message in file order [UTC ns]
    last_t_ns: int | None = None  # log_time of the last message in file order [UTC ns]
    schema: str | None = None  # JSON Schema name; None = schemaless


# ---------------------------------------------------------------------------------------
# Write side

_MSG_HEAD = struct.Struct("<BQHIQQ")  # opcode, record length, channel, sequence, log, publish


class _FastMessageIndex(MessageIndex):
    """MessageIndex whose ``write`` packs all entries at once (same bytes)."""

    def write(self, stream: Any) -> None:
        flat = [x for entry in self.records for x in entry]
        stream.start_record(Opcode.MESSAGE_INDEX)
        stream.write2(self.channel_id)
        stream.write4(len(self.records) * 16)
        stream.write(struct.pack(f"<{len(flat)}Q", *flat))
        stream.finish_record()


class _FastAdd:
    """``Writer.add_message`` for chunked writers, byte for byte, at a quarter of the cost.

    mcap-python builds each Message record with eight small stream writes (about 6 us a
    message, most of the recorder's time). This does the same bookkeeping (statistics,
    chunk times, message index) and writes the record with one ``struct.pack``. It relies
    on the internals of the pinned mcap 1.6 Writer; :func:`fast_writer_ok` checks they are
    there (else the official method is used) and a test checks the bytes are identical.
    """

    def __init__(self, w: Any) -> None:
        self._cb = w._Writer__chunk_builder
        self._stats = w._Writer__statistics
        self._limit = w._Writer__chunk_size
        self._finalize = w._Writer__finalize_chunk

    def add(self, channel_id: int, log_time: int, data: bytes, publish_time: int,
            sequence: int) -> None:
        st = self._stats
        if st.message_count == 0 or log_time < st.message_start_time:
            st.message_start_time = log_time
        if log_time > st.message_end_time:
            st.message_end_time = log_time
        st.channel_message_counts[channel_id] += 1
        st.message_count += 1
        cb = self._cb
        if cb.num_messages == 0 or log_time < cb.message_start_time:
            cb.message_start_time = log_time
        if log_time > cb.message_end_time:
            cb.message_end_time = log_time
        idx = cb.message_indices.get(channel_id)
        if idx is None:
            idx = cb.message_indices[channel_id] = _FastMessageIndex(channel_id=channel_id,
                                                                     records=[])
        buf = cb.record_writer._buffer
        idx.records.append((log_time, buf.tell()))
        cb.num_messages += 1
        buf.write(_MSG_HEAD.pack(Opcode.MESSAGE, 22 + len(data), channel_id, sequence,
                                 log_time, publish_time))
        buf.write(data)
        if buf.tell() > self._limit:
            self._finalize()

    def add_items(self, items: list[tuple[str, bytes, int]], chans: dict[str, _Chan],
                  new_channel: Callable[[str], _Chan]) -> None:
        """:meth:`add` for each ``(topic, data, log_time)`` in order (``publish_time =
        log_time``, the channel's message sequence from its running count in ``chans``;
        ``new_channel`` registers a topic not seen before), the same bytes: the running
        figures kept in locals and the records joined into one buffer write per chunk."""
        st = self._stats
        cb = self._cb
        counts = st.channel_message_counts
        head = _MSG_HEAD.pack
        op = Opcode.MESSAGE
        limit = self._limit
        n_all, lo_all, hi_all = st.message_count, st.message_start_time, st.message_end_time
        n, lo, hi = cb.num_messages, cb.message_start_time, cb.message_end_time
        indices = cb.message_indices
        buf = cb.record_writer._buffer
        pos = buf.tell()
        parts: list[bytes] = []
        add = parts.append
        for topic, data, t in items:
            ch = chans.get(topic)
            if ch is None:  # its Channel record goes after the messages before it (and
                buf.write(b"".join(parts))  # the writer may close the chunk for it)
                parts.clear()
                st.message_count, st.message_start_time, st.message_end_time = (
                    n_all, lo_all, hi_all)
                cb.num_messages, cb.message_start_time, cb.message_end_time = n, lo, hi
                ch = new_channel(topic)
                n, lo, hi = cb.num_messages, cb.message_start_time, cb.message_end_time
                buf = cb.record_writer._buffer
                pos = buf.tell()
            seq = ch.count
            ch.count = seq + 1
            if seq == 0:
                ch.first = t
            ch.last = t
            if n_all == 0 or t < lo_all:
                lo_all = t
            if t > hi_all:
                hi_all = t
            if n == 0 or t < lo:
                lo = t
            if t > hi:
                hi = t
            n_all += 1
            n += 1
            cid = ch.cid
            counts[cid] += 1
            idx = indices.get(cid)
            if idx is None:
                idx = indices[cid] = _FastMessageIndex(channel_id=cid, records=[])
            idx.records.append((t, pos))
            size = len(data)
            add(head(op, 22 + size, cid, seq, t, t))
            add(data)
            pos += 31 + size
            if pos > limit:  # the chunk is full after this message, as in add()
                buf.write(b"".join(parts))
                parts.clear()
                st.message_count, st.message_start_time, st.message_end_time = (
                    n_all, lo_all, hi_all)
                cb.num_messages, cb.message_start_time, cb.message_end_time = n, lo, hi
                self._finalize()
                n, lo, hi = cb.num_messages, cb.message_start_time, cb.message_end_time
                buf = cb.record_writer._buffer
                pos = buf.tell()
        if parts:
            buf.write(b"".join(parts))
        st.message_count, st.message_start_time, st.message_end_time = n_all, lo_all, hi_all
        cb.num_messages, cb.message_start_time, cb.message_end_time = n, lo, hi


def fast_writer_ok(w: Any) -> bool:
    """True when the Writer has the internals :class:`_FastAdd` relies on."""
    try:
        cb = w._Writer__chunk_builder
        return (cb is not None and hasattr(cb, "record_writer") and hasattr(cb, "message_indices")
                and hasattr(w, "_Writer__statistics") and hasattr(w, "_Writer__finalize_chunk")
                and hasattr(cb.record_writer, "_buffer") and getattr(mcap, "__version__", "")
                .startswith("1.6"))
    except AttributeError:
        return False


class _Chan:
    """A channel being written: id and running counts."""

    __slots__ = ("cid", "count", "first", "last", "schema")

    def __init__(self, cid: int, schema: str | None) -> None:
        self.cid = cid
        self.schema = schema
        self.count = 0
        self.first: int | None = None
        self.last: int | None = None


class McapSink:
    """One MCAP file being written. Not thread-safe: owned by the recorder's thread."""

    def __init__(self, stream: IO[bytes], *, chunk_size_bytes: int = 4 * 1024 * 1024,
                 compression: str = "zstd", fast: bool = True) -> None:
        if compression not in _COMPRESSION:
            raise InputError(f"compression must be one of {', '.join(_COMPRESSION)}")
        self._stream = stream
        self._w: Any = Writer(stream, chunk_size=chunk_size_bytes,
                              compression=_COMPRESSION[compression], enable_data_crcs=True)
        self._w.start(profile="", library=LIBRARY)
        self._fast = _FastAdd(self._w) if fast and fast_writer_ok(self._w) else None
        self._add = self._w.add_message if self._fast is None else self._fast.add
        self._schemas: dict[str, int] = {}
        self._chans: dict[str, _Chan] = {}
        self.message_count = 0
        self.first_t_ns: int | None = None  # first log_time written [UTC ns]
        self.finished = False

    @property
    def stats(self) -> dict[str, TopicStats]:
        """Per topic: count, first and last log_time (file order), schema name."""
        return {t: TopicStats(c.count, c.first, c.last, c.schema) for t, c in self._chans.items()}

    def _channel(self, topic: str) -> _Chan:
        name = keys.schema_name(topic)
        schema_id = 0
        if name is not None and name in schemas.names():
            schema_id = self._schemas.get(name, 0)
            if not schema_id:
                schema_id = self._w.register_schema(name, "jsonschema", schemas.load_bytes(name))
                self._schemas[name] = schema_id
        else:
            name = None
        ch = self._chans[topic] = _Chan(self._w.register_channel(topic, "json", schema_id), name)
        return ch

    def write(self, topic: str, payload: bytes, log_time_ns: int) -> None:
        """Append one message; ``log_time = publish_time = log_time_ns``; the channel's
        message sequence counts from 0."""
        ch = self._chans.get(topic)
        if ch is None:
            ch = self._channel(topic)
        n = ch.count
        self._add(ch.cid, log_time_ns, payload, log_time_ns, n)
        if n == 0:
            ch.first = log_time_ns
            if self.message_count == 0:
                self.first_t_ns = log_time_ns
        ch.count = n + 1
        ch.last = log_time_ns
        self.message_count += 1

    def write_many(self, items: list[tuple[str, bytes, int]]) -> None:
        """:meth:`write` for each ``(topic, payload, log_time_ns)`` in order, the same
        file (the recorder's drain: one call per batch of messages)."""
        if self._fast is None:
            for topic, payload, t in items:
                self.write(topic, payload, t)
            return
        if not items:
            return
        if self.message_count == 0:
            self.first_t_ns = items[0][2]
        self.message_count += len(items)
        self._fast.add_items(items, self._chans, self._channel)

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        self._w.add_metadata(name, data)

    def add_attachment(self, name: str, media_type: str, data: bytes, log_time_ns: int,
                       create_time_ns: int = 0) -> None:
        self._w.add_attachment(create_time_ns, log_time_ns, name, media_type, data)

    def flush(self) -> None:
        """Close the open chunk and flush the stream (what a SIGKILL would otherwise lose)."""
        self._w.flush()

    def tell(self) -> int:
        return self._stream.tell()

    def size_estimate(self) -> int:
        """Bytes written plus the open chunk's uncompressed bytes (an upper estimate)."""
        cb = getattr(self._w, "_Writer__chunk_builder", None)
        pending = int(getattr(cb, "count", 0)) if cb is not None else 0
        return self._stream.tell() + pending

    def finish(self) -> None:
        if not self.finished:
            self.finished = True
            self._w.finish()
            self._stream.flush()


@dataclass(frozen=True)
class RecordingHeader:
    """What goes at the start of every file of a recording (audit record)."""

    metadata: dict[str, str]  # the "hrsg.run" metadata record
    attachments: tuple[tuple[str, str, bytes], ...] = ()  # (name, media type, data)
    created_wall_ns: int = 0


def split_name(out: str, index: int) -> str:
    """``runs/a.mcap``, 3 -> ``runs/a-0003.mcap``."""
    p = Path(out)
    suffix = p.suffix or ".mcap"
    return str(p.with_name(f"{p.stem if p.suffix else p.name}-{index:04d}{suffix}"))


class Recording:
    """A recording: one file, or a series split by size or duration; manifests on close."""

    def __init__(self, out: str, header: RecordingHeader, *, split_size_mb: float | None = None,
                 split_duration_s: float | None = None, chunk_size_bytes: int = 4 << 20,
                 compression: str = "zstd", manifest: bool = True, run_id: str = "") -> None:
        self.out = out
        self.header = header
        self.split_bytes = None if split_size_mb is None else int(split_size_mb * 1e6)
        self.split_ns = None if split_duration_s is None else int(split_duration_s * 1e9)
        self.splitting = self.split_bytes is not None or self.split_ns is not None
        self.chunk_size_bytes = chunk_size_bytes
        self.compression = compression
        self.manifest = manifest
        self.run_id = run_id
        self.files: list[str] = []
        self.manifests: list[dict[str, Any]] = []
        self.totals: dict[str, TopicStats] = {}
        self._file: IO[bytes] | None = None
        self._sink: McapSink | None = None
        self._since_size_check = 0
        self._span_start_ns: int | None = None  # first plant-time log_time of this file
        self._open_next()

    @property
    def sink(self) -> McapSink:
        assert self._sink is not None
        return self._sink

    def _open_next(self) -> None:
        path = split_name(self.out, len(self.files)) if self.splitting else self.out
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        self._file = open(path, "wb")  # noqa: SIM115 - closed in _close_current
        self._sink = McapSink(self._file, chunk_size_bytes=self.chunk_size_bytes,
                              compression=self.compression)
        self.files.append(path)
        meta = dict(self.header.metadata)
        if self.splitting:
            meta["split_index"] = str(len(self.files) - 1)
        self._sink.add_metadata("hrsg.run", meta)
        for name, media, data in self.header.attachments:
            self._sink.add_attachment(name, media, data, self.header.created_wall_ns,
                                      self.header.created_wall_ns)
        self._sink.flush()

    def write(self, topic: str, payload: bytes, log_time_ns: int) -> None:
        if self.splitting:
            self._maybe_rotate(topic, log_time_ns)
        self._sink.write(topic, payload, log_time_ns)  # type: ignore[union-attr]

    def write_many(self, items: list[tuple[str, bytes, int]]) -> None:
        """:meth:`write` for each ``(topic, payload, log_time_ns)`` in order."""
        if self.splitting:
            for topic, payload, t in items:
                self.write(topic, payload, t)
        else:
            self._sink.write_many(items)  # type: ignore[union-attr]

    def _maybe_rotate(self, topic: str, log_time_ns: int) -> None:
        if self.split_ns is not None and keys.stream_name(topic) != "health":
            # Recorded duration counts plant time only: health messages may carry wall time.
            if self._span_start_ns is None:
                self._span_start_ns = log_time_ns
            elif log_time_ns - self._span_start_ns >= self.split_ns:
                self._rotate()
                self._span_start_ns = log_time_ns
                return
        if self.split_bytes is not None and self.sink.message_count:
            self._since_size_check += 1
            if self._since_size_check >= 256:
                self._since_size_check = 0
                if self.sink.size_estimate() >= self.split_bytes:
                    self._rotate()

    def flush(self) -> None:
        self.sink.flush()

    def _rotate(self) -> None:
        self._close_current(next_file=split_name(self.out, len(self.files)))
        self._open_next()

    def _close_current(self, next_file: str | None = None) -> None:
        sink, f = self._sink, self._file
        if sink is None or f is None:
            return
        sink.finish()
        f.close()
        path = self.files[-1]
        stats = sink.stats
        for topic, st in stats.items():
            tot = self.totals.setdefault(topic, TopicStats(schema=st.schema))
            if tot.count == 0:
                tot.first_t_ns = st.first_t_ns
            tot.count += st.count
            tot.last_t_ns = st.last_t_ns
        if self.manifest:
            m = build_manifest(path, stats, run_id=self.run_id,
                               split_index=len(self.files) - 1 if self.splitting else None,
                               next_file=next_file)
            manifest_path(path).write_text(json.dumps(m, indent=2, sort_keys=True) + "\n")
            self.manifests.append(m)
        self._sink = None
        self._file = None

    def close(self) -> None:
        self._close_current()


def build_manifest(path: str, stats: dict[str, TopicStats], *, run_id: str = "",
                   split_index: int | None = None, next_file: str | None = None
                   ) -> dict[str, Any]:
    """The audit manifest of a finished file (written beside it as JSON)."""
    p = Path(path)
    return {
        "format": MANIFEST_FORMAT,
        "file": p.name,
        "sha256": sha256_file(p),
        "size_bytes": p.stat().st_size,
        "run_id": run_id,
        "software": f"hrsg {__version__}",
        "message_count": sum(s.count for s in stats.values()),
        "topics": {t: asdict(s) for t, s in sorted(stats.items())},
        "split_index": split_index,
        "next_file": None if next_file is None else Path(next_file).name,
    }


# ---------------------------------------------------------------------------------------
# Read side


@dataclass
class ScanResult:
    """Everything a stream read of a file found."""

    path: str
    topics: dict[str, TopicStats] = field(default_factory=dict)
    channels: dict[int, str] = field(default_factory=dict)  # channel id -> topic
    schemas: dict[str, str] = field(default_factory=dict)  # schema name -> encoding
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    attachments: list[tuple[str, str, int]] = field(default_factory=list)  # name, media, size
    library: str = ""
    profile: str = ""
    message_count: int = 0
    start_ns: int | None = None  # smallest log_time
    end_ns: int | None = None  # largest log_time
    complete: bool = False  # the footer and closing magic were read
    error: str | None = None  # why reading stopped early (corrupt or truncated)

    @property
    def ok(self) -> bool:
        return self.complete and self.error is None


def _reason(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
    name = type(exc).__name__
    if name in ("EndOfFile", "EOFError") or (isinstance(exc, McapError) and not text):
        return "truncated (unexpected end of file)"
    if isinstance(exc, struct.error):
        return "truncated or damaged record (a record runs past the end of the data)"
    if name == "CRCValidationError":
        return f"CRC mismatch: {text}"
    return f"{name}: {text}" if text else name


def _records(path: str, validate_crcs: bool = True) -> Iterator[Any]:
    with open(path, "rb") as f:
        yield from StreamReader(f, validate_crcs=validate_crcs).records


def scan(path: str | os.PathLike[str], validate_crcs: bool = True,
         keep: Iterable[str] | None = None) -> ScanResult:
    """Read the whole file in order (CRCs checked); never raises on bad content."""
    res = ScanResult(path=os.fspath(path))
    schema_names: dict[int, str] = {}
    channel_schema: dict[int, str | None] = {}
    try:
        for rec in _records(res.path, validate_crcs):
            if isinstance(rec, Message):
                topic = res.channels.get(rec.channel_id, f"#{rec.channel_id}")
                st = res.topics.get(topic)
                if st is None:
                    st = res.topics[topic] = TopicStats(
                        schema=channel_schema.get(rec.channel_id))
                t = rec.log_time
                if st.count == 0:
                    st.first_t_ns = t
                st.count += 1
                st.last_t_ns = t
                res.message_count += 1
                res.start_ns = t if res.start_ns is None else min(res.start_ns, t)
                res.end_ns = t if res.end_ns is None else max(res.end_ns, t)
            elif isinstance(rec, Channel):
                res.channels[rec.id] = rec.topic
                channel_schema[rec.id] = schema_names.get(rec.schema_id)
            elif isinstance(rec, Schema):
                schema_names[rec.id] = rec.name
                res.schemas[rec.name] = rec.encoding
            elif isinstance(rec, Metadata):
                res.metadata[rec.name] = dict(rec.metadata)
            elif isinstance(rec, Attachment):
                res.attachments.append((rec.name, rec.media_type, len(rec.data)))
            elif isinstance(rec, Header):
                res.library, res.profile = rec.library, rec.profile
            elif isinstance(rec, Footer):
                res.complete = True
    except FileNotFoundError:
        raise
    except Exception as exc:  # the file's content is bad; report where we got to
        res.error = _reason(exc)
        res.complete = False
    return res


@dataclass(frozen=True)
class QuickSummary:
    """From the summary section only (no full read): counts per topic, time range."""

    topics: dict[str, int]
    start_ns: int
    end_ns: int


def quick_summary(path: str | os.PathLike[str]) -> QuickSummary:
    """Counts per topic and time range from the file's summary; InputError when the file
    has no footer or summary (truncated, e.g. a recording that was killed)."""
    p = os.fspath(path)
    try:
        with open(p, "rb") as f:
            summary = make_reader(f).get_summary()
    except FileNotFoundError:
        raise
    except Exception as exc:
        raise InputError(f"corrupt or truncated MCAP: {_reason(exc)} (no readable footer; "
                         "hrsg verify tells more)", file=p) from None
    if summary is None or summary.statistics is None:
        raise InputError("MCAP without a summary section: cannot replay it", file=p)
    st = summary.statistics
    topics: dict[str, int] = {}
    for cid, ch in summary.channels.items():
        topics[ch.topic] = topics.get(ch.topic, 0) + st.channel_message_counts.get(cid, 0)
    return QuickSummary(topics, st.message_start_time, st.message_end_time)


@dataclass(frozen=True, slots=True)
class StoredMessage:
    topic: str
    log_time_ns: int
    payload: bytes
    schema: str | None


def iter_messages(path: str | os.PathLike[str], topics: Iterable[str] | None = None, *,
                  validate_crcs: bool = True, partial_ok: bool = False
                  ) -> Iterator[StoredMessage]:
    """Messages in file order. A corrupt or truncated file raises InputError at the point
    of damage, unless ``partial_ok`` (then iteration just stops there)."""
    want = None if topics is None else set(topics)
    channels: dict[int, tuple[str, str | None]] = {}
    schema_names: dict[int, str] = {}
    p = os.fspath(path)
    seen_footer = False
    try:
        for rec in _records(p, validate_crcs):
            if isinstance(rec, Message):
                topic, schema = channels.get(rec.channel_id, (f"#{rec.channel_id}", None))
                if want is None or topic in want:
                    yield StoredMessage(topic, rec.log_time, bytes(rec.data), schema)
            elif isinstance(rec, Channel):
                channels[rec.id] = (rec.topic, schema_names.get(rec.schema_id))
            elif isinstance(rec, Schema):
                schema_names[rec.id] = rec.name
            elif isinstance(rec, DataEnd | Footer):
                seen_footer = True
    except FileNotFoundError:
        raise
    except Exception as exc:
        if not partial_ok:
            raise InputError(f"corrupt or truncated MCAP: {_reason(exc)}", file=p) from None
        return
    if not seen_footer and not partial_ok:
        raise InputError("truncated MCAP: no end record", file=p)


@dataclass
class VerifyReport:
    path: str
    scan: ScanResult
    problems: list[str] = field(default_factory=list)
    manifest: dict[str, Any] | None = None

    @property
    def ok(self) -> bool:
        return not self.problems


def verify(path: str | os.PathLike[str], require_manifest: bool = True) -> VerifyReport:
    """Check CRCs and structure (stream reader, validate_crcs=True), then the manifest."""
    p = os.fspath(path)
    if not is_mcap(p):
        if not Path(p).exists():
            raise FileNotFoundError(2, "no such file", p)
        return VerifyReport(p, ScanResult(p, error="not an MCAP file (bad magic)"),
                            ["not an MCAP file (bad magic)"])
    res = scan(p, validate_crcs=True)
    rep = VerifyReport(p, res)
    if res.error:
        rep.problems.append(f"{res.error} after {res.message_count} messages")
        return rep
    if not res.complete:
        rep.problems.append("no footer: the file was not finished")
    mp = manifest_path(p)
    if not mp.exists():
        if require_manifest:
            rep.problems.append(f"no audit manifest ({mp.name})")
        return rep
    try:
        m = json.loads(mp.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        rep.problems.append(f"manifest {mp.name} is not JSON: {exc}")
        return rep
    rep.manifest = m
    digest = sha256_file(p)
    if m.get("sha256") != digest:
        rep.problems.append("SHA-256 differs from the manifest (file changed since recorded)")
    want = m.get("topics", {})
    got = {t: asdict(s) for t, s in res.topics.items()}
    for topic in sorted(set(want) | set(got)):
        w, g = want.get(topic), got.get(topic)
        if w is None or g is None:
            rep.problems.append(f"topic {topic}: in {'file' if w is None else 'manifest'} only")
            continue
        for k in ("count", "first_t_ns", "last_t_ns"):
            if w.get(k) != g.get(k):
                rep.problems.append(f"topic {topic}: {k} {g.get(k)} in file, "
                                    f"{w.get(k)} in manifest")
    return rep


def topic_digests(path: str | os.PathLike[str], exclude_streams: Iterable[str] = ("health",)
                  ) -> dict[str, str]:
    """SHA-256 per topic over the topic's payloads, sorted bytewise (order-independent).

    Every payload carries its ``t_ns`` and ``seq``, so the sorted multiset determines the
    stream; sorting removes the interleaving of several publishers on one key (events).
    Health topics are excluded by default: heartbeats carry wall time and their number
    depends on how long the run took. :func:`stream_digests` keeps the order.
    """
    out = {}
    for topic, items in sorted(_payloads(path, exclude_streams).items()):
        out[topic] = _digest(sorted(items))
    return out


def stream_digests(path: str | os.PathLike[str], exclude_streams: Iterable[str] = ("health",)
                   ) -> dict[str, str]:
    """SHA-256 per publisher stream over its payloads in the order they were recorded.

    A stream is a topic, except on ``event``, where several services publish on one key in
    an interleaving that depends on timing: there each source is a stream of its own
    (``hrsg/u1/event@replay``, ``hrsg/u1/event@estimator``, ...), in its own order. Equal
    digests mean the same messages in the same order on every stream; a reordering that
    :func:`topic_digests` would not see shows here. Health topics excluded (wall time).
    """
    out = {}
    streams: dict[str, list[bytes]] = {}
    for topic, items in _payloads(path, exclude_streams).items():
        if keys.stream_name(topic) != "event":
            streams[topic] = items
            continue
        for item in items:
            try:
                source = str(json.loads(item).get("source", ""))
            except (ValueError, AttributeError):
                source = "?"
            streams.setdefault(f"{topic}@{source}", []).append(item)
    for name, items in sorted(streams.items()):
        out[name] = _digest(items)
    return out


def _payloads(path: str | os.PathLike[str], exclude_streams: Iterable[str]
              ) -> dict[str, list[bytes]]:
    """Payloads per topic in file order, the excluded streams left out."""
    skip = set(exclude_streams)
    payloads: dict[str, list[bytes]] = {}
    for m in iter_messages(path):
        if keys.stream_name(m.topic) in skip:
            continue
        payloads.setdefault(m.topic, []).append(m.payload)
    return payloads


def _digest(items: Iterable[bytes]) -> str:
    h = hashlib.sha256()
    for item in items:
        h.update(len(item).to_bytes(8, "little"))
        h.update(item)
    return h.hexdigest()
