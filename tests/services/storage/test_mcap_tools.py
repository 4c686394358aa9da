"""``hrsg mcap filter`` and ``hrsg mcap recover``: outputs pass the independent mcap reader
(CRC checks on), counts equal the input's selection as that reader sees it, and recovery of
files cut at random byte offsets loses at most the chunk the cut falls into."""

from __future__ import annotations

import fnmatch
import io
import json
import random
from pathlib import Path

import pytest
from mcap.data_stream import ReadDataStream
from mcap.reader import make_reader
from mcap.records import Chunk
from mcap.stream_reader import breakup_chunk

from hrsg.cli import main
from services.storage.mcap_store import McapSink, manifest_path, verify
from services.storage.mcap_tools import filter_mcap, recover_mcap

T0 = 1_714_521_600_000_000_000
TOPICS = ["hrsg/u1/sample", "hrsg/u1/raw", "hrsg/u1/event", "hrsg/u1/health/replay",
          "hrsg/u2/sample"]


def _write(path: Path, n: int = 3000, seed: int = 1) -> None:
    """A recording-shaped file: small chunks (many of them), metadata and an attachment."""
    rng = random.Random(seed)
    with open(path, "wb") as f:
        sink = McapSink(f, chunk_size_bytes=4096)
        sink.add_metadata("hrsg.run", {"run_id": "r1"})
        sink.add_attachment("config.json", "application/json", b"{}", T0)
        for i in range(n):
            topic = rng.choice(TOPICS)
            t = T0 + i * 1_000_000_000
            payload = json.dumps({"t_ns": t, "seq": i, "pad": "x" * rng.randint(0, 120)})
            sink.write(topic, payload.encode(), t)
        sink.finish()


def _messages(path: Path) -> list[tuple[str, int, int, bytes]]:
    """The independent reader, CRCs validated: (topic, log_time, sequence, data)."""
    with open(path, "rb") as f:
        r = make_reader(f, validate_crcs=True)
        return [(c.topic, m.log_time, m.sequence, bytes(m.data))
                for _, c, m in r.iter_messages(log_time_order=False)]


def _chunks(path: Path) -> list[tuple[int, int, int]]:
    """(start offset, end offset, messages) of every chunk, read with the mcap library."""
    data = path.read_bytes()
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    out = []
    for ci in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
        body = data[ci.chunk_start_offset + 9: ci.chunk_start_offset + ci.chunk_length]
        chunk = Chunk.read(ReadDataStream(io.BytesIO(body)))
        n = sum(1 for r in breakup_chunk(chunk, validate_crc=True)
                if type(r).__name__ == "Message")
        out.append((ci.chunk_start_offset, ci.chunk_start_offset + ci.chunk_length, n))
    return out


@pytest.fixture(scope="module")
def rec(tmp_path_factory: pytest.TempPathFactory) -> Path:
    p = tmp_path_factory.mktemp("tools") / "run.mcap"
    _write(p)
    return p


@pytest.mark.parametrize("globs,start,end", [
    ((), None, None),
    (("hrsg/u1/sample",), None, None),
    (("hrsg/*/sample", "hrsg/u1/health/*"), "+10m", "+30m"),
    (("hrsg/u1/event",), "2024-05-01T00:20:00Z", None),
])
def test_filter_equals_the_selection(rec: Path, tmp_path: Path, globs: tuple[str, ...],
                                     start: str | None, end: str | None) -> None:
    out = tmp_path / "f.mcap"
    res = filter_mcap(str(rec), str(out), globs, start, end)
    lo = {None: None, "+10m": T0 + 600e9, "2024-05-01T00:20:00Z": T0 + 1200e9}[start]
    hi = {None: None, "+30m": T0 + 1800e9}[end]
    want = [m for m in _messages(rec)
            if (not globs or any(fnmatch.fnmatchcase(m[0], g) for g in globs))
            and (lo is None or m[1] >= lo) and (hi is None or m[1] <= hi)]
    got = _messages(out)
    assert got == want and res.messages_out == len(want) > 0
    with open(out, "rb") as f:  # schemas and metadata as in the input
        r = make_reader(f)
        summary = r.get_summary()
        assert summary is not None
        names = {s.name for s in summary.schemas.values()}
        assert names <= {"PlantSample", "RawPoint", "Event", "Heartbeat"}
        meta = {m.name for m in r.iter_metadata()}
        assert {"hrsg.run", "hrsg.filter"} <= meta
        assert [a.name for a in r.iter_attachments()] == ["config.json"]
    assert verify(out).ok and manifest_path(out).exists()


@pytest.mark.parametrize("seed", range(3))
def test_recover_cut_files_lose_at_most_the_cut_chunk(rec: Path, tmp_path: Path,
                                                      seed: int) -> None:
    data = rec.read_bytes()
    chunks = _chunks(rec)
    assert len(chunks) > 20
    everything = _messages(rec)
    rng = random.Random(seed)
    for k in range(8):
        cut = rng.randrange(9, chunks[-1][1] + 1)
        src = tmp_path / f"cut{k}.mcap"
        src.write_bytes(data[:cut])
        out = tmp_path / f"rec{k}.mcap"
        res = recover_mcap(str(src), str(out))
        got = _messages(out)  # the independent reader, CRCs checked
        assert got == everything[: len(got)], "a prefix, in file order"
        complete = sum(n for _, end, n in chunks if end <= cut)  # chunks wholly before
        assert complete <= len(got) <= complete + max(n for *_, n in chunks)
        assert len(got) == complete, "a chunk cut anywhere is lost whole, nothing more"
        assert res.messages_out == len(got) and not res.complete_input
        assert verify(out).ok


def test_recover_skips_a_damaged_chunk_and_keeps_the_rest(rec: Path, tmp_path: Path) -> None:
    data = bytearray(rec.read_bytes())
    chunks = _chunks(rec)
    s, e, n_bad = chunks[5]
    data[(s + e) // 2] ^= 0xFF  # inside the compressed records of chunk 5
    src = tmp_path / "bad.mcap"
    src.write_bytes(bytes(data))
    out = tmp_path / "ok.mcap"
    res = recover_mcap(str(src), str(out))
    everything = _messages(rec)
    before = sum(n for *_, n in chunks[:5])
    assert _messages(out) == everything[:before] + everything[before + n_bad:]
    assert res.chunks_damaged == 1 and res.complete_input
    assert any("damaged chunk" in d for d in res.damage)


def test_cli_filter_and_recover(rec: Path, tmp_path: Path,
                                capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "s.mcap"
    assert main(["mcap", "filter", str(rec), str(out), "--topic", "hrsg/u1/sample",
                 "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    n = sum(1 for m in _messages(rec) if m[0] == "hrsg/u1/sample")
    assert rep["messages_out"] == n == rep["topics_out"]["hrsg/u1/sample"]
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(rec.read_bytes()[:50_000])
    # a damaged input: one line, exit 2, nothing written
    assert main(["mcap", "filter", str(cut), str(tmp_path / "x.mcap")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "cut.mcap" in err[0] and "recover" in err[0]
    assert not (tmp_path / "x.mcap").exists()
    assert main(["mcap", "recover", str(cut), str(tmp_path / "r.mcap")]) == 0
    assert "chunks:" in capsys.readouterr().out
