"""A service held in a put by backpressure still says it is alive (``Pulse``): its
heartbeat stream carries ``stalled`` beats on a publisher that never blocks, on the
in-memory bus and on real Zenoh sessions; a service busy outside a put gets none."""

from __future__ import annotations

import threading
import time
from typing import Any

import msgspec
import pytest

from pipeline.messages import Heartbeat
from services.runtime.config import RunConfig
from services.runtime.service import Service
from services.runtime.threads import Pulse
from services.transport.bus import Bus, InMemoryBus
from services.transport.clock import WallClock
from services.transport.zenoh_bus import ZenohBus, ZenohOptions, free_tcp_port


class Publishing(Service):
    """Publishes on ``k/data`` from its loop: held when the one subscriber stops reading."""

    name = "pusher"

    def setup(self) -> None:
        self.pub = self.bus.publisher("k/data")

    def push(self, n: int) -> None:
        for i in range(n):
            if self.stop_requested:
                return
            self.pub.put(b"%d" % i)
            self.processed += 1

    def poll(self, timeout_s: float) -> bool:  # driven by push() here, never polled
        return not self.stop_requested


def _cfg() -> RunConfig:
    return RunConfig(heartbeat_period_s=0.1)


def _stalled(sub: Any) -> list[Heartbeat]:
    out = []
    while (r := sub.try_recv()) is not None:
        hb = msgspec.json.decode(r.payload, type=Heartbeat)
        if hb.status == "stalled":
            out.append(hb)
    return out


def test_memory_health_publisher_never_blocks_and_blocked_put_s_measures_the_wait() -> None:
    bus = InMemoryBus()
    never_read = bus.subscribe("k/**", capacity=2)
    health = bus.health_publisher("k/h")
    for _ in range(10):  # queue of 2: the rest is dropped for that subscriber, no wait
        health.put(b"x")
    data = bus.publisher("k/d")
    assert bus.blocked_put_s() == 0.0
    t = threading.Thread(target=lambda: [data.put(b"y") for _ in range(3)], daemon=True)
    t.start()  # the queue is already full: the first put waits
    time.sleep(0.3)
    assert t.is_alive()
    assert 0.2 <= bus.blocked_put_s() <= 5.0
    never_read.close()  # a closed subscriber no longer holds the publisher
    t.join(2.0)
    assert not t.is_alive() and bus.blocked_put_s() == 0.0
    bus.close()


def _held_service(bus: Bus, slow_sub_capacity: int) -> tuple[Publishing, threading.Thread]:
    svc = Publishing(_cfg(), bus, WallClock())
    svc.start()
    t = threading.Thread(target=svc.push, args=(slow_sub_capacity + 50,), daemon=True)
    t.start()
    return svc, t


def test_pulse_sends_stalled_beats_only_while_the_loop_is_held_in_a_put() -> None:
    bus = InMemoryBus()
    health = bus.subscribe("hrsg/**", capacity=10_000)
    slow = bus.subscribe("k/data", capacity=5)  # a consumer that stopped reading
    svc, t = _held_service(bus, 5)
    pulse = Pulse(bus, [svc], period_s=0.1)
    time.sleep(0.35)  # held for more than a period, its own heartbeat overdue
    pulse.check()
    beats = _stalled(health)
    assert len(beats) == 1 and pulse.sent == 1
    assert beats[0].service == "pusher" and beats[0].detail["blocked_put_s"] >= 0.1
    assert beats[0].processed == svc.processed  # what it got through before the wait
    while t.is_alive():  # the consumer reads again: the put goes through
        while slow.try_recv() is not None:
            pass
        t.join(0.01)
    svc.heartbeat()
    pulse.check()
    assert _stalled(health) == [] and pulse.sent == 1
    svc.stop()
    bus.close()


def test_pulse_is_silent_for_a_service_busy_outside_a_put() -> None:
    bus = InMemoryBus()
    health = bus.subscribe("hrsg/**", capacity=10_000)
    svc = Publishing(_cfg(), bus, WallClock())
    svc.start()
    time.sleep(0.3)  # heartbeat overdue, but no put waits: busy or hung, not backpressure
    assert svc.heartbeat_overdue()
    Pulse(bus, [svc], period_s=0.1).check()
    assert _stalled(health) == []
    svc.stop()
    bus.close()


