"""Recording tools: ``hrsg mcap filter`` (slice by topic and time) and ``hrsg mcap recover``
(every complete message of a truncated or corrupt file).

Both write a new, complete MCAP (zstd chunks, summary, CRCs) with the input's schemas and
channels as they were (name, encoding, bytes; channel metadata), the input's metadata
records and attachments, one more metadata record saying what was done (``hrsg.filter`` /
``hrsg.recover``: source file, selection, counts), and the audit manifest beside it, so
``hrsg verify OUT`` checks the result like any recording.

- filter reads the input with the mcap stream reader and CRC checks: a damaged input is an
  ``InputError`` naming the file and the damage (recover it first). ``--topic GLOB``
  (fnmatch on the topic, repeatable; none = every topic), ``--start``/``--end`` (ISO time,
  or an offset from the file's first message, ``+10m``; ``--end`` inclusive) select on
  ``log_time`` (= ``t_ns`` in hrsg recordings). Message order, ``log_time``,
  ``publish_time`` and ``sequence`` are kept.
- recover walks the file record by record itself (as :mod:`services.storage.runlog` does): every
  message of every intact chunk is kept; a chunk whose bytes are damaged (CRC, bad
  compression) is skipped and counted; reading ends where the file is cut. A recorder
  closes a chunk at least once a second, so a crash-truncated file loses at most its last
  chunk. The counts are compared with the manifest beside the input when there is one.
"""

from __future__ import annotations

import fnmatch
import io
import json
import os
import struct
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Attachment, Channel, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from pipeline import __version__
from pipeline.errors import InputError
from services.runtime.config import parse_time_spec
from services.storage.mcap_store import (
    LIBRARY,
    MAGIC,
    TopicStats,
    build_manifest,
    is_mcap,
    manifest_path,
)
from services.storage.runlog import _DAMAGE, _chunk_records, _parse_chunk
from services.storage.runlog import _reason as _damage_reason

_HEAD = struct.Struct("<BQ")  # record opcode, length
_MSG = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time


@dataclass
class ToolResult:
    """What a filter or recover run wrote and why."""

    source: str
    out: str
    messages_in: int = 0  # messages read from the input
    messages_out: int = 0  # messages written
    topics_in: dict[str, int] = field(default_factory=dict)
    topics_out: dict[str, int] = field(default_factory=dict)
    chunks_read: int = 0  # recover: intact chunks
    chunks_damaged: int = 0  # recover: chunks skipped (damaged bytes)
    damage: list[str] = field(default_factory=list)  # recover: where and what
    complete_input: bool = False  # the input ended with its footer
    expected: dict[str, int] | None = None  # recover: per-topic counts of the input's manifest
    attachments: int = 0
    metadata: int = 0

    def lost(self) -> dict[str, int] | None:
        """Per topic: manifest count minus recovered (recover with a manifest)."""
        if self.expected is None:
            return None
        return {t: n - self.topics_out.get(t, 0) for t, n in sorted(self.expected.items())
                if n - self.topics_out.get(t, 0)}

    def to_json(self) -> dict[str, Any]:
        out = {k: v for k, v in self.__dict__.items()}
        out["lost"] = self.lost()
        return out


