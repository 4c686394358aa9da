"""Controller service on the in-memory bus and a manual clock.

What a command should be comes from the pure core (pipeline.control.step, itself tested
against hand-derived cases in tests/control) fed with the same tick's inputs; the service is
tested for the join, the modes, the watchdog events and the handling of bad messages."""

from __future__ import annotations

import math
from dataclasses import replace

import msgspec
import pytest

from pipeline.control import ControllerConfig, PiffGains, inputs_from_sample
from pipeline.control import initial_state as ctrl_init
from pipeline.control import step as ctrl_step
from pipeline.errors import ConfigError
from pipeline.messages import Event, Gains, PlantSample
from services.runtime.config import RunConfig
from services.stages.controller import ControllerService, with_controller_options
from services.transport import keys
from services.transport.bus import InMemoryBus
from services.transport.clock import ManualClock
from tests.services.stages.join_helpers import (
    S_NS,
    T0_NS,
    Tap,
    estimate,
    pump,
    put,
    replay_end,
    sample,
)


def _gains(k: int, kp: float = 0.5, ki: float = 0.008, kff: float = 0.1) -> Gains:
    return Gains(t_ns=T0_NS + k * S_NS, kp=kp, ki=ki, kff=kff, loss=None, weight_norm=3.0,
                 weight_max_abs=0.9, adapting=False, seq=k)


def _service(cfg: RunConfig) -> tuple[ControllerService, InMemoryBus, Tap]:
    bus = InMemoryBus()
    tap = Tap(bus)
    svc = ControllerService(cfg, bus, ManualClock())
    svc.start()
    return svc, bus, tap


def _samples(n: int) -> list[PlantSample]:
    # A hot excursion and back: the law's P, I and FF terms all move.
    return [sample(k, T_sh_out=517.0 + 3.0 * math.sin(k / 15.0), T_gt=600.0 + 0.2 * k,
                   u_cmd=2.5 + 0.01 * k) for k in range(n)]


def test_ff_shadow_commands_equal_the_core_step_per_tick() -> None:
    cfg = RunConfig(controller="ff", services=("replay", "controller"))
    svc, bus, tap = _service(cfg)
    smp = _samples(40)
    for s in smp:
        put(bus, keys.sample(), s)
    put(bus, keys.event(), replay_end(len(smp) - 1))
    pump([svc])
    assert svc.ended and not svc.poll(0.0)
    law = ControllerConfig(controller="ff")
    st = ctrl_init(law)
    cmds = tap.commands()
    assert [c.seq for c in cmds] == list(range(len(smp)))
    for s, c in zip(smp, cmds, strict=True):
        st, want = ctrl_step(law, st, inputs_from_sample(s.t_ns, s.values, s.quality, "shadow"))
        assert c == want.message(c.seq)
        assert c.mode == "shadow" and c.controller == "ff" and c.t_ns == s.t_ns
    # Shadow tracking: the advice follows what the DCS actually does (within the terms).
    assert cmds[0].u_kg_s == pytest.approx(smp[0].values["u_cmd"])
    assert [e.kind for e in tap.events()][-1] == "service.end"


def test_proposed_joins_gains_and_leak_estimate_by_t_ns() -> None:
    cfg = RunConfig(controller="proposed", services=("replay", "estimator", "gains",
                                                     "controller"))
    svc, bus, tap = _service(cfg)
    assert svc.streams == ("gains", "estimate")
    smp = _samples(20)
    # Arrival order scrambled across streams: estimates early, gains late, samples between.
    for k in range(20):
        put(bus, keys.estimate(), estimate(k, leak=0.3 if k >= 10 else 0.0))
    for s in smp[:12]:
        put(bus, keys.sample(), s)
    pump([svc])
    assert tap.commands() == []  # nothing without the gains of the tick
    for k in range(20):
        if k != 7:  # the gains service skipped tick 7
            put(bus, keys.gains(), _gains(k, kp=0.4 + 0.01 * k))
    for s in smp[12:]:
        put(bus, keys.sample(), s)
    put(bus, keys.event(), replay_end(19))
    pump([svc])
    cmds = tap.commands()
    assert len(cmds) == 20 and svc.missing == {"gains": 1, "estimate": 0}
    law = ControllerConfig(controller="proposed")
    st = ctrl_init(law)
    for k, (s, c) in enumerate(zip(smp, cmds, strict=True)):
        g = None if k == 7 else PiffGains(0.4 + 0.01 * k, 0.008, 0.1)
        st, want = ctrl_step(law, st, inputs_from_sample(
            s.t_ns, s.values, s.quality, "shadow", leak_kg_s=0.3 if k >= 10 else 0.0, gains=g))
        assert c == want.message(k)
    assert cmds[7].frozen and cmds[7].reason == "gains bad or missing"
    # The estimate's 0.3 kg/s from tick 10 reaches the law through its leak_tau_s filter:
    # three ticks of it by tick 12.
    dt = (smp[1].t_ns - smp[0].t_ns) / 1e9
    want_leak = 0.3 * -math.expm1(-3 * dt / law.leak_tau_s)
    assert cmds[9].leak_comp_kg_s == 0.0
    assert not cmds[8].frozen and cmds[12].leak_comp_kg_s == pytest.approx(want_leak)
    kinds = [e.kind for e in tap.events() if e.source == "controller"]
    assert kinds == ["control.frozen", "control.resumed", "service.end"]


