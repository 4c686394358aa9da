"""Recorder: what crossed the bus, as it crossed it, in MCAP with JSON Schemas; the end
protocol; backpressure through a slow service loses nothing."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import jsonschema
import msgspec
import pytest
from mcap.reader import make_reader

from pipeline.messages import Event, Heartbeat, PlantSample, encode
from services.runtime.config import RecordOptions, ReplayOptions, RunConfig
from services.runtime.pipeline_run import run_replay
from services.stages.recorder import RecorderService
from services.storage.mcap_store import iter_messages, manifest_path, verify
from services.transport import keys
from services.transport.bus import InMemoryBus
from services.transport.clock import ManualClock, WallClock
from tests.services.fakes import pipeline_off
from tests.services.synth import SynthReader, SynthSpec, source

WALL0 = 1_800_000_000_000_000_000


def _recorder(tmp_path: Path, expected: tuple[str, ...] = ("a",), clock: ManualClock | None = None
              ) -> tuple[InMemoryBus, RecorderService, ManualClock]:
    clock = clock or ManualClock(wall_start_ns=WALL0)
    cfg = RunConfig(record=RecordOptions(out=str(tmp_path / "r.mcap"), flush_period_s=0.5),
                    services=("recorder", *expected), run_id="run-1",
                    command_line=("hrsg", "replay", "x.csv"), input_sha256="ab" * 32,
                    tagmap_text="[source]\n", heartbeat_period_s=3600)
    bus = InMemoryBus()
    rec = RecorderService(cfg, bus, clock)
    rec.start()
    return bus, rec, clock


def test_payloads_as_received_schemas_log_time_metadata(tmp_path: Path) -> None:
    bus, rec, clock = _recorder(tmp_path)
    s = encode(PlantSample(t_ns=10**18, seq=0, values={"T_sh_out": 517.25},
                           quality={"T_sh_out": "good"}))
    odd = b'{"t_ns": 1000000000000000005, "values":  {}}'  # spacing kept as sent
    hb0 = encode(Heartbeat(service="a", status="running", processed=0, dropped=0, t_ns=0))
    bus.publisher(keys.sample()).put(s)
    bus.publisher("hrsg/u1/custom").put(odd)  # no schema known: schemaless channel
    bus.publisher("hrsg/u1/health/a").put(hb0)
    bus.publisher("hrsg/u1/junk").put(b"not json")  # recorded anyway, last log time
    bus.publisher("elsewhere/x").put(b"{}")  # outside hrsg/**: not ours
    bus.publisher(keys.event()).put(encode(Event(t_ns=10**18 + 9, source="a",
                                                 kind="service.end", severity="info",
                                                 text="a finished")))
    wall_at_receipt = clock.wall_ns()  # the manual clock moves only when the recorder waits
    while rec.poll(0.01):
        pass
    rec.stop()
    path = tmp_path / "r.mcap"
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        got = {ch.topic: (m.data, m.log_time, m.publish_time, sc)
               for sc, ch, m in reader.iter_messages()
               if ch.topic != keys.health("u1", "recorder")}
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        atts = {a.name: a.data for a in reader.iter_attachments()}
    assert got[keys.sample()][:3] == (s, 10**18, 10**18)
    assert got["hrsg/u1/custom"][:2] == (odd, 10**18 + 5)
    assert got["hrsg/u1/custom"][3] is None
    assert got["hrsg/u1/health/a"][1] == wall_at_receipt  # heartbeat t_ns 0 -> wall time
    assert got["hrsg/u1/junk"][0] == b"not json" and "elsewhere/x" not in got
    assert rec.unparsed == 1
    sc = got[keys.sample()][3]
    assert sc.name == "PlantSample" and sc.encoding == "jsonschema"
    jsonschema.validate(json.loads(s), json.loads(sc.data))  # the registered schema
    run = meta["hrsg.run"]
    assert run["run_id"] == "run-1" and run["input_sha256"] == "ab" * 32
    assert json.loads(run["command_line"]) == ["hrsg", "replay", "x.csv"]
    assert json.loads(run["config"])["services"] == ["recorder", "a"]
    assert run["tag_map"] == "[source]\n" and atts["tags.toml"] == b"[source]\n"
    assert json.loads(atts["config.json"])["run_id"] == "run-1"
    m = json.loads(manifest_path(path).read_text())
    assert m["sha256"] == hashlib.sha256(path.read_bytes()).hexdigest()
    assert m["topics"][keys.sample()]["count"] == 1
    assert verify(path).ok


def test_recorder_waits_for_every_service_end_or_loss(tmp_path: Path) -> None:
    bus, rec, clock = _recorder(tmp_path, expected=("a", "b"))
    tok_b = bus.declare_token(keys.health("u1", "b"))
    end_a = encode(Event(t_ns=1, source="a", kind="service.end", severity="info", text=""))
    bus.publisher(keys.event()).put(end_a)
    assert rec.poll(0.01)  # b still running
    tok_b.close()  # b vanished without service.end (crashed)
    assert rec.poll(0.01)  # waits a quiet period for stragglers
    clock.advance(1.0)
    assert not rec.poll(0.01)
    assert rec.lost_services == {"b"} and rec.ended_services == {"a"}
    rec.stop()


def test_flush_timer_closes_chunks_for_crash_safety(tmp_path: Path) -> None:
    bus, rec, clock = _recorder(tmp_path)
    pub = bus.publisher(keys.sample())
    for i in range(10):
        pub.put(b'{"t_ns": %d}' % (10**18 + i))
        rec.poll(0.0)
        clock.advance(0.6)  # > flush_period_s: every message lands in a closed chunk
    # Without finishing: the stream reader sees every message already on disk.
    seen = [m.log_time_ns for m in iter_messages(tmp_path / "r.mcap", partial_ok=True)
            if m.topic == keys.sample()]
    assert seen == [10**18 + i for i in range(10)]
    rec.request_stop(force=True)
    assert not rec.poll(0.0)
    rec.stop()


@pytest.mark.parametrize("delay_s", [0.0, 0.0005])
def test_slow_service_means_backpressure_not_loss(tmp_path: Path, delay_s: float) -> None:
    spec = SynthSpec(ticks=1500, raw_per_tick=1.0)
    cfg = RunConfig(
        replay=ReplayOptions(file="synth.csv", afap=True, progress=False),
        record=RecordOptions(out=str(tmp_path / "bp.mcap")),
        services_cfg={"extra": {"echo": "tests.services.fakes:build"},
                      "echo": {"delay_s": delay_s, "capacity": 4}, **pipeline_off()},
    )
    summary = run_replay(cfg, source=source(spec), bus=InMemoryBus(), clock=WallClock())
    assert summary.results and {r["name"] for r in summary.results} == {
        "recorder", "echo", "replay"}  # the echo is the only estimate publisher
    reader = SynthReader(spec)
    assert summary.topics[keys.sample()] == 1500
    assert summary.topics[keys.estimate()] == 1500
    assert summary.topics[keys.raw()] == len(reader.raw)
    echo = next(r for r in summary.results if r["name"] == "echo")
    assert echo["dropped"] == 0 and echo["expect_seq"] == 1500
    est = [msgspec.json.decode(m.payload)["seq"]
           for m in iter_messages(tmp_path / "bp.mcap", [keys.estimate()])]
    assert est == list(range(1500))


def test_an_event_received_twice_is_recorded_once(tmp_path: Path) -> None:
    # The supervisor re-publishes (at least once) what it sent while it could not see the
    # recorder; the same bytes again are one event. A distinct event with equal text but
    # its own seq is a second event and is kept.
    bus, rec, _ = _recorder(tmp_path)
    ev = [encode(Event(t_ns=10**18 + k, source="supervisor", kind="supervisor.gap",
                       severity="warning", text="supervisor: 5 messages lost", seq=k))
          for k in range(2)]
    pub = bus.publisher(keys.event())
    for p in (ev[0], ev[0], ev[1], ev[0]):
        pub.put(p)
    pub.put(encode(Event(t_ns=10**18 + 9, source="a", kind="service.end", severity="info",
                         text="a finished")))
    while rec.poll(0.01):
        pass
    rec.stop()
    got = [m.payload for m in iter_messages(tmp_path / "r.mcap") if m.topic == keys.event()]
    assert got[:2] == ev and len(got) == 3
    assert rec.duplicate_events == 2 and rec.result()["duplicate_events"] == 2
