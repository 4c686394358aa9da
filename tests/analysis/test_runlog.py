"""Reading recorded runs: tables equal the messages written, damage is an InputError or
(salvage) a readable prefix, never a crash."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

import schemas
from pipeline import messages as m
from pipeline.errors import InputError
from services.storage import runlog
from tests.analysis.runs import KEY, T0_NS, analytic_run, write_mcap


@pytest.fixture(scope="module")
def small_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, object]:
    run = analytic_run(n=600, leak_on_s=200, alarm_on_s=260, false_alarm=(50, 55))
    path = run.write(tmp_path_factory.mktemp("runlog") / "small.mcap", chunk_size=8 * 1024)
    return path, run


def test_tables_equal_what_was_written(small_run: tuple[Path, object]) -> None:
    path, run = small_run
    rd = runlog.read_run(path)
    assert rd.complete and rd.unit == "u1" and not rd.warnings
    sample = rd.tables["sample"]
    written = [msg for topic, msg in run.msgs if topic == KEY + "sample"]  # type: ignore[attr-defined]
    assert len(sample) == len(written)
    assert sample["t_ns"].tolist() == [s.t_ns for s in written]
    assert sample["values.T_sh_out"].tolist() == [s.values["T_sh_out"] for s in written]
    assert set(sample["quality.T_sh_out"]) == {"good"}
    assert (sample["log_time_ns"] == sample["t_ns"]).all()
    # Raw is not decoded for the analysis, but counted.
    assert "raw" not in rd.tables
    raw = next(t for t in rd.topics if t.stream == "raw")
    assert raw.messages == 600 and raw.schema == "RawPoint"
    assert raw.first_t_ns == T0_NS and raw.last_t_ns == T0_NS + 599 * 10**9
    assert rd.run_info["run_id"] == "analytic-1"
    assert rd.sha256 is not None and len(rd.sha256) == 64


def test_all_streams_and_unknown_topics(tmp_path: Path) -> None:
    msgs = [
        (KEY + "sample", m.PlantSample(t_ns=T0_NS, seq=0, values={"T_sh_out": 517.0},
                                       quality={"T_sh_out": "good"})),
        (KEY + "health/estimator", m.Heartbeat(service="estimator", status="running",
                                               processed=1, dropped=0, t_ns=T0_NS)),
        ("other/thing", m.Event(t_ns=T0_NS, source="x", kind="k", severity="info", text="t",
                                data={"nested": {"a": 1}})),
    ]
    path = write_mcap(tmp_path / "all.mcap", msgs, {"run_id": "x"})
    rd = runlog.read_run(path, streams=None)
    assert set(rd.tables) == {"sample", "health/estimator"}
    assert rd.tables["health/estimator"]["processed"].tolist() == [1]
    topic, df = runlog.read_topic(path, "other/thing")
    assert topic == "other/thing" and df["data.nested.a"].tolist() == [1]
    topic, df = runlog.read_topic(path, "sample")
    assert topic == KEY + "sample" and len(df) == 1
    with pytest.raises(InputError, match=r"no topic 'nope'.*hrsg/u1/sample"):
        runlog.read_topic(path, "nope")


def test_undecodable_messages_are_counted_and_skipped(tmp_path: Path) -> None:
    buf = (tmp_path / "bad.mcap").open("wb")
    w = Writer(buf)
    w.start()
    sid = w.register_schema("PlantSample", "jsonschema", schemas.load_bytes("PlantSample"))
    cid = w.register_channel(KEY + "sample", "json", sid)
    good = m.PlantSample(t_ns=T0_NS, seq=0, values={"T_sh_out": 517.0},
                         quality={"T_sh_out": "good"})
    w.add_message(cid, T0_NS, m.encode(good), T0_NS)
    w.add_message(cid, T0_NS + 1, b"{not json", T0_NS + 1)
    w.add_message(cid, T0_NS + 2, b'{"t_ns": "late", "seq": 1}', T0_NS + 2)  # wrong types
    w.finish()
    buf.close()
    rd = runlog.read_run(tmp_path / "bad.mcap")
    assert len(rd.tables["sample"]) == 1
    top = next(t for t in rd.topics if t.stream == "sample")
    assert top.rejected == 2 and top.messages == 1
    assert any("2 undecodable" in w for w in rd.warnings)


def test_missing_empty_and_foreign_files(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="no such file"):
        runlog.read_run(tmp_path / "absent.mcap")
    (tmp_path / "empty.mcap").write_bytes(b"")
    with pytest.raises(InputError, match="empty"):
        runlog.read_run(tmp_path / "empty.mcap")
    (tmp_path / "text.mcap").write_text("t_ns,T_sh_out\n1,517\n")
    with pytest.raises(InputError, match="not an MCAP"):
        runlog.read_run(tmp_path / "text.mcap")
    with pytest.raises(InputError, match="directory"):
        runlog.read_run(tmp_path)


def test_truncated_recording_strict_and_salvage(small_run: tuple[Path, object],
                                                tmp_path: Path) -> None:
    path, _ = small_run
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match=r"truncated.*--salvage"):
        runlog.read_run(cut)
    rd = runlog.read_run(cut, salvage=True)
    assert not rd.complete and rd.warnings
    n = len(rd.tables["sample"])
    assert 0 < n < 600
    # What was recovered is an exact prefix of what was written.
    full = runlog.read_run(path)
    assert rd.tables["sample"]["t_ns"].tolist() == full.tables["sample"]["t_ns"].tolist()[:n]


def test_damage_at_many_offsets_never_crashes(small_run: tuple[Path, object],
                                              tmp_path: Path) -> None:
    path, _ = small_run
    data = path.read_bytes()
    rng = np.random.default_rng(7)
    offsets = sorted(set(rng.integers(0, len(data), 30).tolist()) | {0, 8, 20, len(data) - 10})
    bad = tmp_path / "bad.mcap"
    outcomes = {"error": 0, "read": 0}
    for off in offsets:
        for kind in ("truncate", "flip"):
            if kind == "truncate":
                blob = data[:off]
            else:
                b = bytearray(data)
                for j in range(off, min(off + 16, len(b))):
                    b[j] ^= 0xA5
                blob = bytes(b)
            bad.write_bytes(blob)
            for salvage in (True, False) if off % 3 == 0 else (True,):
                try:
                    rd = runlog.read_run(bad, salvage=salvage)
                except InputError as exc:
                    assert "\n" not in str(exc)
                    outcomes["error"] += 1
                    continue
                outcomes["read"] += 1
                assert len(rd.tables.get("sample", [])) <= 600
    assert outcomes["error"] > 0 and outcomes["read"] > 0


def test_several_units(tmp_path: Path) -> None:
    def s(unit: str, t: int) -> tuple[str, m.PlantSample]:
        return (f"hrsg/{unit}/sample", m.PlantSample(t_ns=t, seq=0, values={"T_sh_out": 1.0},
                                                     quality={"T_sh_out": "good"}))
    path = write_mcap(tmp_path / "units.mcap", [s("u2", 1), s("u1", 2), s("u1", 3)])
    rd = runlog.read_run(path)
    assert rd.unit == "u1" and len(rd.tables["sample"]) == 2
    assert any("several units" in w for w in rd.warnings)
    assert len(runlog.read_run(path, unit="u2").tables["sample"]) == 1


def test_truth_file(tmp_path: Path) -> None:
    p = tmp_path / "x.csv.truth.csv"
    p.write_text("t_ns,leak_kg_s,T_sh_out\n1,0.0,517\n2,0.5,516\n")
    df = runlog.read_truth(p)
    assert df["t_ns"].dtype == np.int64 and df["leak_kg_s"].tolist() == [0.0, 0.5]
    (tmp_path / "bad.csv").write_text("time,leak\n1,2\n")
    with pytest.raises(InputError, match="no column 't_ns'"):
        runlog.read_truth(tmp_path / "bad.csv")
    (tmp_path / "bad2.csv").write_text("t_ns,leak_kg_s\n1,0\nsoon,0\n")
    with pytest.raises(InputError, match=r"bad2.csv:3"):
        runlog.read_truth(tmp_path / "bad2.csv")


def test_truth_is_found_beside_the_input(tmp_path: Path) -> None:
    run = analytic_run(n=5)
    mc = run.write(tmp_path / "r.mcap")
    rd = runlog.read_run(mc)
    assert runlog.find_truth(rd) is None
    (tmp_path / "analytic.csv.truth.csv").write_text("t_ns,leak_kg_s\n1,0\n")
    assert runlog.find_truth(runlog.read_run(mc)) == tmp_path / "analytic.csv.truth.csv"


def test_reads_from_a_recorder_that_never_finished(tmp_path: Path) -> None:
    # The recorder was killed: no summary, no footer, but whole chunks were flushed.
    run = analytic_run(n=300)
    f = io.BytesIO()
    w = Writer(f, chunk_size=4 * 1024)
    w.start()
    ids: dict[str, int] = {}
    for topic, msg in run.msgs:
        if topic not in ids:
            name = type(msg).__name__
            ids[topic] = w.register_channel(
                topic, "json", w.register_schema(name, "jsonschema", schemas.load_bytes(name)))
        w.add_message(ids[topic], msg.t_ns, m.encode(msg), msg.t_ns)
    w.flush()  # closes the open chunk, as the recorder does on its timer
    (tmp_path / "killed.mcap").write_bytes(f.getvalue())
    with pytest.raises(InputError, match="no footer"):
        runlog.read_run(tmp_path / "killed.mcap")
    rd = runlog.read_run(tmp_path / "killed.mcap", salvage=True)
    assert len(rd.tables["sample"]) == 300


@pytest.mark.parametrize("kind", ["lz4", "none", "unchunked"])
def test_other_mcap_encodings_read_the_same(kind: str, small_run: tuple[Path, object],
                                            tmp_path: Path) -> None:
    path, run = small_run
    f = (tmp_path / f"{kind}.mcap").open("wb")
    w = Writer(f, chunk_size=4096, use_chunking=kind != "unchunked",
               compression=CompressionType.LZ4 if kind == "lz4" else CompressionType.NONE)
    w.start()
    ids: dict[str, int] = {}
    for topic, msg in run.msgs:  # type: ignore[attr-defined]
        if topic not in ids:
            name = type(msg).__name__
            ids[topic] = w.register_channel(
                topic, "json", w.register_schema(name, "jsonschema", schemas.load_bytes(name)))
        w.add_message(ids[topic], msg.t_ns, m.encode(msg), msg.t_ns)
    w.finish()
    f.close()
    ref = runlog.read_run(path)
    got = runlog.read_run(tmp_path / f"{kind}.mcap")
    assert got.complete
    for stream, df in ref.tables.items():
        assert got.tables[stream].equals(df), stream


def test_a_damaged_chunk_is_skipped_and_the_rest_read(small_run: tuple[Path, object],
                                                      tmp_path: Path) -> None:
    path, _ = small_run
    data = bytearray(path.read_bytes())
    with path.open("rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes  # type: ignore[union-attr]
    victim = chunks[len(chunks) // 2]
    mid = victim.chunk_start_offset + victim.chunk_length - 40  # inside its compressed data
    data[mid : mid + 8] = b"\xff" * 8
    (tmp_path / "hole.mcap").write_bytes(bytes(data))
    with pytest.raises(InputError, match="damaged chunk"):
        runlog.read_run(tmp_path / "hole.mcap")
    rd = runlog.read_run(tmp_path / "hole.mcap", salvage=True)
    t = rd.tables["sample"]["t_ns"].to_numpy()
    full = runlog.read_run(path).tables["sample"]["t_ns"].to_numpy()
    assert 0 < len(t) < len(full)
    assert t[-1] == full[-1]  # chunks after the hole were read
    assert set(t) <= set(full)
