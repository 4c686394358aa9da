"""Change points inside an identification window (pipeline.leakage.changepoint)."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.identify.window import BALANCE_SIGNALS, balance_water
from pipeline.leakage.changepoint import find_change
from pipeline.signals import QUALITIES

PERIOD = 5.0


def _valve(v: np.ndarray) -> np.ndarray:
    return 0.9 * np.maximum(v - 0.1, 0.0)  # a linear trim with a seat dead zone


def _series(n: int, seed: int, demand: np.ndarray, leak: np.ndarray, offset: np.ndarray,
            sigma: float = 0.05) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    water = _valve(demand) + leak  # what enters the DSH
    m = water + offset + sigma * rng.standard_normal(n)  # the meter
    w_E = water + 0.03 * rng.standard_normal(n)  # the energy balance: water, not offsets
    return m, w_E, np.ones(n, bool)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_a_leak_through_a_valve_held_shut_is_found_and_dated(seed: int) -> None:
    # the valve shut all along (no curve can be fitted), a leak 2 h in
    n = round(4 * 3600 / PERIOD)
    k_on = round(2 * 3600 / PERIOD) + seed * 7
    u = np.zeros(n)
    leak = np.where(np.arange(n) >= k_on, 0.3, 0.0)
    m, w_E, ok = _series(n, seed, u, leak, np.zeros(n))
    for water in (None, w_E):  # with and without the balance
        ch = find_change(u, m, ok, PERIOD, water=water)
        assert ch is not None and ch.channel == "valve"
        assert abs(ch.index - k_on) * PERIOD <= 60.0
        assert ch.shift_kg_s == pytest.approx(0.3, abs=0.08)


def test_a_shut_valve_that_opens_is_learnt_and_a_later_leak_found() -> None:
    n = round(4 * 3600 / PERIOD)
    t = np.arange(n) * PERIOD
    u = np.where((t > 1800) & (t < 4000), 1.5, 0.0)  # a load ramp opened it for a while
    k_on = round(3 * 3600 / PERIOD)
    leak = np.where(np.arange(n) >= k_on, 0.25, 0.0)
    m, w_E, ok = _series(n, 4, u, leak, np.zeros(n))
    ch = find_change(u, m, ok, PERIOD, water=w_E)
    assert ch is not None and abs(ch.index - k_on) * PERIOD <= 60.0


def test_a_meter_offset_at_new_demand_is_found_by_the_balance() -> None:
    # The demand moves to where the curve was never seen, and the meter gains an offset at
    # the same time: the valve cannot judge that block, the balance can.
    n = round(3 * 3600 / PERIOD)
    t = np.arange(n) * PERIOD
    u = np.where(t < 3000, 2.0 + 0.2 * np.sin(t / 300), 6.0)
    k_on = round(3000 / PERIOD)
    off = np.where(np.arange(n) >= k_on, -0.3, 0.0)
    m, w_E, ok = _series(n, 5, u, np.zeros(n), off)
    ch = find_change(u, m, ok, PERIOD, water=w_E)
    assert ch is not None and ch.channel == "balance"
    assert abs(ch.index - k_on) * PERIOD <= 60.0 and ch.shift_kg_s == pytest.approx(-0.3,
                                                                                      abs=0.05)


@pytest.mark.parametrize("seed", [6, 7, 8])
def test_healthy_windows_have_no_change(seed: int) -> None:
    n = round(6 * 3600 / PERIOD)
    t = np.arange(n) * PERIOD
    rng = np.random.default_rng(seed)
    u = np.clip(2.0 + 0.8 * np.sin(t / 2000.0) + 0.05 * rng.standard_normal(n), 0, None)
    u[: round(1800 / PERIOD)] = 0.0  # a shut start
    m, w_E, ok = _series(n, seed, u, np.zeros(n), np.zeros(n))
    assert find_change(u, m, ok, PERIOD, water=w_E) is None
    assert find_change(u, m, ok, PERIOD) is None


@pytest.mark.parametrize("seed", [9, 10])
def test_nan_stretches_neither_raise_nor_hide_or_fake_a_change(seed: int) -> None:
    # A balance outage (a thermocouple bad: NaN water) and a meter outage (ok False, NaN
    # reading) inside the window: a healthy window stays without a change, and a meter
    # offset after both outages is still found by the balance, at its onset.
    n = round(4 * 3600 / PERIOD)
    t = np.arange(n) * PERIOD
    u = 2.0 + 0.5 * np.sin(t / 900.0)
    k_on = round(3 * 3600 / PERIOD)
    for b in (0.0, 0.3):
        off = np.where(np.arange(n) >= k_on, b, 0.0)
        m, w_E, ok = _series(n, seed, u, np.zeros(n), off)
        w_E[round(4000 / PERIOD):round(5200 / PERIOD)] = np.nan  # 20 min without a balance
        gap = slice(round(6000 / PERIOD), round(6600 / PERIOD))  # 10 min without a meter
        m[gap], ok[gap] = np.nan, False
        u[round(7000 / PERIOD):round(7300 / PERIOD)] = np.nan  # 5 min without a demand
        ch = find_change(u, m, ok, PERIOD, water=w_E)
        if b == 0.0:
            assert ch is None
        else:
            assert ch is not None and ch.channel == "balance"
            assert abs(ch.index - k_on) * PERIOD <= 60.0
            assert ch.shift_kg_s == pytest.approx(b, abs=0.05)


def test_no_balance_where_the_water_is_all_nan() -> None:
    # A balance that is never defined judges nothing: the valve residual alone decides.
    n = round(3 * 3600 / PERIOD)
    t = np.arange(n) * PERIOD
    u = 2.0 + 0.5 * np.sin(t / 900.0)
    m, _, ok = _series(n, 11, u, np.zeros(n), np.zeros(n))
    assert find_change(u, m, ok, PERIOD, water=np.full(n, np.nan)) is None


def test_balance_water_is_the_water_of_an_iapws_mixing_and_nan_where_a_signal_is_bad() -> None:
    # The DSH mixing done by iapws (steam at T_in, water at T_spray, adiabatic): the water
    # the balance implies is the water mixed, whatever the meter reads; a bad-quality
    # temperature leaves that tick without a balance; a signal not measured, no balance.
    from iapws import IAPWS97

    from pipeline.leakage.energy import SteamProperties

    props = SteamProperties()
    p, T_spray = 100.0, 150.0

    def h(T: float, pb: float) -> float:
        return float(IAPWS97(P=pb / 10.0, T=T + 273.15).h)

    T_in = [480.0, 470.0, 490.0, 475.0]
    m_st, w = [60.0, 80.0, 70.0, 90.0], [0.5, 2.0, 1.2, 3.5]
    T_out = []
    for Ti, m, ww in zip(T_in, m_st, w, strict=True):
        h_out = (m * h(Ti, p) + ww * h(T_spray, p + props.spray_overpressure_bar)) / (m + ww)
        T_out.append(float(IAPWS97(P=p / 10.0, h=h_out).T) - 273.15)
    cols = {"m_steam": m_st, "T_dsh_in": T_in, "T_dsh_out": T_out,
            "T_spray": [T_spray] * 4, "p_steam": [p] * 4, "m_spray": [9.0] * 4}
    sig = tuple(cols)
    values = np.column_stack([np.asarray(cols[s], float) for s in sig])
    quality = np.zeros(values.shape, np.int8)  # good
    quality[2, sig.index("T_dsh_out")] = QUALITIES.index("bad")
    got = balance_water(sig, values, quality, props)
    assert got is not None
    assert np.isnan(got[2])
    for k in (0, 1, 3):  # 0.3 kJ/kg of table error over ~2000 kJ/kg, times the steam flow
        assert got[k] == pytest.approx(w[k], abs=m_st[k] * 0.6 / 2000.0 + 0.01)
    for missing in BALANCE_SIGNALS:
        keep = [i for i, s in enumerate(sig) if s != missing]
        assert balance_water(tuple(sig[i] for i in keep), values[:, keep],
                             quality[:, keep]) is None


def test_a_shut_valve_cracked_open_on_a_quick_opening_trim_is_not_a_change() -> None:
    # Held shut for the first stretch, then the DCS opens it by 1-2 % of its travel: a
    # quick-opening trim passes a good part of its flow there. Healthy: that is the valve,
    # not a change of the level the shut valve showed.
    n = round(3 * 3600 / PERIOD)
    t = np.arange(n) * PERIOD
    u = np.where(t < 2400, 0.0, 0.15 + 0.05 * np.sin(t / 600.0))  # of 10 kg/s full scale
    water = 10.0 * (1.0 - (1.0 - u / 10.0) ** 2)  # quick-opening: twice the linear flow
    rng = np.random.default_rng(12)
    m = water + 0.05 * rng.standard_normal(n)
    w_E = water + 0.03 * rng.standard_normal(n)
    ok = np.ones(n, bool)
    assert find_change(u, m, ok, PERIOD, water=w_E, full_scale=10.0) is None
    assert find_change(u, m, ok, PERIOD, full_scale=10.0) is None


def test_less_flow_than_the_curve_with_the_meter_on_the_balance_is_no_leak_nor_offset() -> None:
    # The valve passes 0.3 kg/s less than its curve after 2 h (a curve misfit or the
    # positioner's): real water, so the balance agrees with the meter. It is not a leak (a
    # leak is more water) nor a meter offset (the balance would see it): no change where the
    # balance is measured; without it, the valve residual alone cannot tell, and cuts.
    n = round(4 * 3600 / PERIOD)
    t = np.arange(n) * PERIOD
    u = 2.0 + 0.5 * np.sin(t / 900.0)
    k_on = round(2 * 3600 / PERIOD)
    water = _valve(u) - np.where(np.arange(n) >= k_on, 0.3, 0.0)
    rng = np.random.default_rng(13)
    m = water + 0.05 * rng.standard_normal(n)
    w_E = water + 0.03 * rng.standard_normal(n)
    ok = np.ones(n, bool)
    assert find_change(u, m, ok, PERIOD, water=w_E) is None
    ch = find_change(u, m, ok, PERIOD)
    assert ch is not None and abs(ch.index - k_on) * PERIOD <= 60.0
