"""The paper's model against physics: adiabatic mixing, equilibrium, first-order dynamics."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.plant.model import Disturbances, PaperParams, derivatives, simulate, steady_state

NOMINAL = Disturbances(T_gt=600.0, m_steam=65.0, T_spray=150.0)


@settings(max_examples=100, deadline=None)
@given(
    u=st.floats(0.0, 10.0), f=st.floats(0.0, 2.0), m=st.floats(30.0, 90.0),
    t_in=st.floats(420.0, 540.0), t_sp=st.floats(100.0, 200.0),
)
def test_constant_cp_mixing_balance(u: float, f: float, m: float, t_in: float, t_sp: float) -> None:
    # With the paper's constant-Cp mixing, the DSH equilibrium is the adiabatic mixing of
    # m kg/s of steam at t_in with (u + f) kg/s of water at t_sp.
    d = Disturbances(T_gt=600.0, m_steam=m, T_spray=t_sp, T_dsh_in=t_in)
    _, x2 = steady_state(PaperParams(), u, f, d)
    w = u + f
    assert x2 == pytest.approx((m * t_in + w * t_sp) / (m + w), rel=1e-12)


@pytest.mark.parametrize(
    "params", [PaperParams(), PaperParams(h_evap_c=700.0, ua=40.0, m_in=0.0)], ids=["paper", "ext"]
)
def test_steady_state_is_an_equilibrium(params: PaperParams) -> None:
    x1, x2 = steady_state(params, 2.5, 0.3, NOMINAL)
    dx1, dx2 = derivatives(params, x1, x2, 2.5, 0.3, NOMINAL)
    assert abs(dx1) < 1e-9 and abs(dx2) < 1e-9


def test_sh_time_constant_is_one_over_k2_d7() -> None:
    # With ua = 0 the SH outlet is a first-order lag of time constant 1/(K2 d7) behind a fast
    # DSH: after one time constant 63 % of a spray step has arrived.
    p = PaperParams()
    x0 = steady_state(p, 2.5, 0.0, NOMINAL)
    x_end = steady_state(p, 3.5, 0.0, NOMINAL)
    n = 1500
    x1, _ = simulate(p, x0, np.full(n, 3.5), np.zeros(n), NOMINAL, 1.0)
    tau = 1.0 / (p.K2 * (65.0 + 3.5))
    frac = (x1[round(tau)] - x0[0]) / (x_end[0] - x0[0])
    # The DSH lag (1/(K3 d7), a few s) delays the response slightly below the pure lag value.
    assert 1 - math.exp(-1) - 0.06 < frac < 1 - math.exp(-1) + 0.01
    assert x1[-1] == pytest.approx(x_end[0], abs=1e-3)


def test_leak_acts_like_spray() -> None:
    p = PaperParams()
    a = steady_state(p, 2.0, 0.5, NOMINAL)
    b = steady_state(p, 2.5, 0.0, NOMINAL)
    assert a == pytest.approx(b)


def test_nominal_point_is_the_papers() -> None:
    x1, _ = steady_state(PaperParams(), 2.5, 0.0, NOMINAL)
    assert 512.0 < x1 < 522.0  # setpoint 517 degC reachable with spray mid-range


def test_valve_curve_monotone_and_extrapolates() -> None:
    from pipeline.plant.valve import ValveCurve

    v = ValveCurve((1.0, 5.0, 10.0), (0.5, 4.0, 9.0))
    u = np.linspace(-2.0, 12.0, 57)
    q = v.flow_at(u)
    assert np.all(np.diff(q) >= 0) and np.all(q >= 0)
    assert v.flow_of(3.0) == pytest.approx(0.5 + 3.5 * 2.0 / 4.0)
    assert v.flow_of(0.0) == pytest.approx(0.5 - 3.5 / 4.0 if 0.5 - 3.5 / 4.0 > 0 else 0.0)
    assert v.flow_of(11.0) == pytest.approx(10.0)
    with pytest.raises(ValueError):
        ValveCurve((0.0, 0.0), (0.0, 1.0))
