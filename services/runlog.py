"""Read a recorded run (MCAP) into per-stream tables for the analysis (pipeline.report).

Layout read (the recorder's): one channel per key expression (topic = key, e.g.
``hrsg/u1/sample``), schema name = message type (``schemas.STREAM_SCHEMAS``), JSON
messages (msgspec encoding of ``pipeline.messages``), ``log_time = t_ns``, a metadata
record ``hrsg.run`` (``services.recorder.run_metadata``) and the audit manifest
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
import json
import logging
import struct
import zlib
from collections.abc import Callable, Collection, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import msgspec
import pandas as pd
from mcap.exceptions import McapError
from mcap.records import Channel, Chunk, DataEnd, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk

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
# Errors the mcap reader and decompressors raise on damaged bytes.
try:  # pragma: no branch
    from zstandard import ZstdError
except ImportError:  # pragma: no cover - zstandard is a dependency
    ZstdError = McapError  # type: ignore[misc,assignment]
_DAMAGE = (McapError, struct.error, ValueError, EOFError, ZstdError, RuntimeError,
           UnicodeDecodeError, OverflowError, KeyError, IndexError, zlib.error, MemoryError)


def split_topic(topic: str) -> tuple[str | None, str]:
    """``hrsg/u1/health/estimator`` -> ``("u1", "health/estimator")``; others -> (None, topic)."""
    parts = topic.split("/")
    if len(parts) >= 3 and parts[0] == "hrsg":
        return parts[1], "/".join(parts[2:])
    return None, topic


def _flatten(d: dict[str, Any], prefix: str, out: dict[str, Any]) -> None:
    for k, v in d.items():
        name = f"{prefix}{k}"
        if isinstance(v, dict):
            _flatten(v, f"{name}.", out)
        else:
            out[name] = v


@dataclass
class _Topic:
    topic: str
    schema: str
    rows: list[dict[str, Any]] = field(default_factory=list)  # decoded messages
    seen: int = 0  # messages of this channel in the file
    rejected: int = 0
    first: int | None = None
    last: int | None = None


@dataclass
class _Scan:
    topics: dict[int, _Topic] = field(default_factory=dict)  # channel id -> topic
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    damage: str | None = None  # first damage found, as a reason
    footer: bool = False
    messages: int = 0


def _decoder(schema_name: str, stream: str) -> Callable[[bytes], dict[str, Any]]:
    """bytes -> flat row. Typed (validating) for our message types, generic JSON otherwise."""
    name = schema_name or schemas.STREAM_SCHEMAS.get(stream.split("/")[0], "")
    typ = _TYPES.get(name)
    if typ is not None:
        dec = msgspec.json.Decoder(typ)

        def typed(data: bytes) -> dict[str, Any]:
            row: dict[str, Any] = {}
            _flatten(msgspec.to_builtins(dec.decode(data)), "", row)
            return row

        return typed
    generic = msgspec.json.Decoder()

    def untyped(data: bytes) -> dict[str, Any]:
        obj = generic.decode(data)
        if not isinstance(obj, dict):
            raise msgspec.ValidationError("message is not a JSON object")
        row: dict[str, Any] = {}
        _flatten(obj, "", row)
        return row

    return untyped


def _records(f: IO[bytes], size: int, scan: _Scan) -> Iterator[Any]:
    """Records front to back; chunks opened one by one so a bad chunk is skipped, not fatal."""
    reader = StreamReader(f, emit_chunks=True, validate_crcs=True, record_size_limit=size)
    it = iter(reader.records)
    while True:
        try:
            rec = next(it)
        except StopIteration:
            return
        except _DAMAGE as exc:
            scan.damage = scan.damage or _reason(exc, f)
            return
        if isinstance(rec, Chunk):
            try:
                inner = breakup_chunk(rec, validate_crc=True)
            except _DAMAGE as exc:
                scan.damage = scan.damage or f"a damaged chunk was skipped ({_reason(exc)})"
                continue
            yield from inner
        else:
            yield rec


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
    decoders: dict[int, Callable[[bytes], dict[str, Any]]] = {}
    size = path.stat().st_size
    if size == 0:
        raise InputError("empty file, not an MCAP recording", file=str(path))
    with path.open("rb") as f:
        for rec in _records(f, size, scan):
            if isinstance(rec, Schema):
                schema_names[rec.id] = rec.name
            elif isinstance(rec, Channel):
                channels[rec.id] = rec
            elif isinstance(rec, Message):
                scan.messages += 1
                ch = channels.get(rec.channel_id)
                if ch is None:
                    scan.damage = scan.damage or "a message refers to an unknown channel"
                    continue
                top = scan.topics.get(ch.id)
                if top is None:
                    top = scan.topics[ch.id] = _Topic(ch.topic, schema_names.get(ch.schema_id, ""))
                top.seen += 1
                top.first = rec.log_time if top.first is None else min(top.first, rec.log_time)
                top.last = rec.log_time if top.last is None else max(top.last, rec.log_time)
                if not want(ch.topic):
                    continue  # counted only, not decoded
                dec = decoders.get(ch.id)
                if dec is None:
                    dec = decoders[ch.id] = _decoder(top.schema, split_topic(ch.topic)[1])
                try:
                    row = dec(rec.data)
                except (msgspec.DecodeError, msgspec.ValidationError, UnicodeDecodeError):
                    top.rejected += 1
                    continue
                row["log_time_ns"] = rec.log_time
                top.rows.append(row)
            elif isinstance(rec, Metadata):
                scan.metadata[rec.name] = dict(rec.metadata)
            elif isinstance(rec, Footer):
                scan.footer = True
            elif isinstance(rec, DataEnd):
                pass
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


def _table(rows: list[dict[str, Any]]) -> pd.DataFrame:
    return pd.DataFrame.from_records(rows) if rows else pd.DataFrame()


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
            tables[s] = _table(top.rows)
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
    return found[0].topic, _table(found[0].rows)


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
