"""In-memory bus: Zenoh's semantics (wildcards, order, backpressure, queries, liveliness)."""

from __future__ import annotations

import threading
import time

from services.transport.bus import InMemoryBus, split_selector


def test_wildcard_subscribers_get_every_message_in_order() -> None:
    bus = InMemoryBus()
    everything = bus.subscribe("hrsg/**")
    health = bus.subscribe("hrsg/u1/health/*")
    sample = bus.publisher("hrsg/u1/sample")
    hb = bus.publisher("hrsg/u1/health/replay")
    for i in range(5):
        sample.put(f"s{i}".encode())
        hb.put(f"h{i}".encode())
    got = []
    while (r := everything.try_recv()) is not None:
        got.append((r.key, r.payload))
    assert got == [(k, f"{p}{i}".encode()) for i in range(5)
                   for k, p in (("hrsg/u1/sample", "s"), ("hrsg/u1/health/replay", "h"))]
    hs = []
    while (r := health.try_recv()) is not None:
        hs.append(r.payload)
    assert hs == [f"h{i}".encode() for i in range(5)]
    assert health.recv(0.01) is None


def test_full_subscriber_blocks_publisher_and_loses_nothing() -> None:
    bus = InMemoryBus()
    sub = bus.subscribe("k", capacity=4)
    pub = bus.publisher("k")
    n = 200
    done = threading.Event()

    def produce() -> None:
        for i in range(n):
            pub.put(i.to_bytes(4, "little"))
        done.set()

    t = threading.Thread(target=produce)
    t.start()
    time.sleep(0.2)
    assert not done.is_set(), "publisher ran ahead of a full subscriber"
    got = []
    while len(got) < n:
        r = sub.recv(2.0)
        assert r is not None
        got.append(int.from_bytes(r.payload, "little"))
        if len(got) % 50 == 0:
            time.sleep(0.01)  # a slow consumer
    t.join(2.0)
    assert done.is_set()
    assert got == list(range(n))


def test_query_reply_and_no_queryable() -> None:
    bus = InMemoryBus()
    inbox = bus.queryable("hrsg/u1/replay/control")

    def serve() -> None:
        deadline = time.monotonic() + 2
        while time.monotonic() < deadline:
            q = inbox.try_recv()
            if q is not None:
                q.reply(b'{"op": "%s", "p": "%s"}' % (
                    (q.payload or b"").decode().encode(), q.parameters.get("n", "").encode()))
                return
            time.sleep(0.001)

    t = threading.Thread(target=serve)
    t.start()
    replies = bus.get("hrsg/u1/replay/control?n=3", payload=b"step", timeout_s=2.0)
    t.join()
    assert len(replies) == 1 and replies[0].ok
    assert replies[0].payload == b'{"op": "step", "p": "3"}'
    assert bus.get("hrsg/u1/nothing", timeout_s=0.1) == []
    assert split_selector("a/b?x=1;y=two") == ("a/b", {"x": "1", "y": "two"})


def test_liveliness_history_and_delete() -> None:
    bus = InMemoryBus()
    tok = bus.declare_token("hrsg/u1/health/replay")
    live = bus.subscribe_liveliness("hrsg/u1/health/*")
    r = live.recv(0.1)
    assert r is not None and (r.key, r.kind) == ("hrsg/u1/health/replay", "put")
    tok2 = bus.declare_token("hrsg/u1/health/recorder")
    r = live.recv(0.1)
    assert r is not None and (r.key, r.kind) == ("hrsg/u1/health/recorder", "put")
    tok.close()
    r = live.recv(0.1)
    assert r is not None and (r.key, r.kind) == ("hrsg/u1/health/replay", "delete")
    assert bus.alive("hrsg/u1/health/*") == ["hrsg/u1/health/recorder"]
    tok2.close()
