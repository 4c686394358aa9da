"""MCAP store: the fast message path equals mcap-python's byte for byte; the official reader
(CRC validation) reads what we write; verify catches damage and tampering."""

from __future__ import annotations

import hashlib
import io
import json
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader

from services.storage.mcap_store import (
    McapSink,
    Recording,
    RecordingHeader,
    manifest_path,
    verify,
)

TOPICS = ["hrsg/u1/sample", "hrsg/u1/raw", "hrsg/u1/event", "hrsg/u1/health/replay", "x/y"]
MSGS = st.lists(st.tuples(st.sampled_from(TOPICS), st.binary(min_size=0, max_size=80),
                          st.integers(0, 2**63 - 1), st.booleans()), max_size=300)


def _write(msgs: list[tuple[str, bytes, int, bool]], fast: bool, chunk: int,
           many: bool = False) -> bytes:
    """The file of ``msgs`` (a flag: flush after it); ``many``: through ``write_many``, one
    call per run of messages between flushes."""
    b = io.BytesIO()
    sink = McapSink(b, fast=fast, chunk_size_bytes=chunk)
    sink.add_metadata("hrsg.run", {"run_id": "x"})
    batch: list[tuple[str, bytes, int]] = []
    for topic, data, t, flush in msgs:
        if many:
            batch.append((topic, data, t))
        else:
            sink.write(topic, data, t)
        if flush:
            sink.write_many(batch)
            batch = []
            sink.flush()
    sink.write_many(batch)
    sink.finish()
    return b.getvalue()


@settings(max_examples=60, deadline=None)
@given(MSGS, st.sampled_from([64, 1000, 1 << 20]))
def test_fast_message_path_is_byte_identical(msgs: list[tuple[str, bytes, int, bool]],
                                             chunk: int) -> None:
    official = _write(msgs, False, chunk)
    assert _write(msgs, True, chunk) == official
    assert _write(msgs, True, chunk, many=True) == official
    assert _write(msgs, False, chunk, many=True) == official


def test_official_reader_reads_back_with_crcs() -> None:
    msgs = [(TOPICS[i % 5], f'{{"t_ns":{i}}}'.encode(), 10**18 + i, i % 97 == 0)
            for i in range(3000)]
    data = _write(msgs, True, 4096)
    got = [(ch.topic, m.data, m.log_time, m.publish_time)
           for _, ch, m in make_reader(io.BytesIO(data), validate_crcs=True).iter_messages()]
    assert got == [(t, d, ts, ts) for t, d, ts, _ in msgs]
    summary = make_reader(io.BytesIO(data)).get_summary()
    assert summary is not None
    by_topic = {ch.topic: ch for ch in summary.channels.values()}
    assert summary.schemas[by_topic["hrsg/u1/sample"].schema_id].name == "PlantSample"
    assert summary.schemas[by_topic["hrsg/u1/sample"].schema_id].encoding == "jsonschema"
    assert by_topic["x/y"].schema_id == 0  # unknown key: recorded schemaless
    assert all(ch.message_encoding == "json" for ch in by_topic.values())
    # The stream reader with CRC validation walks every record to the end.
    assert sum(1 for _ in StreamReader(io.BytesIO(data), validate_crcs=True).records) > 3000


def _recording(tmp_path: Path, n: int = 2000, **kw: object) -> Recording:
    rec = Recording(str(tmp_path / "run.mcap"),
                    RecordingHeader({"run_id": "r1"}, (("config.json", "application/json",
                                                         b"{}"),)), run_id="r1", **kw)
    for i in range(n):
        rec.write("hrsg/u1/sample", json.dumps({"t_ns": 10**18 + i * 10**9, "seq": i}).encode(),
                  10**18 + i * 10**9)
    rec.close()
    return rec


def test_manifest_matches_independent_hash_and_counts(tmp_path: Path) -> None:
    rec = _recording(tmp_path)
    path = Path(rec.files[0])
    m = json.loads(manifest_path(path).read_text())
    assert m["sha256"] == hashlib.sha256(path.read_bytes()).hexdigest()
    assert m["topics"]["hrsg/u1/sample"] == {"count": 2000, "first_t_ns": 10**18,
                                             "last_t_ns": 10**18 + 1999 * 10**9,
                                             "schema": "PlantSample"}
    assert verify(path).ok


def test_verify_catches_corruption_truncation_and_tampering(tmp_path: Path) -> None:
    rec = _recording(tmp_path, n=5000)
    path = Path(rec.files[0])
    good = path.read_bytes()
    # A flipped byte in the middle (inside a compressed chunk).
    bad = bytearray(good)
    bad[len(bad) // 2] ^= 0xFF
    path.write_bytes(bytes(bad))
    rep = verify(path)
    assert not rep.ok
    # Truncated (as after a crash).
    path.write_bytes(good[: len(good) * 2 // 3])
    rep = verify(path)
    assert not rep.ok and "truncated" in rep.problems[0]
    # Intact file, manifest changed.
    path.write_bytes(good)
    mp = manifest_path(path)
    m = json.loads(mp.read_text())
    m["topics"]["hrsg/u1/sample"]["count"] += 1
    mp.write_text(json.dumps(m))
    rep = verify(path)
    assert not rep.ok and any("count" in p for p in rep.problems)
    mp.unlink()
    assert not verify(path).ok and verify(path, require_manifest=False).ok


@pytest.mark.parametrize("how", ["size", "duration"])
def test_split_files_are_each_complete_and_chained(tmp_path: Path, how: str) -> None:
    kw = {"split_size_mb": 0.02} if how == "size" else {"split_duration_s": 600.0}
    rec = _recording(tmp_path, n=3000, **kw)
    assert len(rec.files) > 2
    total = 0
    for i, f in enumerate(rec.files):
        assert Path(f).name == f"run-{i:04d}.mcap"
        assert verify(f).ok
        m = json.loads(manifest_path(f).read_text())
        nxt = rec.files[i + 1] if i + 1 < len(rec.files) else None
        assert m["next_file"] == (None if nxt is None else Path(nxt).name)
        total += m["topics"]["hrsg/u1/sample"]["count"]
        with open(f, "rb") as fh:
            r = make_reader(fh)
            assert "hrsg.run" in [x.name for x in r.iter_metadata()]
        if how == "duration":
            span = m["topics"]["hrsg/u1/sample"]["last_t_ns"] - \
                m["topics"]["hrsg/u1/sample"]["first_t_ns"]
            assert span < 600 * 10**9
    assert total == 3000
