"""The bus port on real Zenoh sessions over loopback: explicit endpoints on free ports,
multicast scouting off."""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Iterator

import pytest

from services.transport.zenoh_bus import ZenohBus, ZenohOptions, free_tcp_port, make_config

pytestmark = pytest.mark.zenoh


@pytest.fixture
def pair() -> Iterator[tuple[ZenohBus, ZenohBus]]:
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    a = ZenohBus.open(ZenohOptions(listen=(ep,)))
    b = ZenohBus.open(ZenohOptions(connect=(ep,), listen=()))
    yield a, b
    b.close()
    a.close()


def _wait_token(bus: ZenohBus, key: str) -> None:
    live = bus.subscribe_liveliness(key)
    r = live.recv(5.0)
    live.close()
    assert r is not None and r.kind == "put", f"no token {key}"


def test_defaults_are_peer_no_multicast_loopback() -> None:
    conf = make_config(ZenohOptions())
    assert json.loads(conf.get_json("mode")) == "peer"
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/127.0.0.1:0"]
    client = make_config(ZenohOptions(mode="client", connect=("tcp/127.0.0.1:7447",)))
    assert json.loads(client.get_json("listen/endpoints")) == []
    # Zenoh's own default for closing a link blocked by backpressure, unless told: in us
    key = "transport/link/tx/queue/congestion_control/block/wait_before_close"
    assert json.loads(conf.get_json(key)) == 5_000_000
    assert json.loads(make_config(ZenohOptions(block_close_s=120.0)).get_json(key)) \
        == 120_000_000


def test_pub_sub_across_sessions_in_order(pair: tuple[ZenohBus, ZenohBus]) -> None:
    a, b = pair
    sub = b.subscribe("hrsg/**")
    tok = b.declare_token("hrsg/u1/health/sub")
    _wait_token(a, "hrsg/u1/health/sub")
    pub = a.publisher("hrsg/u1/sample")
    for i in range(1000):
        pub.put(b'{"seq": %d}' % i)
    got = []
    while len(got) < 1000:
        r = sub.recv(5.0)
        assert r is not None, f"lost after {len(got)}"
        assert r.key == "hrsg/u1/sample"
        got.append(json.loads(r.payload)["seq"])
    assert got == list(range(1000))
    tok.close()


def test_slow_subscriber_backpressure_not_loss(pair: tuple[ZenohBus, ZenohBus]) -> None:
    a, b = pair
    sub = b.subscribe("k/**", capacity=8)
    tok = b.declare_token("hrsg/u1/health/slow")
    _wait_token(a, "hrsg/u1/health/slow")
    pub = a.publisher("k/x")
    n, payload = 3000, b"x" * 60_000
    sent = [0]

    def produce() -> None:
        for i in range(n):
            pub.put(i.to_bytes(4, "little") + payload)
            sent[0] = i + 1

    th = threading.Thread(target=produce, daemon=True)
    th.start()
    # Nobody reads: the publisher stalls once the channel and Zenoh's buffers are full.
    stalled_at, t_end = -1, time.monotonic() + 10
    while time.monotonic() < t_end:
        before = sent[0]
        time.sleep(0.3)
        if sent[0] == before:
            stalled_at = before
            break
    assert 0 < stalled_at < n, f"publisher did not stall (sent {sent[0]} of {n})"
    got = []
    while len(got) < n:
        r = sub.recv(10.0)
        assert r is not None, f"lost after {len(got)}"
        got.append(int.from_bytes(r.payload[:4], "little"))
    th.join(5)
    assert got == list(range(n))  # every message, in order, once the consumer caught up
    tok.close()


def test_queryable_and_liveliness_across_sessions(pair: tuple[ZenohBus, ZenohBus]) -> None:
    a, b = pair
    inbox = a.queryable("hrsg/u1/replay/control")
    tok = a.declare_token("hrsg/u1/health/replay")
    _wait_token(b, "hrsg/u1/health/replay")
    stop = threading.Event()

    def serve() -> None:
        while not stop.is_set():
            q = inbox.try_recv()
            if q is None:
                time.sleep(0.001)
                continue
            if q.parameters.get("op") == "bad":
                q.reply_err(b'{"ok": false}')
            else:
                q.reply(json.dumps({"ok": True, "got": json.loads(q.payload or b"{}"),
                                    "params": q.parameters}).encode())

    th = threading.Thread(target=serve)
    th.start()
    try:
        replies = b.get("hrsg/u1/replay/control?op=status", payload=b'{"n": 2}')
        assert len(replies) == 1 and replies[0].ok
        body = json.loads(replies[0].payload)
        assert body == {"ok": True, "got": {"n": 2}, "params": {"op": "status"}}
        bad = b.get("hrsg/u1/replay/control?op=bad")
        assert len(bad) == 1 and not bad[0].ok
    finally:
        stop.set()
        th.join()
    live = b.subscribe_liveliness("hrsg/u1/health/*")
    r = live.recv(5.0)
    assert r is not None and (r.key, r.kind) == ("hrsg/u1/health/replay", "put")
    tok.close()
    r = live.recv(5.0)
    assert r is not None and (r.key, r.kind) == ("hrsg/u1/health/replay", "delete")
