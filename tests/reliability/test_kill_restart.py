"""SIGKILL (and SIGSTOP: a hung service) each service in turn during a supervised
`hrsg up` run: every one is restarted, the run completes, every gap is reported, and the
recordings are valid (the killed recorder's file readable up to its last chunk)."""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import msgspec
import pytest

from services.storage.mcap_store import verify
from services.storage.runlog import read_run
from services.transport import keys
from services.transport.zenoh_bus import ZenohBus, ZenohOptions, free_tcp_port
from tests.reliability.helpers import (
    Recorded,
    finish,
    recordings,
    site_services,
    spawn_up,
    wait_child,
    write_site,
)
from tests.services.export import write_export

pytestmark = pytest.mark.zenoh
OUTPUT = {"estimator": "estimate", "leakage": "leak", "gains": "gains", "controller": "command"}


def _site(tmp: Path, speed: float) -> Path:
    return write_site(tmp / "site.toml", f"""
unit = "u1"
[replay]
file = "unit1.csv"
speed = {speed}
[record]
out = "run.mcap"
flush_period_s = 0.2
[services.supervisor]
backoff_initial_s = 0.2
heartbeat_timeout_s = 3.0
""")


def test_each_service_killed_in_turn_is_restarted_and_the_gap_reported(tmp_path: Path) -> None:
    write_export(tmp_path / "unit1.csv", hours=0.8, seed=21)
    site = _site(tmp_path, speed=180.0)
    names = site_services(site)
    pipeline = [n for n in names if n not in ("recorder", "replay")]
    hung = pipeline[0] if pipeline else None  # this one is stopped (SIGSTOP), not killed
    order = ["recorder", *pipeline, "replay"]
    port = free_tcp_port()
    watch = ZenohBus.open(ZenohOptions(connect=(f"tcp/127.0.0.1:{port}",), listen=()))
    samples = watch.subscribe(keys.sample(), capacity=100_000)
    up = spawn_up(site, "--listen", f"tcp/127.0.0.1:{port}")
    try:
        assert samples.recv(60.0) is not None  # everyone is past the barrier: ticks flow
        time.sleep(0.5)
        for n in order:
            pid = wait_child(up, n)
            os.kill(pid, signal.SIGSTOP if n == hung else signal.SIGKILL)
            wait_child(up, n, not_pid=pid, timeout_s=20.0)
            time.sleep(1.5 if n != "replay" else 0.5)
        rc, err = finish(up, 120.0)
    finally:
        if up.poll() is None:
            up.kill()
        watch.close()
    assert rc == 0, err
    out = tmp_path / "run.mcap"
    files = recordings(out)
    assert [f.name for f in files] == ["run.mcap", "run.r1.mcap"]
    rep = verify(files[1])
    assert rep.ok, rep.problems  # the restarted recorder's file: finished, manifest agrees
    assert not verify(files[0]).ok  # the killed one has no footer ...
    first = read_run(files[0], salvage=True)  # ... but reads up to its last chunk
    assert not first.complete and len(first.tables["sample"]) > 0
    rec = Recorded.read(files)
    r1 = Recorded.read(files[1:])

    # every kill was reported, with its reason, and restarted
    restarts = {e.data["service"]: e for e in rec.events_of("supervisor.restart")}
    assert set(restarts) == set(order), err
    for n in order:
        want = "hung" if n == hung else "killed by signal 9"
        assert restarts[n].data["reason"] == want and restarts[n].severity == "alarm"

    # the run completed: the replay's end, and every service's end, in the last file
    ends = r1.events_of("replay.end")
    assert len(ends) == 1 and not ends[0].data["interrupted"]
    last_seq = ends[0].data["last_seq"]
    ended = {e.source for e in r1.events_of("service.end")}
    assert set(names) - {"recorder"} <= ended

    # samples: seq 0..last_seq, the only ones missing are the recorder's down time, which
    # the supervisor reported (what the killed recorder had not flushed is lost before it)
    seqs: dict[int, bytes] = {}
    for payload in rec.by_topic[keys.sample()]:
        s = msgspec.json.decode(payload)["seq"]
        assert seqs.setdefault(s, payload) == payload  # a re-sent tick is the same tick
    missing = sorted(set(range(last_seq + 1)) - set(seqs))
    unrec = rec.events_of("supervisor.unrecorded")
    assert len(unrec) == 1
    r0_last = max(msgspec.json.decode(p)["seq"] for p in
                  Recorded.read(files[:1]).by_topic[keys.sample()])
    assert missing and missing[0] == r0_last + 1
    assert missing == list(range(missing[0], missing[-1] + 1))  # one run
    # The range opens at the first sample the supervisor drains after the recorder's token
    # went. Samples still in flight to the supervisor then, which the recorder had written,
    # are counted too (seen once on a loaded machine: 22 ticks); at most
    # the same 0.25 s of wall time as at the end.
    assert unrec[0].data["from_seq"] >= missing[0] - 45, (missing[0], unrec[0].data)
    # The supervisor closes the range when it sees the recorder's token again; the replay's
    # session learns of the new subscriber on its own path, so a few ticks after the token
    # may still miss it: at most 0.25 s of wall time (45 ticks at 180x) beyond the report.
    assert missing[-1] - unrec[0].data["to_seq"] <= 45, (missing[-1], unrec[0].data)
    ts = [msgspec.json.decode(seqs[s])["t_ns"] for s in sorted(seqs)]
    assert ts == sorted(ts)  # the restarted replay went on after the last tick
    # the raw stream's numbering continued too: a raw row sent again by the restarted
    # replay is the same row with the same seq, seq order is time order, and the last
    # seq is where the resumed replay says its rows end
    raws: dict[int, bytes] = {}
    for payload in rec.by_topic[keys.raw()]:
        s = msgspec.json.decode(payload)["seq"]
        assert raws.setdefault(s, payload) == payload
    rt = [msgspec.json.decode(raws[s])["t_ns"] for s in sorted(raws)]
    assert rt == sorted(rt)
    end = ends[0].data
    assert end["first_seq"] > 0 and end["first_seq"] + end["ticks"] - 1 == last_seq
    assert end["first_raw_seq"] > 0
    assert end["first_raw_seq"] + end["raw_rows"] - 1 == max(raws)

    # each restarted pipeline service: its output stream resumed later, the skipped ticks
    # counted exactly, against every tick of the run in between: the recorded samples, and
    # the recorder's down time (a service's restart may overlap it). The ticks lie on a 1 s
    # grid (checked), so an unrecorded seq's t_ns follows from its seq.
    t_of = {q: msgspec.json.decode(p)["t_ns"] for q, p in seqs.items()}
    q0 = min(t_of)
    assert all(t == t_of[q0] + (q - q0) * 1_000_000_000 for q, t in t_of.items())
    all_ticks = [t_of[q0] + (q - q0) * 1_000_000_000 for q in range(q0, last_seq + 1)]
    resumed = {e.data["key"]: e for e in r1.events_of("supervisor.resumed")}
    for n in pipeline:
        stream = OUTPUT.get(n)
        if stream is None:
            continue
        ev = resumed[keys.prefix() + "/" + stream]
        lo, hi = ev.data["before_t_ns"], ev.data["after_t_ns"]
        inside = [t for t, _ in r1.heads(stream) if lo < t < hi]
        assert inside == []
        assert ev.data["missing"] == sum(lo < t < hi for t in all_ticks) > 0
