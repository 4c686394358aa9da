"""The threads runner drives the stream services from one shared thread (services.runtime.service):
in the order data flow through them, each service's end, errors and results its own."""

from __future__ import annotations

import json
import threading
from typing import Any

import pytest

from pipeline.errors import InputError
from pipeline.messages import Event, encode
from services.runtime.config import RunConfig
from services.runtime.service import Service
from services.runtime.stream import StreamService
from services.runtime.threads import run_in_threads
from services.runtime.topology import flow_order
from services.transport import keys
from services.transport.bus import Bus, InMemoryBus, Publisher, Subscription
from services.transport.clock import Clock, WallClock

N = 300


class Relay(StreamService):
    """Takes ``{"seq": k}`` on ``hrsg/u1/<src>``, publishes ``{"seq": k, "via": [...]}`` on
    ``hrsg/u1/<dst>``; fails on ``fail_at`` if set."""

    def __init__(self, name: str, src: str, dst: str, bus: Bus, clock: Clock,
                 fail_at: int | None = None) -> None:
        self.name = name
        super().__init__(RunConfig(unit="u1"), bus, clock)
        self.src, self.dst, self.fail_at = src, dst, fail_at
        self.threads: set[str] = set()
        self.seen: list[int] = []
        self.stopped = False
        self._in: Subscription | None = None
        self._out: Publisher | None = None

    def upstream(self) -> set[str]:
        return {self.src}

    def setup_io(self) -> None:
        self._out = self.bus.publisher(f"hrsg/u1/{self.dst}")
        self._in = self.bus.subscribe(f"hrsg/u1/{self.src}")

    def close_io(self) -> None:
        self.stopped = True

    def pump(self) -> bool:
        assert self._in is not None and self._out is not None
        self.threads.add(threading.current_thread().name)
        self.watch()
        worked = False
        while (r := self._in.try_recv()) is not None:
            worked = True
            m: dict[str, Any] = json.loads(r.payload)
            if m["seq"] == self.fail_at:
                raise InputError(f"{self.name}: bad message {m['seq']}")
            m["via"] = [*m.get("via", []), self.name]
            self._out.put(json.dumps(m).encode())
            self.seen.append(m["seq"])
            self.done_seq = m["seq"]
        return worked


def _source(bus: InMemoryBus) -> threading.Thread:
    """Publishes N ticks on hrsg/u1/src, then replay.end (as the replay does)."""
    def run() -> None:
        pub = bus.publisher("hrsg/u1/src")
        for k in range(N):
            pub.put(json.dumps({"seq": k}).encode())
        bus.publisher(keys.event("u1")).put(encode(Event(
            t_ns=1, source="replay", kind="replay.end", severity="info", text="",
            data={"last_seq": N - 1, "last_t_ns": 1})))
    return threading.Thread(target=run, daemon=True)


def _chain(bus: InMemoryBus, fail_at: int | None = None) -> list[Relay]:
    clock = WallClock()
    # given downstream first: the runner must put them in flow order
    return [Relay("c", "b", "out", bus, clock), Relay("b", "a", "b", bus, clock, fail_at),
            Relay("a", "src", "a", bus, clock)]


def test_stream_services_share_one_thread_in_flow_order() -> None:
    bus = InMemoryBus()
    chain = _chain(bus)
    tap = bus.subscribe("hrsg/u1/out", capacity=10 * N)
    src = _source(bus)
    started = threading.Timer(0.2, src.start)
    started.start()
    out = run_in_threads(bus, chain, startup_timeout_s=5.0)
    assert out.errors == {}
    assert [s.name for s in flow_order(chain)] == ["a", "b", "c"]
    assert {t for s in chain for t in s.threads} == {"svc-a+b+c"}
    got = []
    while (r := tap.try_recv()) is not None:
        got.append(json.loads(r.payload))
    assert [m["seq"] for m in got] == list(range(N))  # every tick, in order, once
    assert all(m["via"] == ["a", "b", "c"] for m in got)
    assert all(s.ended and s.stopped for s in chain)
    assert all(s.cpu_s > 0 for s in chain)


def test_one_thread_each_when_not_shared() -> None:
    bus = InMemoryBus()
    chain = _chain(bus)
    src = _source(bus)
    threading.Timer(0.2, src.start).start()
    out = run_in_threads(bus, chain, startup_timeout_s=5.0, share_thread=False)
    assert out.errors == {}
    assert [s.threads for s in chain] == [{"svc-c"}, {"svc-b"}, {"svc-a"}]
    assert all(s.seen == list(range(N)) for s in chain)


def test_a_failing_service_in_the_shared_thread_is_its_own() -> None:
    bus = InMemoryBus()
    chain = _chain(bus, fail_at=50)
    src = _source(bus)
    threading.Timer(0.2, src.start).start()
    out = run_in_threads(bus, chain, startup_timeout_s=5.0)
    b = chain[1]
    assert set(out.errors) == {"b"} and "bad message 50" in out.errors["b"]
    assert isinstance(out.exceptions["b"], InputError)
    assert b.status == "error" and b.stopped and b.seen == list(range(50))
    # the others stop too (the run is over), cleanly, without hanging on b's missing ticks
    assert all(s.stopped for s in chain)
    assert chain[0].seen == list(range(50))  # c: what b passed on before failing
    a = chain[2]
    assert a.seen == list(range(len(a.seen)))  # a: a prefix, in order


class _Named(Service):
    def __init__(self, name: str, up: set[str]) -> None:
        self.name = name
        self._up = up

    def upstream(self) -> set[str]:
        return self._up

    def poll(self, timeout_s: float) -> bool:  # only ordered here, never run
        return False


@pytest.mark.parametrize("given", [["controller", "gains", "plant", "estimator", "leakage"],
                                   ["leakage", "estimator", "controller", "gains", "plant"]])
def test_flow_order_follows_the_waits_and_cuts_the_twin_loop_at_the_plant(
        given: list[str]) -> None:
    up = {"plant": {"controller"}, "estimator": {"plant"}, "leakage": {"estimator", "plant"},
          "gains": {"estimator", "plant"}, "controller": {"gains", "estimator", "plant"}}
    order = [s.name for s in flow_order([_Named(n, up[n]) for n in given])]
    assert sorted(order) == sorted(given)
    pos = {n: i for i, n in enumerate(order)}
    # every wait is satisfied by the order except one edge of the cycle
    broken = [(n, u) for n in order for u in up[n] if pos[u] > pos[n]]
    assert len(broken) == 1