def test_reads_ahead_past_its_limit_only_while_waiting_for_another_stream() -> None:
    """Across processes, one receiving thread per link feeds every queue of a service: a
    full sample queue holds up the gains queued behind it on the same link. So while the
    oldest tick waits for gains, the controller keeps taking samples; when it has work,
    it takes at most max_pending_ticks at a time (backpressure)."""
    cfg = with_controller_options(RunConfig(controller="proposed", services=(
        "replay", "gains", "controller")), max_pending_ticks=4, leak_source="none")
    svc, bus, tap = _service(cfg)
    assert svc.streams == ("gains",)
    smp = _samples(50)
    for s in smp:
        put(bus, keys.sample(), s)
    svc.pump()
    assert svc.join.pending == 50 and tap.commands() == []  # all taken, all waiting
    for k in range(50):
        put(bus, keys.gains(), _gains(k))
    svc.pump()
    assert len(tap.commands()) == 4  # at most max_pending ticks handled a pump
    while svc.pump():
        pass
    assert len(tap.commands()) == 50
    # With the gains there first, the ticks are work: at most 4 taken per pump.
    more = [sample(k) for k in range(50, 70)]
    for k in range(50, 70):
        put(bus, keys.gains(), _gains(k))
    for s in more:
        put(bus, keys.sample(), s)
    svc.pump()
    assert len(tap.commands()) == 54
    put(bus, keys.event(), replay_end(69))
    pump([svc], rounds=5)  # 4 ticks a pump
    assert [c.seq for c in tap.commands()] == list(range(70)) and svc.ended


def test_bad_messages_are_counted_reported_and_skipped() -> None:
    cfg = RunConfig(controller="ff", services=("replay", "controller"))
    svc, bus, tap = _service(cfg)
    smp = _samples(6)
    put(bus, keys.sample(), smp[0])
    put(bus, keys.sample(), b"{not json")
    put(bus, keys.sample(), b'{"t_ns": "soon", "seq": 1}')  # wrong types
    put(bus, keys.sample(), smp[1])
    put(bus, keys.sample(), smp[1])  # duplicate: out of order
    put(bus, keys.sample(), msgspec.structs.replace(smp[0], seq=2))  # time going backwards
    for s in smp[2:]:
        put(bus, keys.sample(), s)
    put(bus, keys.event(), replay_end(5))
    pump([svc])
    assert svc.dropped == 4
    assert [c.seq for c in tap.commands()] == list(range(6))  # every good tick, once
    assert [c.t_ns for c in tap.commands()] == [s.t_ns for s in smp]
    rej = tap.events("message.rejected")
    assert len(rej) == 4 and all(e.source == "controller" for e in rej)
    assert {e.data["key"] for e in rej} == {keys.sample()}


def test_samples_that_never_arrived_are_counted_by_the_service_itself() -> None:
    # A lost link: seq 3, 4 and 7 never reach the controller. It says so itself (input.gap,
    # with the seq on both sides), whatever another session saw, and commands every tick it
    # did get.
    cfg = RunConfig(controller="ff", services=("replay", "controller"))
    svc, bus, tap = _service(cfg)
    smp = _samples(10)
    lost = {3, 4, 7}
    for s in smp:
        if s.seq not in lost:
            put(bus, keys.sample(), s)
    put(bus, keys.event(), replay_end(9))
    pump([svc])
    assert [c.t_ns for c in tap.commands()] == [s.t_ns for s in smp if s.seq not in lost]
    gaps = tap.events("input.gap")
    assert [(e.data["from_seq"], e.data["to_seq"], e.data["missing"]) for e in gaps] == [
        (2, 5, 2), (6, 8, 1)]
    assert gaps[-1].data["total_missing"] == svc.input_missing == len(lost)
    assert svc.dropped == 0  # a gap is not a bad message
    end = tap.events("service.end")
    assert end[0].data["input_missing"] == len(lost)


