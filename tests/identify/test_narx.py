"""The NARX network: the hook signature of the model, its bound and clipping, the analytic
Levenberg-Marquardt Jacobian, and that it learns a known correction and refuses noise."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import approx_fprime

from pipeline.identify import FitOptions, fit_ticks
from pipeline.identify.narx import LaggedDisturbances, NarxModel, lm_problem, train_lm
from pipeline.plant.model import Disturbances, PaperParams, derivatives
from tests.identify.plants import paper_run


def net_of(seed: int = 0, n_in: int = 3, hidden: int = 10) -> NarxModel:
    rng = np.random.default_rng(seed)
    z = rng.normal(size=(n_in, 400)) * [[5.0], [1.0], [1.0]][:n_in] + [[470.0], [2.0], [2.0]][
        :n_in]
    t = 0.05 * np.tanh(z[1] - 2.0) + 0.01 * rng.standard_normal(400)
    return train_lm(z, t, (1,), (0, 3)[: n_in - 1], 1.0, hidden=hidden, max_nfev=20, seed=seed)


def test_hook_plugs_into_model_derivatives() -> None:
    net = net_of()
    p = PaperParams()
    d = Disturbances(T_gt=600.0, m_steam=65.0, T_spray=165.0)
    base = derivatives(p, 517.0, 470.0, 2.0, 0.5, d)
    corr = derivatives(p, 517.0, 470.0, 2.0, 0.5, d, narx=net)
    assert corr[0] == base[0]
    # plain Disturbances: quasi-steady history (every lag = the current value)
    z = np.array([470.0, 2.5, 2.5])
    assert corr[1] - base[1] == pytest.approx(float(net.evaluate(z)), rel=1e-12)
    # with a history, the delayed values come from it
    lags = net.initial_lags(469.0, 1.0)
    dl = LaggedDisturbances(T_gt=600.0, m_steam=65.0, T_spray=165.0, narx_lags=lags)
    got = derivatives(p, 517.0, 470.0, 2.0, 0.5, dl, narx=net)[1] - base[1]
    assert got == pytest.approx(float(net.evaluate(np.array([469.0, 2.5, 1.0]))), rel=1e-12)
    # push: the newest value becomes lag 1
    lags2 = net.push(lags, 471.0, 3.0)
    assert lags2.x2[0] == 471.0 and lags2.x2[1] == 469.0 and lags2.w[0] == 3.0


@settings(max_examples=50, deadline=None)
@given(x2=st.floats(-1e4, 1e4), w1=st.floats(-100, 100), w2=st.floats(-100, 100))
def test_output_bounded_and_clipped_to_training_range(x2: float, w1: float, w2: float) -> None:
    net = net_of()
    z = np.array([x2, w1, w2])
    y = float(net.evaluate(z))
    assert abs(y) <= net.bound() + 1e-12
    assert net.lo is not None and net.hi is not None
    assert y == float(net.evaluate(np.clip(z, net.lo, net.hi)))


def test_analytic_jacobian_matches_finite_differences() -> None:
    rng = np.random.default_rng(1)
    s = rng.normal(size=(3, 60))
    resid, jac = lm_problem(s, np.tanh(s[0]), hidden=4, weight_decay=1e-3)
    theta = rng.normal(size=4 * 3 + 2 * 4 + 1)
    r0 = resid(theta)
    fd = np.column_stack([approx_fprime(theta, lambda th, i=i: resid(th)[i], 1e-7)
                          for i in range(len(r0))]).T
    assert np.allclose(jac(theta), fd, atol=1e-5)


def test_learns_a_known_correction() -> None:
    # target = a smooth function of the delayed water: the fitted network reproduces it.
    rng = np.random.default_rng(2)
    w = rng.uniform(0.0, 5.0, 3000)
    x2 = 470 + rng.normal(0, 3, 3000)
    t = 0.02 * np.tanh(w - 2.5) + 0.001 * (x2 - 470)
    net = train_lm(np.stack([x2, w]), t, (1,), (0,), 1.0, max_nfev=100, weight_decay=1e-6)
    zt = np.stack([470 + rng.normal(0, 3, 200), rng.uniform(0.2, 4.8, 200)])
    yt = 0.02 * np.tanh(zt[1] - 2.5) + 0.001 * (zt[0] - 470)
    assert np.sqrt(np.mean((net.evaluate(zt) - yt) ** 2)) < 0.05 * np.std(yt)


def test_exact_physics_leaves_nothing_for_the_narx() -> None:
    # Data from the paper model itself: any network only fits noise, and validation
    # must reject it.
    sig, t_ns, v, q, _ = paper_run(hours=3.0, seed=11)
    res = fit_ticks(sig, t_ns, v, q, FitOptions())
    assert res.model.narx is None
    assert res.report["narx"]["status"].startswith("dropped")
    assert len(res.report["narx"]["candidates"]) >= 4  # lag sets were tried and judged
