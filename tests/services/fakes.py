"""A stand-in downstream service for runtime tests: a slow consumer that follows the end
protocol (subscribes to sample and event, publishes one StateEstimate-shaped message per
tick on ``hrsg/<unit>/estimate``, ends after the last tick). Registered per run through
``services_cfg["extra"]``.

It publishes where the real estimator does, so a run with the echo leaves the registered
pipeline services out (:func:`pipeline_off`, :func:`pipeline_off_toml`): the run then holds
the sources, the recorder and the echo only, whatever services are registered later."""

from __future__ import annotations

import time
from typing import Any

import msgspec

from pipeline.messages import PlantSample, StateEstimate, encode
from services.runtime import registry
from services.runtime.config import RunConfig
from services.runtime.service import Service
from services.transport import keys
from services.transport.bus import Bus, Publisher, Subscription
from services.transport.clock import Clock

_sample = msgspec.json.Decoder(PlantSample)
RUNTIME = ("recorder", "replay", "tail")  # what a runtime test keeps: sources and recorder


def pipeline_off() -> dict[str, dict[str, Any]]:
    """``services_cfg`` tables that leave every registered pipeline service out of a run
    (``[services.NAME] enabled = false``; see services/registry.py)."""
    return {n: {"enabled": False} for n in registry.names() if n not in RUNTIME}


def pipeline_off_toml() -> str:
    """The same as site TOML tables."""
    return "".join(f"[services.{n}]\nenabled = false\n" for n in pipeline_off())


class SlowEcho(Service):
    name = "echo"

    def __init__(self, cfg: RunConfig, bus: Bus, clock: Clock) -> None:
        super().__init__(cfg, bus, clock)
        opts = cfg.services_cfg.get("echo", {})
        self.delay_s = float(opts.get("delay_s", 0.0))  # work per message [s]
        self.capacity = int(opts.get("capacity", 16))  # a small queue: backpressure
        self.expect_seq = 0
        self._sub: Subscription | None = None
        self._ev: Subscription | None = None
        self._pub: Publisher | None = None

    def setup(self) -> None:
        self._pub = self.bus.publisher(keys.estimate(self.unit))
        self._ev = self.bus.subscribe(keys.event(self.unit))
        self._sub = self.bus.subscribe(keys.sample(self.unit), capacity=self.capacity)

    def poll(self, timeout_s: float) -> bool:
        assert self._sub is not None and self._ev is not None and self._pub is not None
        while (e := self._ev.try_recv()) is not None:
            self.note_event(e.payload)
        r = self._sub.recv(min(timeout_s, 0.02))
        while r is not None:
            try:
                s = _sample.decode(r.payload)
            except (msgspec.DecodeError, msgspec.ValidationError) as exc:
                self.reject(r.key, str(exc))
            else:
                if s.seq != self.expect_seq:
                    self.reject(r.key, f"seq {s.seq}, expected {self.expect_seq}", s.t_ns)
                self.expect_seq = s.seq + 1
                if self.delay_s:
                    time.sleep(self.delay_s)
                x1 = s.values.get("T_sh_out") or 0.0
                self._pub.put(encode(StateEstimate(t_ns=s.t_ns, x1=x1, x2=0.0, leak_kg_s=0.0,
                                                   var={}, nis=None, seq=s.seq)))
                self.processed += 1
                self.last_t_ns = s.t_ns
            r = self._sub.try_recv()
        if self.replay_end is not None and self.expect_seq > self.replay_end[0]:
            self.finish()
            return False
        if self.stop_requested and self.replay_end is not None:
            self.finish()
            return False
        return True

    def result(self) -> dict[str, Any]:
        r = super().result()
        r["expect_seq"] = self.expect_seq
        return r


def build(cfg: RunConfig, bus: Bus, clock: Clock) -> SlowEcho:
    return SlowEcho(cfg, bus, clock)
