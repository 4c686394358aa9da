"""The services of one run stepped in lock-step in one thread, without a bus between them.

A fleet task (:mod:`services.fleet.task`) runs the very service objects ``hrsg replay``
runs (built by :func:`services.runtime.registry.build` from the declared topology, with
their own typed options, model and period), but instead of exchanging messages over Zenoh
they are driven tick by tick, in the topology's flow order
(:func:`services.runtime.topology.flow_order`), by :func:`run_lockstep`:

    twin:     disturbance(k) -> the plant's TwinCore, with the command of tick k-1 -> sample(k)
    shadow:   sample(k) as the replay publishes it
    then      every joined service (estimator, leakage, gains, controller, ...) in flow
              order: JoinedService.handle(sample, {stream: that tick's message or None})

Each service publishes through :class:`DirectBus`: a payload goes to the recording as it is
put (the recorder's rule: log time = the message's ``t_ns``; nothing before the period's
start is written) and is decoded, as a subscriber on the bus would decode it, for the
services downstream of it in the same tick. So the streams are the services' own, message
for message: the join of a tick is complete by construction (every producer ran before its
consumers), which is what the streaming join converges to (``TickJoin``: a tick waits for
every stream it needs). The equality with a real ``hrsg replay`` on the same slice is
tested (tests/fleet).

After the last tick each service finishes (``service.end``, the estimator's last summary)
and stops. What each did over the period (ticks, held or frozen ticks by reason: the
services' ``count_tick``) is measured from their own counters, the warm-up's excluded.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

import msgspec

from pipeline.errors import InputError
from pipeline.messages import LeakStatus, PlantSample, encode
from services.runtime import registry
from services.runtime.config import RunConfig
from services.runtime.service import Service
from services.runtime.stream import JoinedService
from services.runtime.topology import flow_order, topology_of
from services.transport import keys
from services.transport.bus import Publisher, Received, Reply
from services.transport.clock import ManualClock

Deliver = Callable[[str, bytes], None]


class _Stamp(msgspec.Struct, forbid_unknown_fields=False):
    t_ns: int = 0


_stamp = msgspec.json.Decoder(_Stamp)


class _Bad:
    """A payload that did not decode as its stream's message, and why."""

    __slots__ = ("reason",)

    def __init__(self, reason: str) -> None:
        self.reason = reason


# ---------------------------------------------------------------------------------------
# The bus port, in lock-step


class _Pub:
    """A publisher whose ``put`` hands the payload on at once (never blocks)."""

    __slots__ = ("_deliver", "key")

    def __init__(self, key: str, deliver: Deliver | None) -> None:
        self.key = key
        self._deliver = deliver

    def put(self, payload: bytes) -> None:
        if self._deliver is not None:
            self._deliver(self.key, payload)

    def close(self) -> None:
        self._deliver = None


class _Nothing:
    """A subscription, liveliness subscription, query inbox or token that never receives
    anything: in lock-step the caller hands each service its joined tick itself."""

    def try_recv(self) -> Any:
        return None

    def recv(self, timeout_s: float | None = None) -> Received | None:
        return None

    def drain(self, max_n: int) -> list[tuple[str, bytes]]:
        return []

    def close(self) -> None:
        return None


class DirectBus:
    """The bus port (:class:`services.transport.bus.Bus`) of a lock-step run: every
    ``put`` on a publisher calls ``deliver(key, payload)``; health data goes nowhere (it
    carries wall time and is never part of a run's streams); subscriptions, queryables and
    liveliness receive nothing; ``get`` finds no queryable."""

    def __init__(self, deliver: Deliver) -> None:
        self.deliver = deliver

    def publisher(self, key: str) -> Publisher:
        return _Pub(key, self.deliver)

    def health_publisher(self, key: str, local: bool = True) -> Publisher:
        return _Pub(key, None)

    def blocked_put_s(self) -> float:
        return 0.0  # a put never waits

    def subscribe(self, key_expr: str, capacity: int = 4096) -> _Nothing:
        return _Nothing()

    def queryable(self, key: str) -> _Nothing:
        return _Nothing()

    def get(self, selector: str, payload: bytes | None = None,
            timeout_s: float = 2.0) -> list[Reply]:
        return []

    def declare_token(self, key: str) -> _Nothing:
        return _Nothing()

    def subscribe_liveliness(self, key_expr: str) -> _Nothing:
        return _Nothing()

    def close(self) -> None:
        return None