class _Out:
    """The output file: schemas/channels as in the input, messages, manifest on close."""

    def __init__(self, path: str) -> None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self.f: IO[bytes] = open(path, "wb")  # noqa: SIM115 - closed in close()
        self.w = Writer(self.f, compression=CompressionType.ZSTD, enable_data_crcs=True)
        self.w.start(profile="", library=LIBRARY)
        self.schema_ids: dict[int, int] = {}  # input schema id -> output id
        self.channel_ids: dict[int, int] = {}  # input channel id -> output id
        self.stats: dict[str, TopicStats] = {}
        self.topic_of: dict[int, str] = {}

    def schema(self, s: Schema) -> None:
        if s.id not in self.schema_ids:
            self.schema_ids[s.id] = self.w.register_schema(s.name, s.encoding, bytes(s.data))

    def channel(self, c: Channel, schemas: dict[int, Schema]) -> int:
        cid = self.channel_ids.get(c.id)
        if cid is None:
            sid = 0
            if c.schema_id:
                s = schemas.get(c.schema_id)
                if s is not None:
                    self.schema(s)
                    sid = self.schema_ids[s.id]
            cid = self.channel_ids[c.id] = self.w.register_channel(
                c.topic, c.message_encoding, sid, dict(c.metadata))
            self.topic_of[cid] = c.topic
            self.stats[c.topic] = TopicStats(schema=schemas[c.schema_id].name
                                             if c.schema_id in schemas else None)
        return cid

    def message(self, cid: int, log_time: int, publish_time: int, sequence: int,
                data: bytes) -> None:
        self.w.add_message(cid, log_time, data, publish_time, sequence)
        st = self.stats[self.topic_of[cid]]
        if st.count == 0:
            st.first_t_ns = log_time
        st.count += 1
        st.last_t_ns = log_time

    def copy_message(self, ch: Channel, schemas: dict[int, Schema], log_time: int,
                     publish_time: int, sequence: int, data: bytes, res: ToolResult) -> None:
        """One message of input channel ``ch`` written and counted in ``res``."""
        self.message(self.channel(ch, schemas), log_time, publish_time, sequence, data)
        res.messages_out += 1
        res.topics_out[ch.topic] = res.topics_out.get(ch.topic, 0) + 1

    def copy_record(self, rec: Any, schemas: dict[int, Schema], channels: dict[int, Channel],
                    res: ToolResult) -> None:
        """A record other than a message, as filter and recover both take it: schemas and
        channels remembered (written with their first message), metadata and attachments
        copied and counted, the footer noted."""
        if isinstance(rec, Schema):
            schemas[rec.id] = rec
        elif isinstance(rec, Channel):
            channels[rec.id] = rec
        elif isinstance(rec, Metadata):
            self.w.add_metadata(rec.name, dict(rec.metadata))
            res.metadata += 1
        elif isinstance(rec, Attachment):
            self.w.add_attachment(rec.create_time, rec.log_time, rec.name, rec.media_type,
                                  bytes(rec.data))
            res.attachments += 1
        elif isinstance(rec, Footer):
            res.complete_input = True

    def close(self, note_name: str, note: dict[str, str]) -> None:
        self.w.add_metadata(note_name, note)
        self.w.finish()  # type: ignore[no-untyped-call]
        self.f.close()
        m = build_manifest(self.path, self.stats)
        manifest_path(self.path).write_text(json.dumps(m, indent=2, sort_keys=True) + "\n")


def _check_input(path: str) -> None:
    if not Path(path).exists():
        raise FileNotFoundError(2, "no such file", path)
    if Path(path).is_dir():
        raise IsADirectoryError(21, "is a directory", path)
    if not is_mcap(path):
        raise InputError("not an MCAP file (bad magic)", file=path)


def _same_file(a: str, b: str) -> bool:
    try:
        return Path(a).resolve() == Path(b).resolve()
    except OSError:
        return False


# ---------------------------------------------------------------------------------------
# filter


def _first_log_time(path: str) -> int | None:
    from mcap.reader import make_reader

    try:
        with open(path, "rb") as f:
            summary = make_reader(f).get_summary()
        if summary is not None and summary.statistics is not None \
                and summary.statistics.message_count:
            return int(summary.statistics.message_start_time)
    except Exception:  # no summary (a killed recorder): find it by reading
        pass
    for rec in _stream(path):
        if isinstance(rec, Message):
            return int(rec.log_time)
    return None


def _stream(path: str) -> Iterator[Any]:
    try:
        with open(path, "rb") as f:
            yield from StreamReader(f, validate_crcs=True).records
    except FileNotFoundError:
        raise
    except Exception as exc:
        from services.storage.mcap_store import _reason

        raise InputError(f"corrupt or truncated MCAP: {_reason(exc)} (hrsg mcap recover "
                         "copies every complete message of it)", file=path) from None


