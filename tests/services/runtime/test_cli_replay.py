"""`hrsg replay`, `hrsg verify`, `hrsg mcap info` end to end: real historian reader, real
Zenoh, real MCAP files, checked with the mcap reader and the historian's own accounting."""

from __future__ import annotations

import json
from pathlib import Path

import msgspec
import numpy as np
import pytest

from hrsg.cli import main
from pipeline.historian import inspect_file, load_tagmap
from pipeline.messages import Event, PlantSample, RawPoint
from services.storage.mcap_store import (
    iter_messages,
    manifest_path,
    scan,
    stream_digests,
    topic_digests,
    verify,
)
from services.transport import keys
from tests.services.export import Export, write_export
from tests.services.fakes import pipeline_off

pytestmark = pytest.mark.zenoh


@pytest.fixture(scope="module")
def export_1h(tmp_path_factory: pytest.TempPathFactory) -> Export:
    # 1 h is enough for every test here (the split test cuts it into >= 4 parts) and keeps
    # the full pipeline's identification and per-tick work small.
    return write_export(tmp_path_factory.mktemp("exp") / "unit1.csv", hours=1.0, seed=3)


def _replay(args: list[str], capsys: pytest.CaptureFixture[str] | None = None) -> int:
    return main(["-q", "replay", *args])


RECORD_ONLY = ["--services", "replay,recorder"]  # what these tests check: no models


def _streams(path: Path) -> tuple[list[PlantSample], list[RawPoint], list[Event]]:
    s, r, e = [], [], []
    for m in iter_messages(path):
        if m.topic == keys.sample():
            s.append(msgspec.json.decode(m.payload, type=PlantSample))
        elif m.topic == keys.raw():
            r.append(msgspec.json.decode(m.payload, type=RawPoint))
        elif m.topic == keys.event():
            e.append(msgspec.json.decode(m.payload, type=Event))
    return s, r, e


