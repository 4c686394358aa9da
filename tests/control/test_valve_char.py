"""The law's output characterizer (:class:`pipeline.control.law.Characterizer`).

The loop gain from the spray demand to the SH outlet is proportional to the installed
valve's slope dflow/du. The gains (the PINN's, the fixed ones) were made for a valve of
slope about 1; a quick-opening valve near its seat is 3-4x as steep, and the same gains
drive that loop into a limit cycle (tuning seed 95: a healthy 10 s export, the proposed
twin at 529.7 degC, RMSE 4.2 against the baseline's 1.0 degC, 7x its valve travel). With
the characterizer the law's terms act on the valve's flow (over ``valve_slope_ref``, 1.5)
where the valve is steeper than that, so the loop gain stays within what the gains take.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from pipeline.control import ControllerConfig, ControllerInputs, initial_state, step
from pipeline.control.law import Characterizer, LawLimits, LawState, PiffGains, law_step
from pipeline.plant import dcs, gt
from pipeline.plant.hifi import HifiPlant
from pipeline.scenarios import randomized
from pipeline.scenarios.catalog import load_profile
from pipeline.scenarios.sim import _boundary, steady_spray

S = 1_000_000_000
SP = 517.0
HH = 523.0  # the high-high limit of a 517 degC setpoint (the "never above")


def _quick_opening() -> tuple[tuple[float, ...], tuple[float, ...]]:
    c = randomized.valve_curve("quick-opening", 12.0, 2.5, 0.5, 0.02)
    return c.demand, c.flow


def test_characterizer_follows_the_steep_parts_of_the_curve_only() -> None:
    d, q = _quick_opening()
    ch = Characterizer.of_curve(d, q, 10.0)
    lv = np.array([ch.level_of(u) for u in ch.demand])
    assert lv[0] == 0.0 and np.all(np.diff(lv) > 0)  # shut is shut; strictly increasing
    dq = np.diff(np.interp(ch.demand, d, q))
    du = np.diff(ch.demand)
    # dc/du = max(s, 1): the flow itself where the valve is steeper, the demand elsewhere.
    assert np.diff(lv) == pytest.approx(np.maximum(dq, du), rel=1e-9, abs=1e-12)
    assert np.any(dq > 2.5 * du) and np.any(dq < du)  # both kinds of segment are tested
    for u in np.linspace(0.0, 10.0, 41):  # inverse
        assert ch.demand_of(ch.level_of(float(u))) == pytest.approx(float(u), abs=1e-9)
    # A valve nowhere steeper than the gains' one: no characterizer at all.
    lin = ControllerConfig(controller="ff", valve_demand=(0.0, 10.0), valve_flow=(0.0, 8.0))
    assert lin.characterizer is None
    steep = ControllerConfig(controller="ff", valve_demand=d, valve_flow=q)
    assert steep.characterizer is not None
    assert ControllerConfig(controller="baseline", valve_demand=d,
                            valve_flow=q).characterizer is None
    with pytest.raises(ValueError):
        ControllerConfig(controller="ff", valve_demand=d)


@pytest.mark.parametrize("slope_ref", [1.0, 1.5])
def test_a_step_of_the_error_moves_the_flow_by_kp_on_a_steep_valve(slope_ref: float) -> None:
    # Small-signal loop gain: a step of the error changes the law's level by Kp de; through
    # the characterizer the valve's flow changes by slope_ref times that, not by the
    # valve's slope times it.
    d, q = _quick_opening()
    ch = Characterizer.of_curve(d, q, 10.0, slope_ref)
    lim = LawLimits(rate_kg_s2=math.inf, cutoff_c=math.inf)
    g = PiffGains(kp=0.5, ki=0.0, kff=0.0)
    u0 = 0.8  # near the seat: the curve is steep here
    s = float(np.interp(u0 + 0.05, d, q) - np.interp(u0 - 0.05, d, q)) / 0.1
    assert s > 2.5
    st = LawState(i_kg_s=ch.level_of(u0), u_kg_s=u0)
    _, a = law_step(lim, g, st, 0.0, 0.0, 0.0, 1.0, char=ch)
    _, b = law_step(lim, g, st, 0.2, 0.0, 0.0, 1.0, char=ch)
    assert a.u_kg_s == pytest.approx(u0)
    flow = float(np.interp(b.u_kg_s, d, q) - np.interp(a.u_kg_s, d, q))
    assert flow == pytest.approx(slope_ref * g.kp * 0.2, rel=0.02)
    _, raw = law_step(lim, g, LawState(i_kg_s=u0, u_kg_s=u0), 0.2, 0.0, 0.0, 1.0)
    assert float(np.interp(raw.u_kg_s, d, q) - np.interp(u0, d, q)) > 2.5 * g.kp * 0.2


def test_start_and_switch_are_bumpless_with_the_characterizer() -> None:
    d, q = _quick_opening()
    cfg = ControllerConfig(controller="ff", valve_demand=d, valve_flow=q)
    s = initial_state(cfg)
    s, out = step(cfg, s, ControllerInputs(t_ns=0, T_sh_out_c=518.0, T_sp_c=SP, T_gt_c=610.0,
                                           u_dcs_kg_s=1.3, mode="shadow"))
    assert out.u_kg_s == pytest.approx(1.3, abs=0.01)
    s, out = step(cfg, s, ControllerInputs(t_ns=S, T_sh_out_c=518.0, T_sp_c=SP, T_gt_c=610.0,
                                           u_dcs_kg_s=1.3, mode="active"))
    assert out.u_kg_s == pytest.approx(1.3, abs=0.01)


def test_the_command_says_when_its_terms_are_in_the_characterizers_level() -> None:
    """``level_kg_s``: c(u) of the demand where a characterizer acts, so a reader of the
    command can tell the terms' units: on a tick the limits left alone, p + i + ff minus
    the leak compensation is that level, and the demand is its inverse; without one it is
    null and the terms add up to the demand."""
    d, q = _quick_opening()
    for curve in (True, False):
        cfg = ControllerConfig(controller="ff", valve_demand=d if curve else None,
                               valve_flow=q if curve else None)
        s = initial_state(cfg)
        for k, T in enumerate((517.5, 518.0, 518.2, 518.1)):
            s, out = step(cfg, s, ControllerInputs(t_ns=k * S, T_sh_out_c=T, T_sp_c=SP,
                                                   T_gt_c=610.0, u_dcs_kg_s=1.3,
                                                   mode="active"))
        assert not (out.saturated or out.gated or out.rate_limited or out.frozen)
        msg = out.message(0)
        total = msg.p + msg.i + msg.ff - msg.leak_comp_kg_s
        if curve:
            ch = cfg.characterizer
            assert ch is not None and msg.level_kg_s is not None
            assert total == pytest.approx(msg.level_kg_s, abs=1e-9)
            assert ch.demand_of(msg.level_kg_s) == pytest.approx(msg.u_kg_s, abs=1e-9)
            assert abs(msg.level_kg_s - msg.u_kg_s) > 0.1  # the two units differ here
        else:
            assert msg.level_kg_s is None
            assert total == pytest.approx(msg.u_kg_s, abs=1e-9)


def _closed_loop(c: randomized.Case, kind: str, char: bool, period_s: float
                 ) -> tuple[float, float, float]:
    """The case's plant at its base load, +20 MW at 6 MW/min at 10 min, held 20 min, back;
    the controller sampled every ``period_s`` (the plant integrates at 1 s, the demand held
    over the tick, as in the twin). Returns (peak T_sh_out, RMSE, valve travel)."""
    n = 4800
    P = load_profile(n, c.base_load_mw, [(600.0, c.base_load_mw + 20.0, 6.0),
                                         (2400.0, c.base_load_mw, 6.0)])
    plant = HifiPlant(c.plant.with_(seed=1))
    gs = gt.initial_state(c.gt, c.base_load_mw)
    bnd = _boundary(gt.outputs(c.gt, gs, c.base_load_mw))
    u0 = steady_spray(plant, bnd, SP, 0.0)
    m = plant.reset({**bnd, "u_cmd": u0})
    k_t = round(period_s)
    dc = dcs.CascadePIConfig()
    ds = dcs.initial_state(dc, m["T_sh_out"], m["T_dsh_out"], u0, SP)
    # The proposed law's gains at the top of what the PINN gave on the failing run
    # (Kp 0.8, Ki 0.012 before the law's 10 s sampling scale).
    cfg = ControllerConfig(controller="ff", kp=0.8, ki=0.012, kff=0.12, period_s=period_s,
                           valve_demand=c.plant.valve.demand if char else None,
                           valve_flow=c.plant.valve.flow if char else None)
    st = initial_state(cfg)
    Ts, us = [], []
    for j in range(0, n, k_t):
        if kind == "baseline":
            ds, o = dcs.step(dc, ds, dcs.CascadePIInputs(m["T_sh_out"], m["T_dsh_out"], SP,
                                                          period_s))
            u = o.u_kg_s
        else:
            st, out = step(cfg, st, ControllerInputs(
                t_ns=j * S, T_sh_out_c=m["T_sh_out"], T_sp_c=SP, T_gt_c=bnd["T_gt"],
                u_dcs_kg_s=u0, mode="twin"))
            u = out.u_kg_s
        Ts.append(m["T_sh_out"])
        us.append(u)
        for k in range(k_t):
            gs, go = gt.step(c.gt, gs, float(P[min(j + k, n - 1)]), 1.0)
            bnd = _boundary(go)
            m = plant.step(u, bnd, 1.0)
    T, U = np.array(Ts), np.array(us)
    return float(T.max()), float(np.sqrt(np.mean((T - SP) ** 2))), float(np.abs(np.diff(U)).sum())


def test_steep_valve_at_10_s_stays_below_hh_and_beats_the_baseline() -> None:
    # Tuning seed 95: quick-opening valve (the identified curve's slope ~3 at the 1.1 kg/s
    # demand of its band), 10 s export, the failing type of issue 15's closed-loop line.
    c = randomized.case(95)
    assert c.valve_family == "quick-opening" and c.period_s == 10.0
    u = c.demand_kg_s
    assert c.plant.valve.slope(u) > 2.0
    _, rmse_b, travel_b = _closed_loop(c, "baseline", False, c.period_s)
    peak_raw, rmse_raw, _ = _closed_loop(c, "ff", False, c.period_s)
    peak, rmse, travel = _closed_loop(c, "ff", True, c.period_s)
    # The premise: these gains on this valve, uncharacterized, fail (over HH or worse RMSE
    # than the baseline), so the test can tell the fix from its absence.
    assert peak_raw > HH or rmse_raw > rmse_b
    # The lines on this plant: never above HH, RMSE below the baseline's (the goal
    # asks >= 40 % lower in 90 % of plants: asked here of the failing type), travel at most
    # 1.5x the baseline's.
    assert peak < HH
    assert rmse <= 0.6 * rmse_b
    assert travel <= 1.5 * travel_b