def filter_mcap(src: str, out: str, topics: Iterable[str] = (), start: str | None = None,
                end: str | None = None) -> ToolResult:
    """Copy the messages of ``src`` whose topic matches one of ``topics`` (fnmatch globs;
    none = all) and whose ``log_time`` lies in [start, end] into ``out``."""
    _check_input(src)
    if _same_file(src, out):
        raise InputError("the output would overwrite the input", file=out)
    globs = tuple(topics)
    lo = hi = None
    if start is not None or end is not None:
        first = _first_log_time(src)
        if first is not None:
            lo = None if start is None else parse_time_spec(start).resolve(first)
            hi = None if end is None else parse_time_spec(end).resolve(first)
            if lo is not None and hi is not None and hi < lo:
                raise InputError(f"--end ({end}) is before --start ({start})", file=src)
    res = ToolResult(src, out)
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    keep: dict[int, bool] = {}
    o = _Out(out + ".part")
    try:
        for rec in _stream(src):
            if isinstance(rec, Message):
                ch = channels.get(rec.channel_id)
                topic = ch.topic if ch is not None else f"#{rec.channel_id}"
                res.messages_in += 1
                res.topics_in[topic] = res.topics_in.get(topic, 0) + 1
                k = keep.get(rec.channel_id)
                if k is None:
                    k = keep[rec.channel_id] = ch is not None and (
                        not globs or any(fnmatch.fnmatchcase(topic, g) for g in globs))
                if not k or (lo is not None and rec.log_time < lo) \
                        or (hi is not None and rec.log_time > hi):
                    continue
                assert ch is not None
                o.copy_message(ch, schemas, rec.log_time, rec.publish_time, rec.sequence,
                               bytes(rec.data), res)
            else:
                o.copy_record(rec, schemas, channels, res)
        o.close("hrsg.filter", {
            "source": os.path.basename(src), "software": f"hrsg {__version__}",
            "topics": json.dumps(list(globs)), "start": start or "", "end": end or "",
            "start_ns": "" if lo is None else str(lo), "end_ns": "" if hi is None else str(hi),
            "messages_in": str(res.messages_in), "messages_out": str(res.messages_out)})
    except BaseException:
        o.f.close()
        Path(out + ".part").unlink(missing_ok=True)
        raise
    _commit(out)
    return res


def _commit(out: str) -> None:
    """Move ``OUT.part`` (and its manifest) into place once complete."""
    os.replace(out + ".part", out)
    mp = manifest_path(out + ".part")
    m = json.loads(mp.read_text())
    m["file"] = Path(out).name
    manifest_path(out).write_text(json.dumps(m, indent=2, sort_keys=True) + "\n")
    mp.unlink()


# ---------------------------------------------------------------------------------------
# recover


def _walk(f: IO[bytes], size: int, res: ToolResult) -> Iterator[Any]:
    """Records front to back, surviving damage: Schema, Channel, Metadata, Attachment,
    Footer objects and messages as ``(channel_id, sequence, log_time, publish_time,
    payload)``. A damaged chunk is skipped (counted); damage at the top level, or the end
    of the bytes, ends the walk."""
    if f.read(8) != MAGIC:
        res.damage.append("not an MCAP file (bad magic bytes)")
        return
    pos = 8
    while True:
        head = f.read(9)
        if not head:
            res.damage.append(f"ends at byte {pos} without a footer")
            return
        if len(head) < 9:
            res.damage.append(f"cut at byte {pos} inside a record header")
            return
        op, length = _HEAD.unpack(head)
        if length > size - pos - 9:
            res.damage.append(f"cut at byte {pos}: a record of {length} bytes runs past the "
                              "end of the file (lost)")
            return
        start = pos
        pos += 9 + length
        body = f.read(length)
        try:
            if op == Opcode.CHUNK:
                try:
                    inner = _chunk_records_full(body)
                except _DAMAGE as exc:
                    res.chunks_damaged += 1
                    res.damage.append(f"damaged chunk at byte {start} skipped "
                                      f"({_damage_reason(exc)})")
                    continue
                res.chunks_read += 1
                yield from inner
            elif op == Opcode.MESSAGE:
                if length < _MSG.size:
                    raise ValueError("message record too short")
                ch, seq, log_time, pub = _MSG.unpack_from(body, 0)
                yield (ch, seq, log_time, pub, body[_MSG.size:])
            elif op in (Opcode.SCHEMA, Opcode.CHANNEL, Opcode.METADATA, Opcode.ATTACHMENT,
                        Opcode.FOOTER):
                cls = {Opcode.SCHEMA: Schema, Opcode.CHANNEL: Channel,
                       Opcode.METADATA: Metadata, Opcode.ATTACHMENT: Attachment,
                       Opcode.FOOTER: Footer}[op]
                yield cls.read(ReadDataStream(io.BytesIO(body)))  # type: ignore[attr-defined]
                if op == Opcode.FOOTER:
                    return
            elif op == 0:
                raise ValueError("record with the reserved opcode 0 (overwritten bytes)")
        except _DAMAGE as exc:
            res.damage.append(f"damaged record at byte {start}: {_damage_reason(exc)}")
            return


