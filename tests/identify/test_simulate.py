"""The fast simulation paths against the model's own RK4 step (pipeline.plant.model), and
the output-error sensitivities against finite differences."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.identify.narx import LaggedDisturbances, NarxModel, train_lm
from pipeline.identify.noe import simulate_sensitivities
from pipeline.identify.simulate import (
    Chunks,
    chunks,
    cut,
    inputs_from,
    one_step,
    simulate_chunks,
    simulate_linear,
    stack_params,
)
from pipeline.plant.model import PaperParams, rk4_step


@pytest.fixture(scope="module")
def inp_and_pieces(paper_fit):  # type: ignore[no-untyped-def]
    data = paper_fit.data
    p = paper_fit.model.params
    inp = inputs_from(data, p.T_gt0, 165.0, False)
    return inp, cut(data.train, 300, 20)[:6]


def small_net(inp, pieces) -> NarxModel:  # type: ignore[no-untyped-def]
    rng = np.random.default_rng(0)
    ks = np.concatenate([np.arange(a, b) for a, b in pieces])
    z = np.stack([inp.x2[ks], inp.x2[ks - 3], inp.w[ks], inp.w[ks - 5]])
    t = 0.01 * rng.standard_normal(len(ks)) + 0.02 * np.tanh(inp.w[ks] - 2.5)
    return train_lm(z, t, (1, 3), (0, 5), 1.0, max_nfev=10)


@settings(max_examples=15, deadline=None)
@given(
    K2=st.floats(5e-5, 3e-4), K3=st.floats(1e-3, 0.05), ua=st.floats(0.0, 80.0),
    h=st.floats(0.0, 800.0), g1=st.floats(5.0, 40.0),
)
def test_linear_form_equals_rk4_step(inp_and_pieces, K2, K3, ua, h, g1) -> None:  # type: ignore[no-untyped-def]
    # Large K3 forces RK4 sub-steps; the linear form must match them too.
    inp, pieces = inp_and_pieces
    p = PaperParams(K2=K2, K3=K3, ua=ua, h_evap_c=h, g1=g1)
    ch = chunks(inp, pieces)
    a1, a2 = simulate_chunks(p, ch, 1.0)
    b1, b2 = simulate_linear(p, ch, 1.0)
    assert np.allclose(a1, b1, rtol=0, atol=1e-8) and np.allclose(a2, b2, rtol=0, atol=1e-8)


def test_reference_simulation_is_the_models_rk4(inp_and_pieces) -> None:  # type: ignore[no-untyped-def]
    # simulate_chunks, itself checked here against a scalar loop over model.rk4_step.
    inp, pieces = inp_and_pieces
    p = PaperParams(h_evap_c=400.0, ua=30.0)
    ch = chunks(inp, pieces[:1])
    s1, _s2 = simulate_chunks(p, ch, 1.0)
    x1, x2 = float(ch.x1[0, 0]), float(ch.x2[0, 0])
    for k in range(ch.shape[1] - 1):
        assert s1[0, k] == pytest.approx(x1, abs=1e-9)
        d = LaggedDisturbances(T_gt=float(ch.T_gt[0, k]), m_steam=float(ch.m_steam[0, k]),
                               T_spray=float(ch.T_spray[0, k]),
                               T_dsh_in=float(ch.T_dsh_in[0, k]))
        x1, x2 = rk4_step(p, x1, x2, float(ch.w[0, k]), 0.0, d, 1.0)


def test_batch_of_parameter_sets_equals_one_by_one(inp_and_pieces) -> None:  # type: ignore[no-untyped-def]
    inp, pieces = inp_and_pieces
    ps = [PaperParams(), PaperParams(K2=2e-4, ua=20.0), PaperParams(K3=0.03, h_evap_c=500.0)]
    ch = chunks(inp, pieces)
    b1, b2 = simulate_linear(stack_params(ps), ch, 1.0)
    for i, p in enumerate(ps):
        a1, a2 = simulate_linear(p, ch, 1.0)
        assert np.allclose(b1[i], a1, atol=1e-9) and np.allclose(b2[i], a2, atol=1e-9)


def test_narx_paths_agree(inp_and_pieces) -> None:  # type: ignore[no-untyped-def]
    inp, pieces = inp_and_pieces
    net = small_net(inp, pieces)
    p = PaperParams(h_evap_c=400.0, ua=30.0, K3=0.02)
    ch = chunks(inp, pieces, history=net.depth)
    a1, a2 = simulate_chunks(p, ch, 1.0, net)
    b1, b2 = simulate_linear(p, ch, 1.0, net)
    s1, s2, _, _ = simulate_sensitivities(p, ch, 1.0, net,
                                          np.concatenate([net.W1.ravel(), net.b1, net.W2,
                                                          [net.b2]]))
    assert np.allclose(a1, b1, atol=1e-8) and np.allclose(a2, b2, atol=1e-8)
    assert np.allclose(s1, b1, atol=1e-9) and np.allclose(s2, b2, atol=1e-9)
    # and the network changed something (the test would be empty otherwise)
    c1, _ = simulate_linear(p, ch, 1.0)
    assert np.max(np.abs(c1 - b1)) > 1e-3


def test_sensitivities_match_finite_differences(inp_and_pieces) -> None:  # type: ignore[no-untyped-def]
    inp, pieces = inp_and_pieces
    net = small_net(inp, pieces)
    p = PaperParams(h_evap_c=400.0, ua=30.0)
    ch: Chunks = chunks(inp, pieces[:3], history=net.depth)
    theta = np.concatenate([net.W1.ravel(), net.b1, net.W2, [net.b2]])
    _s1, _s2, S1, S2 = simulate_sensitivities(p, ch, 1.0, net, theta)
    for i in range(0, theta.size, 7):
        eps = 1e-4 * max(1.0, abs(theta[i]))
        th = theta.copy()
        th[i] += eps
        u1, u2, _, _ = simulate_sensitivities(p, ch, 1.0, net, th)
        th[i] -= 2 * eps
        l1, l2, _, _ = simulate_sensitivities(p, ch, 1.0, net, th)
        fd1 = (u1 - l1) / (2 * eps)
        fd2 = (u2 - l2) / (2 * eps)
        scale = max(1e-3, float(np.max(np.abs(S1[:, :, i]))))
        assert np.max(np.abs(fd1 - S1[:, :, i])) < 1e-3 * scale + 1e-6, i
        assert np.max(np.abs(fd2 - S2[:, :, i])) < 1e-3 * scale + 1e-6, i


def test_one_step_is_one_rk4_step(inp_and_pieces) -> None:  # type: ignore[no-untyped-def]
    inp, pieces = inp_and_pieces
    p = PaperParams(h_evap_c=400.0, ua=30.0)
    k, a1, a2 = one_step(p, inp, pieces[:1])
    j = 10
    d = LaggedDisturbances(T_gt=inp.T_gt[k[j] - 1], m_steam=inp.m_steam[k[j] - 1],
                           T_spray=inp.T_spray[k[j] - 1], T_dsh_in=inp.T_dsh_in[k[j] - 1])
    e1, e2 = rk4_step(p, inp.x1[k[j] - 1], inp.x2[k[j] - 1], inp.w[k[j] - 1], 0.0, d, 1.0)
    assert a1[j] == pytest.approx(e1, abs=1e-9) and a2[j] == pytest.approx(e2, abs=1e-9)
