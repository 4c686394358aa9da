"""An in-process simulated DCS for fast tests: :class:`services.dcs_sim.DcsSim` on a
LoopThread, its ticks written when the test says (plant time under the test's control),
and the OPC UA source on an in-memory bus."""

from __future__ import annotations

import threading
from dataclasses import replace
from pathlib import Path
from typing import Any

import msgspec
import numpy as np

from pipeline.messages import Event, PlantSample, RawPoint
from pipeline.opcua.dcs import DcsTable
from pipeline.scenarios.tags import TAGS
from services.ops.dcs_sim import DcsSim, DcsSimOptions
from services.runtime.config import RunConfig
from services.runtime.stop import StopControl
from services.runtime.threads import run_in_threads
from services.stages.opcua import OpcuaSource
from services.transport import keys
from services.transport.bus import InMemoryBus
from services.transport.clock import WallClock
from services.transport.opcua import LoopThread

SEC = 1_000_000_000
T0 = 1_750_000_000 * SEC


def table(n: int, seed: int = 0) -> DcsTable:
    """``n`` ticks of plausible values (export units), all Good."""
    rng = np.random.default_rng(seed)
    base = np.array([517.0, 400.0, 420.0, 165.0, 230.0, 20.0, 6.0, 597.0, 147.0, 517.0, 10.0])
    vals = base + rng.normal(0.0, 0.5, size=(n, len(TAGS)))
    return DcsTable(TAGS, T0 + np.arange(n, dtype=np.int64) * SEC, vals,
                    np.zeros((n, len(TAGS)), dtype=np.uint32), np.ones(n, dtype=bool),
                    [""] * n)


class Dcs:
    """A DcsSim whose ticks the test writes (``write(k)``), restartable on its port."""

    def __init__(self, tbl: DcsTable, port: int, **opts: Any) -> None:
        self.table = tbl
        self.opts = DcsSimOptions(scenario="test", endpoint=f"opc.tcp://127.0.0.1:{port}/",
                                  **opts)
        self.loop = LoopThread("test-dcs").start()
        self.sim: DcsSim | None = None

    def start(self, history_upto: int = 0) -> None:
        """Start the server at tick ``history_upto`` (its current values); its history
        holds the ticks before (the plant ran on while it was down)."""
        sim = DcsSim(self.opts, self.table)
        sim.start_tick = history_upto
        self.loop.run(sim.start(), 30.0)
        for k in range(history_upto):
            self.loop.run(sim._write(k, history_only=True), 10.0)
        self.sim = sim

    def write(self, k: int, value: Any = None, j: int | None = None) -> None:
        """Tick ``k`` on every tag (history too); ``value`` replaces tag ``j``'s value."""
        assert self.sim is not None
        if value is None:
            self.loop.run(self.sim._write(k), 10.0)
            return
        from asyncua import ua

        async def _odd() -> None:
            from datetime import UTC, datetime

            sim = self.sim
            assert sim is not None
            now = datetime.now(UTC)
            for jj, node in enumerate(sim.nodes):
                dv = sim._dv(k, jj, now)
                if jj == j:  # this tag serves something else than its number
                    dv = ua.DataValue(ua.Variant(value), SourceTimestamp=dv.SourceTimestamp,
                                      ServerTimestamp=now)
                    # asyncua's server refuses a write of another type unless the value
                    # is null: a misbehaving server is made by clearing it first
                    attrs = sim.server.iserver.aspace._nodes[node.nodeid].attributes
                    attrs[ua.AttributeIds.Value].value = None
                await sim.server.write_attribute_value(node.nodeid, dv)
                if jj == j:  # (sent; the next number may be written again)
                    attrs[ua.AttributeIds.Value].value = None

        self.loop.run(_odd(), 10.0)

    def stop(self) -> None:
        if self.sim is not None:
            self.loop.run(self.sim.stop(), 30.0)
            self.sim = None

    def close(self) -> None:
        self.stop()
        self.loop.stop()


def source_cfg(tags: Path, **opts: Any) -> RunConfig:
    table = {"tags": str(tags), "connect_timeout_s": 2.0, "keepalive_timeout_s": 3.0,
             "backoff_initial_s": 0.1, "backoff_max_s": 0.5, "backfill_wait_s": 1.0, **opts}
    return RunConfig(services=("opcua",), services_cfg={"opcua": table})


class Run:
    """The source on an in-memory bus, in a thread; ``finish()`` returns what it sent."""

    def __init__(self, cfg: RunConfig) -> None:
        self.bus = InMemoryBus()
        self.samples = self.bus.subscribe(keys.sample(cfg.unit), capacity=1_000_000)
        self.raws = self.bus.subscribe(keys.raw(cfg.unit), capacity=1_000_000)
        self.events = self.bus.subscribe(keys.event(cfg.unit), capacity=100_000)
        self.svc = OpcuaSource(cfg, self.bus, WallClock())
        self.stop = StopControl()
        self.out: Any = None
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        self.out = run_in_threads(self.bus, [self.svc], startup_timeout_s=20.0,
                                  stop=self.stop)

    def start(self) -> Run:
        self.thread.start()
        return self

    def finish(self, timeout_s: float = 60.0
               ) -> tuple[list[PlantSample], list[RawPoint], list[Event], dict[str, Any]]:
        self.thread.join(timeout_s)
        if self.thread.is_alive():
            self.stop.soft.set()
            self.thread.join(20.0)
        assert self.out is not None and not self.out.errors, self.out and self.out.errors

        def drain(sub: Any, typ: type) -> list[Any]:
            got = []
            while (r := sub.try_recv()) is not None:
                got.append(msgspec.json.decode(r.payload, type=typ))
            return got

        return (drain(self.samples, PlantSample), drain(self.raws, RawPoint),
                drain(self.events, Event), self.out.results[0])


__all__ = ["SEC", "T0", "Dcs", "Run", "replace", "source_cfg", "table"]