# ---------------------------------------------------------------------------------------
# One run


@dataclass
class ServiceTally:
    """What one service did over the period (its ``count_tick`` counters, warm-up out)."""

    ticks: int = 0  # outputs published in the period
    held: dict[str, int] = field(default_factory=dict)  # of which held or frozen, by reason
    role: str = "held"  # what a held tick means for it (JoinedService.held_role)

    @property
    def held_ticks(self) -> int:
        return sum(self.held.values())


@dataclass
class RunOutcome:
    """What :func:`run_lockstep` gives back."""

    ticks: int = 0  # ticks of the period
    ticks_all: int = 0  # ticks stepped, the warm-up's included
    services: dict[str, ServiceTally] = field(default_factory=dict)  # joined services
    results: list[dict[str, Any]] = field(default_factory=list)  # each service's result()
    cpu_s: float = 0.0  # thread CPU time of the lock-step loop [s]


def build_services(cfg: RunConfig, bus: DirectBus, prepared: Mapping[str, Any] | None = None
                   ) -> tuple[Service | None, list[JoinedService]]:
    """The run's services but its sources and the recorder, built as ``hrsg replay``
    builds them (``registry.build``) and started on ``bus``: the plant (twin mode, or
    None) and the joined services in flow order."""
    topo = topology_of(cfg)
    skip = topo.sources() | {"recorder"}
    clock = ManualClock()
    plant: Service | None = None
    joined: list[JoinedService] = []
    for name in cfg.services:
        if name in skip:
            continue
        svc = registry.build(name, cfg, bus, clock, prepared)
        if name == "plant":
            plant = svc
        elif isinstance(svc, JoinedService):
            joined.append(svc)
        else:
            raise InputError(f"service {name!r} is neither the twin's plant nor a joined "
                             "service: a fleet task cannot step it (leave it out of the run)")
    for one in (plant, *joined):
        if one is not None:
            one.start()
    return plant, flow_order(joined)


