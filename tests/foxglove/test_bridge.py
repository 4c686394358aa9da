"""The Foxglove bridge seen by an independent client: the npm ``@foxglove/ws-protocol``
FoxgloveClient (tests/foxglove/client.mjs, installed by ``make foxglove-client``) against a
real ``hrsg replay --foxglove`` and a real ``hrsg up``, compared with the run's MCAP as the
mcap library reads it."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

import pytest
from mcap.reader import make_reader

from services.transport.zenoh_bus import free_tcp_port
from tests.conftest import RECORDINGS, REPO
from tests.services.fakes import pipeline_off_toml

pytestmark = pytest.mark.zenoh
HERE = Path(__file__).parent
CLIENT = HERE / "client.mjs"
DEMO = RECORDINGS / "demo" / "demo-leak-ramp6.csv"
HRSG = [sys.executable, "-m", "hrsg.cli"]


@pytest.fixture(scope="module", autouse=True)
def _client_installed() -> None:
    if shutil.which("node") is None or not (HERE / "node_modules" / "@foxglove").exists():
        pytest.fail("the test client is not installed: run `make foxglove-client` "
                    "(node 20 + npm; tests/foxglove/package-lock.json)")


def _client(port: int, out: Path, *extra: str) -> subprocess.Popen[bytes]:
    return subprocess.Popen(["node", str(CLIENT), "--url", f"ws://127.0.0.1:{port}",
                             "--out", str(out), "--retry-s", "90", *extra], cwd=HERE)


def _lines(path: Path) -> list[dict[str, Any]]:
    if not path.exists():
        return []
    return [json.loads(x) for x in path.read_text().splitlines() if x.strip()]


def _received(path: Path) -> dict[str, list[bytes]]:
    got: dict[str, list[bytes]] = defaultdict(list)
    for e in _lines(path):
        if e["ev"] == "message":
            got[e["topic"]].append(e["data"].encode())
    return got


def _mcap(path: Path) -> dict[str, list[bytes]]:
    want: dict[str, list[bytes]] = defaultdict(list)
    with open(path, "rb") as f:
        for _, ch, m in make_reader(f, validate_crcs=True).iter_messages(log_time_order=False):
            want[ch.topic].append(bytes(m.data))
    return want


def _not_ours(events: list[bytes]) -> list[bytes]:
    return [e for e in events if json.loads(e)["source"] != "foxglove"]


def _wait_for(pred: Any, timeout_s: float, what: str) -> None:
    t_end = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > t_end:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.05)


def _pipeline_off() -> str:
    """Every pipeline service left out (a fast run), the bridge kept."""
    return pipeline_off_toml().replace("[services.foxglove]\nenabled = false\n", "")


def _contiguous(part: list[bytes], whole: list[bytes]) -> bool:
    if not part:
        return False
    i = whole.index(part[0])
    return whole[i: i + len(part)] == part


def _joined(part: list[bytes]) -> list[bytes]:
    """A late joiner's stream with the one duplicate a join may bring removed: a live
    message that raced the subscription, then its latched copy (never an older one)."""
    for i in range(min(len(part) - 1, 64)):
        if part[i] == part[i + 1]:
            return part[:i] + part[i + 1:]
    return part


def test_replay_live_late_joiner_seek_and_a_stuck_client(tmp_path: Path) -> None:
    port = free_tcp_port()
    out = tmp_path / "run.mcap"
    c1o, c2o, c3o = tmp_path / "c1.jsonl", tmp_path / "c2.jsonl", tmp_path / "c3.jsonl"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    replay = subprocess.Popen(
        [*HRSG, "-q", "replay", str(DEMO), "--end", "+10m", "--fit-hours", "1", "--paused",
         "--speed", "300", "--record", str(out), "--foxglove", f"127.0.0.1:{port}"],
        cwd=REPO, env=env)
    until = ["--max-s", "90"]  # the clients end when the server closes, at the run's end
    try:
        # c1 connects before any data, subscribes to every channel and presses play; after
        # 300 samples it seeks back to +200 s.
        c1 = _client(port, c1o, "--play-on-ready", "--speed", "300", "--control-after", "300",
                     "--control-topic", "hrsg/u1/sample", "--command", "play",
                     "--seek", "+200", *until)
        # c3 stops reading after 5 messages and never reads again
        c3 = _client(port, c3o, "--stall-after", "5", "--max-s", "60")
        # c2 joins late, once c1 has seen 150 samples
        _wait_for(lambda: len(_received(c1o).get("hrsg/u1/sample", [])) >= 150, 60,
                  "150 samples at c1")
        c2 = _client(port, c2o, *until)
        assert replay.wait(timeout=120) == 0
        c1.wait(timeout=30)
        c2.wait(timeout=30)
        c3.kill()
    finally:
        for p in (replay,):
            if p.poll() is None:
                p.kill()
    want = _mcap(out)
    got1, got2 = _received(c1o), _received(c2o)
    info = next(e for e in _lines(c1o) if e["ev"] == "serverInfo")
    t0 = info["dataStartTime"]["sec"] * 10**9 + info["dataStartTime"]["nsec"]
    seek_to = t0 + 200 * 10**9
    # c1 subscribed before the first tick: every data stream equal, payload for payload
    streams = ["raw", "sample", "estimate", "leak", "gains", "command"]
    for s in streams:
        topic = f"hrsg/u1/{s}"
        assert want[topic] and got1[topic] == want[topic], topic
    # events: the setup events published before c1 subscribed came latched, the rest live
    assert _not_ours(got1["hrsg/u1/event"]) == _not_ours(want["hrsg/u1/event"])
    # health: a contiguous run of each service's heartbeats
    for topic, items in got1.items():
        if "/health/" in topic:
            assert _contiguous(items, want[topic]), topic
    # c2 (late): the latched setup events first (the bridge's own client events aside:
    # its connection is announced while it subscribes), the data contiguous with the
    # recording from the latched value on
    kinds2 = [json.loads(e)["kind"] for e in _not_ours(got2["hrsg/u1/event"])]
    assert set(kinds2[:3]) == {"replay.start", "model.ready", "leak.setup"}, kinds2[:6]
    for s in streams:
        topic = f"hrsg/u1/{s}"
        assert _contiguous(_joined(got2[topic]), want[topic]), topic
    # c2 started after c1 had 150 samples: it missed them but the latched one (counted on
    # the samples, which c1 counted: a busy host can hold the services' streams back by
    # more than 150 ticks behind the replay, so that c2 still sees all of gains)
    n_late = len(want["hrsg/u1/sample"]) - len(got2["hrsg/u1/sample"])
    assert n_late >= 150 - 1, "c2 did join late"
    # the seek moved the replay: a replay.pass to the target, then samples from it
    events = [json.loads(e) for e in want["hrsg/u1/event"]]
    seek_ev = [e for e in events if e["kind"] == "replay.pass" and "seek_to" in e["data"]]
    assert [e["data"]["seek_to"] for e in seek_ev] == [seek_to]
    shift = seek_ev[0]["data"]["shift_ns"]
    samples = [json.loads(p) for p in want["hrsg/u1/sample"]]
    after = [s for s in samples if s["t_ns"] >= seek_ev[0]["t_ns"]]
    assert after and after[0]["t_ns"] - shift == seek_to
    states = [e for e in _lines(c1o) if e["ev"] == "playbackState"]
    assert any(e["request_id"] == "req-1" and e["did_seek"] for e in states)
    assert states[-1]["status"] == 3  # ended
    # c1's timeline stays within the file: the shifted pass is shown in file time
    lt = [int(e["log_time"]) for e in _lines(c1o)
          if e["ev"] == "message" and e["topic"] == "hrsg/u1/sample"]
    t_end = info["dataEndTime"]["sec"] * 10**9 + info["dataEndTime"]["nsec"]
    assert min(lt) == t0 and max(lt) == t_end
    # the stuck client held nothing up (the replay finished) and got what it read
    assert len([e for e in _lines(c3o) if e["ev"] == "message"]) <= 5 + 1


def test_hrsg_up_serves_foxglove(tmp_path: Path) -> None:
    port = free_tcp_port()
    site = tmp_path / "site.toml"
    out = tmp_path / "up.mcap"
    site.write_text(f"""unit = "u1"
startup_timeout_s = 120.0
[replay]
file = "{DEMO}"
speed = 600.0
end = "+10m"
paused = true
[record]
out = "{out}"
[services.foxglove]
listen = "127.0.0.1:{port}"
{_pipeline_off()}""")
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    c1o = tmp_path / "c1.jsonl"
    up = subprocess.Popen([*HRSG, "-q", "up", "--config", str(site), "--timeout", "90"],
                          cwd=REPO, env=env)
    try:
        c1 = _client(port, c1o, "--play-on-ready", "--speed", "600", "--max-s", "90")
        c1.wait(timeout=120)
        assert up.wait(timeout=60) == 0
    finally:
        if up.poll() is None:
            up.terminate()
            up.wait(timeout=30)
    want, got = _mcap(out), _received(c1o)
    for s in ("raw", "sample"):
        topic = f"hrsg/u1/{s}"
        assert want[topic] and got[topic] == want[topic], topic
    assert len(want["hrsg/u1/sample"]) == 601
