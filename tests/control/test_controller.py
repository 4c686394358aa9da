"""Controllers around the law: ff, proposed (PINN gains, leak compensation), baseline (the DCS
cascade), watchdog, shadow tracking and bumpless switching."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import jsonschema
import pytest

import schemas
from pipeline.control import (
    ControllerConfig,
    ControllerInputs,
    PiffGains,
    initial_state,
    inputs_from_sample,
    step,
)
from pipeline.control.controller import ControllerState
from pipeline.messages import encode
from pipeline.plant import dcs

S = 1_000_000_000  # ns per s
GAINS = PiffGains(kp=0.5, ki=0.01, kff=0.1)


def tick(k: int, T: float = 519.0, **kw: object) -> ControllerInputs:
    base: dict[str, object] = dict(t_ns=k * S, T_sh_out_c=T, T_sp_c=517.0, T_gt_c=620.0,
                                   T_dsh_out_c=460.0, u_dcs_kg_s=3.0, leak_kg_s=0.0,
                                   gains=GAINS, mode="active")
    base.update(kw)
    return ControllerInputs(**base)  # type: ignore[arg-type]


def run(cfg: ControllerConfig, inputs: list[ControllerInputs]) -> list:  # type: ignore[type-arg]
    s = initial_state(cfg)
    outs = []
    for x in inputs:
        s, o = step(cfg, s, x)
        outs.append(o)
    return outs


def test_ff_hand_case_and_bumpless_start_from_dcs_output() -> None:
    cfg = ControllerConfig(controller="ff", kp=0.5, ki=0.01, kff=0.1, rate_kg_s2=math.inf,
                           gap_c=0.0)  # the paper's linear P (the gap has its own tests)
    a, b = run(cfg, [tick(0), tick(1)])
    # First tick: integral set so the demand equals the DCS's 3.0 kg/s (bumpless start).
    assert a.u_kg_s == pytest.approx(3.0)
    assert a.p == pytest.approx(1.0) and a.ff == pytest.approx(2.0)  # 0.5*2, 0.1*(620-600)
    assert a.i == pytest.approx(0.0)
    # Second tick: integral grew by Ki e dt = 0.02 (no saturation).
    assert b.u_kg_s == pytest.approx(3.02) and b.i == pytest.approx(0.02)
    assert b.controller == "ff" and b.mode == "active" and not b.frozen


def test_proposed_uses_pinn_gains_and_subtracts_the_leak() -> None:
    cfg = ControllerConfig(controller="proposed", rate_kg_s2=math.inf, gap_c=0.0,
                           leak_tau_s=0.0)  # linear P, the leak unfiltered: a hand case
    g2 = PiffGains(kp=1.0, ki=0.02, kff=0.05)
    a, b = run(cfg, [tick(0, leak_kg_s=0.5), tick(1, leak_kg_s=0.5, gains=g2)])
    assert a.u_kg_s == pytest.approx(3.0) and a.leak_comp_kg_s == 0.5
    # i0 = 3 + 0.5 - 0.5*2 - 0.1*20 = 0.5; then i1 = 0.5 + 0.01*2 = 0.52 (gains of tick 0).
    # Tick 1 with the new gains: u = 1.0*2 + 0.52 + 0.05*20 - 0.5 = 3.02.
    assert b.i == pytest.approx(0.52) and b.u_kg_s == pytest.approx(3.02)
    assert b.gains == g2
    off = ControllerConfig(controller="proposed", rate_kg_s2=math.inf, leak_comp=False)
    (c,) = run(off, [tick(0, leak_kg_s=0.5, u_dcs_kg_s=None)])
    assert c.leak_comp_kg_s == 0.0


def test_watchdog_freezes_reports_and_resumes_bumplessly() -> None:
    cfg = ControllerConfig(controller="ff", rate_kg_s2=math.inf)
    outs = run(cfg, [tick(0), tick(1), tick(2, T=None), tick(3, T=float("nan")),
                     tick(4, T=525.0)])
    held = outs[1].u_kg_s
    for o in outs[2:4]:
        assert o.frozen and o.u_kg_s == held and o.reason == "T_sh_out bad or missing"
    assert [e.kind for e in outs[2].events] == ["control.frozen"]
    assert outs[3].events == ()  # one event per episode
    assert [e.kind for e in outs[4].events] == ["control.resumed"]
    # Resume: demand continues from the held output (integral re-initialised), though the
    # error jumped from 2 to 8 degC.
    assert outs[4].u_kg_s == pytest.approx(held) and not outs[4].frozen


@pytest.mark.parametrize(
    ("bad", "reason"),
    [
        ({"T_sp_c": None}, "T_sp bad or missing"),
        ({"T_gt_c": float("inf")}, "T_gt bad or missing"),
        ({"T_sh_out_c": 50.0}, "T_sh_out bad or missing"),  # implausible
        ({"gains": None}, "gains bad or missing"),
        ({"gains": PiffGains(kp=-0.1, ki=0.01, kff=0.1)}, "gains bad or missing"),
        ({"gains": PiffGains(kp=0.5, ki=float("nan"), kff=0.1)}, "gains bad or missing"),
        ({"leak_kg_s": None}, "leak estimate bad or missing"),
        ({"leak_kg_s": 99.0}, "leak estimate bad or missing"),
    ],
)
def test_proposed_watchdog_reasons(bad: dict[str, object], reason: str) -> None:
    cfg = ControllerConfig(controller="proposed")
    _, b = run(cfg, [tick(0), tick(1, **bad)])
    assert b.frozen and b.reason == reason


def test_out_of_order_and_gap_freeze() -> None:
    cfg = ControllerConfig(controller="ff", max_gap_s=5.0)
    s = initial_state(cfg)
    s, _ = step(cfg, s, tick(10))
    s2, o = step(cfg, s, tick(9))
    assert o.frozen and "out of order" in (o.reason or "") and s2.t_ns == 10 * S
    s3, o = step(cfg, s, tick(20))
    assert o.frozen and (o.reason or "").startswith("stale") and s3.t_ns == 20 * S
    _, o = step(cfg, s3, tick(21))
    assert not o.frozen and [e.kind for e in o.events] == ["control.resumed"]


def test_shadow_tracks_dcs_and_switch_to_active_is_bumpless() -> None:
    cfg = ControllerConfig(controller="ff", rate_kg_s2=math.inf, track_tau_s=0.0, gap_c=0.0)
    # Shadow: the DCS does something else (4.2 kg/s); exact tracking keeps the advice at the
    # DCS's output plus one integral increment.
    ins = [tick(k, mode="shadow", u_dcs_kg_s=4.2) for k in range(5)]
    ins.append(tick(5, T=521.0, mode="active", u_dcs_kg_s=4.2))
    outs = run(cfg, ins)
    assert outs[3].u_kg_s == pytest.approx(4.2 + 0.006 * 2.0)
    sw = outs[5]
    assert sw.u_kg_s == pytest.approx(4.2)  # first active output = the DCS's: no bump
    assert [e.kind for e in sw.events] == ["control.mode"]
    assert sw.dcs_u_kg_s == 4.2


def test_shadow_free_running_advice_with_infinite_tracking_time() -> None:
    cfg = ControllerConfig(controller="ff", rate_kg_s2=math.inf, track_tau_s=math.inf,
                           gap_c=0.0)
    outs = run(cfg, [tick(k, mode="shadow", u_dcs_kg_s=4.2) for k in range(50)])
    # Not pulled to the DCS: the integral keeps integrating the 2 degC error.
    assert outs[-1].u_kg_s == pytest.approx(4.2 + 49 * 0.006 * 2.0)


def test_baseline_is_the_dcs_cascade() -> None:
    cfg = ControllerConfig(controller="baseline")
    dcfg = cfg.baseline
    ins = [tick(k, T=517.0 + 0.1 * k, T_dsh_out_c=455.0 + 0.05 * k) for k in range(30)]
    outs = run(cfg, ins)
    s = dcs.initial_state(dcfg, ins[0].T_sh_out_c, ins[0].T_dsh_out_c, 3.0, 517.0)  # type: ignore[arg-type]
    for x, o in zip(ins, outs, strict=True):
        s, ref = dcs.step(dcfg, s, dcs.CascadePIInputs(x.T_sh_out_c, x.T_dsh_out_c, 517.0, 1.0))  # type: ignore[arg-type]
        assert o.u_kg_s == pytest.approx(ref.u_kg_s, abs=1e-12)
        assert o.ff == 0.0 and o.leak_comp_kg_s == 0.0 and o.controller == "baseline"
    _, o = run(cfg, [tick(0), tick(1, T_dsh_out_c=None)])
    assert o.frozen and o.reason == "T_dsh_out bad or missing"


def test_baseline_shadow_tracks_the_real_dcs() -> None:
    cfg = ControllerConfig(controller="baseline", track_tau_s=0.0)
    outs = run(cfg, [tick(k, T=517.0, T_dsh_out_c=455.0, mode="shadow", u_dcs_kg_s=2.0)
                     for k in range(20)])
    assert outs[-1].u_kg_s == pytest.approx(2.0, abs=0.05)


def test_inputs_from_sample_drops_unusable_quality() -> None:
    x = inputs_from_sample(
        5, {"T_sh_out": 518.0, "T_sp": 517.0, "T_gt": 610.0, "u_cmd": 2.0, "T_dsh_out": None},
        {"T_sh_out": "good", "T_sp": "substituted", "T_gt": "stale", "u_cmd": "questionable"},
    )
    assert x.T_sh_out_c == 518.0 and x.T_sp_c == 517.0
    assert x.T_gt_c is None and x.u_dcs_kg_s is None and x.T_dsh_out_c is None


def test_command_message_validates_against_schema() -> None:
    cfg = ControllerConfig(controller="proposed")
    _, o = run(cfg, [tick(0), tick(1)])
    msg = o.message(seq=1)
    jsonschema.validate(json.loads(encode(msg)), schemas.load("ControlCommand"))
    assert msg.controller == "proposed" and msg.seq == 1 and msg.u_kg_s == o.u_kg_s
    assert (msg.kp, msg.ki, msg.kff) == (GAINS.kp, GAINS.ki, GAINS.kff)
    _, held = run(cfg, [tick(0), tick(1, gains=None)])
    m2 = held.message(seq=2)
    assert m2.frozen and m2.reason == "gains bad or missing" and m2.kp is None
    jsonschema.validate(json.loads(encode(m2)), schemas.load("ControlCommand"))


def test_config_from_dict_and_validation() -> None:
    cfg = ControllerConfig.from_dict({"controller": "ff", "kp": 0.3,
                                      "baseline": {"kp_master": 0.7}})
    assert cfg.kp == 0.3 and cfg.baseline.kp_master == 0.7
    with pytest.raises(ValueError, match="unknown controller option"):
        ControllerConfig.from_dict({"kpp": 1.0})
    with pytest.raises(ValueError, match="unknown baseline option"):
        ControllerConfig.from_dict({"baseline": {"kp": 1.0}})
    with pytest.raises(ValueError):
        ControllerConfig(controller="pid")  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        ControllerConfig(rate_kg_s2=-1.0)


def test_state_is_immutable_between_steps() -> None:
    cfg = ControllerConfig(controller="ff")
    s0 = initial_state(cfg)
    s1, _ = step(cfg, s0, tick(0))
    assert s0 == ControllerState() and s1 != s0
    # Same state and input: same output (pure step).
    _, a = step(cfg, s1, tick(1))
    _, b = step(cfg, replace(s1), tick(1))
    assert a == b


def test_measurement_filters_hand_case() -> None:
    # T_sh_out steps 519 -> 521 at tick 1: with pv_tau 3 s the law sees
    # 519 + 2 (1 - exp(-1/3)); T_gt steps 620 -> 640, ff_tau 15 s: 620 + 20 (1 - exp(-1/15)).
    cfg = ControllerConfig(controller="ff", kp=0.5, ki=0.0, kff=0.1, rate_kg_s2=math.inf,
                           pv_tau_s=3.0, ff_tau_s=15.0, gap_c=0.0)
    _, b = run(cfg, [tick(0), tick(1, T=521.0, T_gt_c=640.0)])
    T_f = 519.0 + 2.0 * (1 - math.exp(-1 / 3))
    gt_f = 620.0 + 20.0 * (1 - math.exp(-1 / 15))
    assert b.p == pytest.approx(0.5 * (T_f - 517.0), rel=1e-12)
    assert b.ff == pytest.approx(0.1 * (gt_f - 600.0), rel=1e-12)
    assert b.e_c == pytest.approx(4.0)  # the published error is unfiltered
    nofilt = replace(cfg, pv_tau_s=0.0, ff_tau_s=0.0)
    _, c = run(nofilt, [tick(0), tick(1, T=521.0, T_gt_c=640.0)])
    assert c.p == pytest.approx(2.0) and c.ff == pytest.approx(4.0)