def run_lockstep(cfg: RunConfig, ticks: Iterable[PlantSample], *, start_ns: int,
                 write: Callable[[str, bytes, int], None],
                 on_leak: Callable[[LeakStatus], None] | None = None,
                 truth: Any = None, prepared: Mapping[str, Any] | None = None) -> RunOutcome:
    """Step the services of ``cfg``'s run over ``ticks`` (the replay's samples, ``seq``
    from 0) in lock-step (module docstring). ``write(topic, payload, log_time_ns)`` gets
    every message with ``t_ns >= start_ns``, as the recorder would record it; ``on_leak``
    every LeakStatus of the period; ``truth``: the twin's leak truth when it is not the
    replayed file's own (several files), as a ``services.stages.plant.LeakTruth``."""
    unit = cfg.unit
    sample_key, dist_key = keys.sample(unit), keys.disturbance(unit)
    # What each key a joined service publishes got in this tick: the message as a subscriber
    # decodes it, or why it does not decode. Each payload is decoded once, on its ``put``:
    # its ``t_ns`` (the log time) and the object the services downstream receive.
    last: dict[str, Any] = {}
    stamp = _stamp.decode
    topo = topology_of(cfg)
    typed: dict[str, tuple[str, Callable[[bytes], Any]]] = {}  # key -> (stream, decode)

    def deliver(key: str, payload: bytes) -> None:
        one = typed.get(key)
        if one is None:  # events, and any key no joined service consumes
            t = stamp(payload).t_ns
        else:
            try:
                m = one[1](payload)
                t = m.t_ns
            except (msgspec.DecodeError, msgspec.ValidationError) as exc:
                t = stamp(payload).t_ns  # (raises, as before, when not even t_ns decodes)
                m = _Bad(f"not a {topo.stream(one[0]).message.__name__}: {exc}")
            last[key] = m
        if t >= start_ns:
            write(key, payload, t)

    bus = DirectBus(deliver)
    plant, joined = build_services(cfg, bus, prepared)
    twin = getattr(plant, "twin", None)
    if plant is not None and twin is None:
        raise InputError("the run's plant service has no TwinCore: a fleet task cannot "
                         "step it")
    if twin is not None and truth is not None:
        twin.truth = truth
    # each joined service, the streams it waits for (and their keys), and what it publishes
    outs: list[tuple[JoinedService, tuple[str, ...], dict[str, str],
                     tuple[tuple[str, str], ...]]] = []
    for svc in joined:
        stage = topo.stage(svc.name)
        for st in stage.outputs:
            typed[keys.stream(unit, st)] = (st, msgspec.json.Decoder(
                topo.stream(st).message).decode)
        outs.append((svc, tuple(svc.streams),
                     {st: keys.stream(unit, st) for st in svc.streams},
                     tuple((st, keys.stream(unit, st)) for st in stage.outputs)))
    out = RunOutcome()
    base: dict[str, tuple[int, dict[str, int]]] = {}  # counters when the period began
    clock = time.thread_time
    c0 = clock()
    u_prev: float | None = None
    k = -1
    t = 0
    try:
        for k, d in enumerate(ticks):
            t = d.t_ns
            if t >= start_ns:
                if not out.ticks:  # the period begins: the services' counters so far
                    base = {svc.name: (svc.ticks_out, dict(svc.held_ticks)) for svc in joined}
                out.ticks += 1
            if twin is not None:
                assert plant is not None
                if t >= start_ns:  # (the log time of a sample is its t_ns)
                    write(dist_key, encode(d), t)
                if k == 0:
                    s = twin.first(d)
                else:
                    assert u_prev is not None
                    s = twin.step(d, u_prev)
                plant.processed += 1  # what PlantService.pump counts per sample
                plant.last_t_ns = t
                if s.t_ns >= start_ns:
                    write(sample_key, encode(s), s.t_ns)
            else:
                s = d
                if t >= start_ns:
                    write(sample_key, encode(d), t)
            produced: dict[str, Any] = {}
            bad: dict[str, str] | None = None
            for svc, streams, skeys, produces in outs:
                if bad:
                    for st in streams:  # as JoinedService.pump rejects it
                        if st in bad:
                            svc.reject(skeys[st], bad[st])
                svc.handle(s, {st: produced.get(st) for st in streams})
                for st, key in produces:
                    m = last.pop(key, None)
                    if m is None:
                        continue
                    if type(m) is _Bad:
                        if bad is None:
                            bad = {}
                        bad[st] = m.reason
                    else:
                        produced[st] = m
            if on_leak is not None and t >= start_ns and (lm := produced.get("leak")):
                on_leak(lm)
            if twin is not None:
                cm = produced.get("command")
                if cm is None or not math.isfinite(cm.u_kg_s):
                    raise InputError(f"no finite controller command at t_ns {t} "
                                     f"({'none' if cm is None else cm.u_kg_s}): the twin "
                                     "cannot go on")
                u_prev = float(cm.u_kg_s)
        out.ticks_all = k + 1
        for svc in joined:
            svc.finish()
        if plant is not None:
            plant.finish()
    finally:
        for one in (*joined, plant):
            if one is not None:
                one.stop()
    out.cpu_s = clock() - c0
    for svc in joined:
        n0, h0 = base.get(svc.name, (svc.ticks_out, dict(svc.held_ticks)))
        held = {r: n - h0.get(r, 0) for r, n in svc.held_ticks.items() if n > h0.get(r, 0)}
        out.services[svc.name] = ServiceTally(svc.ticks_out - n0, held, svc.held_role)
    out.results = [one.result() for one in (plant, *joined) if one is not None]
    return out

