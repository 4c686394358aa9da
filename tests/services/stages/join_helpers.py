"""Shared helpers: messages built by hand, services driven on the in-memory bus."""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import msgspec

from pipeline.messages import (
    ControlCommand,
    Event,
    Gains,
    PlantSample,
    StateEstimate,
    encode,
)
from services.runtime.service import Service
from services.transport import keys
from services.transport.bus import InMemoryBus, Subscription

T0_NS = 1_749_672_000_000_000_000
S_NS = 1_000_000_000

# A plausible tick of the unit (canonical units).
BASE = {"T_sh_out": 517.0, "T_dsh_out": 425.0, "T_dsh_in": 423.0, "T_spray": 165.0,
        "m_steam": 65.0, "u_cmd": 2.5, "m_spray": 2.5, "T_gt": 600.0, "P_gt": 150.0,
        "T_sp": 517.0}


def sample(k: int, t_ns: int | None = None, quality: dict[str, str] | None = None,
           **values: float | None) -> PlantSample:
    v: dict[str, float | None] = {**BASE, **values}
    q = {s: "good" for s in v}
    q.update(quality or {})
    return PlantSample(t_ns=T0_NS + k * S_NS if t_ns is None else t_ns, seq=k, values=v,
                       quality=q)  # type: ignore[arg-type]


def estimate(k: int, leak: float) -> StateEstimate:
    return StateEstimate(t_ns=T0_NS + k * S_NS, x1=517.0, x2=425.0, leak_kg_s=leak,
                         var={"x1": 0.1, "x2": 0.1, "leak_kg_s": 0.01}, nis=1.0, seq=k)


def replay_end(last_seq: int) -> bytes:
    return encode(Event(t_ns=T0_NS + last_seq * S_NS, source="replay", kind="replay.end",
                        severity="info", text="", data={"last_seq": last_seq,
                                                        "last_t_ns": T0_NS + last_seq * S_NS}))


class Tap:
    """Everything published on the bus, by key, decoded on demand."""

    def __init__(self, bus: InMemoryBus) -> None:
        self.sub: Subscription = bus.subscribe("hrsg/**", capacity=10**6)
        self.got: dict[str, list[bytes]] = {}

    def drain(self) -> Tap:
        while (r := self.sub.try_recv()) is not None:
            self.got.setdefault(r.key, []).append(r.payload)
        return self

    def msgs(self, key: str, typ: type[Any]) -> list[Any]:
        self.drain()
        return [msgspec.json.decode(p, type=typ) for p in self.got.get(key, [])]

    def events(self, kind: str | None = None) -> list[Event]:
        ev = self.msgs(keys.event(), Event)
        return [e for e in ev if kind is None or e.kind == kind]

    def commands(self) -> list[ControlCommand]:
        return self.msgs(keys.command(), ControlCommand)

    def gains(self) -> list[Gains]:
        return self.msgs(keys.gains(), Gains)

    def samples(self) -> list[PlantSample]:
        return self.msgs(keys.sample(), PlantSample)


def pump(svcs: Iterable[Service], rounds: int = 3) -> None:
    """Poll each service a few times (no waiting: the manual clock moves on sleeps)."""
    for _ in range(rounds):
        for s in svcs:
            s.poll(0.0)


def put(bus: InMemoryBus, key: str, payload: bytes | Any) -> None:
    bus.publisher(key).put(payload if isinstance(payload, bytes) else encode(payload))
