"""The PI + FF law against hand-derived cases: every branch, saturation, anti-windup by
back-calculation, rate limit, cut-off, leak compensation and tracking."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.control.law import (
    LawLimits,
    LawState,
    PiffGains,
    bumpless_integral,
    demand,
    law_step,
)

NO_RATE = LawLimits(rate_kg_s2=math.inf, tt_s=10.0, cutoff_c=0.0)
G = PiffGains(kp=0.5, ki=0.01, kff=0.1)


def test_proportional_integral_feedforward_terms() -> None:
    # e = 2 degC, dT_gt = 20 degC, i = 1 kg/s: p = 1, ff = 2, v = 4 kg/s, inside [0, 10].
    s, out = law_step(NO_RATE, G, LawState(i_kg_s=1.0, u_kg_s=4.0), 2.0, 20.0, 0.0, 1.0)
    assert (out.p_kg_s, out.i_kg_s, out.ff_kg_s) == (1.0, 1.0, 2.0)
    assert out.u_kg_s == out.v_kg_s == 4.0
    assert not (out.saturated or out.gated or out.rate_limited)
    # Unsaturated: back-calculation adds nothing, the integral grows by Ki e dt = 0.02.
    assert s.i_kg_s == pytest.approx(1.02, abs=1e-15)
    assert s.u_kg_s == 4.0


@pytest.mark.parametrize("e", [0.0, -0.1, -5.0])
def test_paper_cutoff_no_spray_when_not_too_hot(e: float) -> None:
    # The paper's rule (cutoff 0): u = 0 when e <= 0, whatever the other terms say.
    _, out = law_step(NO_RATE, G, LawState(i_kg_s=6.0, u_kg_s=6.0), e, 30.0, 0.0, 1.0)
    assert out.gated and out.u_kg_s == 0.0 and out.v_kg_s > 0.0


def test_cutoff_threshold_below_setpoint() -> None:
    lim = LawLimits(rate_kg_s2=math.inf, cutoff_c=3.0)
    _, a = law_step(lim, G, LawState(i_kg_s=2.0), -2.9, 0.0, 0.0, 1.0)
    _, b = law_step(lim, G, LawState(i_kg_s=2.0), -3.0, 0.0, 0.0, 1.0)
    assert not a.gated and a.u_kg_s == pytest.approx(2.0 - 0.5 * 2.9)
    assert b.gated and b.u_kg_s == 0.0
    _, c = law_step(LawLimits(rate_kg_s2=math.inf, cutoff_c=math.inf), G, LawState(i_kg_s=2.0),
                    -100.0, 0.0, 0.0, 1.0)
    assert not c.gated and c.u_kg_s == 0.0 and c.saturated  # v < 0: clipped, not gated


def test_saturation_high_and_back_calculation_hand_case() -> None:
    # i = 11, e = 2: v = 1 + 11 = 12 > u_max = 10. Tt = 10 s, dt = 1 s: a = 0.1.
    # i' = 11 + Ki e dt + a (u - v) = 11 + 0.02 + 0.1 (10 - 12) = 10.82.
    g = PiffGains(kp=0.5, ki=0.01, kff=0.0)
    s, out = law_step(NO_RATE, g, LawState(i_kg_s=11.0, u_kg_s=10.0), 2.0, 0.0, 0.0, 1.0)
    assert out.saturated and out.u_kg_s == 10.0 and out.v_kg_s == 12.0
    assert s.i_kg_s == pytest.approx(10.82, abs=1e-12)


def test_saturation_low_back_calculates_upward() -> None:
    # i = -3, e = 1, no ff: v = 0.5 - 3 = -2.5 < 0 -> u = 0; i' = -3 + 0.01 + 0.1 * 2.5.
    g = PiffGains(kp=0.5, ki=0.01, kff=0.0)
    lim = LawLimits(rate_kg_s2=math.inf, cutoff_c=math.inf)
    s, out = law_step(lim, g, LawState(i_kg_s=-3.0), 1.0, 0.0, 0.0, 1.0)
    assert out.saturated and out.u_kg_s == 0.0
    assert s.i_kg_s == pytest.approx(-3.0 + 0.01 + 0.25, abs=1e-12)


def test_anti_windup_fixed_point_under_sustained_saturation() -> None:
    # Held at u_max with constant e, the integral converges to where Ki e dt = a (v - u):
    # v* = u_max + Ki e Tt, i.e. i* = u_max + Ki e Tt - Kp e (bounded, no windup).
    g = PiffGains(kp=0.5, ki=0.02, kff=0.0)
    lim = LawLimits(rate_kg_s2=math.inf, tt_s=20.0, cutoff_c=0.0)
    s = LawState(i_kg_s=0.0)
    for _ in range(2000):
        s, out = law_step(lim, g, s, 30.0, 0.0, 0.0, 1.0)
    assert out.u_kg_s == 10.0
    assert s.i_kg_s == pytest.approx(10.0 + 0.02 * 30.0 * 20.0 - 0.5 * 30.0, rel=1e-9)


def test_back_calculation_recovers_faster_than_a_pure_integrator() -> None:
    # 300 s hot (saturated), then the error reverses: the back-calculated law leaves the
    # limit at once; a law with (practically) no back-calculation stays saturated for long.
    g = PiffGains(kp=0.3, ki=0.01, kff=0.0)

    def ticks_at_limit(tt_s: float) -> int:
        lim = LawLimits(rate_kg_s2=math.inf, tt_s=tt_s, cutoff_c=math.inf)
        s = LawState()
        for _ in range(300):
            s, _ = law_step(lim, g, s, 20.0, 0.0, 0.0, 1.0)
        n = 0
        for _ in range(2000):
            s, out = law_step(lim, g, s, -2.0, 0.0, 0.0, 1.0)
            if out.u_kg_s < 10.0:
                break
            n += 1
        return n

    assert ticks_at_limit(10.0) <= 1
    assert ticks_at_limit(1e9) > 100


def test_rate_limit_hand_case() -> None:
    lim = LawLimits(rate_kg_s2=0.5, cutoff_c=0.0)
    s, out = law_step(lim, G, LawState(i_kg_s=5.0, u_kg_s=0.0), 1.0, 0.0, 0.0, 2.0)
    # target v = 0.5 + 5 = 5.5; |du| <= 0.5 kg/s^2 * 2 s = 1.0.
    assert out.rate_limited and out.u_kg_s == 1.0
    # Back-calculation toward the rate-limited output: i' = 5 + 0.01*1*2 + (2/10)(1 - 5.5).
    assert s.i_kg_s == pytest.approx(5.0 + 0.02 - 0.2 * 4.5, abs=1e-12)
    # Closing is rate limited too (cut-off included).
    _, out = law_step(lim, G, LawState(i_kg_s=5.0, u_kg_s=4.0), -1.0, 0.0, 0.0, 1.0)
    assert out.gated and out.rate_limited and out.u_kg_s == 3.5


def test_leak_compensation_subtracts_the_estimate() -> None:
    _, a = law_step(NO_RATE, G, LawState(i_kg_s=2.0), 1.0, 0.0, 0.0, 1.0)
    _, b = law_step(NO_RATE, G, LawState(i_kg_s=2.0), 1.0, 0.0, 0.7, 1.0)
    assert a.u_kg_s - b.u_kg_s == pytest.approx(0.7)
    assert b.leak_comp_kg_s == 0.7
    # A leak bigger than the demand shuts the valve (the undershoot a leak causes).
    _, c = law_step(NO_RATE, G, LawState(i_kg_s=0.1), 0.1, 0.0, 1.0, 1.0)
    assert c.u_kg_s == 0.0 and c.saturated


def test_exact_tracking_and_bumpless_integral() -> None:
    # Tracking with tau 0: the next demand (same error) is u_ref plus one increment Ki e dt.
    s, _ = law_step(NO_RATE, G, LawState(i_kg_s=4.0, u_kg_s=4.0), 1.5, 10.0, 0.2, 1.0,
                    u_ref_kg_s=2.0, track_tau_s=0.0)
    assert demand(G, 1.5, 10.0, s.i_kg_s, 0.2) == pytest.approx(2.0 + 0.01 * 1.5)
    i = bumpless_integral(G, 1.5, 10.0, 0.2, 3.3)
    assert demand(G, 1.5, 10.0, i, 0.2) == pytest.approx(3.3)


def test_gain_change_does_not_bump_the_integral_term() -> None:
    # The integral is stored as a term in kg/s: doubling Ki changes only its slope.
    s0 = LawState(i_kg_s=3.0, u_kg_s=3.5)
    _, a = law_step(NO_RATE, PiffGains(0.5, 0.01, 0.0), s0, 1.0, 0.0, 0.0, 1.0)
    _, b = law_step(NO_RATE, PiffGains(0.5, 0.02, 0.0), s0, 1.0, 0.0, 0.0, 1.0)
    assert a.u_kg_s == b.u_kg_s == 3.5


def test_limits_validation() -> None:
    for bad in ({"u_max_kg_s": 0.0}, {"rate_kg_s2": 0.0}, {"tt_s": 0.0}, {"cutoff_c": -1.0}):
        with pytest.raises(ValueError):
            LawLimits(**bad)


finite = st.floats(-1e3, 1e3, allow_nan=False)


@settings(max_examples=300, deadline=None)
@given(
    kp=st.floats(0.0, 5.0), ki=st.floats(0.0, 0.5), kff=st.floats(0.0, 2.0),
    i=finite, u=st.floats(0.0, 10.0), e=finite, dgt=st.floats(-100.0, 100.0),
    leak=st.floats(0.0, 5.0), dt=st.floats(0.1, 5.0), rate=st.floats(0.01, 5.0),
)
def test_output_always_inside_valve_range_and_rate(
    kp: float, ki: float, kff: float, i: float, u: float, e: float, dgt: float, leak: float,
    dt: float, rate: float,
) -> None:
    lim = LawLimits(rate_kg_s2=rate, cutoff_c=0.0)
    s, out = law_step(lim, PiffGains(kp, ki, kff), LawState(i, u), e, dgt, leak, dt)
    assert 0.0 <= out.u_kg_s <= 10.0
    assert abs(out.u_kg_s - u) <= rate * dt * (1 + 1e-12) + 1e-12
    assert math.isfinite(s.i_kg_s)
