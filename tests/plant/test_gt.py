"""The GT / upstream-HRSG chain: steady state, first-order lag physics, directions."""

from __future__ import annotations

import math

import pytest

from pipeline.plant import gt

P = gt.GTParams()


def test_initial_state_is_steady() -> None:
    s0 = gt.initial_state(P, 137.0)
    s = s0
    for _ in range(100):
        s, _ = gt.step(P, s, 137.0, 1.0)
    for a, b in zip(vars(s0).values(), vars(s).values(), strict=True):
        assert a == pytest.approx(b, abs=1e-9)


def test_exhaust_temperature_is_a_first_order_lag() -> None:
    s = gt.initial_state(P, 150.0)
    T0 = s.T_gt_c
    T_end = gt.initial_state(P, 175.0).T_gt_c
    n = round(P.tau_T_s)
    for _ in range(n):
        s, o = gt.step(P, s, 175.0, 1.0)
    assert (o.T_gt_c - T0) / (T_end - T0) == pytest.approx(1 - math.exp(-1), abs=1e-9)


def test_dt_independence_of_the_exact_discretisation() -> None:
    a = b = gt.initial_state(P, 120.0)
    for _ in range(600):
        a, oa = gt.step(P, a, 160.0, 1.0)
    for _ in range(300):
        b, ob = gt.step(P, b, 160.0, 2.0)
    # Single lags are exact; the cascaded ones (steam, DSH inlet) agree closely.
    assert oa.T_gt_c == pytest.approx(ob.T_gt_c, abs=1e-9)
    assert oa.m_steam_kg_s == pytest.approx(ob.m_steam_kg_s, abs=0.05)
    assert oa.T_dsh_in_c == pytest.approx(ob.T_dsh_in_c, abs=0.1)


def test_load_increase_heats_the_dsh_inlet_before_the_steam_flow_catches_up() -> None:
    s = gt.initial_state(P, 150.0)
    start = gt.outputs(P, s, 150.0)
    end = gt.outputs(P, gt.initial_state(P, 175.0), 175.0)
    peak = -math.inf
    for _ in range(1500):
        s, o = gt.step(P, s, 175.0, 1.0)
        peak = max(peak, o.T_dsh_in_c)
    assert end.m_steam_kg_s > start.m_steam_kg_s and end.T_gt_c > start.T_gt_c
    assert peak > end.T_dsh_in_c + 0.5  # the evaporator lag makes a transient overshoot
    assert o.T_dsh_in_c == pytest.approx(end.T_dsh_in_c, abs=0.05)


def test_load_is_clipped_to_the_model_range() -> None:
    assert gt.outputs(P, gt.initial_state(P, 1000.0), 1000.0).P_gt_mw == P.P_max_mw
    assert gt.initial_state(P, -5.0) == gt.initial_state(P, P.P_min_mw)