def test_ticks_lost_at_the_end_do_not_hang_the_service() -> None:
    # The replay announced seq 9 and ended, but seq 8 and 9 never arrive (lost on a link).
    # The service does not wait forever: once nothing has come for end_quiet_s it finishes,
    # saying how far it got; before that it keeps waiting.
    cfg = RunConfig(controller="ff", services=("replay", "controller"))
    svc, bus, tap = _service(cfg)
    clock = svc.clock
    assert isinstance(clock, ManualClock)
    for s in _samples(8):
        put(bus, keys.sample(), s)
    put(bus, keys.event(), replay_end(9))
    put(bus, keys.event(), Event(t_ns=T0_NS + 9 * S_NS, source="replay", kind="service.end",
                                 severity="info", text="replay finished"))
    pump([svc])
    assert len(tap.commands()) == 8 and not svc.ended
    clock.advance(0.5 * svc.end_quiet_s)
    pump([svc])
    assert not svc.ended
    clock.advance(svc.end_quiet_s)
    pump([svc])
    assert svc.ended
    inc = tap.events("service.incomplete")
    assert len(inc) == 1 and inc[0].data == {"last_seq": 9, "done_seq": 7, "missing": 2}
    end = [e for e in tap.events("service.end") if e.source == "controller"]
    assert end[0].data["incomplete"] is True and end[0].data["never_arrived"] == 2


def test_a_replay_gone_without_its_end_does_not_hang_the_service() -> None:
    # The link that carried the last samples and replay.end was closed (lost), and the
    # replay has exited: its token goes. After gone_quiet_s of nothing, the service
    # finishes, saying how far it got; a replay that comes back in time (restarted by a
    # supervisor) keeps it running.
    cfg = RunConfig(controller="ff", services=("replay", "controller"))
    svc, bus, tap = _service(cfg)
    clock = svc.clock
    assert isinstance(clock, ManualClock)
    token = bus.declare_token(keys.health("u1", "replay"))
    for s in _samples(8):
        put(bus, keys.sample(), s)
    pump([svc])
    token.close()
    pump([svc])
    assert "replay" in svc.gone and not svc.ended
    clock.advance(0.9 * svc.gone_quiet_s)
    pump([svc])
    assert not svc.ended  # longer than the end rule's 10 s: a restart may still come
    token = bus.declare_token(keys.health("u1", "replay"))  # restarted
    clock.advance(svc.gone_quiet_s)
    pump([svc])
    assert not svc.ended and "replay" not in svc.gone
    token.close()
    pump([svc])
    assert not svc.ended  # quiet for long, but only just gone
    clock.advance(1.1 * svc.gone_quiet_s)
    pump([svc])
    assert svc.ended and len(tap.commands()) == 8
    inc = tap.events("service.incomplete")
    assert len(inc) == 1 and inc[0].data == {"last_seq": None, "done_seq": 7, "missing": None}


def test_secondary_stream_garbage_and_orphans_are_rejected() -> None:
    cfg = RunConfig(controller="proposed", services=("replay", "gains", "controller"))
    svc, bus, tap = _service(cfg)
    assert svc.streams == ("gains",)  # no estimator, no detector: no leak stream to wait for
    put(bus, keys.gains(), b"garbage")
    orphan = msgspec.structs.replace(_gains(0), t_ns=T0_NS - S_NS)  # a tick that never came
    put(bus, keys.gains(), orphan)
    for k in range(3):
        put(bus, keys.gains(), _gains(k))
        put(bus, keys.sample(), sample(k))
    put(bus, keys.gains(), _gains(1))  # out of order
    put(bus, keys.event(), replay_end(2))
    pump([svc])
    assert len(tap.commands()) == 3 and not any(c.frozen for c in tap.commands())
    assert svc.dropped == 3
    reasons = sorted(e.data["reason"] for e in tap.events("message.rejected"))
    assert reasons[0] == f"no sample at t_ns {T0_NS - S_NS}"
    assert reasons[1].startswith("not a Gains")
    assert reasons[2] == f"t_ns {T0_NS + S_NS} not after the previous {T0_NS + 2 * S_NS}"


