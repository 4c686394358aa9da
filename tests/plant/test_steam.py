"""The IF97 tables against the ``iapws`` package itself."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from iapws import IAPWS97

from pipeline.plant.steam import steam_tables

P_BAR, P_W_BAR = 100.0, 125.0


@settings(max_examples=60, deadline=None)
@given(T=st.floats(330.0, 700.0))
def test_steam_enthalpy_and_inverse_match_iapws(T: float) -> None:
    t = steam_tables(P_BAR, P_W_BAR)
    ref = IAPWS97(P=P_BAR / 10, T=T + 273.15)
    assert t.h_steam(T) == pytest.approx(ref.h, abs=0.02)  # kJ/kg
    assert t.T_steam(ref.h) == pytest.approx(T, abs=0.01)  # degC
    assert t.cp_steam(T) == pytest.approx(ref.cp, rel=0.01)


@settings(max_examples=40, deadline=None)
@given(T=st.floats(20.0, 300.0))
def test_water_enthalpy_matches_iapws(T: float) -> None:
    t = steam_tables(P_BAR, P_W_BAR)
    ref = IAPWS97(P=P_W_BAR / 10, T=T + 273.15)
    assert ref.region == 1
    assert t.h_water(T) == pytest.approx(ref.h, abs=0.02)


def test_saturation_temperature_is_iapws() -> None:
    t = steam_tables(P_BAR, P_W_BAR)
    assert t.T_sat_c == pytest.approx(IAPWS97(P=P_BAR / 10, x=1.0).T - 273.15, abs=1e-9)


@settings(max_examples=60, deadline=None)
@given(T=st.floats(5.0, 800.0), p=st.floats(1.0, 200.0))
def test_table_builder_enthalpy_is_iapws97s_own(T: float, p: float) -> None:
    """The tables' builder (the region's basic equation, iapws's region choice) gives
    exactly IAPWS97(P, T).h, in regions 1, 2 and 3 alike."""
    from pipeline.plant.steam import if97_h

    ref = IAPWS97(P=p / 10, T=T + 273.15)
    assert if97_h(T, p) == float(ref.h)