def _chunk_records_full(body: bytes) -> list[Any]:
    """A chunk's records with each message's sequence and publish time (runlog's
    ``_chunk_records`` keeps log time and payload only): re-parse the messages."""
    chunk = _parse_chunk(body)
    recs = _chunk_records(chunk)  # checks sizes, bounds and the CRC
    if not any(isinstance(r, tuple) for r in recs):
        return recs
    import lz4.frame
    import zstandard

    if chunk.compression == "zstd":
        data = zstandard.decompress(chunk.data, max_output_size=chunk.uncompressed_size)
    elif chunk.compression == "lz4":
        data = lz4.frame.decompress(chunk.data)
    else:
        data = bytes(chunk.data)
    out: list[Any] = []
    off, n = 0, len(data)
    it = iter(recs)
    while off < n:
        op = data[off]
        (length,) = struct.unpack_from("<Q", data, off + 1)
        s = off + 9
        if op == Opcode.MESSAGE:
            ch, seq, log_time, pub = _MSG.unpack_from(data, s)
            out.append((ch, seq, log_time, pub, data[s + _MSG.size: s + length]))
            next(it)
        elif op in (Opcode.SCHEMA, Opcode.CHANNEL):
            out.append(next(it))
        off = s + length
    return out


def recover_mcap(src: str, out: str) -> ToolResult:
    """Every complete message of ``src`` (truncated or corrupt) into a complete ``out``."""
    _check_input(src)
    if _same_file(src, out):
        raise InputError("the output would overwrite the input", file=out)
    res = ToolResult(src, out)
    mp = manifest_path(src)
    if mp.exists():
        try:
            res.expected = {t: int(s["count"]) for t, s in
                            json.loads(mp.read_text()).get("topics", {}).items()}
        except (json.JSONDecodeError, KeyError, TypeError, ValueError):
            res.expected = None
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    size = Path(src).stat().st_size
    o = _Out(out + ".part")
    try:
        with open(src, "rb") as f:
            for rec in _walk(f, size, res):
                if isinstance(rec, tuple):
                    ch_id, seq, log_time, pub, payload = rec
                    ch = channels.get(ch_id)
                    res.messages_in += 1
                    if ch is None:
                        res.damage.append(f"message on unknown channel {ch_id} skipped")
                        continue
                    o.copy_message(ch, schemas, log_time, pub, seq, bytes(payload), res)
                else:
                    o.copy_record(rec, schemas, channels, res)
        res.topics_in = dict(res.topics_out)
        o.close("hrsg.recover", {
            "source": os.path.basename(src), "software": f"hrsg {__version__}",
            "messages": str(res.messages_out), "chunks_read": str(res.chunks_read),
            "chunks_damaged": str(res.chunks_damaged), "damage": json.dumps(res.damage),
            "complete_input": str(res.complete_input).lower()})
    except BaseException:
        o.f.close()
        Path(out + ".part").unlink(missing_ok=True)
        raise
    _commit(out)
    return res
