"""Gains service (online PINN) on the in-memory bus and a manual clock.

The expected gains come from the pure core (pipeline.pinn.online.step on the shipped
checkpoint, itself tested in tests/pinn) fed with the same ticks; the service is tested for
the join with the leak estimate, the bounds it must keep, its events and bad input."""

from __future__ import annotations

from pathlib import Path

import msgspec
import numpy as np
import pytest
import torch

from pipeline.errors import InputError
from pipeline.messages import PlantSample
from pipeline.pinn import checkpoint, online
from services.runtime.config import RunConfig
from services.stages.gains import DEFAULT_CHECKPOINT, GainsService, pinn_inputs, with_gains_options
from services.transport import keys
from services.transport.bus import InMemoryBus
from services.transport.clock import ManualClock
from tests.services.stages.join_helpers import Tap, estimate, pump, put, replay_end


def _run(cfg: RunConfig, smp: list[PlantSample], leaks: list[float] | None = None
         ) -> tuple[GainsService, Tap]:
    bus = InMemoryBus()
    tap = Tap(bus)
    svc = GainsService(cfg, bus, ManualClock())
    svc.start()
    for k, s in enumerate(smp):
        if leaks is not None:
            e = estimate(0, leaks[k])
            put(bus, keys.estimate(), msgspec.structs.replace(e, t_ns=s.t_ns, seq=k))
        put(bus, keys.sample(), s)
        if k % 50 == 0:
            pump([svc], 1)
    put(bus, keys.event(), replay_end(smp[-1].seq))
    pump([svc])
    return svc, tap


def test_gains_per_tick_equal_the_online_core(ramp_samples: list[PlantSample]) -> None:
    smp = ramp_samples[:400]
    leaks = [0.0 if k < 200 else 0.25 for k in range(len(smp))]
    cfg = with_gains_options(RunConfig(controller="proposed",
                                       services=("replay", "estimator", "gains")),
                             pinn={"adapt_every": 20})
    svc, tap = _run(cfg, smp, leaks)
    assert torch.get_num_threads() == 1
    assert svc.ended and svc.streams == ("estimate",)
    got = tap.gains()
    assert [g.seq for g in got] == list(range(len(smp)))
    assert [g.t_ns for g in got] == [s.t_ns for s in smp]
    # The same ticks through the core, on the same checkpoint.
    ck = checkpoint.load(DEFAULT_CHECKPOINT)
    from dataclasses import replace

    pcfg = replace(ck.config, adapt_every=20)
    st = online.initial_state(pcfg, ck.net)
    for k, (s, g) in enumerate(zip(smp, got, strict=True)):
        st, out = online.step(pcfg, st, pinn_inputs(s, leaks[k]))
        assert g == out.message(k)
    steps = got[-1].steps
    assert steps >= 10 and sum(g.adapting for g in got) == steps  # it did adapt
    lo_hi = np.array([pcfg.kp_range, pcfg.ki_range, pcfg.kff_range])
    arr = np.array([[g.kp, g.ki, g.kff] for g in got])
    assert np.all(arr >= lo_hi[:, 0]) and np.all(arr <= lo_hi[:, 1])  # the safe ranges
    assert max(g.weight_max_abs for g in got) <= pcfg.weight_bound + 1e-12
    assert all(g.loss is not None and np.isfinite(g.loss) for g in got if g.adapting)
    assert all(g.lyapunov_v is not None and g.lyapunov_v >= 0 for g in got)


def test_bad_inputs_freeze_and_resume_with_events(ramp_samples: list[PlantSample]) -> None:
    smp = list(ramp_samples[:260])
    for k in range(100, 130):  # 30 s of a failed thermocouple
        s = smp[k]
        smp[k] = msgspec.structs.replace(s, values={**s.values, "T_sh_out": None},
                                         quality={**s.quality, "T_sh_out": "bad"})
    cfg = RunConfig(controller="proposed", services=("replay", "gains"))
    svc, tap = _run(cfg, smp)
    got = tap.gains()
    assert len(got) == len(smp) and svc.streams == ()  # no estimator: no leak stream
    assert all(g.frozen and g.reason == "T_sh_out bad or missing" for g in got[100:130])
    assert not got[99].frozen and not got[130].frozen
    held = {(g.kp, g.ki, g.kff) for g in got[99:130]}
    assert len(held) == 1  # the gains held while frozen
    ev = [e for e in tap.events() if e.source == "gains"]
    assert [(e.kind, e.t_ns) for e in ev[:2]] == [("gains.frozen", smp[100].t_ns),
                                                  ("gains.resumed", smp[130].t_ns)]
    assert ev[0].data == {"reason": "T_sh_out bad or missing"}
    # Later, adaptation waits until the bad stretch has left every rollout window of the
    # history (frozen with that reason, gains still following the network).
    later = [e for e in ev[2:-1] if e.kind == "gains.frozen"]
    assert all(e.data["reason"] == "no valid window to learn from" for e in later)
    assert ev[-1].kind == "service.end" and ev[-1].t_ns == smp[-1].t_ns


def test_garbage_is_counted_and_skipped(ramp_samples: list[PlantSample]) -> None:
    bus = InMemoryBus()
    tap = Tap(bus)
    cfg = RunConfig(controller="proposed", services=("replay", "estimator", "gains"))
    svc = GainsService(cfg, bus, ManualClock())
    svc.start()
    put(bus, keys.estimate(), b"\x00\x01")
    for s in ramp_samples[:5]:
        put(bus, keys.estimate(), msgspec.structs.replace(estimate(0, 0.1), t_ns=s.t_ns))
        put(bus, keys.sample(), s)
        put(bus, keys.sample(), b"[1, 2, 3]")
    put(bus, keys.event(), replay_end(4))
    pump([svc])
    assert len(tap.gains()) == 5 and svc.dropped == 6
    assert len(tap.events("message.rejected")) == 6


def test_checkpoint_options(tmp_path: Path) -> None:
    cfg = RunConfig(controller="proposed", services=("gains",))
    missing = tmp_path / "nope.pt"
    with pytest.raises(InputError, match=r"nope\.pt"):
        GainsService(with_gains_options(cfg, checkpoint=str(missing)), InMemoryBus(),
                     ManualClock())
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(InputError, match="not a PINN checkpoint"):
        GainsService(with_gains_options(cfg, checkpoint=str(junk)), InMemoryBus(),
                     ManualClock())
    untrained = GainsService(with_gains_options(cfg, checkpoint="none"), InMemoryBus(),
                             ManualClock())
    assert untrained.core.cfg.kp0 == pytest.approx(0.45)
    wider = GainsService(with_gains_options(cfg, pinn={"kp_range": [0.1, 2.0]}),
                         InMemoryBus(), ManualClock())
    assert float(wider.core.state.net.span[0]) == pytest.approx(1.9)  # ranges applied


def test_checkpoint_law_matches_the_controller_defaults() -> None:
    """The shipped PINN tunes the law the controller service runs by default."""
    from pipeline.control import ControllerConfig

    pcfg = checkpoint.load(DEFAULT_CHECKPOINT).config
    law = ControllerConfig(controller="proposed")
    for f in ("t_gt0_c", "u_max_kg_s", "rate_kg_s2", "tt_s", "cutoff_c", "leak_comp",
              "setpoint_c"):
        assert getattr(pcfg, f) == getattr(law, f), f
