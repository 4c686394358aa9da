"""Shared pieces of the estimator/leakage service tests: simulated plants with known truth
(the paper model, tests/estimator/paper_sim.py), the run model identified from a leak-free
window of them, and a driver that runs services on the in-memory bus with a manual clock."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import msgspec
import numpy as np

from pipeline.messages import Event, LeakStatus, PlantSample, StateEstimate, encode
from services.runtime.config import RunConfig
from services.runtime.service import REPLAY_END_KIND, Service
from services.stages.model import ModelOptions, RunModel, identify_window
from services.transport import keys
from services.transport.bus import InMemoryBus, Publisher, Subscription
from services.transport.clock import ManualClock
from tests.estimator.paper_sim import Sim, SimSpec, simulate

QCODE = {"good": 0, "bad": 1, "questionable": 2, "substituted": 3, "stale": 4}


def arrays(sim: Sim) -> tuple[tuple[str, ...], np.ndarray, np.ndarray, np.ndarray]:
    sig = tuple(sim.values)
    V = np.column_stack([sim.values[s] for s in sig])
    Q = np.column_stack([[QCODE[q] for q in sim.quality[s]] for s in sig]).astype(np.int8)
    return sig, sim.t_ns, V, Q


def with_sensor_noise(sim: Sim, seed: int) -> Sim:
    """The constant inputs of the paper simulation (steam flow, spray temperature) read
    through noisy sensors, as on a plant (an exactly constant reading is a stuck sensor to
    the identification's window cleaning)."""
    rng = np.random.default_rng(seed)
    for name, sigma in (("m_steam", 0.05), ("T_spray", 0.2)):
        sim.values[name] = sim.values[name] + sigma * rng.standard_normal(len(sim.t_ns))
    return sim


def train_model(seed: int = 1, n: int = 3600, **opts: Any) -> RunModel:
    """The run's model identified from a leak-free paper-model run (as a replay would)."""
    sim = with_sensor_noise(simulate(SimSpec(n=n, seed=seed, gt_amp_c=15.0)), seed)
    sig, t, V, Q = arrays(sim)
    return identify_window(sig, t, V, Q, ModelOptions(**opts), origin="paper-sim")


def samples(sim: Sim, first_seq: int = 0) -> list[PlantSample]:
    out = []
    for k in range(len(sim.t_ns)):
        t, v, q = sim.sample(k)
        out.append(PlantSample(t_ns=t, seq=first_seq + k, values=v, quality=q))  # type: ignore[arg-type]
    return out


def run_config(rm: RunModel | None, services: Sequence[str] = ("estimator", "leakage"),
               **services_cfg: dict[str, Any]) -> RunConfig:
    sc: dict[str, dict[str, Any]] = {k: dict(v) for k, v in services_cfg.items()}
    return RunConfig(services=("replay", *services), services_cfg=sc,
                     model=None if rm is None else rm.to_prepared())


@dataclass
class Harness:
    """Services on one InMemoryBus with a ManualClock, fed by hand, polled in turn."""

    cfg: RunConfig
    builders: Sequence[Callable[[RunConfig, InMemoryBus, ManualClock], Service]]
    bus: InMemoryBus = field(default_factory=InMemoryBus)
    clock: ManualClock = field(default_factory=ManualClock)

    def __post_init__(self) -> None:
        self.services = [b(self.cfg, self.bus, self.clock) for b in self.builders]
        self.out: dict[str, Subscription] = {
            name: self.bus.subscribe(key, capacity=1 << 20)
            for name, key in (("estimate", keys.estimate()), ("leak", keys.leak()),
                              ("event", keys.event()))}
        for s in self.services:
            s.start()
        self.sample_pub: Publisher = self.bus.publisher(keys.sample())
        self.event_pub: Publisher = self.bus.publisher(keys.event())
        self.estimate_pub: Publisher = self.bus.publisher(keys.estimate())
        self.replay_token = self.bus.declare_token(keys.health("u1", "replay"))
        self.running = {s.name: True for s in self.services}
        self.got: dict[str, list[bytes]] = {k: [] for k in self.out}

    def poll(self, rounds: int = 3) -> None:
        for _ in range(rounds):
            for s in self.services:
                if self.running[s.name]:
                    self.running[s.name] = s.poll(0.001)
            self._drain()

    def _drain(self) -> None:
        for name, sub in self.out.items():
            while (r := sub.try_recv()) is not None:
                self.got[name].append(r.payload)

    def feed(self, items: Sequence[PlantSample], every: int = 200) -> None:
        for i, s in enumerate(items):
            self.sample_pub.put(encode(s))
            if i % every == every - 1:
                self.poll(2)
        self.poll(2)

    def end(self, last: PlantSample, max_rounds: int = 2000) -> None:
        """Announce the replay's end and poll until every service has finished."""
        ev = Event(t_ns=last.t_ns, source="replay", kind=REPLAY_END_KIND, severity="info",
                   text="end", data={"last_seq": last.seq, "last_t_ns": last.t_ns})
        self.event_pub.put(encode(ev))
        for _ in range(max_rounds):
            if not any(self.running.values()):
                break
            self.poll(1)
        assert not any(self.running.values()), f"still running: {self.running}"
        for s in self.services:
            s.stop()
        self._drain()

    def estimates(self) -> list[StateEstimate]:
        return [msgspec.json.decode(p, type=StateEstimate) for p in self.got["estimate"]]

    def leaks(self) -> list[LeakStatus]:
        return [msgspec.json.decode(p, type=LeakStatus) for p in self.got["leak"]]

    def events(self, source: str | None = None) -> list[Event]:
        evs = [msgspec.json.decode(p, type=Event) for p in self.got["event"]]
        return [e for e in evs if source is None or e.source == source]


def finite(*xs: float | None) -> bool:
    return all(x is not None and math.isfinite(x) for x in xs)