def test_producer_that_ends_early_does_not_hang_the_join() -> None:
    from pipeline.messages import Event, encode

    cfg = RunConfig(controller="proposed", services=("replay", "gains", "controller"))
    svc, bus, tap = _service(cfg)
    put(bus, keys.gains(), _gains(0))
    put(bus, keys.sample(), sample(0))
    put(bus, keys.sample(), sample(1))
    pump([svc])
    assert len(tap.commands()) == 1  # tick 1 waits for gains(1)
    put(bus, keys.event(), encode(Event(t_ns=T0_NS, source="gains", kind="service.end",
                                        severity="info", text="")))
    put(bus, keys.event(), replay_end(1))
    pump([svc])
    cmds = tap.commands()
    assert len(cmds) == 2 and cmds[1].frozen and svc.ended


def test_a_lost_token_ends_a_stream_only_after_a_grace_period() -> None:
    """A token's loss may overtake the producer's last messages (declarations travel apart
    from data): data arriving just after it must still be joined."""
    cfg = RunConfig(controller="proposed", services=("replay", "gains", "controller"))
    bus = InMemoryBus()
    tap = Tap(bus)
    clock = ManualClock()
    svc = ControllerService(cfg, bus, clock)
    svc.start()
    bus.declare_token(keys.health("u1", "gains")).close()  # gains vanished (no service.end)
    put(bus, keys.sample(), sample(0))
    put(bus, keys.sample(), sample(1))
    pump([svc])
    assert tap.commands() == []
    put(bus, keys.gains(), _gains(0))  # its last message, late
    pump([svc])
    assert len(tap.commands()) == 1 and not tap.commands()[0].frozen
    clock.advance(svc.gone_grace_s)
    pump([svc])
    cmds = tap.commands()
    assert len(cmds) == 2 and cmds[1].reason == "gains bad or missing"


def test_modes_twin_and_active_behind_config_and_flag(monkeypatch: pytest.MonkeyPatch) -> None:
    base = RunConfig(controller="ff", services=("replay", "controller"))
    svc, bus, tap = _service(replace(base, mode="twin"))
    put(bus, keys.sample(), sample(0))
    pump([svc])
    assert tap.commands()[0].mode == "twin"
    active = with_controller_options(base, mode="active")
    monkeypatch.delenv("HRSG_ALLOW_ACTIVE", raising=False)
    with pytest.raises(ConfigError, match="HRSG_ALLOW_ACTIVE"):
        ControllerService(active, InMemoryBus(), ManualClock())
    monkeypatch.setenv("HRSG_ALLOW_ACTIVE", "1")
    svc, bus, tap = _service(active)
    put(bus, keys.sample(), sample(0))
    pump([svc])
    assert tap.commands()[0].mode == "active"
    with pytest.raises(ConfigError, match="mode must be shadow or active"):
        ControllerService(with_controller_options(base, mode="twin"), InMemoryBus(),
                          ManualClock())


def test_config_errors_are_one_line_config_errors() -> None:
    base = RunConfig(controller="proposed", services=("replay", "gains", "controller"))
    for opts, match in (
        ({"leak_source": "psychic"}, "leak_source must be one of"),
        ({"wait_for": ["gains", "weather"]}, "unknown stream"),
        ({"wait_for": []}, "needs the gains stream"),
        ({"law": {"kp": 1.0, "kd": 2.0}}, "unknown controller option"),
        ({"colour": "red"}, "unknown option"),
        ({"law": {"controller": "ff"}}, "disagrees with the run's controller"),
        ({"max_pending_ticks": 0}, "max_pending_ticks must be >= 1"),
    ):
        with pytest.raises(ConfigError, match=match):
            ControllerService(with_controller_options(base, **opts), InMemoryBus(),
                              ManualClock())
    with pytest.raises(ConfigError, match="controller must be one of"):
        ControllerService(replace(base, controller="pid"), InMemoryBus(), ManualClock())


def test_law_options_reach_the_core() -> None:
    cfg = with_controller_options(RunConfig(controller="ff", services=("controller",)),
                                  law={"kp": 0.9, "setpoint_c": 520.0})
    svc, bus, tap = _service(cfg)
    put(bus, keys.sample(), sample(0, T_sh_out=521.0))
    put(bus, keys.sample(), sample(1, T_sh_out=522.0))
    pump([svc])
    c = tap.commands()[1]
    assert c.kp == 0.9 and c.e_c == pytest.approx(2.0)  # against the configured setpoint
