"""The estimator's discrete model against the plant model (pipeline.plant.model) and physics."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.estimator import Held, fx, hx, measurement_noise_std
from pipeline.estimator.model import constants, fx_sigmas, lag_step, substeps, valve_flow
from pipeline.plant.model import Disturbances, PaperParams, rk4_step, simulate, steady_state
from pipeline.plant.valve import ValveCurve

EXT = PaperParams(h_evap_c=650.0, ua=40.0, m_in=30.0, d3=5.0)


def _held(q: float, T_in: float | None = None, d6: float = 0.0) -> Held:
    return Held(q, q, q, 610.0, 62.0, T_in, 160.0, d6)


@pytest.mark.parametrize("params", [PaperParams(), EXT], ids=["paper", "extended"])
@pytest.mark.parametrize("T_in", [None, 480.0])
def test_one_substep_is_the_plant_models_rk4(params: PaperParams, T_in: float | None) -> None:
    # One RK4 substep of the estimator equals pipeline.plant.model.rk4_step on the same inputs.
    held = _held(2.2, T_in, d6=0.01)
    x = np.array([515.0, 455.0, 0.4])
    got = fx(params, x, 1.0, held, 1)
    d = Disturbances(T_gt=610.0, m_steam=62.0, T_spray=160.0, T_dsh_in=T_in, dT_dsh_in_dt=0.01)
    want = rk4_step(params, 515.0, 455.0, 2.2, 0.4, d, 1.0)
    assert got[0] == pytest.approx(want[0], rel=1e-13)
    assert got[1] == pytest.approx(want[1], rel=1e-13)
    assert got[2] == 0.4


def test_substeps_track_the_fine_solution_on_30_s_ticks() -> None:
    # A 30 s tick (the real Xin'an export) needs substeps: RK4 in one 30 s step is unstable for
    # the DSH (lambda = K3 d7 ~ 0.15/s, 30 lambda > 2.78). With the chosen substeps the result
    # matches a 0.05 s reference integration of the plant model.
    p = PaperParams()
    held = _held(3.0)
    c = constants(p, held)
    n = substeps(c, 0.2, 30.0, 0.5)
    assert n * 0.5 >= 30.0 * p.K3 * (62.0 + 3.2)
    x0 = (530.0, 470.0)
    got = fx(p, np.array([*x0, 0.2]), 30.0, held, n)
    d = Disturbances(T_gt=610.0, m_steam=62.0, T_spray=160.0)
    m = 600
    ref = simulate(p, x0, np.full(m + 1, 3.0), np.full(m + 1, 0.2), d, 0.05)
    assert got[0] == pytest.approx(ref[0][m], abs=2e-3)  # degC
    assert got[1] == pytest.approx(ref[1][m], abs=2e-3)


def test_fx_converges_to_the_plant_equilibrium() -> None:
    p = EXT
    held = _held(2.0, 475.0)
    d = Disturbances(T_gt=610.0, m_steam=62.0, T_spray=160.0, T_dsh_in=475.0)
    want = steady_state(p, 2.0, 0.3, d)
    x = np.array([500.0, 440.0, 0.3])
    for _ in range(40):
        x = fx(p, x, 60.0, held, substeps(constants(p, held), 0.3, 60.0, 0.5))
    assert x[0] == pytest.approx(want[0], abs=1e-6)
    assert x[1] == pytest.approx(want[1], abs=1e-6)


def test_fx_sigmas_equals_fx_per_point() -> None:
    p = EXT
    held = _held(1.5)
    X = np.array([[515.0 + i, 455.0 - i, 0.1 * i] for i in range(7)])
    c = constants(p, held)
    many = fx_sigmas(c, X, 1.0, 2)
    for i in range(7):
        np.testing.assert_allclose(many[i], fx(p, X[i], 1.0, held, 2), rtol=1e-15)


def test_hx_rows() -> None:
    x = np.array([510.0, 450.0, 0.25])
    np.testing.assert_allclose(hx(x, 2.0, (0, 1, 2)), [510.0, 450.0, 2.25])
    np.testing.assert_allclose(hx(x, 2.0, (2,)), [2.25])
    np.testing.assert_allclose(hx(x, 2.0, (1,)), [450.0])


@settings(max_examples=200, deadline=None)
@given(
    pts=st.lists(st.tuples(st.floats(0.05, 5.0), st.floats(0.0, 3.0)), min_size=2, max_size=6),
    u=st.floats(-5.0, 30.0),
)
def test_valve_flow_equals_valve_curve(pts: list[tuple[float, float]], u: float) -> None:
    d = np.cumsum([a for a, _ in pts]) - 1.0
    q = np.cumsum([b for _, b in pts])
    curve = ValveCurve(tuple(float(v) for v in d), tuple(float(v) for v in q))
    assert valve_flow(curve, u) == pytest.approx(curve.flow_of(u), rel=1e-12, abs=1e-12)


def test_lag_step_is_the_exact_first_order_response() -> None:
    # Step response of v' = (u - v)/tau sampled at 1 s: v_k = 1 - exp(-k/tau).
    v = 0.0
    for _ in range(7):
        v = lag_step(v, 1.0, 1.0, 4.0)
    assert v == pytest.approx(1.0 - math.exp(-7.0 / 4.0), rel=1e-12)
    assert lag_step(0.3, 2.0, 1.0, 0.0) == 2.0


@pytest.mark.parametrize("sigma", [0.05, 0.5])
def test_measurement_noise_std_recovers_white_noise_on_a_slow_signal(sigma: float) -> None:
    rng = np.random.default_rng(3)
    t = np.arange(5000.0)
    y = 500.0 + 5.0 * np.sin(2 * np.pi * t / 600.0) + sigma * rng.standard_normal(len(t))
    ok = rng.random(len(t)) > 0.05
    est = measurement_noise_std(y, ok)
    assert est == pytest.approx(sigma, rel=0.08)


@pytest.mark.parametrize("dof", [1, 2, 3])
@pytest.mark.parametrize("prob", [0.5, 0.95, 0.999])
def test_gate_quantiles_equal_scipy_chi2(dof: int, prob: float) -> None:
    from scipy.stats import chi2

    from pipeline.estimator.ukf import chi2_ppf

    assert chi2_ppf(prob, dof) == pytest.approx(float(chi2.ppf(prob, dof)), rel=1e-9)
