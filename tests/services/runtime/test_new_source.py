"""A new sample source is one module and one declaration: this module is both.

:class:`SimSource` publishes the measured signals of a simulated plant run
(``pipeline.scenarios``) as ``raw`` and ``sample``, and :data:`SOURCE` declares it. A run
names the declaration once (``RunConfig.extra``, the site file's ``[services.extra]``);
nothing else in the code base knows about it. The whole pipeline then runs on it,
ends on its ``replay.end`` and records every stream: the recorder waits for it, the
stream services take it as the run's source, the options table is checked before the
start, the supervisor would watch and resume it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import msgspec
import numpy as np
import pytest

from pipeline.messages import Event, PlantSample, RawPoint, encode
from pipeline.scenarios import simulate_scenario
from services.ops.restart import restart_config
from services.runtime.config import RecordOptions, RunConfig
from services.runtime.loader import Options, options
from services.runtime.pipeline_run import run_replay
from services.runtime.source import SampleSource
from services.runtime.topology import Stage, topology_of
from services.storage.mcap_store import iter_messages, verify
from services.transport import keys
from services.transport.bus import Bus, InMemoryBus, Publisher
from services.transport.clock import Clock, WallClock

HERE = "tests.services.runtime.test_new_source"


class SimOptions(Options, frozen=True):
    """``[services.sim]``: which simulated run to publish."""

    scenario: str = "ramp-6mw"  # pipeline.scenarios name
    hours: float = 0.1  # of plant time
    seed: int = 0


class SimSource(SampleSource):
    """The measured signals of a simulated run, one tick per sample period."""

    name = "sim"

    def __init__(self, cfg: RunConfig, bus: Bus, clock: Clock) -> None:
        super().__init__(cfg, bus, clock)
        self.opts = options(cfg, self.name, SimOptions)
        r = simulate_scenario(self.opts.scenario, hours=self.opts.hours, seed=self.opts.seed)
        self.signals = tuple(r.measured)
        self.t_ns = r.t_ns.tolist()
        self.rows = np.column_stack([r.measured[s] for s in self.signals]).tolist()
        self.next = 0 if self.resume is None else \
            int(np.searchsorted(r.t_ns, self.resume.after_t_ns, side="right"))
        self.seq = 0 if self.resume is None else self.resume.next_seq
        self.raw_seq = 0 if self.resume is None else self.resume.next_raw_seq
        self._raw: Publisher | None = None
        self._sample: Publisher | None = None

    def setup(self) -> None:
        self._raw = self.bus.publisher(keys.raw(self.unit))
        self._sample = self.bus.publisher(keys.sample(self.unit))

    def poll(self, timeout_s: float) -> bool:
        assert self._raw is not None and self._sample is not None
        if self.stop_requested or self.next >= len(self.t_ns):
            t = self.last_t_ns
            self.end_stream(t, f"sim ended after {self.processed} ticks",
                            {"last_seq": self.seq - 1, "last_t_ns": t,
                             "ticks": self.processed, "raw_rows": self.raw_seq,
                             "interrupted": self.stop_requested},
                            {"ticks": self.processed})
            return False
        for _ in range(256):
            if self.next >= len(self.t_ns):
                break
            t, row = self.t_ns[self.next], self.rows[self.next]
            for sig, v in zip(self.signals, row, strict=True):
                self._raw.put(encode(RawPoint(t_ns=t, tag=sig, signal=sig, value=v,
                                              status="Good", seq=self.raw_seq)))
                self.raw_seq += 1
            self._sample.put(encode(PlantSample(
                t_ns=t, seq=self.seq, values=dict(zip(self.signals, row, strict=True)),
                quality=dict.fromkeys(self.signals, "good"), source=self.name)))
            self.seq += 1
            self.next += 1
            self.processed += 1
            self.last_t_ns = t
        return True

    def result(self) -> dict[str, Any]:
        r = super().result()
        r.update(ticks=self.processed, raw_rows=self.raw_seq)
        return r


def build(cfg: RunConfig, bus: Bus, clock: Clock) -> SimSource:
    return SimSource(cfg, bus, clock)


# The one declaration.
SOURCE = Stage("sim", f"{HERE}:build", outputs=("raw", "sample"), source=True,
               options=f"{HERE}:SimOptions")


def _cfg(out: Path, **run: Any) -> RunConfig:
    return RunConfig(record=RecordOptions(out=str(out)), controller="proposed",
                     extra={"sim": f"{HERE}:SOURCE"},
                     services_cfg={"sim": {"hours": 0.1, "seed": 3}}, **run)


def _check_recording(out: Path, cfg: RunConfig) -> None:
    assert verify(out).ok
    by: dict[str, list[bytes]] = {}
    for m in iter_messages(out):
        by.setdefault(m.topic, []).append(m.payload)
    n = 360  # 0.1 h at 1 s
    for stream in ("sample", "estimate", "leak", "gains", "command"):
        msgs = by[keys.stream("u1", stream)]
        seqs = [msgspec.json.decode(p, type=dict)["seq"] for p in msgs]
        assert seqs == list(range(n)), stream
    samples = [msgspec.json.decode(p, type=PlantSample) for p in by[keys.sample()]]
    assert {s.source for s in samples} == {"sim"}
    events = [msgspec.json.decode(p, type=Event) for p in by[keys.event()]]
    ended = {e.source for e in events if e.kind == "service.end"}
    assert ended == set(cfg.services) - {"recorder"}
    assert [e.data["last_seq"] for e in events if e.kind == "replay.end"] == [n - 1]


def test_a_declared_source_runs_the_whole_pipeline(tmp_path: Path) -> None:
    cfg = _cfg(tmp_path / "sim.mcap")
    topo = topology_of(cfg)
    names = topo.run_stages(cfg)
    assert "sim" in names and "replay" not in names  # no replay: the sim is the source
    assert topo.sources() & set(names) == {"sim"} and "sim" in topo.producers("sample")
    summary = run_replay(cfg, bus=InMemoryBus(), clock=WallClock(), quiet=True)
    assert summary.ticks == 360 and not summary.interrupted
    by = {r["name"]: r for r in summary.results}
    assert set(by) == {"recorder", "leakage", "estimator", "controller", "gains", "sim"}
    assert "sim" in by["recorder"]["ended"] and by["recorder"]["lost"] == []
    _check_recording(tmp_path / "sim.mcap", replace_services(cfg, tuple(by)))
    # a supervisor restarts it from its last seen sample, as any source (the declaration
    # travels in RunConfig.extra, so --processes and hrsg up children have it too)
    again = restart_config(cfg, "sim", 1, (10, 9), next_raw_seq=90,
                           sources=topology_of(cfg).sources())
    assert again.resume is not None and again.resume.service == "sim"
    assert (again.resume.next_seq, again.resume.next_raw_seq) == (10, 90)


def test_its_options_are_checked_before_anything_starts(tmp_path: Path) -> None:
    from pipeline.errors import ConfigError
    from services.runtime.loader import check_run

    cfg = _cfg(tmp_path / "x.mcap")
    bad = RunConfig(**{**cfg.__dict__, "services_cfg": {"sim": {"hours": "long"}}})
    with pytest.raises(ConfigError, match=r"\[services.sim\] hours: Expected `float`"):
        check_run(bad)


def replace_services(cfg: RunConfig, names: tuple[str, ...]) -> RunConfig:
    return RunConfig(**{**cfg.__dict__, "services": names})
