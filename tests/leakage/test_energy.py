"""The DSH energy balance against IAPWS-IF97 (``iapws``), independently of our tables."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from iapws import IAPWS97

from pipeline.leakage.energy import SteamProperties, flow_sensitivity, spray_series, spray_water

PROPS = SteamProperties()


def _h(T_c: float, p_bar: float) -> float:
    return float(IAPWS97(P=p_bar / 10.0, T=T_c + 273.15).h)


def _T(h: float, p_bar: float) -> float:
    return float(IAPWS97(P=p_bar / 10.0, h=h).T) - 273.15


def _t_sat(p_bar: float) -> float:
    return float(IAPWS97(P=p_bar / 10.0, x=1.0).T) - 273.15


@pytest.mark.parametrize("p_bar", [61.3, 99.1, 140.0])
def test_enthalpies_match_iapws_between_grid_pressures(p_bar: float) -> None:
    t_sat = _t_sat(p_bar)
    assert PROPS.t_sat(p_bar) == pytest.approx(t_sat, abs=0.3)
    for T in np.linspace(t_sat + 5.0, 560.0, 9):
        assert PROPS.h_steam(float(T), p_bar) == pytest.approx(_h(float(T), p_bar), abs=0.3)
    for T in (60.0, 120.0, 165.0, 200.0):
        p_w = p_bar + PROPS.spray_overpressure_bar
        assert PROPS.h_water(T, p_bar) == pytest.approx(_h(T, p_w), abs=0.3)


@settings(max_examples=25, deadline=None)
@given(p=st.floats(97.0, 103.0),  # a few tables: each takes a while to build
        m=st.floats(30.0, 110.0), w=st.floats(0.05, 6.0),
       superheat=st.floats(40.0, 140.0), T_spray=st.floats(100.0, 200.0),
       loss_kw=st.floats(0.0, 300.0))
def test_balance_recovers_the_water_of_an_iapws_mixing(p: float, m: float, w: float,
                                                       superheat: float, T_spray: float,
                                                       loss_kw: float) -> None:
    # Adiabatic (or lossy) mixing done by iapws itself: steam at T_in, water at T_spray.
    T_in = _t_sat(p) + superheat
    h_out = (m * _h(T_in, p) + w * _h(T_spray, p + PROPS.spray_overpressure_bar)
             - loss_kw) / (m + w)
    T_out = _T(h_out, p)
    if T_out < _t_sat(p) + 6.0:
        return  # wet or nearly: outside the balance's domain (tested below)
    got = spray_water(PROPS, m, T_in, T_out, T_spray, p, heat_loss_kw=loss_kw)
    assert got is not None
    # 0.3 kJ/kg table error on h_in - h_out, over h_out - h_w (~2000 kJ/kg), times m
    tol = m * 0.6 / (h_out - _h(T_spray, p + PROPS.spray_overpressure_bar)) + 1e-3 * w
    assert got == pytest.approx(w, abs=tol)


def test_a_heat_loss_ignored_reads_as_more_water() -> None:
    p, m, T_in, T_spray, w = 100.0, 65.0, 423.0, 165.0, 1.0
    h_w = _h(T_spray, p + PROPS.spray_overpressure_bar)
    q = 200.0  # kW lost by the DSH
    T_out = _T((m * _h(T_in, p) + w * h_w - q) / (m + w), p)
    naive = spray_water(PROPS, m, T_in, T_out, T_spray, p)
    assert naive is not None
    # the loss, read as water, is q / (h_out - h_w)
    assert naive - w == pytest.approx(q / (_h(T_out, p) - h_w), rel=0.02)


def test_undefined_where_the_outlet_is_wet_or_inputs_are_missing() -> None:
    p = 100.0
    t_sat = _t_sat(p)
    assert spray_water(PROPS, 65.0, 423.0, t_sat + 1.0, 165.0, p) is None
    assert spray_water(PROPS, 65.0, 423.0, 400.0, 165.0, math.nan) is None
    assert spray_water(PROPS, 0.0, 423.0, 400.0, 165.0, p) is None
    assert spray_water(PROPS, 65.0, 423.0, 400.0, 165.0, 300.0) is None  # beyond the tables
    out = spray_series(PROPS, [65.0, 65.0], [423.0, 423.0], [400.0, t_sat], [165.0, 165.0],
                       [p, p])
    assert math.isfinite(out[0]) and math.isnan(out[1])


def test_flow_sensitivity_is_the_derivative_of_the_balance() -> None:
    args = (65.0, 423.0, 400.0, 165.0, 100.0)
    s = flow_sensitivity(PROPS, *args)
    d = 0.05
    w1 = spray_water(PROPS, 65.0, 423.0, 400.0 + d, 165.0, 100.0)
    w0 = spray_water(PROPS, 65.0, 423.0, 400.0 - d, 165.0, 100.0)
    assert s is not None and w1 is not None and w0 is not None
    assert s == pytest.approx(abs(w1 - w0) / (2 * d), rel=0.03)
    # a 1 degC bias of the outlet thermocouple at 65 kg/s: about 0.1 kg/s of water
    assert 0.05 < s < 0.2