@pytest.mark.zenoh
def test_zenoh_stalled_beats_reach_a_watcher_while_a_link_is_full() -> None:
    # Three sessions: the service's, a consumer that never reads (its link fills), and a
    # watcher (the supervisor's place). Zenoh releases the interpreter lock while a put
    # waits, and the health publisher (DROP, higher priority) is not held by the full link.
    ep_slow, ep_watch = (f"tcp/127.0.0.1:{free_tcp_port()}" for _ in range(2))
    slow = ZenohBus.open(ZenohOptions(listen=(ep_slow,)))
    watch = ZenohBus.open(ZenohOptions(listen=(ep_watch,)))
    bus = ZenohBus.open(ZenohOptions(connect=(ep_slow, ep_watch), listen=(),
                                     block_close_s=60.0))
    never_read = slow.subscribe("k/**", capacity=4)  # kept: a dropped one undeclares
    svc: Service | None = None
    try:
        health = watch.subscribe("hrsg/**", capacity=10_000)
        time.sleep(1.0)  # routes declared
        svc, t = _held_service(bus, 1_000_000)
        pulse = Pulse(bus, [svc], period_s=0.2).start()
        deadline = time.monotonic() + 20.0
        beats: list[Heartbeat] = []
        while not beats and time.monotonic() < deadline:
            time.sleep(0.1)
            beats = _stalled(health)
        pulse.stop()
        assert t.is_alive(), "the put went through: the link never filled"
        assert beats, "no stalled heartbeat reached the watcher"
        # the pulse beat because a put had been held a full period (the bus's own figure)
        assert beats[0].detail["blocked_put_s"] >= 0.2
        svc.request_stop()
        never_read.close()  # the consumer goes: the held put returns, the loop ends
        t.join(10.0)
        assert not t.is_alive()
        svc.stop()
    finally:
        # Release the held put before the sessions close, even when an assertion failed:
        # a session closed under a held put times out, and Zenoh's runtime in this
        # process with it (every later Zenoh test of the run would fail).
        if svc is not None:
            svc.request_stop(force=True)
        never_read.close()
        slow.close()
        watch.close()
        bus.close()


class Consuming(Service):
    """Like the recorder: subscribes to everything, its own health included."""

    name = "recorder"
    consumes_own_output = True

    def setup(self) -> None:
        self.all = self.bus.subscribe("hrsg/**", capacity=2)  # never read here

    def poll(self, timeout_s: float) -> bool:  # never polled: its queue stays full
        return not self.stop_requested


@pytest.mark.zenoh
def test_zenoh_a_service_whose_own_queue_is_full_still_heartbeats_without_waiting() -> None:
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    watch = ZenohBus.open(ZenohOptions(listen=(ep,)))
    bus = ZenohBus.open(ZenohOptions(connect=(ep,), listen=()))
    try:
        health = watch.subscribe("hrsg/*/health/**", capacity=1000)
        svc = Consuming(_cfg(), bus, WallClock())
        svc.start()
        time.sleep(1.0)  # routes declared
        filler = watch.publisher("hrsg/u1/x")
        for _ in range(10):  # its own queue (2) full; the rest waits in Zenoh's queues
            threading.Thread(target=filler.put, args=(b"{}",), daemon=True).start()
        time.sleep(0.5)
        t = threading.Thread(target=lambda: [svc.heartbeat() for _ in range(5)], daemon=True)
        t.start()
        t.join(3.0)
        assert not t.is_alive(), "a heartbeat waited on the service's own full queue"
        deadline = time.monotonic() + 5.0
        got = 0
        while got < 5 and time.monotonic() < deadline:
            r = health.recv(0.2)
            if r is not None and msgspec.json.decode(r.payload, type=Heartbeat).service \
                    == "recorder":
                got += 1
        assert got >= 5  # the start-up beat and ours reached the watcher
        svc.all.close()  # the held fillers go through before the sessions close
        time.sleep(0.5)
    finally:
        bus.close()
        watch.close()