def test_every_tick_once_and_every_used_row(export_1h: Export, tmp_path: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    """A record-only replay (``--services replay,recorder``): every tick once, every used
    row once, nothing else recorded; the recording says which services ran and the
    analysis which KPIs it cannot compute, without failing."""
    out = tmp_path / "run.mcap"
    assert _replay([str(export_1h.csv), "--afap", "--record", str(out), *RECORD_ONLY]) == 0
    summary = capsys.readouterr().out
    assert f"{export_1h.ticks:,} ticks" in summary and str(out) in summary
    acc = inspect_file(export_1h.csv, load_tagmap(export_1h.tags))  # the reader's own count
    s, raw, ev = _streams(out)
    assert len(s) == export_1h.ticks == acc.ticks
    assert [x.seq for x in s] == list(range(len(s)))
    t = np.array([x.t_ns for x in s])
    assert t[0] == export_1h.first_ns and t[-1] == export_1h.last_ns and np.all(np.diff(t) > 0)
    assert len(raw) == acc.rows_used == export_1h.rows
    assert [r.seq for r in raw] == list(range(len(raw)))
    assert sorted(r.line for r in raw) == list(range(2, export_1h.rows + 2))  # every line once
    assert sum(r.value is None for r in raw) == 5  # the digital states: null values
    # the replay's own last events (the other services end after it, in any order)
    assert [e.kind for e in ev if e.source == "replay"][-2:] == ["replay.end", "service.end"]
    assert verify(out).ok
    rec = scan(out)
    assert {keys.stream_name(t) for t, n in rec.topics.items() if n} == {
        "raw", "sample", "event", "health"}
    assert rec.metadata["hrsg.run"]["services"] == "recorder,replay"
    capsys.readouterr()
    assert main(["analyze", str(out), "--json", str(tmp_path / "k.json")]) == 0
    kpis = json.loads((tmp_path / "k.json").read_text())
    note = next(n for n in kpis["notes"] if n.startswith("not computed"))
    assert "the recording ran recorder, replay" in note and "leak detection delay" in note
    assert kpis["leak_detection_delay_s"] is None and kpis["rmse_c"] is not None


def test_same_file_same_payloads_whatever_speed_or_layout(export_1h: Export,
                                                          tmp_path: Path) -> None:
    """The whole pipeline on the same window: as fast as possible in threads and in one
    process per service, paced at 60x and at 5x: every stream the same messages in the same
    order (ordered digests per publisher stream; health excluded, it holds wall time)."""
    runs = {
        "threads-afap": ["--afap"],
        "processes-afap": ["--afap", "--processes"],
        "threads-speed-60": ["--speed", "60"],
        "threads-speed-5": ["--speed", "5"],
    }
    digests = {}
    for name, extra in runs.items():
        out = tmp_path / f"{name}.mcap"
        assert _replay([str(export_1h.csv), "--end", "+40s", "--fit-hours", "0.2",
                        "--record", str(out), *extra]) == 0
        digests[name] = stream_digests(out)
    base = digests["threads-afap"]
    assert {keys.sample(), keys.raw(), keys.command(), keys.gains(), keys.estimate(),
            keys.leak(), f"{keys.event()}@replay", f"{keys.event()}@estimator"} <= set(base)
    for name, d in digests.items():
        assert d == base, name


def test_corrupt_and_truncated_mcap_one_line_exit_2(export_1h: Export, tmp_path: Path,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    good = tmp_path / "good.mcap"
    assert _replay([str(export_1h.csv), "--afap", "--end", "+20m", "--record", str(good),
                    *RECORD_ONLY]) == 0
    capsys.readouterr()
    data = good.read_bytes()
    trunc = tmp_path / "trunc.mcap"
    trunc.write_bytes(data[: len(data) // 2])
    flipped = tmp_path / "flip.mcap"
    b = bytearray(data)
    b[len(b) // 2] ^= 0x5A
    flipped.write_bytes(bytes(b))
    notmcap = tmp_path / "not.mcap"
    notmcap.write_bytes(b"hello")
    for path in (trunc, flipped):
        for argv in (["verify", str(path)], ["replay", str(path), "--afap", "--services",
                                              "replay"]):
            rc = main(["-q", *argv])
            err = capsys.readouterr().err.strip().splitlines()
            assert rc == 2, (argv, err)
            assert len(err) == 1 and str(path) in err[0] and "Traceback" not in err[0], err
    assert main(["verify", str(notmcap)]) == 2
    assert main(["mcap", "info", str(trunc)]) == 2
    capsys.readouterr()
    assert main(["verify", str(good)]) == 0
    assert "OK" in capsys.readouterr().out


def test_mcap_info_summarises(export_1h: Export, tmp_path: Path,
                              capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "i.mcap"
    assert _replay([str(export_1h.csv), "--afap", "--end", "+10m", "--record", str(out),
                    *RECORD_ONLY]) == 0
    capsys.readouterr()
    assert main(["mcap", "info", str(out), "--json", "--digests"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["complete"] and info["manifest"]
    assert info["topics"][keys.sample()]["count"] == 601
    assert info["topics"][keys.sample()]["schema"] == "PlantSample"
    assert info["metadata"]["hrsg.run"]["input_file"] == str(export_1h.csv)
    assert info["digests"][keys.sample()] == topic_digests(out)[keys.sample()]
    assert main(["mcap", "info", str(out)]) == 0
    text = capsys.readouterr().out
    assert keys.sample() in text and "PlantSample" in text and "manifest: present" in text


def test_replay_of_an_mcap_recording_gives_the_same_samples(export_1h: Export,
                                                            tmp_path: Path) -> None:
    first = tmp_path / "first.mcap"
    again = tmp_path / "again.mcap"
    assert _replay([str(export_1h.csv), "--afap", "--end", "+30m", "--record", str(first),
                    *RECORD_ONLY]) == 0
    assert _replay([str(first), "--afap", "--record", str(again), *RECORD_ONLY]) == 0
    d1, d2 = topic_digests(first), topic_digests(again)
    assert d1[keys.sample()] == d2[keys.sample()] and d1[keys.raw()] == d2[keys.raw()]
    assert manifest_path(again).exists()


def test_processes_slow_service_loses_nothing(export_1h: Export, tmp_path: Path) -> None:
    """One process per service, a slow consumer with a tiny queue: backpressure across
    processes, every tick processed once, everything recorded."""
    from services.runtime.config import RecordOptions, ReplayOptions, RunConfig
    from services.runtime.pipeline_run import run_replay

    out = tmp_path / "slow.mcap"
    cfg = RunConfig(
        replay=ReplayOptions(file=str(export_1h.csv), afap=True, end="+20m", progress=False),
        record=RecordOptions(out=str(out)), processes=True,
        services_cfg={"extra": {"echo": "tests.services.fakes:build"},
                      "echo": {"delay_s": 0.0005, "capacity": 4}, **pipeline_off()},
    )
    summary = run_replay(cfg)
    assert summary.processes and summary.ticks == 1201
    assert {r["name"] for r in summary.results} == {"recorder", "echo", "replay"}
    assert summary.topics[keys.sample()] == summary.topics[keys.estimate()] == 1201
    echo = next(r for r in summary.results if r["name"] == "echo")
    assert echo["dropped"] == 0 and echo["expect_seq"] == 1201
    est = [msgspec.json.decode(m.payload)["seq"] for m in iter_messages(out, [keys.estimate()])]
    assert est == list(range(1201))


def test_real_plant_data_replays_every_tick(xinan_csv: Path, tmp_path: Path) -> None:
    """The Xin'an CFB boiler export (real DCS data, wide, 30 s): replay and recorder over
    Zenoh account for every tick and every used cell (the pipeline services on this file:
    tests/services/runtime/test_replay_e2e.py)."""
    from services.runtime.config import RecordOptions, ReplayOptions, RunConfig
    from services.runtime.pipeline_run import run_replay

    tags = Path(__file__).resolve().parents[3] / "recordings" / "tagmaps" / "xinan-cfb.toml"
    out = tmp_path / "xinan.mcap"
    cfg = RunConfig(replay=ReplayOptions(file=str(xinan_csv), tags=str(tags), afap=True,
                                         progress=False),
                    record=RecordOptions(out=str(out)), services_cfg=pipeline_off())
    summary = run_replay(cfg, quiet=True)
    assert summary.ticks == 14401
    acc = inspect_file(xinan_csv, load_tagmap(tags))
    # the summary accounts for every input row, as the reader does
    assert (summary.rows_read, summary.rows_used, summary.rows_rejected) == (
        acc.rows_read, acc.rows_used, dict(sorted(acc.rows_rejected.items())))
    assert summary.rows_read == summary.rows_used + sum(summary.rows_rejected.values())
    assert f"input: {acc.rows_read:,} rows read" in summary.format()
    s, raw, _ = _streams(out)
    assert len(s) == acc.ticks and [x.seq for x in s] == list(range(acc.ticks))
    assert np.all(np.diff([x.t_ns for x in s]) == 30 * 10**9)  # the tag map's 30 s period
    # A wide file: one raw row per used value (cell), every line once per mapped signal.
    assert len(raw) == acc.values_used == sum(sc.used for sc in acc.signals.values())
    assert len({(r.line, r.signal) for r in raw}) == len(raw)
    assert verify(out).ok


def test_split_by_recorded_duration(export_1h: Export, tmp_path: Path) -> None:
    out = tmp_path / "split.mcap"
    assert _replay([str(export_1h.csv), "--afap", "--record", str(out),
                    "--split-duration", "15m", *RECORD_ONLY]) == 0
    files = sorted(tmp_path.glob("split-*.mcap"))
    assert len(files) >= 4
    seqs: list[int] = []
    for f in files:
        assert verify(f).ok
        s = [msgspec.json.decode(m.payload, type=PlantSample)
             for m in iter_messages(f, [keys.sample()])]
        if s:
            assert s[-1].t_ns - s[0].t_ns < 15 * 60 * 10**9
        seqs += [x.seq for x in s]
    assert seqs == list(range(export_1h.ticks))


def test_run_replay_resolves_the_model_once_before_the_services(export_1h: Export,
                                                                tmp_path: Path) -> None:
    """`run_replay` called directly (demo, benchmarks) prepares the run's model like
    `hrsg replay`: it travels in the configuration to every service, and the estimator and
    the leak detector run on that one model."""
    from dataclasses import replace

    from services.runtime.config import RecordOptions, ReplayOptions, RunConfig
    from services.runtime.pipeline_run import prepare, run_replay
    from services.stages.model import RunModel, resolve, with_model_options

    cfg = with_model_options(RunConfig(
        replay=ReplayOptions(file=str(export_1h.csv), afap=True, end="+5m", progress=False),
        record=RecordOptions(out=str(tmp_path / "m.mcap"))), fit_hours=0.25)
    ready, src = prepare(cfg)
    assert src is not None
    src.close()
    prepared = ready.model
    assert prepared is not None
    rm = RunModel.from_prepared(prepared)
    assert rm.window is not None and rm.window[2] == 0.25 * 3600 + 1  # first 0.25 h, 1 s
    assert (tmp_path / "m.model.toml").read_text() == rm.toml  # beside the recording
    again, src = prepare(ready)  # prepared once: kept as it is
    assert src is not None
    src.close()
    assert again.model is prepared
    off, src = prepare(cfg, model=False)  # hrsg serve NAME: the service resolves it
    assert src is not None
    src.close()
    assert off.model is None
    assert resolve(replace(off, services=ready.services)).sha256 == rm.sha256  # same model
    summary = run_replay(cfg, quiet=True)
    by = {r["name"]: r for r in summary.results}
    assert by["estimator"]["model_sha256"] == rm.sha256
    run_cfg = json.loads(_run_metadata(tmp_path / "m.mcap")["config"])
    assert run_cfg["model"]["toml"] == rm.toml  # recorded


def _run_metadata(path: Path) -> dict[str, str]:
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        for m in make_reader(f).iter_metadata():
            if m.name == "hrsg.run":
                return dict(m.metadata)
    raise AssertionError("no hrsg.run metadata")


def test_a_window_outside_the_file_is_a_one_line_error(export_1h: Export, tmp_path: Path,
                                                       capsys: pytest.CaptureFixture[str]
                                                       ) -> None:
    # --start after the last tick (or --end before the first) holds no tick: exit 2 with
    # the file's span, not an empty run that looks like a success.
    out = tmp_path / "none.mcap"
    for window in (["--start", "+2h"], ["--end", "2000-01-01T00:00:00Z"]):
        rc = _replay([str(export_1h.csv), "--afap", *window, "--record", str(out),
                      *RECORD_ONLY])
        err = capsys.readouterr().err.strip().splitlines()
        assert rc == 2, (window, err)
        assert len(err) == 1 and "holds no tick" in err[0] and "spans" in err[0], err
        assert str(export_1h.csv) in err[0] and "Traceback" not in err[0]
